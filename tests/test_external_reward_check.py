"""The keyframe reward's whole path on Gymnasium-Robotics' Fetch pick-and-place (benchmarks/external_reward_check.py)
at toy size: the scripted demonstrator succeeds on course and fails in each failure mode, the check runs end to end
and writes the reward benchmark's tables, and its encoder and generator are the ones the recipes make."""

import importlib
import json
from pathlib import Path

import pytest
import torch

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
    keyframe_rows = ["default", "default, mean sequence", "kf_torchrl default"]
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

    # The recipes on the same demos (their task from the demos' metadata) make the same encoder and generator bit
    # for bit: the script calls what they call, with their defaults.
    encoder_recipe, generator_recipe = check.train_encoder, check.train_generator
    encoder_recipe.main(encoder_recipe.Config(demos_path=out / "demos", output_dir=tmp_path / "e", steps=5))
    generator_recipe.main(
        generator_recipe.Config(
            demos_path=out / "demos",
            encoder_path=out / "encoder" / "encoder.pt",
            holdout_path=out / "holdout_demos",
            output_dir=tmp_path / "g" / "keyframes",
            steps=5,
        )
    )
    pairs = (
        (load_checkpoint(out / "encoder" / "encoder.pt"), load_checkpoint(tmp_path / "e" / "encoder.pt")),
        (
            load_generator(out / "generator" / "generator.pt"),
            load_generator(tmp_path / "g" / "keyframes" / "generator.pt"),
        ),
    )
    for mine, made in pairs:
        theirs = made.state_dict()
        assert all(torch.equal(value, theirs[key]) for key, value in mine.state_dict().items()), type(mine).__name__
