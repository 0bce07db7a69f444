"""``make_gaussian_actor``: a TanhNormal policy over the same backbone, for TorchRL's SAC-style losses."""

from __future__ import annotations

from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal


def make_gaussian_actor(
    backbone: TensorDictModuleBase,
    action_dim: int,
    hidden: tuple[int, ...] = (256, 256),
    low: float = -1.0,
    high: float = 1.0,
) -> ProbabilisticActor:
    """A ``ProbabilisticActor`` (TanhNormal in ``[low, high]``) reading ``backbone``'s features.

    With it, the online recipe swaps ``ConRFTLoss`` for ``torchrl.objectives.SACLoss`` (HIL-SERL's actor) on the same
    observations. The head mirrors ``ConsistencyActor``'s widths so the two learners cost about the same.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.modules import LatentBackbone
        >>> actor = make_gaussian_actor(LatentBackbone(("z",), (16,), None, projection_dim=8), action_dim=7,
        ...                             hidden=(32,))
        >>> action = actor(TensorDict({"z": torch.randn(4, 16)}, [4]))["action"]
        >>> action.shape, bool(action.abs().max() <= 1)
        (torch.Size([4, 7]), True)
    """
    widths = (backbone.feature_dim, *hidden)
    layers = []
    for width_in, width_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(width_in, width_out), nn.SiLU()]
    head = TensorDictModule(
        nn.Sequential(*layers, nn.Linear(widths[-1], 2 * action_dim)), backbone.out_keys, ["params"]
    )
    network = TensorDictSequential(
        backbone, head, TensorDictModule(NormalParamExtractor(), ["params"], ["loc", "scale"])
    )
    return ProbabilisticActor(
        network, in_keys=["loc", "scale"], distribution_class=TanhNormal, distribution_kwargs={"low": low, "high": high}
    )
