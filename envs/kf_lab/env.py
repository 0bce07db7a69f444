"""``LabEnv``: a Gymnasium environment that joins a lab task, the simulated robot and the cameras."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first ``import mujoco``

import gymnasium as gym
import mujoco
import numpy as np

from .cameras import Cameras, check_image_size
from .conventions import (
    ACTION_DIM,
    IMAGE_KEY,
    OBJECT_STATE_KEY,
    OBS_MODES,
    STATE_DIM,
    STATE_KEY,
    WRIST_IMAGE_KEY,
    ActionScale,
    Workspace,
    validate_action,
)
from .robot import SimRobot
from .scene import scene_xml
from .tasks import LabTask, make_task


class LabEnv(gym.Env):
    """A simulated laboratory task at 10 Hz with the observation and action conventions of ``kf_lab.conventions``.

    The reward is 1 on the step the strict success predicate first holds and 0 otherwise; the paper's rewards
    (keyframe progress, sparse) are TorchRL transforms of the ``kf_torchrl`` library. ``info`` carries the
    simulator's ground truth: ``stage`` (index of the stage being worked on; ``len(task.stages)`` once all are
    done), ``stage_name``, ``is_success`` and one latched ``failure_<mode>`` flag per failure mode of the task.

    Args:
        task: a task name (see ``kf_lab.TASK_NAMES``) or a ``LabTask`` instance.
        obs_mode: ``"pixels"`` (both cameras and proprioception) or ``"state"`` (proprioception and privileged
            object state, no rendering; for fast tests and state-based baselines).
        image_size: front camera size, an int or (height, width).
        wrist_image_size: wrist camera size, an int or (height, width).
        difficulty: the task's ``Difficulty`` (defaults to the paper's settings).
        action_scale: how actions map to physical increments.
        workspace: bounds of the commanded pose.
        terminate_on_success: end the episode when the task succeeds.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns the front camera).

    Examples:
        >>> import gymnasium as gym, kf_lab
        >>> env = gym.make("kf_lab/PetriDishDelidding-v0", obs_mode="state")
        >>> obs, info = env.reset(seed=0)
        >>> obs["proprio"].shape, info["stage_name"]
        ((7,), 'Reach')
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str | LabTask = "petri_dish_delidding",
        obs_mode: str = "pixels",
        image_size=256,
        wrist_image_size=128,
        difficulty=None,
        action_scale: ActionScale | None = None,
        workspace: Workspace | None = None,
        terminate_on_success: bool = True,
        render_mode: str | None = None,
    ):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if isinstance(task, LabTask):
            if difficulty is not None:
                raise ValueError("pass difficulty to the task, not to the env, when giving a LabTask instance")
            self.task = task
        else:
            self.task = make_task(task, difficulty)
        self.obs_mode, self.render_mode = obs_mode, render_mode
        self.terminate_on_success = terminate_on_success
        self.image_size = check_image_size("image_size", image_size)
        self.wrist_image_size = check_image_size("wrist_image_size", wrist_image_size)

        framebuffer = (
            max(self.image_size[1], self.wrist_image_size[1]),
            max(self.image_size[0], self.wrist_image_size[0]),
        )
        xml = scene_xml(
            self.task.tool, self.task.objects_xml(), self.task.equalities_xml(), self.task.home, framebuffer
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.robot = SimRobot(
            self.model, self.data, self.task.tool, action_scale or ActionScale(), workspace or Workspace()
        )
        self.task.bind(self.model, self.data, self.robot)
        self._cameras: Cameras | None = None  # created on first render, in the process that renders

        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        spaces = {STATE_KEY: gym.spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32)}
        if obs_mode == "pixels":
            spaces[IMAGE_KEY] = gym.spaces.Box(0, 255, shape=(*self.image_size, 3), dtype=np.uint8)
            spaces[WRIST_IMAGE_KEY] = gym.spaces.Box(0, 255, shape=(*self.wrist_image_size, 3), dtype=np.uint8)
        else:
            self.robot.reset(self.task.home)
            self.task.start_episode(np.random.default_rng(0))  # a placeholder episode, to size object_state
            mujoco.mj_forward(self.model, self.data)
            dim = int(self.task.object_state().shape[0])
            spaces[OBJECT_STATE_KEY] = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    # --- gym API ----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.robot.reset(self.task.home)
        self.task.start_episode(self.np_random)
        mujoco.mj_forward(self.model, self.data)
        self.task.update_progress()
        return self._observation(), self.task.info()

    def step(self, action):
        action = validate_action(action)
        self.robot.apply(action)
        self.task.before_physics()
        self.robot.step_physics()
        self.task.after_physics()
        self.task.update_progress()
        info = self.task.info()
        success = info["is_success"]
        reward = 1.0 if success else 0.0
        terminated = bool(success and self.terminate_on_success)
        return self._observation(), reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_camera("front")

    def close(self):
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None

    # --- helpers ----------------------------------------------------------------------------------------------
    def render_camera(self, camera: str) -> np.ndarray:
        """Renders ``"front"`` or ``"wrist"`` at its configured size, whatever the observation mode."""
        if self._cameras is None:
            self._cameras = Cameras(self.model, {"front": self.image_size, "wrist": self.wrist_image_size})
        return self._cameras.render(self.data, camera)

    def _observation(self) -> dict:
        obs = {STATE_KEY: self.robot.proprioception()}
        if self.obs_mode == "pixels":
            obs[IMAGE_KEY] = self.render_camera("front")
            obs[WRIST_IMAGE_KEY] = self.render_camera("wrist")
        else:
            obs[OBJECT_STATE_KEY] = self.task.object_state().astype(np.float32)
        return obs
