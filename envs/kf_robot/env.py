"""``RobotEnv``: a Gymnasium env with the spaces of ``kf_lab.LabEnv`` (pixels mode) that drives a real or simulated
arm through a ``RobotServer``, with the safety checks on the client side."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from kf_lab import TASKS, ActionScale, Workspace
from kf_lab.cameras import check_image_size
from kf_lab.conventions import (
    ACTION_DIM,
    CONTROL_HZ,
    IMAGE_KEY,
    STATE_DIM,
    STATE_KEY,
    WRIST_IMAGE_KEY,
    validate_action,
)

import gymnasium as gym
import numpy as np

from kf_torchrl._validation import positive_int

from .client import RobotClient
from .protocol import DEFAULT_PORT, MotionLimits, RobotError, RobotTimeoutError, StateReply

IMAGE_KEYS = (IMAGE_KEY, WRIST_IMAGE_KEY)
RESET_PROMPT = "reset the scene, then press Enter"


@dataclass(frozen=True)
class SafetyConfig:
    """The client's safety checks: where the commanded pose may go, how far a step may move it, how old data may be.

    Args:
        workspace: bounds (task frame) the commanded TCP position is clipped to, and the roll/pitch limit.
        limits: per-step, per-axis caps on the increment actually sent; they also bound the step back into the
            workspace of a pose that starts outside it. Must not exceed the server's limits.
        response_timeout: seconds a ``step`` or ``state`` reply may take before the watchdog stops the robot.
        frame_timeout: largest age in seconds of a camera frame before the watchdog stops the robot.
        reset_timeout: seconds a ``reset`` may take (a real arm's homing is slow).
        stop_timeout: seconds allowed for a watchdog ``stop`` to be confirmed before the connection is dropped.

    Examples:
        >>> SafetyConfig().response_timeout
        0.5
        >>> SafetyConfig(frame_timeout=0)
        Traceback (most recent call last):
        ...
        ValueError: SafetyConfig.frame_timeout must be a positive number of seconds, got 0
    """

    workspace: Workspace = field(default_factory=Workspace)
    limits: MotionLimits = field(default_factory=MotionLimits)
    response_timeout: float = 0.5
    frame_timeout: float = 0.5
    reset_timeout: float = 30.0
    stop_timeout: float = 1.0

    def __post_init__(self):
        if not isinstance(self.workspace, Workspace):
            raise ValueError(f"SafetyConfig.workspace must be a kf_lab.Workspace, got {type(self.workspace).__name__}")
        if not isinstance(self.limits, MotionLimits):
            raise ValueError(f"SafetyConfig.limits must be a MotionLimits, got {type(self.limits).__name__}")
        for name in ("response_timeout", "frame_timeout", "reset_timeout", "stop_timeout"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ValueError(f"SafetyConfig.{name} must be a positive number of seconds, got {value!r}")


def _info_value(value):
    """A wire value as the lab env's ``info`` gives it: numpy scalars, so TorchRL's info reader can copy them."""
    if isinstance(value, bool):
        return np.bool_(value)
    if isinstance(value, int):
        return np.int64(value)
    if isinstance(value, float):
        return np.float64(value)
    return value


class RobotEnv(gym.Env):
    """A robot behind a ``RobotServer``, with exactly the observation and action spaces of ``kf_lab.LabEnv``.

    Observations are ``image`` and ``wrist_image`` (RGB ``uint8``) and ``proprio`` (``float32``, 7), the action a
    7-vector in ``[-1, 1]`` (``kf_lab.conventions``), at 10 Hz. Before anything is sent the action is checked
    (NaN or inf raise ``ValueError``), clipped to ``[-1, 1]``, scaled to metres and radians with ``action_scale``,
    and the commanded pose is clipped to ``safety.workspace`` and each increment to ``safety.limits``. The
    commanded pose is tracked here from the pose read back at reset, as the simulated arm does.

    Each image comes from the server or, for the keys in ``cameras``, from a camera on this machine
    (``kf_robot.OpenCVCamera``). The watchdog stops the robot and raises ``RobotTimeoutError`` when a reply takes
    longer than ``safety.response_timeout`` or a frame is older than ``safety.frame_timeout``; a lost server raises
    ``RobotConnectionError``. After either, ``step`` refuses until ``reset`` (which reconnects if needed).
    ``close()`` and Ctrl-C during ``step`` send ``stop`` first.

    Reset: the arm goes to its start pose; if the backend cannot reset the scene (a real robot),
    ``reset_prompt(RESET_PROMPT)`` is then called (default ``input``: a human resets the scene and presses Enter)
    and the state is read afresh.

    Reward and ``info``: ``info`` carries what the server knows (a simulated backend: ``stage``, ``stage_name``,
    ``is_success``, ``failure_*`` as the lab env gives them; a real robot: nothing). The reward is 1 on a step
    whose ``info`` says ``is_success`` and 0 otherwise, and that ends the episode if ``terminate_on_success``; on
    a real robot it is therefore always 0, and the keyframe reward (``kf_torchrl.transforms.KeyframeProgressReward``,
    with its ``terminate_on_success``) is the only success signal. Episodes are truncated after
    ``max_episode_steps``.

    Args:
        host: the server's address.
        port: the server's port.
        keys: this client's CURVE key folder (``python -m kf_robot.keys DIR`` makes ``DIR/client``), needed when
            the server has keys.
        task: the ``kf_lab`` task being run, for its tool (checked against the server's), episode length and
            instruction.
        image_size: front image (height, width), or an int; ``None`` takes the camera's size.
        wrist_image_size: wrist image size, likewise.
        cameras: observation key (``"image"``, ``"wrist_image"``) to a local camera; the env closes them on ``close``.
        action_scale: metres and radians per step of a full action (the tool command is sent as it is).
        safety: workspace, per-step limits and watchdog timeouts.
        reset_prompt: called with ``RESET_PROMPT`` when the backend cannot reset the scene; default ``input``.
        max_episode_steps: default the task's.
        terminate_on_success: end the episode when ``info`` reports success.
        connect_timeout: seconds to connect and say ``hello``.

    Attributes:
        task: the ``kf_lab`` task class (its ``stages``, ``instruction``, ``tool``; nothing is simulated here).
        client: the ``RobotClient``.

    Examples:
        >>> import numpy as np
        >>> from kf_robot import RobotServer, ServerConfig, SimulatedRobotBackend
        >>> backend = SimulatedRobotBackend("petri_dish_delidding", image_size=(48, 64), wrist_image_size=32)
        >>> server = RobotServer(backend, ServerConfig(port=0)).start()
        >>> env = RobotEnv(port=server.port, task="petri_dish_delidding")
        >>> obs, info = env.reset(seed=0)
        >>> sorted(obs), obs["image"].shape, obs["proprio"].dtype, info["stage_name"]
        (['image', 'proprio', 'wrist_image'], (48, 64, 3), dtype('float32'), 'Reach')
        >>> obs, reward, terminated, truncated, info = env.step(np.array([1, 0, 0, 0, 0, 0, -1], np.float32))
        >>> env.close(); server.close(); backend.close()
    """

    metadata = {"render_modes": [], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        keys: str | Path | None = None,
        task: str = "petri_dish_delidding",
        image_size=None,
        wrist_image_size=None,
        cameras: Mapping | None = None,
        action_scale: ActionScale | None = None,
        safety: SafetyConfig | None = None,
        reset_prompt: Callable[[str], object] | None = None,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = True,
        connect_timeout: float = 5.0,
    ):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; expected one of {tuple(TASKS)}")
        self.task = TASKS[task]
        self.action_scale = action_scale or ActionScale()
        self.safety = safety or SafetyConfig()
        if not isinstance(self.action_scale, ActionScale) or not isinstance(self.safety, SafetyConfig):
            raise ValueError("action_scale must be a kf_lab.ActionScale and safety a SafetyConfig")
        self.max_episode_steps = self.task.max_episode_steps if max_episode_steps is None else max_episode_steps
        positive_int("max_episode_steps", self.max_episode_steps)
        self.local_cameras = dict(cameras or {})
        if unknown := set(self.local_cameras) - set(IMAGE_KEYS):
            raise ValueError(f"cameras may only give {IMAGE_KEYS}, got {sorted(unknown)}")
        self.reset_prompt = reset_prompt or input
        self.terminate_on_success = terminate_on_success
        self._server_cameras = tuple(key for key in IMAGE_KEYS if key not in self.local_cameras)
        self._connection = dict(
            host=host, port=port, keys=keys, connect_timeout=connect_timeout, stop_timeout=self.safety.stop_timeout
        )
        self.client: RobotClient | None = None
        self._connect()
        try:
            requested = {IMAGE_KEY: image_size, WRIST_IMAGE_KEY: wrist_image_size}
            self.image_sizes = {key: self._image_size(key, requested[key]) for key in IMAGE_KEYS}
        except ValueError:
            self.client.close()  # the server serves one client at a time: do not keep it waiting on a dead env
            raise
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                STATE_KEY: gym.spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32),
                **{
                    key: gym.spaces.Box(0, 255, shape=(*self.image_sizes[key], 3), dtype=np.uint8) for key in IMAGE_KEYS
                },
            }
        )
        self._target = np.zeros(6)  # the commanded pose (x, y, z, roll, pitch, yaw), set from the read-back at reset
        self._steps = 0
        self._needs_reset = True

    # --- connection ---------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        client = RobotClient(**self._connection)
        server, limits = client.server, self.safety.limits
        problems = []
        if server.tool is not None and server.tool != self.task.tool:
            problems.append(f"the server's tool is {server.tool!r} but task {self.task.name} uses {self.task.tool!r}")
        if limits.max_translation > server.limits.max_translation or limits.max_rotation > server.limits.max_rotation:
            problems.append(
                f"safety.limits {limits} exceed the server's {server.limits}, which would refuse the larger steps"
            )
        if missing := [key for key in self._server_cameras if key not in server.cameras]:
            problems.append(
                f"the server has no camera {missing} (it has {sorted(server.cameras)}): give a local "
                f"camera for it in cameras="
            )
        if problems:
            client.close()
            raise ValueError("; ".join(problems))
        if self.client is not None:  # a reconnection: the spaces are fixed, the server's cameras must not change
            changed = [key for key in self._server_cameras if server.cameras[key] != self.image_sizes[key]]
            if changed:
                client.close()
                raise ValueError(f"after reconnecting, the server's cameras {changed} changed size")
        self.client = client

    def _image_size(self, key: str, requested) -> tuple[int, int]:
        if key in self.local_cameras:
            actual, where = tuple(self.local_cameras[key].size), "the local camera"
        else:
            actual, where = self.client.server.cameras[key], "the server's camera"
        if requested is not None and (wanted := check_image_size(f"{key} size", requested)) != actual:
            raise ValueError(
                f"{where} for {key!r} gives {actual[0]} x {actual[1]} images, but {wanted[0]} x "
                f"{wanted[1]} was asked for: configure the camera's size, or pass None to take it"
            )
        return actual

    # --- gym API ----------------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        try:
            if self.client is None or not self.client.connected:
                self._connect()
            reply = self.client.reset(seed, self._server_cameras, timeout=self.safety.reset_timeout)
            if not self.client.server.can_reset:
                self.reset_prompt(RESET_PROMPT)
                # the scene changed while the human worked: read the state and frames again
                reply = self.client.read_state(self._server_cameras, timeout=self.safety.response_timeout)
            observation = self._observation(reply)
        except KeyboardInterrupt:
            self._halt()
            raise
        self._target = reply.proprio[:6].astype(np.float64)
        self._steps, self._needs_reset = 0, False
        return observation, {key: _info_value(value) for key, value in reply.info.items()}

    def step(self, action):
        if self._needs_reset:
            raise RobotError(
                "call reset() before step(): first, and after a watchdog stop, a refused command or a lost connection"
            )
        action = validate_action(action)  # shape, NaN and inf raise here, before anything is sent
        delta, tool = self._increment(action)
        try:
            reply = self.client.step(delta, tool, self._server_cameras, timeout=self.safety.response_timeout)
            self._target += delta
            observation = self._observation(reply)
        except KeyboardInterrupt:
            self._needs_reset = True
            self._halt()
            raise
        except RobotError:
            self._needs_reset = True
            raise
        info = {key: _info_value(value) for key, value in reply.info.items()}
        success = bool(info.get("is_success", False))
        self._steps += 1
        terminated = success and self.terminate_on_success
        return observation, float(success), terminated, self._steps >= self.max_episode_steps, info

    def close(self):
        if self.client is not None:
            self._halt()
            self.client.close()
            self.client = None
        for camera in self.local_cameras.values():
            camera.close()
        self.local_cameras = {}

    # --- safety -----------------------------------------------------------------------------------------------------
    def _increment(self, action: np.ndarray) -> tuple[np.ndarray, float]:
        """The physical increment for a validated, clipped action: scaled, then kept in the workspace and limits."""
        scale, workspace, limits = self.action_scale, self.safety.workspace, self.safety.limits
        position, rpy = self._target[:3], self._target[3:]
        goal_position = np.clip(position + action[:3] * scale.translation, workspace.low, workspace.high)
        goal_rpy = rpy + action[3:6] * scale.rotation
        goal_rpy[:2] = np.clip(goal_rpy[:2], -workspace.max_tilt, workspace.max_tilt)
        delta = np.concatenate([goal_position - position, goal_rpy - rpy])
        delta[:3] = np.clip(delta[:3], -limits.max_translation, limits.max_translation)
        delta[3:] = np.clip(delta[3:], -limits.max_rotation, limits.max_rotation)
        return delta, float(action[6])

    def _observation(self, reply: StateReply) -> dict:
        observation = {STATE_KEY: reply.proprio}
        for key in IMAGE_KEYS:
            if key in self.local_cameras:
                image, age = self.local_cameras[key].read()
                where = "local camera"
            else:
                image, age = reply.images[key], reply.frame_ages[key]
                where = "server's camera"
            if age > self.safety.frame_timeout:
                self._needs_reset = True
                self._halt()
                raise RobotTimeoutError(
                    f"the {where} frame for {key!r} is {age:.3f} s old, over the "
                    f"{self.safety.frame_timeout} s limit; the robot was sent stop"
                )
            if image.shape != self.observation_space[key].shape or image.dtype != np.uint8:
                raise ValueError(
                    f"the {where} for {key!r} gave {image.dtype} {image.shape}, not uint8 "
                    f"{self.observation_space[key].shape}"
                )
            observation[key] = image
        return observation

    def _halt(self) -> None:
        """Best-effort stop: used on the way out of an error, where a second error would hide the first."""
        if self.client is not None and self.client.connected:
            try:
                self.client.stop()
            except RobotError:
                pass
