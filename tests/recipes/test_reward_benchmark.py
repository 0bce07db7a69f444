"""The reward benchmark at toy size: rollouts of every kind recorded once, every reward scored on them, the goal
judged; and the pieces it is made of."""

import dataclasses
import json
import shutil

import kf_lab

import pytest
import torch

from kf_torchrl.modules import PixelEncoder, save_pixel_encoder
from kf_torchrl.transforms import TASK_PRESETS

TASK = "tip_attachment"  # the shortest episodes


@pytest.fixture
def reward_benchmark(recipe):
    return recipe("reward_benchmark")


def test_every_failure_mode_fails_and_the_on_course_expert_succeeds(reward_benchmark):
    """On state observations (no rendering): the off-course demonstrator never succeeds, the one on course does,
    and the failure modes named after a task's flags raise them."""
    for task, modes in reward_benchmark.FAILURES.items():
        env = kf_lab.LabEnv(task, obs_mode="state")
        for mode in (None, *modes):
            rollout = run_state_rollout(reward_benchmark, env, mode, seed=60_000)
            assert rollout["success"] == (mode is None), (task, mode)
            if mode is not None and mode.name in env.task.failure_modes:
                assert rollout["flags"][mode.name], (task, mode)
        env.close()


def test_every_task_has_its_failure_modes(reward_benchmark):
    """A tool mode (release or press too early, named after the flag it raises), a misjudged position and a stall."""
    assert set(reward_benchmark.FAILURES) == set(kf_lab.TASK_NAMES)
    for task in kf_lab.PROTOCOL_TASKS:
        kinds = [mode.kind for mode in reward_benchmark.FAILURES[task]]
        assert (
            kinds == ["tool", "offset", "stall"]
            and reward_benchmark.FAILURES[task][0].name in kf_lab.TASKS[task].failure_modes
        )


def run_state_rollout(module, env, mode, seed):
    expert = module.OffCourseExpert(env, mode, seed)
    _, info = env.reset(seed=seed)
    for _ in range(env.task.max_episode_steps):
        _, _, terminated, truncated, info = env.step(expert.act())
        if terminated or truncated:
            break
    return {"success": bool(info["is_success"]), "flags": {k[8:]: v for k, v in info.items() if k[:8] == "failure_"}}


@pytest.mark.slow
def test_the_benchmark_scores_every_reward_on_the_same_rollouts(reward_benchmark, toy_artefacts, tmp_path):
    cfg = reward_benchmark.Config(
        tasks=(TASK,), artefacts_dir=toy_artefacts, episodes=1, classifier_steps=5, output_dir=tmp_path / "b"
    )
    results = reward_benchmark.main(cfg)[TASK]
    rows = results["rows"]
    assert list(rows) == [
        "paper",
        "paper w/o KE",
        "paper, mean sequence",
        "kf_torchrl default",
        "paper, demo thresholds",
        "kf_torchrl default, demo thresholds",
        "clock",
        "success classifier",
    ]
    kinds = ["success", *(mode.name for mode in reward_benchmark.FAILURES[TASK])]
    for row in rows.values():
        assert [episode["kind"] for episode in row["episodes"]] == kinds  # one of each kind, in order
        assert -1 <= row["spearman"] <= 1 and 0 <= row["false_completion"] <= 1
    # a clock reaches all H stages on a failure that runs to the time limit (twice the demos' length)
    assert rows["clock"]["false_completion"] == 1.0
    assert set(results["goals"]) == set(rows) - {"clock", "success classifier"}
    # the demo thresholds' rows: one theta per stage, the others' one theta, all in the tables
    assert len(rows["paper, demo thresholds"]["threshold"]) == 8
    assert rows["paper"]["threshold"] == TASK_PRESETS[TASK]["threshold"]
    out = tmp_path / "b" / TASK
    assert json.loads((out / "benchmark.json").read_text())["counts"] == dict.fromkeys(kinds, 1)
    assert (out / "benchmark.png").stat().st_size > 0 and "Goal:" in (out / "benchmark.md").read_text()
    recorded = (out / "rollouts.pt").stat().st_mtime_ns
    # the rollouts are read back, not recorded again: the same scores; and the rules at other thresholds beside them;
    # with a wrist encoder in the artefacts, the rule that reads its features too
    with_cnn = tmp_path / "with_cnn" / TASK
    shutil.copytree(toy_artefacts / TASK, with_cnn)
    (with_cnn / "wrist_encoder").mkdir()
    save_pixel_encoder(
        PixelEncoder(side=16, out_dim=4, bottleneck=True), with_cnn / "wrist_encoder" / "wrist_encoder.pt"
    )
    again = reward_benchmark.main(dataclasses.replace(cfg, artefacts_dir=with_cnn.parent, thresholds=(0.3, 0.99)))
    again = again[TASK]
    assert (out / "rollouts.pt").stat().st_mtime_ns == recorded
    assert again["rows"]["paper"]["episodes"] == rows["paper"]["episodes"]
    cnn = again["rows"]["paper, wrist CNN, mean sequence"]
    assert (
        cnn["threshold"] == reward_benchmark.WRIST_CNN_THRESHOLD and "paper, wrist CNN, mean sequence" in again["goals"]
    )
    for rule in ("paper", "kf_torchrl default", "paper, wrist CNN, mean sequence"):
        low, high = (again["rows"][f"{rule}, theta {theta}"]["episodes"] for theta in (0.3, 0.99))
        assert all(h["stages"] <= lo["stages"] for h, lo in zip(high, low))  # a higher theta never gets further


def test_a_clock_pays_the_whole_bonus_to_any_long_episode():
    from kf_torchrl.reward_metrics import clock_progress, stage_rewards

    progress = clock_progress(10, horizon=8, length=5.0)
    assert progress[-1] == 8 and float(stage_rewards(progress, torch.ones(8)).sum()) == pytest.approx(8 - 0.5)
