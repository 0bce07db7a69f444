"""Collects scripted-expert demonstrations of a lab task into the on-disk demo format (``kf_torchrl.data``).

The demonstrator is the scripted expert at its non-expert level by default: imperfect, like a human's demos.
Each demo keeps both camera images, proprioception, actions, rewards, boundaries and the ground-truth stage labels.
Only successful episodes are kept unless ``--keep-failures``; seeds are tried in order until ``demos`` are stored.
``--from-lerobot PATH`` imports a LeRobot dataset (``kf_torchrl.data.import_lerobot``) instead, and
``--to-lerobot PATH`` also writes the demo set as one (``export_lerobot``; docs/lerobot.md).

Run: ``.venv/bin/python recipes/collect_demos.py --task petri_dish_delidding --demos 20``
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import kf_lab

import gymnasium as gym
from tqdm import tqdm

from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.data import DemoWriter, export_lerobot, import_lerobot, lerobot_info, make_episode
from kf_torchrl.data.lerobot import SIDECAR


@dataclass
class Config:
    """Demonstration collection."""

    task: str = "petri_dish_delidding"
    """lab task to demonstrate"""
    demos: int | None = None
    """demonstrations to store; default the task's own count (``kf_lab`` task's ``demos``: 20 on most tasks)"""
    level: str = "non_expert"
    """demonstrator level: expert or non_expert"""
    image_size: int = 256
    """front camera side in pixels"""
    wrist_image_size: int = 128
    """wrist camera side in pixels"""
    seed: int = 0
    """first seed tried; later demos use the following seeds"""
    keep_failures: bool = False
    """also store episodes that did not succeed"""
    max_attempts: int = 0
    """give up after this many episodes (0: three times the number of demos)"""
    output: Path | None = None
    """demo set directory (default outputs/demos/<task>)"""
    overwrite: bool = False
    """replace an existing demo set at the output path once the new one is complete"""
    from_lerobot: Path | None = None
    """import this LeRobot dataset (v3.0) instead of scripting demos: all its episodes, at its camera sizes"""
    to_lerobot: Path | None = None
    """also write the demo set as a LeRobot dataset (v3.0) here"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if self.level not in kf_lab.EXPERT_LEVELS:
            raise ValueError(f"unknown level {self.level!r}; expected one of {sorted(kf_lab.EXPERT_LEVELS)}")
        self.demos = kf_lab.TASKS[self.task].demos if self.demos is None else self.demos
        positive_int("demos", self.demos)
        self.max_attempts = self.max_attempts or 3 * self.demos
        self.output = self.output or Path("outputs/demos") / self.task


def task_metadata(cfg: Config) -> dict:
    """What the later recipes read of a demo set's metadata, from the lab task (its difficulty too: a variant's
    setting may change under its name, and demos of another setting must not feed the artefacts made after)."""
    task = kf_lab.TASKS[cfg.task]
    return {
        "task": cfg.task,
        "difficulty": kf_lab.difficulty_record(cfg.task),
        "max_episode_steps": task.max_episode_steps,
        "env_id": kf_lab.ENV_IDS[cfg.task],
        "instruction": task.instruction,
        "stages": list(task.stages),
        "core_stages": list(task.core_stages),
        "failure_modes": list(task.failure_modes),
        "control_hz": kf_lab.conventions.CONTROL_HZ,
        "image_size": cfg.image_size,
        "wrist_image_size": cfg.wrist_image_size,
    }


def import_demos(cfg: Config) -> Path:
    """The LeRobot dataset at ``cfg.from_lerobot`` as the demo set, once it is known to fit the lab task's env."""
    info = lerobot_info(cfg.from_lerobot)
    sizes = {name: spec["shape"] for name, spec in info["features"].items()}
    expected = {"observation.state": [kf_lab.conventions.STATE_DIM], "action": [kf_lab.conventions.ACTION_DIM]}
    wrong = {name: sizes.get(name) for name, shape in expected.items() if sizes.get(name) != shape}
    if wrong or info["fps"] != kf_lab.conventions.CONTROL_HZ:
        raise ValueError(
            f"{cfg.from_lerobot}: the lab task's env steps at {kf_lab.conventions.CONTROL_HZ} fps with the shapes "
            f"{expected}; the dataset has {info['fps']} fps and {wrong or 'those shapes'}"
        )
    exported = cfg.from_lerobot / SIDECAR  # a demo set exported by this project says which lab task it shows
    task = json.loads(exported.read_text())["metadata"].get("task", cfg.task) if exported.is_file() else cfg.task
    if task != cfg.task:
        raise ValueError(f"{cfg.from_lerobot} holds demos of {task}, not of {cfg.task}")
    metadata = task_metadata(cfg) | {"demonstrator": "lerobot dataset"}
    demos = import_lerobot(cfg.from_lerobot, cfg.output, metadata=metadata, overwrite=cfg.overwrite)
    print(f"{len(demos)} demos of {cfg.task} imported from {cfg.from_lerobot} into {cfg.output}")
    return cfg.output


def main(cfg: Config) -> Path:
    if cfg.from_lerobot is not None:
        path = import_demos(cfg)
    else:
        path = collect(cfg)
    if cfg.to_lerobot is not None:
        export_lerobot(path, cfg.to_lerobot, overwrite=cfg.overwrite)
        print(f"the demo set as a LeRobot dataset: {cfg.to_lerobot}")
    return path


def collect(cfg: Config) -> Path:
    """Scripted demos of ``cfg.task`` at ``cfg.output``."""
    env = gym.make(kf_lab.ENV_IDS[cfg.task], image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size)
    expert = kf_lab.ScriptedExpert(env, cfg.level)
    metadata = task_metadata(cfg) | {"demonstrator": cfg.level, "expert_version": kf_lab.EXPERT_VERSION}
    seeds, successes = [], []
    with (
        DemoWriter(cfg.output, metadata, overwrite=cfg.overwrite) as writer,
        tqdm(total=cfg.demos, desc=f"demos of {cfg.task}") as progress,
    ):
        for seed in range(cfg.seed, cfg.seed + cfg.max_attempts):
            episode = kf_lab.run_expert_episode(env, expert, seed)
            if episode.success or cfg.keep_failures:
                writer.add_episode(
                    make_episode(
                        episode.observations, episode.actions, episode.rewards, episode.terminated, episode.stages
                    )
                )
                seeds.append(seed)
                successes.append(episode.success)
                progress.update()
            if len(seeds) == cfg.demos:
                break
        else:
            raise RuntimeError(
                f"only {len(seeds)} of {cfg.demos} demos succeeded in {cfg.max_attempts} attempts; nothing was written"
            )
        writer.metadata.update(seeds=seeds, successes=successes)
    env.close()
    print(f"{len(seeds)} demos of {cfg.task} in {cfg.output} ({sum(successes)} successful)")
    return cfg.output


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
