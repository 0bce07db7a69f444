"""``SimulatedRobotBackend``: a ``kf_lab`` task behind the robot protocol, so the whole hardware path runs without a
robot."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from kf_lab import TASK_NAMES, ActionScale, LabEnv, Workspace
from kf_lab.conventions import IMAGE_KEY, WRIST_IMAGE_KEY
from kf_lab.robot import rpy_to_quat

import numpy as np

from .backend import RobotBackend, RobotState
from .protocol import MotionLimits


class SimulatedRobotBackend(RobotBackend):
    """A ``kf_lab`` task behind the robot protocol: the hardware path, end to end, with no robot.

    The lab env's action scale is set to the server's motion limits, so every increment the server accepts maps
    into ``[-1, 1]`` without clipping and the simulated arm moves by exactly the commanded ``delta``. MuJoCo's
    renderer is bound to the thread that made it, so the env lives on one thread of its own.

    Args:
        task: a ``kf_lab`` task name.
        image_size: front camera size, an int or (height, width).
        wrist_image_size: wrist camera size.
        limits: the server's motion limits (must match the ``ServerConfig``'s).
        plunger: fraction of the plunger stroke per step at a tool command of 1 (pipette tasks).
        workspace: bounds of the simulated arm's commanded pose.
        difficulty: the task's ``Difficulty``.
        seed: seed of the first episode.

    Examples:
        >>> import numpy as np
        >>> backend = SimulatedRobotBackend("petri_dish_delidding", image_size=16, wrist_image_size=16, seed=0)
        >>> before = backend.read_state().proprio
        >>> after = backend.apply(np.array([0.01, 0, 0, 0, 0, 0]), tool=-1.0).proprio
        >>> round(float(after[0] - before[0]), 3), backend.tool, backend.cameras()["image"].shape
        (0.01, 'gripper', (16, 16, 3))
        >>> backend.close()
    """

    can_reset = True

    def __init__(
        self,
        task: str = "petri_dish_delidding",
        image_size=256,
        wrist_image_size=128,
        limits: MotionLimits | None = None,
        plunger: float = ActionScale().plunger,
        workspace: Workspace | None = None,
        difficulty=None,
        seed: int | None = None,
    ):
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r}; expected one of {TASK_NAMES}")
        self.limits = limits or MotionLimits()
        scale = ActionScale(translation=self.limits.max_translation, rotation=self.limits.max_rotation, plunger=plunger)
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kf_robot-sim")
        self.env = self._call(
            lambda: LabEnv(
                task,
                obs_mode="pixels",
                image_size=image_size,
                wrist_image_size=wrist_image_size,
                difficulty=difficulty,
                action_scale=scale,
                workspace=workspace,
                terminate_on_success=False,
            )
        )
        self.tool = self.env.task.tool
        self._observation: dict = {}
        self._info: dict = {}
        self.reset(seed)  # so that read_state and cameras have a scene before the client's first reset

    def _call(self, function):
        return self._thread.submit(function).result()

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        return {IMAGE_KEY: self.env.image_size, WRIST_IMAGE_KEY: self.env.wrist_image_size}

    def reset(self, seed: int | None = None) -> RobotState:
        self._observation, self._info = self._call(lambda: self.env.reset(seed=seed))
        return self.read_state()

    def apply(self, delta: np.ndarray, tool: float) -> RobotState:
        action = np.empty(7)
        action[:3] = np.asarray(delta[:3]) / self.limits.max_translation
        action[3:6] = np.asarray(delta[3:6]) / self.limits.max_rotation
        action[6] = tool
        if np.any(np.abs(action[:6]) > 1 + 1e-9):  # the lab env would clip it silently: a configuration mismatch
            raise ValueError(
                f"delta {np.asarray(delta).tolist()} exceeds this backend's {self.limits}: give the "
                f"SimulatedRobotBackend the server's MotionLimits"
            )
        self._observation, _, _, _, self._info = self._call(lambda: self.env.step(action))
        return self.read_state()

    def read_state(self) -> RobotState:
        return RobotState(self._observation["proprio"], self._info)

    def stop(self) -> None:
        self._call(self._hold_pose)

    def _hold_pose(self) -> None:
        """The simulated arm moves only inside ``step``; stopping makes its commanded pose the measured one, as a
        real arm's stop does, so that no motion left over from the last command runs on the next step."""
        robot, proprio = self.env.robot, self.env.robot.proprioception().astype(np.float64)
        robot.target_pos = np.clip(proprio[:3], robot.low, robot.high)
        robot.target_rpy = proprio[3:6]
        self.env.data.mocap_pos[0] = robot.target_pos
        self.env.data.mocap_quat[0] = rpy_to_quat(robot.target_rpy)

    def cameras(self) -> dict[str, np.ndarray]:
        return {IMAGE_KEY: self._observation[IMAGE_KEY], WRIST_IMAGE_KEY: self._observation[WRIST_IMAGE_KEY]}

    def close(self) -> None:
        self._call(self.env.close)
        self._thread.shutdown()
