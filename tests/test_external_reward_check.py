"""The keyframe reward's whole path on Gymnasium-Robotics' Fetch pick-and-place (benchmarks/external_reward_check.py)
at toy size: the scripted demonstrator succeeds on course and fails in each failure mode, the check runs end to end
and writes the reward benchmark's tables, and its encoder and generator are made by the recipes, run as commands."""

import importlib
import json
from pathlib import Path

import pytest

from kf_torchrl.encoders import load_checkpoint
from kf_torchrl.modules import load_generator

pytest.importorskip("gymnasium_robotics", reason="the external extra (pip install -e .[external])")

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def check(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports fetch_scripted from beside it
    return importlib.import_module("external_reward_check")


def test_the_demonstrator_succeeds_on_course_and_fails_off_course(check):
    fetch = check.fetch
    env = fetch.FetchCameras(image_size=16, wrist_image_size=16)
    for mode in (None, *fetch.FAILURES):
        episode = check.run_episode(env, fetch.ScriptedPicker(env, "non_expert", mode, seed=60_001), 60_001)
        assert episode["success"] == (mode is None), mode
        stages = episode["stages"]
        assert stages == sorted(stages) and stages[0] == 0  # advanced in order, latched
        if mode is None:
            assert episode["terminated"] and stages[-1] == len(fetch.STAGES)
        else:
            assert len(episode["actions"]) == env.max_episode_steps and stages[-1] < len(fetch.STAGES)
    assert episode["observations"][0]["image"].shape == (16, 16, 3)
    env.close()


def test_the_defaults_are_counts(check):
    # the pipeline's demo count defaults to the lab task's own, which Fetch has not: the check sets the paper's 20
    defaults = check.Config()
    assert (defaults.demos, defaults.holdout_demos) == (20, 5)


@pytest.mark.slow
def test_the_check_runs_end_to_end_with_the_recipes_artefacts(check, tmp_path):
    cfg = check.Config(
        demos=2,
        holdout_demos=1,
        image_size=48,
        wrist_image_size=32,
        encoder_steps=5,
        generator_steps=5,
        episodes=1,
        classifier_steps=5,
        output_dir=tmp_path / "check",
    )
    results = check.main(cfg)
    rows = results["rows"]
    keyframe_rows = ["default", "default, mean sequence", "kf_torchrl default", "default, demo thresholds"]
    keyframe_rows += ["kf_torchrl default, demo thresholds", "default, mean sequence, demo thresholds"]
    assert list(rows) == [*keyframe_rows, "clock", "success classifier"]
    kinds = ["success", *(mode.name for mode in check.fetch.FAILURES)]
    for row in rows.values():
        assert [episode["kind"] for episode in row["episodes"]] == kinds
        assert -1 <= row["spearman"] <= 1 and 0 <= row["false_completion"] <= 1
    assert rows["clock"]["false_completion"] == 1.0  # failures run to the time limit, past the demos' length
    assert list(results["goals"]) == keyframe_rows
    assert set(results["generator_evaluation"]) == {"generator", "nearest demo", "mean sequence"}
    out = cfg.output_dir
    assert json.loads((out / "benchmark.json").read_text())["left_out"] == {}
    assert "Goal:" in (out / "benchmark.md").read_text() and (out / "benchmark.png").stat().st_size > 0
    assert "theta (per stage)" in (out / "benchmark.md").read_text()
    assert len(rows["default, demo thresholds"]["threshold"]) == cfg.keyframes.horizon

    # The encoder and the generator are the recipes' own, run as commands on the check's demos (their task from the
    # demos' metadata) with the settings kept under commands/; the generator's evaluation is train_generator's.
    encoder_settings = json.loads((out / "commands" / "train_encoder.json").read_text())
    assert encoder_settings["demos_path"] == str(out / "demos") and encoder_settings["steps"] == 5
    assert encoder_settings["threads"] == cfg.encoder_threads
    _, extra = load_checkpoint(out / "encoder" / "encoder.pt", return_extra=True)
    assert extra["task"] == "fetch_pick_and_place" and extra["demos_path"] == str(out / "demos")
    generator_settings = json.loads((out / "commands" / "train_generator.json").read_text())
    assert generator_settings["holdout_path"] == str(out / "holdout_demos") and generator_settings["steps"] == 5
    _, extra = load_generator(out / "generator" / "generator.pt", return_extra=True)
    assert extra["targets"] == "keyframes" and extra["encoder"] == str(out / "encoder" / "encoder.pt")
    evaluation = json.loads((out / "generator" / "evaluation.json").read_text())["similarity"]
    assert results["generator_evaluation"] == evaluation
