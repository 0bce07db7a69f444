"""The arm behind a ``RobotServer``: ``RobotBackend`` (what a user implements with a robot SDK) and ``RobotState``
(what every command reads back)."""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .protocol import PROPRIO_DIM, ProtocolError, check_info


@dataclass(frozen=True)
class RobotState:
    """What a backend reads back after a command: proprioception and, where it knows them, task facts.

    Args:
        proprio: 7 numbers as ``kf_lab.conventions`` defines them: TCP position (x, y, z) in metres in the task
            frame, roll-pitch-yaw in radians relative to the tool-down home orientation, tool state in ``[0, 1]``.
        info: task facts for the client's ``info`` (``stage``, ``is_success``...); a real robot gives none.

    Examples:
        >>> import numpy as np
        >>> RobotState(np.zeros(7), {"stage": np.int64(2)}).info
        {'stage': 2}
        >>> RobotState(np.full(7, np.nan))
        Traceback (most recent call last):
        ...
        ValueError: RobotState.proprio must be 7 finite numbers, got [nan, nan, nan, nan, nan, nan, nan]
    """

    proprio: np.ndarray
    info: Mapping = field(default_factory=dict)

    def __post_init__(self):
        proprio = np.asarray(self.proprio, dtype=np.float32)
        if proprio.shape != (PROPRIO_DIM,) or not np.all(np.isfinite(proprio)):
            raise ValueError(f"RobotState.proprio must be {PROPRIO_DIM} finite numbers, got {proprio.tolist()}")
        object.__setattr__(self, "proprio", proprio)
        try:
            object.__setattr__(self, "info", check_info(dict(self.info)))
        except ProtocolError as error:
            raise ValueError(f"RobotState.info: {error}") from None


class RobotBackend(abc.ABC):
    """The arm behind a ``RobotServer``: fill these methods in with your robot SDK's calls.

    The server validates every command before calling a method: ``apply`` only ever sees finite increments within
    the server's ``MotionLimits``. ``stop`` is called from another thread than the other methods, possibly while
    ``apply`` runs, and must be safe there (typically: set the SDK's halt flag or call its stop). The
    template in ``docs/robot_protocol.md`` shows a skeleton.

    Attributes:
        can_reset: whether ``reset`` also resets the scene (a simulator); if not, the client asks a human.
        tool: the tool, as ``kf_lab`` tasks name it (``"gripper"``, ``"pipette"``, ``"pipette_with_tip"``); the
            client checks it against its task, since the tool command means different things per tool.

    Examples:
        >>> import numpy as np
        >>> class StillArm(RobotBackend):  # a robot that never moves, with one 2 x 2 camera
        ...     tool = "gripper"
        ...     def camera_sizes(self): return {"image": (2, 2)}
        ...     def reset(self, seed=None): return self.read_state()
        ...     def apply(self, delta, tool): return self.read_state()
        ...     def read_state(self): return RobotState(np.zeros(7))
        ...     def stop(self): pass
        ...     def cameras(self): return {"image": np.zeros((2, 2, 3), np.uint8)}
        >>> StillArm().apply(np.zeros(6), 0.0).proprio.dtype
        dtype('float32')
    """

    can_reset: bool = False
    tool: str | None = None

    @abc.abstractmethod
    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Camera name (``"image"``, ``"wrist_image"``) to the (height, width) that ``cameras`` returns."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> RobotState:
        """Moves to the start pose (and, if ``can_reset``, resets the scene with ``seed``); returns the state."""

    @abc.abstractmethod
    def apply(self, delta: np.ndarray, tool: float) -> RobotState:
        """Adds ``delta`` (x, y, z in metres, roll, pitch, yaw in radians, world axes) to the commanded TCP pose,
        sets the tool command (normalised, ``[-1, 1]``), waits for the control period and returns the state."""

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """The current state, without moving."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halts all motion now and holds the current pose; the tool keeps its command."""

    @abc.abstractmethod
    def cameras(self) -> dict[str, np.ndarray]:
        """The newest frame of every camera: RGB ``uint8`` of shape ``(height, width, 3)`` per ``camera_sizes``."""

    def frame_ages(self) -> dict[str, float]:
        """Seconds since each frame of the last ``cameras()`` call was captured; empty means just captured."""
        return {}

    def close(self) -> None:
        """Releases the robot and cameras (the server never calls it: whoever made the backend does)."""
