"""``EnsembleCritic``: an ensemble of Q networks evaluated as one batched network."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from .backbone import backbone_features


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied in one batched matmul: ``[E, *batch, in] -> [E, *batch, out]``.

    Written by hand because running ``E`` separate MLPs (or ``torch.vmap`` over them, as TorchRL's losses do) costs
    ``E`` times the kernel launches; with small layers on a CPU that overhead, not arithmetic, sets the pace.

    Args:
        members: ``E``, the number of independent layers (ensemble members).
        width_in: input features of each member.
        width_out: output features of each member.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> layer = EnsembleLinear(members=3, width_in=4, width_out=2)
        >>> x = torch.randn(3, 5, 6, 4)  # member, then any batch dimensions, then features
        >>> out = layer(x)
        >>> out.shape
        torch.Size([3, 5, 6, 2])
        >>> bool(torch.allclose(out[1], x[1] @ layer.weight[1] + layer.bias[1], atol=1e-6))  # member 1 alone
        True
    """

    def __init__(self, members: int, width_in: int, width_out: int):
        super().__init__()
        bound = 1 / math.sqrt(width_in)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(members, width_in, width_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, width_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(x.shape[0], -1, x.shape[-1])
        return torch.baddbmm(self.bias, flat, self.weight).reshape(*x.shape[:-1], -1)


class EnsembleCritic(TensorDictModuleBase):
    """Q(s, a) for each of ``num_critics`` ensemble members, written as ``[*batch, num_critics]``.

    Each member is ``Linear -> LayerNorm -> ReLU`` blocks and a scalar output (layer norm in the critic, as in RLPD
    and HIL-SERL, keeps Q from diverging when fine-tuning from few demos). The members share the observation
    backbone, so the observation is encoded once per call.

    Args:
        backbone: the observation backbone (its own instance, not the actor's).
        action_dim: action size.
        num_critics: ensemble size (the Bellman target uses the min over two members).
        hidden: widths of the hidden layers.
        action_key: the action read.
        value_key: where the values are written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.modules import LatentBackbone
        >>> critic = EnsembleCritic(LatentBackbone(("z",), (16,), None, projection_dim=8), action_dim=7)
        >>> td = TensorDict({"z": torch.randn(5, 16), "action": torch.rand(5, 7)}, [5])
        >>> critic(td)["state_action_value"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        backbone: TensorDictModuleBase,
        action_dim: int,
        num_critics: int = 2,
        hidden: tuple[int, ...] = (256, 256),
        action_key: NestedKey = "action",
        value_key: NestedKey = "state_action_value",
    ):
        super().__init__()
        if num_critics < 1 or action_dim < 1 or not hidden or min(hidden) < 1:
            raise ValueError(
                f"num_critics, action_dim and hidden widths must be >= 1, got {num_critics}, {action_dim}, {hidden}"
            )
        self.backbone, self.num_critics, self.action_key = backbone, num_critics, action_key
        self.in_keys, self.out_keys = [*backbone.in_keys, action_key], [value_key]
        widths = (backbone.feature_dim + action_dim, *hidden)
        layers = []
        for width_in, width_out in zip(widths[:-1], widths[1:]):
            layers += [
                EnsembleLinear(num_critics, width_in, width_out),
                nn.LayerNorm(width_out, elementwise_affine=False),
                nn.ReLU(),
            ]
        self.body = nn.Sequential(*layers, EnsembleLinear(num_critics, widths[-1], 1))

    def values(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q of every member, ``[*batch, num_critics]``, from backbone features and actions."""
        inputs = torch.cat([features, action], dim=-1)
        return self.body(inputs.expand(self.num_critics, *inputs.shape)).squeeze(-1).movedim(0, -1)

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        return backbone_features(self.backbone, tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = self.values(self.features(tensordict), tensordict.get(self.action_key))
        return tensordict.set(self.out_keys[0], values)
