"""Run throughput: the online stage of ``train_online`` (collection and learning in turn) against
``train_actor_learner`` (the learner in its own Ray process, collection and learning overlapped), measured in the
same invocation on the same task, artefacts and settings.

Both recipes run as commands (``commands.run_recipe``) for ``--frames`` env steps at train_online's update-to-data
ratio (``updates_per_frame``; the split holds its learner to it), after a short offline stage and with no periodic
evaluation or checkpoint inside the timed stretch. Timed: the online stage alone (train_online: its first training
row after the offline stage to its last; the split: the robot loop). The split's learner may lag behind its robot,
so each recipe is scored by the time it takes to make both the env steps and as many updates (the split's at its
learner's rate), and the speed-up is their ratio. Printed besides: env steps/s, updates/s, and what a paper-budget
run (24k env steps, 3000 offline updates, the paper budget's evaluations) would take at the rates measured.

Run: ``.venv/bin/python benchmarks/run_throughput.py --task petri_dish_delidding [--frames 2000]`` on the
artefacts of ``recipes/pipeline.py --task T --prepare-only`` (``--artefacts-dir``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import tyro

from kf_recipes.commands import run_recipe
from kf_recipes.sweep import BUDGETS
from kf_torchrl.record import markdown_table, save_results


@dataclass
class Config:
    task: str = "petri_dish_delidding"
    artefacts_dir: Path = field(default_factory=lambda: Path("outputs/pipeline"))
    """per task, the folder recipes/pipeline.py made"""
    frames: int = 2000
    """online env steps per recipe"""
    offline_updates: int = 200
    """before the timed stretch (not timed)"""
    sequential_threads: int = 2
    """train_online's torch threads (its one process has the machine's 2 cores)"""
    split_threads: int = 1
    """torch threads of each of the split's two processes (the robot loop and the learner: one core each)"""
    output_dir: Path = field(default_factory=lambda: Path("outputs/run_throughput"))

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if self.frames < 200 or self.offline_updates < 1:
            raise ValueError("need frames >= 200 (two collector batches at least) and offline_updates >= 1")


def online_settings(cfg: Config, threads: int) -> dict:
    """train_online's settings for the timed runs: no evaluation or checkpoint before the last step, one final
    evaluation episode, no video, no wandb (the split puts the run under its own output_dir)."""
    return {
        "task": cfg.task,
        "run_dir": str(cfg.artefacts_dir / cfg.task),
        "frames": cfg.frames,
        "offline_updates": cfg.offline_updates,
        "eval_every": 10 * cfg.frames,
        "checkpoint_every": 10 * cfg.frames,
        "eval_episodes": 1,
        "final_eval_episodes": 1,
        "video": False,
        "wandb": False,
        "threads": threads,
    }


def sequential(cfg: Config) -> dict:
    out = cfg.output_dir / "train_online"
    settings = online_settings(cfg, cfg.sequential_threads) | {"output_dir": str(out)}
    run_recipe("train_online", settings, cfg.output_dir / "train_online.json")
    history = json.loads((out / "history.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    start = next(row["time/seconds"] for row in history if row["frames"] == 0)
    end = max(row["time/seconds"] for row in history if "train/intervention_rate" in row)
    return {"seconds": end - start, "frames": summary["frames"], "updates": summary["updates"] - cfg.offline_updates}


def split(cfg: Config) -> dict:
    out = cfg.output_dir / "actor_learner"
    settings = {
        "online": online_settings(cfg, cfg.split_threads),
        "frames": cfg.frames,
        "output_dir": str(out),
    }
    run_recipe("train_actor_learner", settings, cfg.output_dir / "train_actor_learner.json")
    summary = json.loads((out / "summary.json").read_text())
    return {
        "seconds": 60 * summary["robot_minutes"],
        "frames": summary["frames"],
        "updates": summary["learner_updates"] - cfg.offline_updates,
    }


def paper_minutes(sequential: dict, split: dict, cfg: Config) -> dict[str, float]:
    """A paper-budget run (24k env steps at one update each, 3000 offline updates, the paper budget's evaluation
    episodes at the task's time limit each: an upper bound) at the rates measured: collection alone at the split's
    robot rate, learning alone at its learner's rate; train_online collects and learns in turn at its own rate,
    the split in parallel, so its online stage lasts as long as the slower of the two."""
    budget = BUDGETS["paper"]
    episodes = budget["frames"] // budget["eval_every"] * budget["eval_episodes"] + budget["final_eval_episodes"]
    fixed = (
        episodes * kf_lab.TASKS[cfg.task].max_episode_steps / split["env_steps_per_s"]
        + budget["offline_updates"] / split["updates_per_s"]
    )
    online = budget["frames"] / sequential["env_steps_per_s"]
    overlapped = max(budget["frames"] / split["env_steps_per_s"], budget["frames"] / split["updates_per_s"])
    return {"train_online": (fixed + online) / 60, "train_actor_learner": (fixed + overlapped) / 60}


def scores(results: dict[str, dict], cfg: Config) -> float:
    """Adds each recipe's rates, its time for the env steps and as many updates, and its paper-budget minutes to
    ``results`` (``train_online`` and ``train_actor_learner``: seconds, frames, updates); returns the split's
    speed-up."""
    for result in results.values():
        result["env_steps_per_s"] = result["frames"] / result["seconds"]
        result["updates_per_s"] = result["updates"] / result["seconds"]
        # as long as it takes to make both its env steps and as many updates (the split's learner may lag)
        result["seconds_for_both"] = max(result["seconds"], result["frames"] / result["updates_per_s"])
    for name, minutes in paper_minutes(results["train_online"], results["train_actor_learner"], cfg).items():
        results[name]["paper_minutes"] = minutes
    return results["train_online"]["seconds_for_both"] / results["train_actor_learner"]["seconds_for_both"]


def main(cfg: Config) -> dict:
    started = time.perf_counter()
    results = {"train_online": sequential(cfg), "train_actor_learner": split(cfg)}
    ratio = scores(results, cfg)
    keys = ("frames", "updates", "seconds", "env_steps_per_s", "updates_per_s", "seconds_for_both", "paper_minutes")
    table = markdown_table(
        ["recipe", "env steps", "updates", "online stage (s)", "env steps/s", "updates/s"]
        + ["s for the steps and as many updates", "paper-budget run (min)"],
        [[name, *(result[key] for key in keys)] for name, result in results.items()],
    )
    minutes = (time.perf_counter() - started) / 60
    table += (
        f"\n\nSpeed-up of the split (the same env steps and updates): {ratio:.2f}x ({cfg.task}, {cfg.frames} env "
        f"steps, torch threads {cfg.sequential_threads} / {cfg.split_threads} per process; {minutes:.1f} min in all)"
    )
    save_results(cfg.output_dir, "run_throughput", table, {"config": str(cfg), "ratio": ratio, **results})
    print(f"\n{table}")
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
