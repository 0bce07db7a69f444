"""recipes/record_demos.py driven by a scripted device event stream, from a lab env and from a robot server."""

import doctest
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from kf_torchrl.data import load_demos

from robot_fixtures import bare_arm, serve  # noqa: F401  (fixtures)

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


@pytest.fixture
def record_demos(monkeypatch):
    monkeypatch.syspath_prepend(str(RECIPES))
    spec = importlib.util.spec_from_file_location("record_demos", RECIPES / "record_demos.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "record_demos", module)
    spec.loader.exec_module(module)
    return module


class ScriptedDevice:
    """A human at the keyboard, poll by poll: each poll returns the next list of (key, pressed) events."""

    def __init__(self, *polls):
        self.polls = list(polls)

    def poll(self):
        return self.polls.pop(0) if self.polls else []


TAKE_OVER = [("space", True), ("space", False)]
END = [("enter", True), ("enter", False)]


def test_keyboard_demos_from_the_lab_env_are_stored_in_the_demo_format(record_demos, tmp_path):
    device = ScriptedDevice(
        [],
        [],
        TAKE_OVER + [("w", True), ("g", True)],  # waits two polls, takes over: +x, gripper toggled closed
        [("g", False)],
        [],
        [],
        [("w", False)] + END,  # 4 steps of +x, then a still step that ends the demo
        TAKE_OVER + [("r", True)],
        [("r", False)] + END,  # the second demo: one step up, one still
    )
    cfg = record_demos.Config(
        demos=2, image_size=32, wrist_image_size=24, keep_failures=True, realtime=False, output=tmp_path / "demos"
    )
    path = record_demos.main(cfg, source=device, ask=lambda question: pytest.fail(f"asked {question!r}"))
    demos = load_demos(path)
    assert len(demos) == 2 and demos.lengths == [6, 3]
    first, second = demos[0], demos[1]
    np.testing.assert_array_equal(first["action"][:4, 0], [1, 1, 1, 1])
    assert first["action"][4].abs().sum() == 1.0 and first["action"][4, 6] == 1.0, "still, the gripper kept closed"
    assert first["action"][:5, 6].tolist() == [1.0] * 5 and first["is_terminal"][-1]
    assert second["action"][0, 2] == 1.0 and second["action"][1, :6].abs().sum() == 0
    assert first["image"].shape == (6, 32, 32, 3) and first["wrist_image"].shape == (6, 24, 24, 3)
    assert first["stage"][0] == 0, "the lab env's ground-truth stages are recorded"
    metadata = demos.metadata
    assert metadata["demonstrator"] == "teleop:keyboard" and metadata["image_size"] == 32
    assert metadata["stages"] == ["Reach", "Grasp", "Lift", "Relocate"] and metadata["successes"] == [False, False]


def test_failed_demos_are_dropped_unless_kept(record_demos, tmp_path):
    device = ScriptedDevice(TAKE_OVER, END, TAKE_OVER, END)
    cfg = record_demos.Config(
        demos=1, max_attempts=2, image_size=16, wrist_image_size=16, realtime=False, output=tmp_path / "demos"
    )
    with pytest.raises(RuntimeError, match="only 0 of 1 demos were kept in 2 attempts; nothing was written"):
        record_demos.main(cfg, source=device)
    assert not (tmp_path / "demos").exists()


def test_on_a_robot_without_info_the_demonstrator_says_whether_it_succeeded(record_demos, tmp_path, bare_arm, serve):
    questions = []

    def ask(question):
        questions.append(question)
        return "y" if question == record_demos.SUCCESS_QUESTION else ""

    device = ScriptedDevice(TAKE_OVER + [("a", True)], [("a", False)] + END)
    cfg = record_demos.Config(
        env="robot", port=serve(bare_arm).port, demos=1, realtime=False, output=tmp_path / "demos"
    )
    demos = load_demos(record_demos.main(cfg, source=device, ask=ask))
    assert questions == ["reset the scene, then press Enter", record_demos.SUCCESS_QUESTION]
    episode = demos[0]
    assert episode["stage"].tolist() == [-1, -1, -1], "a real robot knows no stages"
    assert episode["image"].shape == (3, 48, 64, 3) and demos.metadata["image_size"] == [48, 64]
    np.testing.assert_allclose(episode["proprio"][1, 1] - episode["proprio"][0, 1], 0.01, atol=1e-6)
    assert demos.metadata["source"] == "robot" and demos.metadata["successes"] == [True]


def test_the_config_refuses_unknown_settings(record_demos):
    for field, value in (("task", "juggling"), ("env", "cloud"), ("device", "theremin"), ("demos", 0)):
        with pytest.raises(ValueError, match=field if field != "env" else "env must be"):
            record_demos.Config(**{field: value})


def test_examples_in_the_recipe_docstrings_run(record_demos):
    assert doctest.testmod(record_demos).failed == 0
