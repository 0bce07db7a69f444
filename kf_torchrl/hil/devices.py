"""Teleoperation interveners for a real robot: keyboard, gamepad and SpaceMouse, reading from event sources.

A device intervener reads events from a *source*, any object with ``poll() -> list[event]`` that returns the
events since the last call. The real sources (:class:`PynputKeyboardSource`, :class:`PygameJoystickSource`,
:class:`SpaceMouseSource`) import their backend only when built (``pip install 'kf_torchrl[teleop]'`` installs all
three), so this module needs none of them; tests and other front ends push events into an :class:`EventQueue`.
Like :class:`ScriptedIntervener`, a device intervener counts :attr:`takeovers` and :attr:`intervened_steps` in the
current episode (cleared by ``reset``).
"""

from __future__ import annotations

import abc
import importlib
import math
from collections import deque
from collections.abc import Mapping
from typing import Protocol

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .intervention import Intervener, _check_unbatched


class EventSource(Protocol):
    """What a device intervener reads: ``poll()`` returns the events since the last call, oldest first.

    Examples:
        >>> isinstance(EventQueue().poll(), list)
        True
    """

    def poll(self) -> list: ...


class EventQueue:
    """A thread-safe event source: a device thread (or a test) pushes events, the intervener polls them.

    Examples:
        >>> queue = EventQueue()
        >>> queue.push(("w", True))
        >>> queue.poll(), queue.poll()
        ([('w', True)], [])
    """

    def __init__(self):
        self._events = deque()  # append and popleft are atomic, so a listener thread may push while we poll

    def push(self, event) -> None:
        self._events.append(event)

    def poll(self) -> list:
        return [self._events.popleft() for _ in range(len(self._events))]


def _check_targets(targets: Mapping[str, int], action_dim: int, tool_index: int) -> None:
    """Checks the action indices that keys or axes drive (checked before a device is opened)."""
    if not 0 <= tool_index < action_dim:
        raise ValueError(f"tool_index must be in [0, {action_dim}), got {tool_index}")
    for what, dim in targets.items():
        if not 0 <= dim < action_dim or dim == tool_index:
            raise ValueError(
                f"{what} maps to action index {dim}: it must be in [0, {action_dim}) and not the tool "
                f"index {tool_index} (the tool has its own key or button)"
            )


TELEOP_EXTRA = "pip install 'kf_torchrl[teleop]'"  # the extra that brings pynput, pygame and pyspacemouse


def _import_backend(module: str, user: str, hint: str = ""):
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"{user} needs {module.split('.')[0]}, which failed to import ({error}): {TELEOP_EXTRA} "
            f"installs it with the other teleoperation libraries{hint}"
        ) from error


class _TeleopIntervener(Intervener):
    """Shared logic: the human is in control or not; motion comes from the device, the tool from a toggle.

    Subclasses handle events (setting ``_in_control``, counting tool toggles in ``_tool_flips``) and compute the
    motion part of the action.
    """

    def __init__(self, source: EventSource, action_dim: int, tool_index: int, action_key: NestedKey):
        if not callable(getattr(source, "poll", None)):
            raise TypeError(f"source must have a poll() method returning events, got {type(source)}")
        self.source, self.action_dim, self.tool_index, self.action_key = source, action_dim, tool_index, action_key
        self._in_control = False
        self._tool_flips = 0
        self.reset()

    def reset(self) -> None:
        self.takeovers = 0
        self.intervened_steps = 0
        self._was_in_control = False  # a takeover held across the episode start counts in the new episode

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        _check_unbatched(tensordict, type(self).__name__)
        for event in self.source.poll():
            self._handle(event)
        if not self._in_control:
            self._was_in_control = False
            self._tool_flips = 0  # tool presses while the policy drives are ignored
            return None
        if not self._was_in_control:
            # start from the policy's tool command, so that taking over never opens or closes the gripper by itself
            self._tool = float(tensordict.get(self.action_key)[self.tool_index].clamp(-1, 1))
            self.takeovers += 1
        if self._tool_flips % 2:
            self._tool = -1.0 if self._tool > 0 else 1.0
        self._was_in_control, self._tool_flips = True, 0
        self.intervened_steps += 1
        action = self._motion().clamp(-1, 1)
        action[self.tool_index] = self._tool
        return action

    @abc.abstractmethod
    def _handle(self, event) -> None:
        """Updates the device state from one event."""

    @abc.abstractmethod
    def _motion(self) -> torch.Tensor:
        """The action from the device state, before the tool command is set."""


DEFAULT_KEY_MAP = {
    "w": (0, 1.0),
    "s": (0, -1.0),
    "a": (1, 1.0),
    "d": (1, -1.0),
    "r": (2, 1.0),
    "f": (2, -1.0),
    "q": (5, 1.0),
    "e": (5, -1.0),
}


class KeyboardIntervener(_TeleopIntervener):
    """Keyboard teleoperation: a toggle key hands control to the human and back; held keys move the tool centre.

    While in control, every held key of ``key_map`` adds its value to its action index: by default w/s is +x/-x,
    a/d +y/-y, r/f +z/-z and q/e yaw +/-, at full scale; the sum is clipped to ``[-1, 1]``. The tool command is
    a toggle: each press of ``tool_key`` flips it between -1 and +1 (gripper: open and closed; pipette: release
    and press the plunger), starting from the policy's command when the takeover begins. Events are
    ``(key, pressed)`` pairs; a press of a key already held (the OS's key repeat) is ignored. :meth:`reset`
    ends a takeover, so that each episode starts with the policy in control.

    Args:
        source: the event source; ``None`` listens to the keyboard through ``pynput``.
        toggle_key: starts and ends a takeover.
        tool_key: toggles the tool command.
        key_map: key name -> (action index, value added while held).
        action_dim: length of the action.
        tool_index: the tool command's index in the action.
        action_key: the policy's proposed action, read for its tool command.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> keys = EventQueue()
        >>> keyboard = KeyboardIntervener(keys)
        >>> step = TensorDict(action=torch.ones(7))
        >>> keyboard(step) is None
        True
        >>> for event in [("space", True), ("space", False), ("w", True), ("e", True)]:
        ...     keys.push(event)
        >>> keyboard(step).tolist()
        [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0]
    """

    def __init__(
        self,
        source: EventSource | None = None,
        toggle_key: str = "space",
        tool_key: str = "g",
        key_map: Mapping[str, tuple[int, float]] = DEFAULT_KEY_MAP,
        action_dim: int = 7,
        tool_index: int = 6,
        action_key: NestedKey = "action",
    ):
        if toggle_key == tool_key or {toggle_key, tool_key} & set(key_map):
            raise ValueError(f"toggle_key {toggle_key!r}, tool_key {tool_key!r} and the motion keys must differ")
        _check_targets({f"key {key!r}": dim for key, (dim, _) in key_map.items()}, action_dim, tool_index)
        super().__init__(PynputKeyboardSource() if source is None else source, action_dim, tool_index, action_key)
        self.toggle_key, self.tool_key, self.key_map = toggle_key, tool_key, dict(key_map)
        self._held: set[str] = set()

    def reset(self) -> None:
        super().reset()
        self._in_control = False

    def _handle(self, event) -> None:
        key, pressed = event
        if not pressed:
            self._held.discard(key)
            return
        if key in self._held:
            return
        self._held.add(key)
        if key == self.toggle_key:
            self._in_control = not self._in_control
        elif key == self.tool_key:
            self._tool_flips += 1

    def _motion(self) -> torch.Tensor:
        action = torch.zeros(self.action_dim)
        for key in self._held & self.key_map.keys():
            dim, value = self.key_map[key]
            action[dim] += value
        return action


class GamepadIntervener(_TeleopIntervener):
    """Gamepad or SpaceMouse teleoperation: held takeover button = human in control (HIL-SERL's semantics).

    Events are ``("axis", index, value)`` with ``value`` in ``[-1, 1]`` and ``("button", index, pressed)``.
    ``axis_map`` sends axes to action indices with a per-axis scale (a negative scale flips the sign); axes
    mapped to one index add up and the action is clipped to ``[-1, 1]``. Inside ``deadzone`` an axis reads 0,
    and outside it is rescaled so that it still reaches 1 (no jump at the deadzone's edge). The default map is
    the identity on the first six axes, a SpaceMouse's x, y, z, roll, pitch, yaw. Each press of ``tool_button``
    flips the tool command between -1 and +1, starting from the policy's command when the takeover begins.

    Args:
        source: the event source; ``None`` reads the first joystick through ``pygame``; for a 3Dconnexion
            SpaceMouse pass ``SpaceMouseSource()``.
        axis_map: axis index -> (action index, scale).
        deadzone: axis magnitude read as 0, in ``[0, 1)``.
        takeover_button: held while the human is in control.
        tool_button: toggles the tool command.
        action_dim: length of the action.
        tool_index: the tool command's index in the action.
        action_key: the policy's proposed action, read for its tool command.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> pad = EventQueue()
        >>> gamepad = GamepadIntervener(pad, axis_map={0: (0, 1.0), 1: (2, -0.5)}, deadzone=0.1)
        >>> for event in [("button", 0, True), ("axis", 0, 0.05), ("axis", 1, 1.0)]:
        ...     pad.push(event)
        >>> gamepad(TensorDict(action=-torch.ones(7))).tolist()
        [0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0]
    """

    def __init__(
        self,
        source: EventSource | None = None,
        axis_map: Mapping[int, tuple[int, float]] | None = None,
        deadzone: float = 0.1,
        takeover_button: int = 0,
        tool_button: int = 1,
        action_dim: int = 7,
        tool_index: int = 6,
        action_key: NestedKey = "action",
    ):
        if not 0.0 <= deadzone < 1.0:
            raise ValueError(f"deadzone must be in [0, 1), got {deadzone}")
        if takeover_button == tool_button:
            raise ValueError(f"takeover_button and tool_button must differ, both are {tool_button}")
        axis_map = {axis: (axis, 1.0) for axis in range(6)} if axis_map is None else dict(axis_map)
        for axis, (_, scale) in axis_map.items():
            if not math.isfinite(scale):
                raise ValueError(f"axis {axis} has a non-finite scale {scale}")
        _check_targets({f"axis {axis}": dim for axis, (dim, _) in axis_map.items()}, action_dim, tool_index)
        super().__init__(PygameJoystickSource() if source is None else source, action_dim, tool_index, action_key)
        self.axis_map, self.deadzone = axis_map, float(deadzone)
        self.takeover_button, self.tool_button = takeover_button, tool_button
        self._axes: dict[int, float] = {}

    def _handle(self, event) -> None:
        kind, index, value = event
        if kind == "axis":
            self._axes[index] = float(value)
        elif kind != "button":
            raise ValueError(
                f"unknown event kind {kind!r}: expected ('axis', index, value) or ('button', index, pressed)"
            )
        elif index == self.takeover_button:
            self._in_control = bool(value)
        elif index == self.tool_button and value:
            self._tool_flips += 1

    def _motion(self) -> torch.Tensor:
        action = torch.zeros(self.action_dim)
        for axis, (dim, scale) in self.axis_map.items():
            value = self._axes.get(axis, 0.0)
            magnitude = max(abs(value) - self.deadzone, 0.0) / (1.0 - self.deadzone)
            action[dim] += math.copysign(magnitude, value) * scale
        return action


class PynputKeyboardSource(EventQueue):
    """The keyboard, through a ``pynput`` listener thread: ``(key, pressed)`` events, key names lower-case.

    Letters and digits are named by their character (``"w"``), other keys by pynput's name (``"space"``).

    Raises:
        ImportError: if ``pynput`` is missing or has no backend here (it needs a display).

    Examples:
        >>> source = PynputKeyboardSource()  # doctest: +SKIP
        >>> keyboard = KeyboardIntervener(source)  # doctest: +SKIP
    """

    def __init__(self):
        super().__init__()
        keyboard = _import_backend(
            "pynput.keyboard", "KeyboardIntervener without a source", "; or pass an event source"
        )

        def name(key) -> str:
            char = getattr(key, "char", None)
            return char.lower() if char else getattr(key, "name", str(key))

        self._listener = keyboard.Listener(
            on_press=lambda key: self.push((name(key), True)), on_release=lambda key: self.push((name(key), False))
        )
        self._listener.start()

    def close(self) -> None:
        """Stops the listener thread."""
        self._listener.stop()


class _StateSource(abc.ABC):
    """Turns a polled device state (axis values, button states) into events: every axis, changed buttons."""

    def __init__(self):
        self._buttons: list[bool] = []

    @abc.abstractmethod
    def _read(self) -> tuple[list[float], list[bool]]:
        """The device's axis values and button states now."""

    def poll(self) -> list:
        axes, buttons = self._read()
        previous = self._buttons + [False] * (len(buttons) - len(self._buttons))
        self._buttons = list(buttons)
        return [("axis", index, float(value)) for index, value in enumerate(axes)] + [
            ("button", index, now) for index, (now, was) in enumerate(zip(buttons, previous)) if now != was
        ]


class PygameJoystickSource(_StateSource):
    """A gamepad through ``pygame``'s joystick module: its axes every poll, its buttons when they change.

    Args:
        index: which joystick.

    Raises:
        ImportError: if ``pygame`` is missing.
        RuntimeError: if no such joystick is connected.

    Examples:
        >>> gamepad = GamepadIntervener(PygameJoystickSource())  # doctest: +SKIP
    """

    def __init__(self, index: int = 0):
        super().__init__()
        self._pygame = _import_backend(
            "pygame",
            "GamepadIntervener without a source",
            "; for a 3Dconnexion SpaceMouse, pass source=SpaceMouseSource() (pyspacemouse, in the same extra)",
        )
        self._pygame.init()
        count = self._pygame.joystick.get_count()
        if index >= count:
            raise RuntimeError(f"no joystick {index}: {count} connected")
        self._joystick = self._pygame.joystick.Joystick(index)
        self._joystick.init()

    def _read(self) -> tuple[list[float], list[bool]]:
        self._pygame.event.pump()  # pygame refreshes the joystick state only while its events are pumped
        joystick = self._joystick
        return (
            [joystick.get_axis(i) for i in range(joystick.get_numaxes())],
            [bool(joystick.get_button(i)) for i in range(joystick.get_numbuttons())],
        )


class SpaceMouseSource(_StateSource):
    """A 3Dconnexion SpaceMouse through ``pyspacemouse``: axes x, y, z, roll, pitch, yaw (0-5), then buttons.

    Raises:
        ImportError: if ``pyspacemouse`` is missing.
        RuntimeError: if no SpaceMouse can be opened.

    Examples:
        >>> gamepad = GamepadIntervener(SpaceMouseSource())  # doctest: +SKIP
    """

    def __init__(self):
        super().__init__()
        self._pyspacemouse = _import_backend("pyspacemouse", "SpaceMouseSource")
        if not self._pyspacemouse.open():
            raise RuntimeError(
                "no 3Dconnexion SpaceMouse could be opened (is it plugged in, and may this user "
                "read its hidraw device?)"
            )

    def _read(self) -> tuple[list[float], list[bool]]:
        state = self._pyspacemouse.read()
        return [state.x, state.y, state.z, state.roll, state.pitch, state.yaw], [bool(b) for b in state.buttons]
