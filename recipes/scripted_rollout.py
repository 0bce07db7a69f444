"""Scripted-expert rollouts of every kf_lab task: success rates per demonstrator level, a picture strip and a video.

Run: ``.venv/bin/python recipes/scripted_rollout.py [--episodes 20] [--tasks petri_dish_delidding ...]``
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import gymnasium as gym
from tqdm import tqdm

from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.record import markdown_table, save_picture_strip, save_results, save_video


@dataclass
class Config:
    """Scripted-expert rollouts of every lab task."""

    tasks: tuple[str, ...] = kf_lab.TASK_NAMES
    """tasks to run"""
    levels: tuple[str, ...] = ("expert", "non_expert")
    """demonstrator levels whose success rates are measured (state-only, fast)"""
    episodes: int = 20
    """episodes per task and level for the success rates"""
    seed: int = 0
    """first seed; episode i uses seed + i"""
    image_size: int = 256
    """front camera side in pixels for the recorded episode"""
    wrist_image_size: int = 128
    """wrist camera side in pixels for the recorded episode"""
    output_dir: Path = field(default_factory=lambda: Path("outputs/scripted_rollout"))
    """where the strips, videos and the table go"""

    def __post_init__(self):
        unknown = set(self.tasks) - set(kf_lab.TASK_NAMES)
        if unknown:
            raise ValueError(f"unknown tasks {sorted(unknown)}; expected some of {kf_lab.TASK_NAMES}")
        unknown = set(self.levels) - set(kf_lab.EXPERT_LEVELS)
        if unknown:
            raise ValueError(f"unknown levels {sorted(unknown)}; expected some of {sorted(kf_lab.EXPERT_LEVELS)}")
        positive_int("episodes", self.episodes)


def success_rate(task: str, level: str, cfg: Config) -> tuple[float, float]:
    """Success rate and mean episode length of one demonstrator level, state-only."""
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    expert = kf_lab.ScriptedExpert(env, level)
    episodes = [
        kf_lab.run_expert_episode(env, expert, cfg.seed + i)
        for i in tqdm(range(cfg.episodes), desc=f"{task} {level}", leave=False)
    ]
    env.close()
    return (sum(e.success for e in episodes) / len(episodes), sum(e.length for e in episodes) / len(episodes))


def record(task: str, cfg: Config) -> tuple[Path, Path]:
    """Renders one non-expert episode with both cameras and saves its picture strip and video."""
    env = gym.make(
        kf_lab.ENV_IDS[task], obs_mode="state", image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size
    )
    episode = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "non_expert"), cfg.seed, record=True)
    env.close()
    return (
        save_picture_strip(episode.frames, cfg.output_dir / f"{task}_strip.png"),
        save_video(episode.frames, cfg.output_dir / f"{task}.gif"),
    )


def main(cfg: Config) -> dict:
    results = {}
    for task in cfg.tasks:
        results[task] = {
            level: dict(zip(("success_rate", "mean_length"), success_rate(task, level, cfg))) for level in cfg.levels
        }
        strip, video = record(task, cfg)
        results[task]["strip"], results[task]["video"] = str(strip), str(video)

    table = markdown_table(
        ["task", *(f"{level} success (mean length)" for level in cfg.levels)],
        [
            [
                task,
                *(
                    f"{results[task][level]['success_rate']:.2f} ({results[task][level]['mean_length']:.0f})"
                    for level in cfg.levels
                ),
            ]
            for task in cfg.tasks
        ],
    )
    save_results(cfg.output_dir, "success_rates", table, results)
    print(f"\nScripted-expert success over {cfg.episodes} seeds (state-only):\n{table}")
    print(f"\nPicture strips and videos in {cfg.output_dir}/")
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
