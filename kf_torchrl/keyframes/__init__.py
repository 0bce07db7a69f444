"""Keyframe extraction from demonstrations, the demos' stage-target sequences, and the metrics that score the
keyframes against ground-truth milestones."""

from .extraction import (
    KeyframeConfig,
    anchor_centric_sequence,
    composite_feature,
    extract_keyframes,
    extract_keyframes_batch,
    find_peaks,
    gaussian_smooth,
    latent_kinematics,
    select_keyframes,
    transition_score,
    uniform_sequence,
)
from .metrics import boundary_f1, core_milestone_recall, milestone_times, stepwise_coverage
from .sequences import TARGET_KINDS, demo_mean_sequence, demo_sequences

__all__ = [
    "TARGET_KINDS",
    "KeyframeConfig",
    "anchor_centric_sequence",
    "composite_feature",
    "demo_mean_sequence",
    "demo_sequences",
    "extract_keyframes",
    "extract_keyframes_batch",
    "find_peaks",
    "gaussian_smooth",
    "latent_kinematics",
    "select_keyframes",
    "transition_score",
    "uniform_sequence",
    "boundary_f1",
    "core_milestone_recall",
    "milestone_times",
    "stepwise_coverage",
]
