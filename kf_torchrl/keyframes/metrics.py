"""How well selected frames hit the ground-truth milestones of a demonstration (the paper's Table II).

With milestone times ``m_1 < ... < m_S`` (the frame at which stage ``s`` is completed; stage ``s`` is the interval
``(m_{s-1}, m_s]`` with ``m_0 = -1``):

- core milestone recall@w: the fraction of core milestones that have a selected frame within ``+-w`` frames, each
  selected frame matched to at most one milestone (maximum one-to-one matching);
- step-wise coverage@w: the fraction of stages with a selected frame in ``(m_{s-1} - w, m_s + w]``;
- event-boundary F1@w: precision and recall of the selected frames against all milestones under one-to-one
  matching within ``+-w`` (GEBD's metric, usually with ``w = 0.05 T``).

Uniform sampling of H frames in T frames reaches a recall of about ``(2w + 1) H / T``, the baseline to beat.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .._validation import finite_float


def milestone_times(stage: torch.Tensor) -> torch.Tensor:
    """Frames at which the ground-truth stage index increases, one per completed stage.

    ``stage[t]`` is the index of the stage being worked on at frame ``t`` (as ``kf_lab`` reports it). A frame
    where it jumps by more than one completes several stages at once and appears once per stage.

    Examples:
        >>> milestone_times(torch.tensor([0, 0, 1, 1, 1, 3, 3])).tolist()
        [2, 5, 5]
    """
    stage = torch.as_tensor(stage).long()
    jumps = torch.diff(stage, prepend=stage[:1])
    if (jumps < 0).any():
        raise ValueError("the stage index must never decrease along a demonstration")
    return torch.repeat_interleave(torch.arange(stage.numel()), jumps.clamp(min=0))


def _matches(selected, targets, tolerance: float) -> int:
    """Size of the maximum one-to-one matching between two sets of frames within ``tolerance``."""
    selected = np.asarray(selected, dtype=np.float64).reshape(-1)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1)
    if selected.size == 0 or targets.size == 0:
        return 0
    within = np.abs(selected[:, None] - targets[None, :]) <= tolerance
    rows, cols = linear_sum_assignment(~within)  # minimising the number of out-of-tolerance pairs
    return int(within[rows, cols].sum())


def _check_tolerance(tolerance: float) -> None:
    finite_float("tolerance", tolerance, minimum=0)


def core_milestone_recall(selected, core_milestones, tolerance: float) -> float:
    """Fraction of core milestones matched one-to-one by a selected frame within ``+-tolerance`` frames.

    Examples:
        >>> core_milestone_recall([10, 12, 40], [11, 30], tolerance=2)
        0.5
    """
    _check_tolerance(tolerance)
    core = np.asarray(core_milestones).reshape(-1)
    if core.size == 0:
        raise ValueError("no core milestones to recall")
    return _matches(selected, core, tolerance) / core.size


def stepwise_coverage(selected, milestones, tolerance: float) -> float:
    """Fraction of stages ``(m_{s-1}, m_s]``, widened by ``tolerance`` on both sides, holding a selected frame.

    Examples:
        >>> stepwise_coverage([3, 25], [5, 10, 30], tolerance=0)  # stages (-1, 5], (5, 10], (10, 30]
        0.6666666666666666
    """
    _check_tolerance(tolerance)
    milestones = np.asarray(milestones, dtype=np.float64).reshape(-1)
    if milestones.size == 0:
        raise ValueError("no milestones: nothing to cover")
    selected = np.asarray(selected, dtype=np.float64).reshape(-1)
    starts = np.concatenate([[-1.0], milestones[:-1]])
    covered = [
        np.any((selected > start - tolerance) & (selected <= end + tolerance)) for start, end in zip(starts, milestones)
    ]
    return float(np.mean(covered))


def boundary_f1(selected, boundaries, tolerance: float) -> float:
    """F1 of selected frames against event boundaries, one-to-one within ``+-tolerance`` frames.

    Examples:
        >>> boundary_f1([10, 20, 30, 40], [11, 29], tolerance=1)
        0.6666666666666666
    """
    _check_tolerance(tolerance)
    selected = np.asarray(selected).reshape(-1)
    boundaries = np.asarray(boundaries).reshape(-1)
    matched = _matches(selected, boundaries, tolerance)
    if matched == 0:
        return 0.0
    precision, recall = matched / selected.size, matched / boundaries.size
    return 2 * precision * recall / (precision + recall)
