"""Validates the keyframe progress reward on held-out scripted rollouts, with w/ KE and w/o KE targets.

For each target kind (a generator trained on keyframe sequences, one trained on uniform sequences, see
``train_generator.py``) the lab env is wrapped in ``LatentEncoding`` + ``KeyframeProgressReward`` with the task's
preset view weights and threshold, and the scripted non-expert is rolled out on new seeds:

- successful rollouts: Spearman rank correlation between the reward's progress index and the simulator's
  ground-truth stage, and the episode return next to its ceiling (the full bonus budget minus the step penalties);
  beside it, as a reference, the correlation of a progress index that knows nothing but the time (it passes the
  H targets evenly over the episode): the truth has only 3-4 stages against H = 8 targets, so even a perfect
  reward advances within a stage, and this column shows how much of the metric that structure alone gives;
- failing rollouts, made by taking the expert off course in one of the paper's failure modes (premature release,
  dropping early, dispensing early, skipping the insertion): their return, which should be clearly lower.

Run: ``.venv/bin/python recipes/validate_reward.py --task petri_dish_delidding``
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import numpy as np
import torch
from scipy.stats import spearmanr
from torchrl.data import Unbounded
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from tqdm import tqdm

from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import LatentEncoder, load_checkpoint
from kf_torchrl.modules import GeneratorTargets, load_generator
from kf_torchrl.record import markdown_table, save_results
from kf_torchrl.transforms import KeyframeProgressReward, LatentEncoding

# How the expert is taken off course: (stage being worked on when it starts, steps into that stage, what changes).
FAILURES = {
    "petri_dish_delidding": ("premature_release", 3, 2, {"tool": -1.0}),
    "centrifuge_tube_loading": ("early_drop", 2, 3, {"tool": -1.0}),
    "liquid_transfer": ("early_dispense", 3, 1, {"tool": 1.0}),
    "tip_attachment": ("skipped_insertion", 1, 0, {"up": True}),
}


@dataclass
class Config:
    """Keyframe progress reward validation on held-out rollouts."""

    task: str = "petri_dish_delidding"
    """lab task"""
    encoder_path: Path | None = None
    """encoder checkpoint (default outputs/keyframes/<task>/seed0/encoder/encoder.pt)"""
    generators: tuple[str, ...] = ("keyframes", "uniform")
    """generator runs to compare (<generator_root>/<task>/<name>/generator.pt)"""
    generator_root: Path = field(default_factory=lambda: Path("outputs/generator"))
    """where train_generator.py put its runs"""
    demos_path: Path | None = None
    """the demos the generators were trained on, read for the camera sizes (default: the path each generator's
    checkpoint records; pass this when those demos have moved since)"""
    episodes: int = 10
    """held-out rollouts of each kind (successful, failing)"""
    threshold: float | None = None
    """override the task preset's threshold theta"""
    seed: int = 60_000
    """first held-out seed"""
    output_dir: Path | None = None
    """where the table goes (default outputs/reward/<task>)"""
    threads: int = 1
    """torch CPU threads"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        positive_int("episodes", self.episodes)
        self.encoder_path = self.encoder_path or Path("outputs/keyframes") / self.task / "seed0/encoder/encoder.pt"
        self.output_dir = self.output_dir or Path("outputs/reward") / self.task


class OffCourseExpert:
    """The scripted expert, taken off course in a failure mode once the given stage has lasted some steps."""

    def __init__(self, env, task: str, seed: int):
        self.expert = kf_lab.ScriptedExpert(env, "non_expert", seed=seed)
        self.task = env.unwrapped.task
        _, self.stage, self.delay, self.change = FAILURES[task]
        self.steps_in_stage = 0

    def act(self) -> np.ndarray:
        action = self.expert.act()
        if self.task.stage == self.stage:
            self.steps_in_stage += 1
        if self.task.stage >= self.stage and self.steps_in_stage > self.delay:
            if "tool" in self.change:
                action[6] = self.change["tool"]
            if self.change.get("up"):
                action[:3] = (0.0, 0.0, 1.0)
        return action


def make_env(task: str, encoder: LatentEncoder, reward: KeyframeProgressReward, sizes) -> TransformedEnv:
    env = GymEnv(kf_lab.ENV_IDS[task], image_size=sizes[0], wrist_image_size=sizes[1])
    env.set_info_dict_reader(
        default_info_dict_reader(["stage"], spec={"stage": Unbounded(shape=(), dtype=torch.int64)})
    )
    return TransformedEnv(env, Compose(LatentEncoding(encoder, latent_dims=(encoder.latent_dim,) * 2), reward))


def rollout(env: TransformedEnv, seed: int, off_course: bool, task: str, reward: KeyframeProgressReward) -> dict:
    lab = env.base_env.unwrapped  # the LabEnv: TorchRL's wrappers forward unknown attributes to the Gymnasium env
    expert = OffCourseExpert(lab, task, seed) if off_course else kf_lab.ScriptedExpert(lab, "non_expert", seed=seed)
    env.set_seed(seed)
    data = env.rollout(
        lab.task.max_episode_steps,
        policy=lambda td: td.set("action", torch.as_tensor(expert.act())),
        break_when_any_done=True,
    )
    progress = data["next", "keyframe_stage"].squeeze(-1).numpy()
    truth = data["next", "stage"].numpy()
    steps = len(progress)
    time_linear = np.floor(reward.horizon * np.arange(1, steps + 1) / steps)
    ceiling = float(reward.bonuses.sum()) + reward.step_penalty * steps  # every bonus, every step's penalty
    return {
        "success": bool(lab.task.is_success()),
        "return": float(data["next", "reward"].sum()),
        "length": steps,
        "ceiling": ceiling,
        "spearman": rank_correlation(progress, truth),
        "spearman_time_linear": rank_correlation(time_linear, truth),
        "stages": int(progress[-1]),
    }


def mean(runs: list[dict], key: str) -> float:
    """The mean of one measure over rollouts; NaN where there are none (say, no held-out rollout succeeded)."""
    return float(np.mean([r[key] for r in runs])) if runs else float("nan")


def rank_correlation(progress: np.ndarray, truth: np.ndarray) -> float:
    """Spearman's rho; 0 where either side never changes (a progress index stuck at one stage tracks nothing)."""
    return float(spearmanr(progress, truth).statistic) if progress.std() > 0 and truth.std() > 0 else 0.0


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    encoder = LatentEncoder(load_checkpoint(cfg.encoder_path))
    results = {}
    for name in cfg.generators:
        path = cfg.generator_root / cfg.task / name / "generator.pt"
        generator, extra = load_generator(path, return_extra=True)
        demos_path = cfg.demos_path or Path(extra["demos"])
        if not demos_path.exists():
            raise FileNotFoundError(
                f"{path} was trained on the demos at {demos_path}, which do not exist (moved "
                "since?); pass --demos-path with where they are now"
            )
        demos = load_demos(demos_path, verify="size")
        sizes = demos.camera_sizes
        overrides = {} if cfg.threshold is None else {"threshold": cfg.threshold}
        reward = KeyframeProgressReward.from_preset(
            cfg.task,
            GeneratorTargets(generator, extra["instruction"], seed=cfg.seed),
            horizon=generator.config.horizon,
            centre=extra["latent_centre"],
            **overrides,
        )
        env = make_env(cfg.task, encoder, reward, sizes)
        runs = {
            kind: [
                rollout(env, cfg.seed + i, kind == "failing", cfg.task, reward)
                for i in tqdm(range(cfg.episodes), desc=f"{name} {kind}")
            ]
            for kind in ("successful", "failing")
        }
        env.close()
        good = [r for r in runs["successful"] if r["success"]]
        bad = [r for r in runs["failing"] if not r["success"]]
        results[name] = {
            "spearman": mean(good, "spearman"),
            "spearman_time_linear": mean(good, "spearman_time_linear"),
            "return_successful": mean(good, "return"),
            "ceiling": mean(good, "ceiling"),
            "stages_successful": mean(good, "stages"),
            "return_failing": mean(bad, "return"),
            "stages_failing": mean(bad, "stages"),
            "episodes": {kind: len(v) for kind, v in (("successful", good), ("failing", bad))},
        }
    failure = FAILURES[cfg.task][0]
    table = markdown_table(
        [
            "targets",
            "Spearman (progress vs truth)",
            "Spearman, time-linear progress (reference)",
            "return, successful",
            "ceiling (all bonuses less step penalties)",
            "stages reached",
            f"return, {failure}",
            f"stages reached, {failure}",
        ],
        [
            [
                name,
                r["spearman"],
                r["spearman_time_linear"],
                r["return_successful"],
                r["ceiling"],
                r["stages_successful"],
                r["return_failing"],
                r["stages_failing"],
            ]
            for name, r in results.items()
        ],
    )
    save_results(cfg.output_dir, "validation", table, results)
    print(
        f"\n{cfg.task}: keyframe reward on held-out rollouts (theta "
        f"{reward.threshold}, {cfg.episodes} of each kind):\n{table}"
    )
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
