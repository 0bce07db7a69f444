import sys
import tomllib
import types
from collections import namedtuple
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.hil import (
    DEFAULT_KEY_MAP,
    EventQueue,
    GamepadIntervener,
    KeyboardIntervener,
    PygameJoystickSource,
    PynputKeyboardSource,
    SpaceMouseSource,
)


class ScriptedSource:
    """A fake device: each poll returns the next list of events (none once the script is used up)."""

    def __init__(self, *polls):
        self.polls = list(polls)

    def poll(self):
        return self.polls.pop(0) if self.polls else []


def step(tool=-1.0):
    action = torch.zeros(7)
    action[6] = tool
    return TensorDict(action=action)


def press(*keys):
    return [(key, True) for key in keys]


def release(*keys):
    return [(key, False) for key in keys]


@pytest.mark.parametrize("key", sorted(DEFAULT_KEY_MAP))
def test_each_held_key_drives_its_dimension_and_sign(key):
    keyboard = KeyboardIntervener(ScriptedSource(press("space", key)))
    action = keyboard(step())
    dim, value = DEFAULT_KEY_MAP[key]
    expected = torch.zeros(7)
    expected[dim], expected[6] = value, -1.0
    assert action.dtype == torch.float32 and torch.equal(action, expected)


def test_keyboard_motion_follows_held_keys_and_opposite_keys_cancel():
    keyboard = KeyboardIntervener(ScriptedSource(press("space", "w", "a"), press("s"), release("w", "s", "a")))
    assert keyboard(step())[:3].tolist() == [1.0, 1.0, 0.0]
    assert keyboard(step())[:3].tolist() == [0.0, 1.0, 0.0]
    assert keyboard(step())[:6].tolist() == [0.0] * 6


def test_toggle_key_starts_and_ends_a_takeover_and_key_repeat_is_ignored():
    keyboard = KeyboardIntervener(
        ScriptedSource([], press("space"), press("space"), release("space"), press("space") + release("space"))
    )
    assert keyboard(step()) is None
    assert keyboard(step()) is not None
    assert keyboard(step()) is not None  # a repeated press of the held key does not toggle back
    assert keyboard(step()) is not None
    assert keyboard(step()) is None
    assert (keyboard.takeovers, keyboard.intervened_steps) == (1, 3)


def test_tool_toggle_starts_from_the_policy_command():
    keyboard = KeyboardIntervener(
        ScriptedSource(press("g") + release("g"), press("space"), press("g") + release("g"), [], press("g"))
    )
    assert keyboard(step(tool=0.7)) is None  # a tool press while the policy drives is ignored
    assert keyboard(step(tool=0.7))[6].item() == pytest.approx(0.7)  # taking over keeps the grip as it is
    assert keyboard(step(tool=0.7))[6].item() == -1.0
    assert keyboard(step(tool=0.7))[6].item() == -1.0
    assert keyboard(step(tool=0.7))[6].item() == 1.0
    # a tool press in the same step as the takeover applies after the policy's command is taken
    same_step = KeyboardIntervener(ScriptedSource(press("space", "g")))
    assert same_step(step(tool=1.0))[6].item() == -1.0


def test_keyboard_reset_ends_the_takeover_and_clears_the_counters():
    keyboard = KeyboardIntervener(ScriptedSource(press("space")))
    assert keyboard(step()) is not None and keyboard.takeovers == 1
    keyboard.reset()
    assert (keyboard.takeovers, keyboard.intervened_steps) == (0, 0)
    assert keyboard(step()) is None


def test_keyboard_rejects_bad_configuration():
    with pytest.raises(ValueError, match="must differ"):
        KeyboardIntervener(EventQueue(), tool_key="w")
    with pytest.raises(ValueError, match="tool index"):
        KeyboardIntervener(EventQueue(), key_map={"u": (6, 1.0)})
    with pytest.raises(ValueError, match="tool_index"):
        KeyboardIntervener(EventQueue(), tool_index=7)
    with pytest.raises(TypeError, match="poll"):
        KeyboardIntervener(source=[("w", True)])
    with pytest.raises(ValueError, match="batch size"):
        KeyboardIntervener(EventQueue())(TensorDict(action=torch.zeros(2, 7), batch_size=[2]))


def test_gamepad_deadzone_scale_and_sign():
    events = [
        ("button", 0, True),
        ("axis", 0, 0.05),
        ("axis", 1, 0.55),
        ("axis", 2, -1.0),
        ("axis", 3, 0.6),
        ("axis", 4, 0.6),
    ]
    axis_map = {0: (0, 1.0), 1: (1, 1.0), 2: (2, -0.5), 3: (3, 4.0), 4: (4, 1.0), 5: (4, 1.0)}
    gamepad = GamepadIntervener(ScriptedSource(events, [("axis", 5, 0.6)]), axis_map=axis_map, deadzone=0.1)
    action = gamepad(step())
    # inside the deadzone: 0; outside: rescaled from the deadzone's edge; scaled, signed and clipped
    assert action.tolist() == pytest.approx([0.0, 0.5, 0.5, 1.0, 5 / 9, 0.0, -1.0])
    assert gamepad(step())[4].item() == 1.0  # two axes on one index add up (10 / 9), then clip


def test_gamepad_takeover_button_is_held_for_control():
    gamepad = GamepadIntervener(
        ScriptedSource([("axis", 0, 1.0)], [("button", 0, True)], [], [("button", 0, False)], [("button", 0, True)])
    )
    assert gamepad(step()) is None  # axes move, but the button is not held
    assert gamepad(step())[0].item() == 1.0
    assert gamepad(step())[0].item() == 1.0
    assert gamepad(step()) is None
    assert gamepad(step()) is not None
    assert (gamepad.takeovers, gamepad.intervened_steps) == (2, 3)


def test_gamepad_tool_button_toggles_and_reset_counts_a_held_takeover_anew():
    gamepad = GamepadIntervener(
        ScriptedSource([("button", 0, True)], [("button", 1, True)], [("button", 1, False)], [("button", 1, True)])
    )
    assert [gamepad(step(tool=-1.0))[6].item() for _ in range(4)] == [-1.0, 1.0, 1.0, -1.0]
    gamepad.reset()
    assert (gamepad.takeovers, gamepad.intervened_steps) == (0, 0)
    assert gamepad(step(tool=0.3))[6].item() == pytest.approx(0.3) and gamepad.takeovers == 1


def test_gamepad_rejects_bad_events_and_configuration():
    with pytest.raises(ValueError, match="unknown event kind"):
        GamepadIntervener(ScriptedSource([("hat", 0, 1)]))(step())
    with pytest.raises(ValueError, match="deadzone"):
        GamepadIntervener(EventQueue(), deadzone=1.0)
    with pytest.raises(ValueError, match="must differ"):
        GamepadIntervener(EventQueue(), tool_button=0)
    with pytest.raises(ValueError, match="axis 0"):
        GamepadIntervener(EventQueue(), axis_map={0: (6, 1.0)})
    with pytest.raises(ValueError, match="non-finite"):
        GamepadIntervener(EventQueue(), axis_map={0: (0, float("nan"))})


@pytest.mark.parametrize(
    "build, module, hint",
    [
        (KeyboardIntervener, "pynput", "KeyboardIntervener without a source needs pynput"),
        (GamepadIntervener, "pygame", "GamepadIntervener without a source needs pygame"),
        (SpaceMouseSource, "pyspacemouse", "SpaceMouseSource needs pyspacemouse"),
    ],
)
def test_missing_backend_names_the_extra_to_install(monkeypatch, build, module, hint):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail
    monkeypatch.delitem(sys.modules, f"{module}.keyboard", raising=False)
    with pytest.raises(ImportError, match=hint) as missing:
        build()
    assert "pip install 'kf_torchrl[teleop]'" in str(missing.value)


def test_the_teleop_extra_brings_every_device_library():
    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    extra = {requirement.split(">")[0].split("=")[0] for requirement in project["optional-dependencies"]["teleop"]}
    assert extra == {"pynput", "pygame", "pyspacemouse"}


def test_gamepad_import_error_points_to_the_spacemouse_adapter(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)
    with pytest.raises(ImportError, match="SpaceMouseSource"):
        PygameJoystickSource()


def test_pynput_source_names_keys_and_queues_events(monkeypatch):
    class Listener:
        def __init__(self, on_press, on_release):
            self.on_press, self.on_release, self.running = on_press, on_release, False

        def start(self):
            self.running = True

        def stop(self):
            self.running = False

    keyboard = types.SimpleNamespace(Listener=Listener)
    monkeypatch.setitem(sys.modules, "pynput", types.SimpleNamespace(keyboard=keyboard))
    monkeypatch.setitem(sys.modules, "pynput.keyboard", keyboard)
    source = PynputKeyboardSource()
    listener = source._listener
    assert listener.running
    listener.on_press(types.SimpleNamespace(char="W"))
    listener.on_press(types.SimpleNamespace(name="space"))
    listener.on_release(types.SimpleNamespace(char="W"))
    assert source.poll() == [("w", True), ("space", True), ("w", False)]
    source.close()
    assert not listener.running


def test_spacemouse_source_turns_its_state_into_gamepad_events(monkeypatch):
    State = namedtuple("State", ["t", "x", "y", "z", "roll", "pitch", "yaw", "buttons"])
    states = [
        State(0.0, 0.5, 0.0, 0.0, 0.0, 0.0, -0.5, [1, 0]),
        State(0.1, 0.5, 0.0, 0.0, 0.0, 0.0, -0.5, [1, 0]),
        State(0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0]),
    ]
    monkeypatch.setitem(
        sys.modules, "pyspacemouse", types.SimpleNamespace(open=lambda: True, read=lambda: states.pop(0))
    )
    source = SpaceMouseSource()
    events = source.poll()
    assert events[:6] == [("axis", 0, 0.5)] + [("axis", i, 0.0) for i in range(1, 5)] + [("axis", 5, -0.5)]
    assert events[6:] == [("button", 0, True)]
    assert source.poll()[6:] == []  # buttons are reported when they change
    assert source.poll()[6:] == [("button", 0, False)]

    states[:] = [State(0.0, 0.55, 0.0, 0.0, 0.0, 0.0, 0.0, [1, 0])]
    gamepad = GamepadIntervener(SpaceMouseSource())
    assert gamepad(step()).tolist() == pytest.approx([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


def test_spacemouse_that_cannot_open_raises(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyspacemouse", types.SimpleNamespace(open=lambda: None))
    with pytest.raises(RuntimeError, match="SpaceMouse"):
        SpaceMouseSource()
