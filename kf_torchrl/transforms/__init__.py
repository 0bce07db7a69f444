"""TorchRL transforms: latent encoding, the keyframe progress reward and the sparse baseline reward."""

from .encoding import LatentEncoding
from .keyframe_reward import (
    DEFAULT_RULE,
    TASK_PRESETS,
    FixedTargets,
    KeyframeProgressReward,
    TargetSource,
    demo_thresholds,
    fused_similarity,
    geometric_bonuses,
    varying_cells,
)
from .sparse_reward import SparseSuccessReward

__all__ = [
    "LatentEncoding",
    "KeyframeProgressReward",
    "FixedTargets",
    "TargetSource",
    "TASK_PRESETS",
    "DEFAULT_RULE",
    "demo_thresholds",
    "fused_similarity",
    "geometric_bonuses",
    "varying_cells",
    "SparseSuccessReward",
]
