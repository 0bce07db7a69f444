"""How well the keyframe reward tells a trained policy's successes from its failures, threshold by threshold.

The reward benchmark (``reward_benchmark.py``) scores scripted failures. A policy in training fails in its own ways,
and in the benchmark a quarter to a third of the failed training episodes on three tasks were paid the whole stage
bonus (docs/reward.md). This recipe takes a finished benchmark run, rolls its actor out
on held-out seeds as it collects (with exploration noise, no interventions: the policy's own failures), keeps each
step's latents and the targets drawn at reset, and relabels every episode offline with ``KeyframeProgressReward``
at each threshold theta, on the same targets and latents (``relabel_rewards``, which gives the online result; the
recipe checks that it does at the run's own theta). Per theta it reports the mean stage bonus of the successful
and of the failed episodes, the share of failures paid the whole bonus, the share of successes that reach every
stage, and the AUC of the episode's bonus as a score of success: 1 when every success is paid more than every
failure, 0.5 no better than chance (the sparse reward's is 1 by construction). The same again with the env's
verified success completing the stages (``verified_key``, the ``ours_verified`` variant).

Any method's run can be scored: the episodes are always scored with the keyframe reward (the run's own targets,
keyframe or uniform), whatever reward the run trained with.

Run: ``.venv/bin/python recipes/reward_agreement.py --task centrifuge_tube_loading --method ours --seed 0
--sweep-dir outputs/benchmark_paper``
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import kf_lab

import matplotlib
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from kf_recipes import factories, sweep
from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.data import relabel_rewards
from kf_torchrl.record import markdown_table, save_results
from kf_torchrl.reward_metrics import stage_bonus, success_auc
from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward
from kf_torchrl.transforms.keyframe_reward import TASK_PRESETS

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

VIEWS = factories.VIEWS
TARGETS = "keyframe_targets"


@dataclass
class Config:
    """The keyframe reward's agreement with success on a trained policy's own episodes."""

    task: str = "centrifuge_tube_loading"
    """lab task"""
    method: str = "ours"
    """the benchmark method whose run is scored (sweep.METHODS)"""
    seed: int = 0
    """the run's seed"""
    sweep_dir: Path = Path("outputs/benchmark_paper")
    """the benchmark's --output-dir: the run's settings (its budget, artefacts, ...) and checkpoint are read there"""
    thresholds: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9)
    """thetas to relabel with (the task's preset is added if missing)"""
    episodes: int = 50
    """rollouts of the run's final actor"""
    exploration: bool = True
    """act as in collection (exploration noise); --no-exploration: the deterministic evaluation policy"""
    episode_seed: int = 300_000
    """first held-out env seed (the runs' evaluations use 200000 + 1000 * seed onwards)"""
    output_dir: Path | None = None
    """default outputs/reward_agreement/<task>/<method>_seed<seed>"""
    threads: int = 1
    """torch CPU threads"""

    def __post_init__(self):
        sweep.check_selection((self.task,), (self.method,))
        positive_int("episodes", self.episodes)
        if not self.thresholds:
            raise ValueError("thresholds must not be empty")
        if any(not -1 < theta <= 1 for theta in self.thresholds):
            raise ValueError(f"thresholds must be in (-1, 1], got {self.thresholds}")
        self.thresholds = tuple(sorted({*self.thresholds, TASK_PRESETS[self.task]["threshold"]}))
        default = Path("outputs/reward_agreement", self.task, f"{self.method}_seed{self.seed}")
        self.output_dir = self.output_dir or default


def mean(rollouts: list[dict], key: str) -> float:
    """The mean of one measure over rollouts; NaN where there are none."""
    return float(np.mean([rollout[key] for rollout in rollouts])) if rollouts else float("nan")


def load_run(cfg: Config):
    """The run's config, its inputs and its final actor (with the weights it is evaluated with)."""
    config = sweep.recorded_config(sweep.run_dir(cfg.sweep_dir, cfg.task, cfg.method, cfg.seed), threads=cfg.threads)
    return (config, *sweep.final_actor(config))


def roll_out(cfg: Config, config, inputs, actor, weights) -> list:
    """The actor's episodes through the lab env with the keyframe reward of the run's targets (at its preset)."""
    encoder, generator, extra, demos, _ = inputs
    scoring = dataclasses.replace(config, reward="keyframe")  # the paper's reward, whatever the run trained with
    env = factories.make_env(
        scoring, encoder, factories.make_reward(scoring, generator, extra, cfg.episode_seed), demos.camera_sizes
    )
    torch.manual_seed(cfg.episode_seed)  # the exploration noise: the same rollouts, so the same table, every time
    mode = ExplorationType.RANDOM if cfg.exploration else ExplorationType.DETERMINISTIC
    max_steps, episodes = kf_lab.TASKS[cfg.task].max_episode_steps, []
    swap = weights.to_module(actor) if weights is not None else contextlib.nullcontext()
    with set_exploration_type(mode), torch.no_grad(), swap:
        for episode in tqdm(range(cfg.episodes), desc=f"{cfg.task} {cfg.method} seed {cfg.seed} rollouts"):
            env.set_seed(cfg.episode_seed + episode)
            episodes.append(env.rollout(max_steps, actor, break_when_any_done=True))
    env.close()
    return episodes


def score(episode, task: str, theta: float, centre, verified: bool) -> dict:
    """An episode relabelled at ``theta`` on its own targets: its return, stage bonus, stages reached and whether
    it reached all H (every stage reached is the whole bonus paid)."""
    targets = {key: episode[0][TARGETS][key] for key in VIEWS}
    horizon = targets[VIEWS[0]].shape[0]
    reward = KeyframeProgressReward.from_preset(
        task,
        FixedTargets(targets),
        horizon=horizon,
        threshold=theta,
        centre=centre,
        verified_key="is_success" if verified else None,
    )
    keys = (*VIEWS, *(("next", key) for key in (*VIEWS, "is_success")))
    out = relabel_rewards(episode.select(*keys), reward, VIEWS)
    rewards = out["next", "reward"]
    stages = int(out["next", reward.stage_key][-1])
    return {
        "return": float(rewards.sum()),
        "bonus": stage_bonus(stages, reward.bonuses),
        "stages": stages,
        "complete": stages == horizon,
    }


def agreement(cfg: Config, episodes: list, centre) -> dict:
    """Per theta, with and without the verified success: the bonus of successes and failures and how they split."""
    success = [bool(episode["next", "is_success"].any()) for episode in episodes]
    by_theta = {}
    for theta in cfg.thresholds:
        by_theta[theta] = {}
        for variant, verified in (("keyframe", False), ("verified", True)):
            scored = [score(episode, cfg.task, theta, centre, verified) for episode in episodes]
            won = [row for row, ok in zip(scored, success) if ok]
            lost = [row for row, ok in zip(scored, success) if not ok]
            by_theta[theta][variant] = {  # means NaN where there are none (say, no success)
                "bonus_successful": mean(won, "bonus"),
                "bonus_failed": mean(lost, "bonus"),
                "failed_paid_in_full": mean(lost, "complete"),
                "successful_all_stages": mean(won, "complete"),
                "auc": success_auc([row["bonus"] for row in won], [row["bonus"] for row in lost]),
                "episodes": scored,
            }
    return {"success": success, "thresholds": by_theta}


def plot(cfg: Config, results: dict, path: Path) -> None:
    """Mean bonus of successes and failures, and the AUC with and without the verified success, against theta."""
    thetas = list(results["thresholds"])
    rows = [results["thresholds"][theta] for theta in thetas]
    figure, (bonus_axis, auc_axis) = plt.subplots(1, 2, figsize=(10, 3.6))
    for kind, style in (("successful", "-o"), ("failed", "--o")):
        bonus_axis.plot(thetas, [row["keyframe"][f"bonus_{kind}"] for row in rows], style, label=f"{kind} episodes")
    bonus_axis.axvline(TASK_PRESETS[cfg.task]["threshold"], color="grey", lw=0.8, label="task preset")
    bonus_axis.set(xlabel="threshold theta", ylabel="mean stage bonus (of 10)")
    bonus_axis.legend(fontsize=8)
    for variant, label in (("keyframe", "keyframe reward"), ("verified", "with verified success")):
        auc_axis.plot(thetas, [row[variant]["auc"] for row in rows], "-o", label=label)
    auc_axis.axhline(0.5, color="grey", lw=0.8)
    auc_axis.set(xlabel="threshold theta", ylabel="AUC of the bonus for success", ylim=(0, 1.02))
    auc_axis.legend(fontsize=8)
    wins = sum(results["success"])
    figure.suptitle(
        f"{cfg.task}, {cfg.method} seed {cfg.seed}: {wins} of {len(results['success'])} episodes successful",
        fontsize=10,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    config, inputs, actor, weights = load_run(cfg)
    episodes = roll_out(cfg, config, inputs, actor, weights)
    centre, preset = inputs[2]["latent_centre"], TASK_PRESETS[cfg.task]["threshold"]
    results = agreement(cfg, episodes, centre)
    # The offline relabel must give what the env paid online, at the env's own theta, or the table means nothing.
    online = [float(episode["next", "reward"].sum()) for episode in episodes]
    relabelled = [row["return"] for row in results["thresholds"][preset]["keyframe"]["episodes"]]
    if not np.allclose(online, relabelled, atol=1e-3):
        raise RuntimeError(
            f"the offline relabel at theta {preset} does not reproduce the online returns "
            f"({online[:3]} against {relabelled[:3]}, ...)"
        )
    results |= {"run": str(config.output_dir), "online_returns": online, "exploration": cfg.exploration}
    head = [
        "theta",
        "bonus, successful / failed",
        "failures paid in full",
        "successes reaching every stage",
        "AUC",
        "AUC with verified success",
    ]
    body = [
        [
            f"{theta}{' (preset)' if theta == preset else ''}",
            f"{row['keyframe']['bonus_successful']:.2f} / {row['keyframe']['bonus_failed']:.2f}",
            row["keyframe"]["failed_paid_in_full"],
            row["keyframe"]["successful_all_stages"],
            row["keyframe"]["auc"],
            row["verified"]["auc"],
        ]
        for theta, row in results["thresholds"].items()
    ]
    table = markdown_table(head, body)
    path = save_results(
        cfg.output_dir,
        "agreement",
        table,
        {**results, "thresholds": {str(theta): row for theta, row in results["thresholds"].items()}},
    )
    plot(cfg, results, cfg.output_dir / "agreement.png")
    wins = sum(results["success"])
    print(
        f"\n{cfg.task}, {cfg.method} seed {cfg.seed}: {wins} of {cfg.episodes} episodes successful "
        f"({'with' if cfg.exploration else 'without'} exploration noise); the keyframe reward by theta:\n{table}\n"
        f"{path}, {cfg.output_dir / 'agreement.png'}"
    )
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
