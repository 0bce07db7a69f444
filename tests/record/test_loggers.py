"""Training logs: the CSV logger's rows and the kept history, episodes that span collector batches, the curves."""

import matplotlib.image
import torch
from tensordict import TensorDict

from kf_torchrl.record import EpisodeLog, Loggers, plot_curves, plot_progress


def test_loggers_write_csv_and_keep_every_row(tmp_path):
    loggers = Loggers(tmp_path, "run")
    loggers.log({"train/success": 0.5, "eval/success_rate": 1.0}, step=100)
    loggers.log({"train/success": 0.25}, step=200)
    assert loggers.history == [
        {"frames": 100, "train/success": 0.5, "eval/success_rate": 1.0},
        {"frames": 200, "train/success": 0.25},
    ]
    csv = next(tmp_path.rglob("train/success.csv")).read_text().split()
    assert [row.split(",") for row in csv] == [["100", "0.5"], ["200", "0.25"]]


def test_episode_log_keeps_episodes_that_span_collector_batches():
    log = EpisodeLog()

    def batch(done, success, intervened, reward):
        n = len(done)
        return TensorDict(
            {
                "intervened": torch.tensor(intervened).reshape(n, 1),
                "next": {
                    "done": torch.tensor(done).reshape(n, 1),
                    "is_success": torch.tensor(success).reshape(n, 1),
                    "reward": torch.tensor(reward).reshape(n, 1),
                },
            },
            [n],
        )

    # episode 1: 3 steps (2 intervened) ending in the first batch; episode 2: 5 steps over both batches, a success
    log.add(batch([0, 0, 1, 0], [0, 0, 0, 0], [1, 1, 0, 1], [-0.5, 1.0, -0.5, 2.0]), frames_before=0, seconds=1.0)
    log.add(batch([0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 1, 1], [-0.5, -0.5, 0.5, 4.0]), frames_before=4, seconds=2.0)
    assert log.rows == [
        {"frames": 3, "seconds": 1.0, "success": False, "length": 3, "intervention_rate": 2 / 3, "human_steps": 2}
        | {"return": 0.0, "ended_by": "time_limit"},
        {"frames": 8, "seconds": 2.0, "success": True, "length": 5, "intervention_rate": 3 / 5, "human_steps": 3}
        | {"return": 5.5, "ended_by": "success"},
    ]


def test_episode_log_records_what_ended_each_episode():
    """The env's success (the verification) first, then the keyframe reward's completed stages where they ended the
    episode (terminated: the episode rule), else the time limit (also for stages completed earlier, without it)."""
    log = EpisodeLog()
    done, success, stages = [0, 1, 1, 1, 1], [0, 0, 1, 0, 0], [0, 1, 1, 0, 1]
    terminated = [0, 1, 1, 0, 0]
    batch = TensorDict(
        {
            "intervened": torch.zeros(5, 1, dtype=torch.bool),
            "next": {
                "done": torch.tensor(done, dtype=torch.bool).reshape(5, 1),
                "terminated": torch.tensor(terminated, dtype=torch.bool).reshape(5, 1),
                "is_success": torch.tensor(success, dtype=torch.bool).reshape(5, 1),
                "keyframe_success": torch.tensor(stages, dtype=torch.bool).reshape(5, 1),
                "reward": torch.zeros(5, 1),
            },
        },
        [5],
    )
    log.add(batch, frames_before=0, seconds=0.0)
    assert [row["ended_by"] for row in log.rows] == ["stages", "success", "time_limit", "time_limit"]
    log.add(batch.exclude(("next", "terminated")), frames_before=5, seconds=0.0)  # no terminated: stages suffice
    assert [row["ended_by"] for row in log.rows[4:]] == ["stages", "success", "time_limit", "stages"]


def test_plot_curves_draws_every_panel(tmp_path):
    history = [
        {"frames": 100 * i, "train/intervention_rate": 1 / i, "train/episode_length": 50.0 + i} for i in range(1, 13)
    ] + [{"frames": 1200, "eval/success_rate": 0.5}]
    image = matplotlib.image.imread(plot_curves(history, tmp_path / "curves.png", "toy"))
    assert image.shape[1] > image.shape[0] > 100 and image.std() > 0


def test_plot_progress_draws_a_panel_per_reward_and_the_true_stage(tmp_path):
    episodes = [
        {"kind": kind, "success": kind == "success", "stage": torch.tensor(stages)}
        for kind, stages in (("success", [0, 1, 2, 3]), ("stall", [0, 1, 1, 1]), ("stall", [0, 0, 0, 0]))
    ]
    progress = {name: [torch.tensor([1, 1, 2])] * 3 for name in ("ours", "clock", "classifier")}
    small = matplotlib.image.imread(plot_progress(episodes, {"ours": progress["ours"]}, 2, 3, tmp_path / "a.png", "a"))
    large = matplotlib.image.imread(plot_progress(episodes, progress, 2, 3, tmp_path / "b.png", "b"))
    assert large.shape[0] > small.shape[0] and large.shape[1] == small.shape[1]  # four panels take a second row
    assert small.std() > 0
