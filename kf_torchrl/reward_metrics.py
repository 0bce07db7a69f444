"""How well a progress reward tracks the truth and tells success from failure, and the clock it must beat.

A progress reward is a machine with a stage ``M_t`` in ``0..H``: ``stage_rewards`` pays what the keyframe reward
pays for any such sequence (the step penalty plus the bonus of every stage newly reached), so rewards that are
not transforms (a clock, a success classifier) are scored on the same terms. ``clock_progress`` is the progress
index that knows only the time; ``rank_correlation`` and ``success_auc`` are the reward benchmark's measures
(``recipes/reward_benchmark.py``).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.stats import mannwhitneyu, spearmanr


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
