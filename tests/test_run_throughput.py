"""benchmarks/run_throughput.py's scoring: a recipe is timed by how long it takes to make its env steps and as many
updates, so a split whose learner lags gains nothing from collecting faster."""

import importlib
from pathlib import Path

import kf_lab

import pytest

from kf_recipes.sweep import BUDGETS

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def throughput(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("run_throughput")


def measured(split_updates: int) -> dict:
    return {
        "train_online": {"seconds": 100.0, "frames": 2000, "updates": 2000},
        "train_actor_learner": {"seconds": 50.0, "frames": 2000, "updates": split_updates},
    }


def test_the_split_is_scored_by_its_slower_side(throughput):
    cfg = throughput.Config(task="petri_dish_delidding")
    lagging = measured(split_updates=1000)  # collects twice as fast, learns at train_online's rate
    assert throughput.scores(lagging, cfg) == pytest.approx(1.0)
    assert lagging["train_actor_learner"]["seconds_for_both"] == pytest.approx(100.0)
    budget = BUDGETS["paper"]
    episodes = budget["frames"] // budget["eval_every"] * budget["eval_episodes"] + budget["final_eval_episodes"]
    steps = kf_lab.TASKS["petri_dish_delidding"].max_episode_steps
    fixed = episodes * steps / 40 + budget["offline_updates"] / 20  # at the split's robot and learner rates
    for name in ("train_online", "train_actor_learner"):  # both make 20 updates/s: the same paper-budget time
        assert lagging[name]["paper_minutes"] == pytest.approx((fixed + budget["frames"] / 20) / 60)
    keeping_up = measured(split_updates=2000)
    assert throughput.scores(keeping_up, cfg) == pytest.approx(2.0)
    assert keeping_up["train_actor_learner"]["paper_minutes"] < keeping_up["train_online"]["paper_minutes"]


def test_bad_settings_are_refused(throughput):
    for bad in ({"task": "nope"}, {"frames": 100}, {"offline_updates": 0}):
        with pytest.raises(ValueError):
            throughput.Config(**bad)
