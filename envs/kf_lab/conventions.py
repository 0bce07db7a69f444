"""Observation and action conventions shared by every kf_lab environment.

This module is the single place where the interface between a policy and a robot is defined. The simulated lab
tasks use it, and a hardware environment reuses it unchanged, so that a policy, encoder and reward trained in
simulation run on a real arm.

Control
    10 Hz: one ``step`` is 0.1 s of robot time.

Action: a float vector of length 7 in ``[-1, 1]``
    ``a[0:3]``  end-effector translation increment (x, y, z) in the world frame, scaled by
                ``ActionScale.translation`` metres per step (default 0.01 m, i.e. at most 0.1 m/s);
    ``a[3:6]``  end-effector rotation increment (roll, pitch, yaw) about the world axes, scaled by
                ``ActionScale.rotation`` radians per step (default 0.05 rad);
    ``a[6]``    tool command. Gripper (parallel fingers): the target opening, -1 fully open, +1 fully closed.
                Pipette: the plunger velocity, +1 presses the plunger a full stroke in
                ``1 / ActionScale.plunger`` steps, -1 releases it as fast.
    Values outside ``[-1, 1]`` are clipped (not rejected). An action of the wrong shape, or containing NaN or
    inf, raises ``ValueError``. The commanded pose is further clipped to the workspace bounds and tilt limit.

Observation: a dict
    ``"image"``        front (side) RGB camera, ``uint8`` of shape ``(H, W, 3)``, default 256 x 256;
    ``"wrist_image"``  wrist RGB camera, ``uint8`` of shape ``(h, w, 3)``, default 128 x 128;
    ``"proprio"``      proprioception, ``float32`` of length 7: end-effector position (x, y, z) in metres,
                       orientation (roll, pitch, yaw) in radians relative to the home orientation (tool pointing
                       down), and the tool state in ``[0, 1]`` (gripper: 0 open, 1 closed; pipette: plunger
                       position, 0 released, 1 pressed).
    In the state-only mode (``obs_mode="state"``) the two images are absent and ``"object_state"`` (privileged
    object poses and task variables, task-specific length) is added instead; no real robot gives it.

The image keys follow TorchRL's VLA wrapper convention (``image``, ``wrist_image``). Proprioception is called
``proprio`` rather than the VLA's ``state`` because TorchRL's ``GymEnv`` renames a top-level ``state`` key to
``observation``; a pipeline that wants the VLA layout maps ``proprio`` to ``("observation", "state")``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONTROL_HZ = 10
ACTION_DIM = 7
STATE_DIM = 7

IMAGE_KEY = "image"
WRIST_IMAGE_KEY = "wrist_image"
STATE_KEY = "proprio"
OBJECT_STATE_KEY = "object_state"

OBS_MODES = ("pixels", "state")


@dataclass(frozen=True)
class ActionScale:
    """How a normalised action maps to physical increments.

    Args:
        translation: metres per step for an action of magnitude 1 on a translation axis.
        rotation: radians per step for an action of magnitude 1 on a rotation axis.
        plunger: fraction of the full plunger stroke per step for a pipette tool command of 1.

    Examples:
        >>> import numpy as np, kf_lab
        >>> env = kf_lab.LabEnv("petri_dish_delidding", obs_mode="state", action_scale=ActionScale(translation=0.02))
        >>> _ = env.reset(seed=0)
        >>> before = env.robot.target_pos.copy()
        >>> _ = env.step(np.array([1, 0, 0, 0, 0, 0, 0], dtype=np.float32))  # full speed along +x
        >>> round(float(env.robot.target_pos[0] - before[0]), 6)  # metres commanded in one step
        0.02
        >>> ActionScale(rotation=0.0)
        Traceback (most recent call last):
        ...
        ValueError: ActionScale.rotation must be a positive finite number, got 0.0
    """

    translation: float = 0.01
    rotation: float = 0.05
    plunger: float = 0.25

    def __post_init__(self):
        for name in ("translation", "rotation", "plunger"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ActionScale.{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class Workspace:
    """Bounds the commanded end-effector pose is clipped to (metres, radians).

    Args:
        low: lower corner (x, y, z) of the reachable box.
        high: upper corner (x, y, z).
        max_tilt: largest roll or pitch away from the tool-down orientation.

    Examples:
        >>> import numpy as np, kf_lab
        >>> env = kf_lab.LabEnv("petri_dish_delidding", obs_mode="state", workspace=Workspace(high=(0.25, 0.2, 0.21)))
        >>> _ = env.reset(seed=0)  # the TCP starts 0.2 m above the bench
        >>> for _ in range(3):  # command 1 cm up per step, three times
        ...     _ = env.step(np.array([0, 0, 1, 0, 0, 0, 0], dtype=np.float32))
        >>> round(float(env.robot.target_pos[2]), 6)  # clipped to the top of the workspace
        0.21
        >>> Workspace(low=(0.0, 0.0, 0.1), high=(0.2, 0.2, 0.1))
        Traceback (most recent call last):
        ...
        ValueError: Workspace low (0.0, 0.0, 0.1) must be below high (0.2, 0.2, 0.1) on every axis
        >>> Workspace(low=(0.0,))
        Traceback (most recent call last):
        ...
        ValueError: Workspace.low must be 3 finite numbers (x, y, z), got (0.0,)
    """

    low: tuple[float, float, float] = (-0.25, -0.2, 0.005)
    high: tuple[float, float, float] = (0.25, 0.2, 0.35)
    max_tilt: float = 0.5

    def __post_init__(self):
        for name in ("low", "high"):
            value = getattr(self, name)
            try:
                bound = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                bound = None
            if bound is None or bound.shape != (3,) or not np.all(np.isfinite(bound)):
                raise ValueError(f"Workspace.{name} must be 3 finite numbers (x, y, z), got {value!r}")
        if any(lo >= hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"Workspace low {self.low} must be below high {self.high} on every axis")
        if not 0 <= self.max_tilt < math.pi / 2:
            raise ValueError(f"Workspace.max_tilt must be in [0, pi/2), got {self.max_tilt}")


def validate_action(action) -> np.ndarray:
    """Checks an action and returns it as a clipped float64 array.

    Raises:
        ValueError: if the shape is not ``(7,)`` or any entry is NaN or infinite.
    """
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action contains NaN or inf: {array.tolist()}")
    return np.clip(array, -1.0, 1.0)
