"""How well a progress reward tracks the truth and tells success from failure, and the clock it must beat.

A progress reward is a machine with a stage ``M_t`` in ``0..H``: ``stage_rewards`` pays what the keyframe reward
pays for any such sequence (the step penalty plus the bonus of every stage newly reached), so rewards that are
not transforms (a clock, a success classifier) are scored on the same terms. ``clock_progress`` is the progress
index that knows only the time; ``keyframe_progress`` replays an episode's latents through the keyframe reward;
``measures`` (with ``rank_correlation`` and ``success_auc``) and ``goal`` are the reward benchmark's
(``recipes/reward_benchmark.py``).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from scipy.stats import mannwhitneyu, spearmanr
from tensordict import TensorDictBase


def rank_correlation(progress, truth) -> float:
    """Spearman's rho between a progress index and the true stage; 0 where either side never changes (a progress
    index stuck at one stage tracks nothing).

    Examples:
        >>> round(rank_correlation([0, 1, 1, 2], [0, 0, 1, 1]), 3), rank_correlation([3, 3, 3], [0, 1, 2])
        (0.707, 0.0)
    """
    progress, truth = np.asarray(progress, dtype=float), np.asarray(truth, dtype=float)
    if progress.shape != truth.shape:
        raise ValueError(f"progress {progress.shape} and truth {truth.shape} must have the same shape")
    return float(spearmanr(progress, truth).statistic) if progress.std() > 0 and truth.std() > 0 else 0.0


def success_auc(successes, failures) -> float:
    """P(a success's score > a failure's), ties counting half (the Mann-Whitney AUC); NaN without both kinds.

    Examples:
        >>> success_auc([3.0, 2.0], [1.0, 2.0]), success_auc([1.0], [])
        (0.875, nan)
    """
    successes, failures = list(successes), list(failures)
    if not successes or not failures:
        return float("nan")
    return float(mannwhitneyu(successes, failures).statistic / (len(successes) * len(failures)))


def stage_rewards(progress, bonuses, step_penalty: float = -0.05) -> torch.Tensor:
    """The reward of each step of a progress sequence: ``step_penalty`` plus the bonuses of the stages newly
    reached (``bonuses[n - 1]`` for stage n), as ``KeyframeProgressReward`` pays them.

    Args:
        progress: the stage after each step, ``[T]`` integers in ``0..H``, never decreasing.
        bonuses: the H stage bonuses (``geometric_bonuses``).
        step_penalty: added every step.

    Examples:
        >>> [round(r, 2) for r in stage_rewards([0, 2, 2, 3], torch.tensor([1.0, 2.0, 3.0])).tolist()]
        [-0.05, 2.95, -0.05, 2.95]
    """
    progress = torch.as_tensor(progress).long()
    bonuses = torch.as_tensor(bonuses, dtype=torch.float32)
    if progress.ndim != 1 or progress.min() < 0 or progress.max() > len(bonuses):
        raise ValueError(f"progress must be [T] stages in 0..{len(bonuses)}, got {progress.tolist()}")
    if (progress.diff() < 0).any():
        raise ValueError("progress must never decrease")
    paid = torch.cat([torch.zeros(1), bonuses.cumsum(0)])  # bonus paid once stage n is reached
    before = torch.cat([torch.zeros(1, dtype=torch.long), progress[:-1]])
    return step_penalty + paid[progress] - paid[before]


def clock_progress(steps: int, horizon: int, length: float) -> torch.Tensor:
    """The progress index of a clock: ``floor(H t / length)`` after step t = 1..steps, capped at H; with ``length``
    a typical episode's (say the demos' mean), it passes the H stages evenly over such an episode, whatever
    happens in it.

    Examples:
        >>> clock_progress(6, horizon=4, length=4).tolist()
        [1, 2, 3, 4, 4, 4]
    """
    if not length > 0:
        raise ValueError(f"length must be > 0, got {length}")
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.floor(horizon * t / length).clamp(max=horizon).long()


def keyframe_progress(latents: TensorDictBase, reward) -> tuple[torch.Tensor, float]:
    """A ``KeyframeProgressReward``'s stage after each step of one episode's latents ``[T + 1]`` (its latent keys),
    replayed through the transform as online (``relabel_rewards``, the targets drawn at the first frame), and the
    reward's seconds per step. Checks that ``stage_rewards`` of that progress is what the transform paid.

    Examples:
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward
        >>> reward = KeyframeProgressReward(FixedTargets({"z": torch.eye(3)[1:]}), horizon=2, latent_keys=("z",),
        ...                                 view_weights=(1.0,), threshold=0.9)
        >>> progress, seconds = keyframe_progress(TensorDict({"z": torch.eye(3)}, [3]), reward)
        >>> progress.tolist()
        [1, 2]
    """
    from .data import relabel_rewards  # the data package imports the transforms, which import nothing from here

    keys = list(reward.in_keys)
    steps = latents.batch_size[0] - 1
    zeros = torch.zeros(steps, 1, dtype=torch.bool)
    following = latents[1:].select(*keys).clone()
    following.update({"reward": torch.zeros(steps, 1), "done": zeros, "terminated": zeros})
    transitions = latents[:-1].select(*keys).clone().set("next", following)
    start = time.perf_counter()
    out = relabel_rewards(transitions, reward, keys)
    seconds = (time.perf_counter() - start) / steps
    progress = out["next", reward.stage_key].reshape(-1)
    paid = stage_rewards(progress, reward.bonuses, reward.step_penalty)
    if not torch.allclose(out["next", "reward"].reshape(-1), paid, atol=1e-4):
        raise RuntimeError("stage_rewards does not reproduce what the reward paid: is it a KeyframeProgressReward?")
    return progress, seconds


def measures(episodes: list[dict], progress: list[torch.Tensor], bonuses, step_penalty: float = -0.05) -> dict:
    """The reward benchmark's measures of one reward's progress over labelled episodes, overall and per kind.

    Args:
        episodes: one dict per episode with ``kind`` (``"success"`` or a failure mode's name), ``success`` (bool)
            and ``stage`` (the true stage of each of its ``T + 1`` frames).
        progress: the reward's stage after each of the episode's ``T`` steps.
        bonuses: the H stage bonuses.
        step_penalty: the reward of every step.

    Returns:
        ``spearman`` (mean over successes of the rank correlation of progress and true stage), ``auc_return`` and
        ``auc_bonus`` (``success_auc`` of the episode return and of the bonus alone), ``false_completion`` (the
        share of failures reaching all H stages), ``success_completion``, ``bonus_success``, per failure kind
        (``modes``) its mean bonus, stages and false completion, and each episode's scores (``episodes``).

    Examples:
        >>> episodes = [{"kind": "success", "success": True, "stage": torch.tensor([0, 1, 2])},
        ...             {"kind": "stall", "success": False, "stage": torch.tensor([0, 0, 0])}]
        >>> out = measures(episodes, [torch.tensor([1, 2]), torch.tensor([0, 1])], torch.tensor([4.0, 6.0]))
        >>> round(out["spearman"], 6), out["auc_bonus"], out["false_completion"], out["modes"]["stall"]["bonus"]
        (1.0, 1.0, 0.0, 4.0)
    """
    horizon = len(bonuses)
    scored = []
    for episode, stages in zip(episodes, progress):
        rewards = stage_rewards(stages, bonuses, step_penalty)
        scored.append(
            {
                "kind": episode["kind"],
                "success": bool(episode["success"]),
                "spearman": rank_correlation(stages.numpy(), torch.as_tensor(episode["stage"])[1:].numpy()),
                "return": float(rewards.sum()),
                "bonus": round(float(rewards.sum() - step_penalty * len(rewards)), 6),  # no -0.00 in the tables
                "stages": int(stages[-1]),
                "complete": int(stages[-1]) == horizon,
            }
        )
    won = [row for row in scored if row["success"]]
    lost = [row for row in scored if not row["success"]]
    return {
        "spearman": _mean(won, "spearman"),
        "auc_return": success_auc([r["return"] for r in won], [r["return"] for r in lost]),
        "auc_bonus": success_auc([r["bonus"] for r in won], [r["bonus"] for r in lost]),
        "false_completion": _mean(lost, "complete"),
        "success_completion": _mean(won, "complete"),
        "bonus_success": _mean(won, "bonus"),
        "modes": {
            kind: {
                key: _mean([r for r in lost if r["kind"] == kind], column)
                for key, column in (("bonus", "bonus"), ("stages", "stages"), ("false_completion", "complete"))
            }
            for kind in dict.fromkeys(row["kind"] for row in lost)
        },
        "episodes": scored,
    }


def _mean(rows: list[dict], key: str) -> float:
    """The mean of one measure over rows; NaN where there are none."""
    return float(np.mean([row[key] for row in rows])) if rows else float("nan")


def goal(rows: dict, name: str, peers: tuple[str, ...] = ("clock", "success classifier")) -> dict:
    """The reward issue's goal for the reward ``name`` among ``measures`` rows, criterion by criterion: Spearman
    >= 0.9, false completion <= 5 %, stage-bonus AUC >= 0.95, and ahead of each peer on Spearman and on false
    completion (below it, or both at 0, where no reward can be ahead).

    Examples:
        >>> rows = {"ours": {"spearman": 0.95, "false_completion": 0.0, "auc_bonus": 1.0},
        ...         "clock": {"spearman": 0.9, "false_completion": 1.0, "auc_bonus": 0.2}}
        >>> all(goal(rows, "ours", peers=("clock",)).values())
        True
    """
    row = rows[name]
    return {
        "Spearman >= 0.9": row["spearman"] >= 0.9,
        "false completion <= 5%": row["false_completion"] <= 0.05,
        "bonus AUC >= 0.95": row["auc_bonus"] >= 0.95,
        "Spearman above the peers": all(row["spearman"] > rows[peer]["spearman"] for peer in peers),
        "false completion below the peers": all(
            row["false_completion"] < rows[peer]["false_completion"] or row["false_completion"] == 0 for peer in peers
        ),
    }
