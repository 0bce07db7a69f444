"""``ConsistencyActor``: a one-step consistency-policy action head (EDM parameterisation) over a pluggable backbone.

The parameterisation and the constants are those of the public ConRFT / CPQL code (see ``../shared/NOTES.md``):
``f(x, s) = c_skip(s) x + c_out(s) F(c_in(s) x, 250 ln s, features)``, clipped to the action bounds, so that
``f(x, sigma_min) = x`` holds by construction (the consistency boundary condition), and one-step sampling is
``a = f(sigma_max z, sigma_max)`` with ``z ~ N(0, I)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from .._validation import finite_float
from .backbone import backbone_features


@dataclass(frozen=True)
class EDMConfig:
    """Noise levels and scalings of the EDM / consistency-model parameterisation.

    Examples:
        >>> levels = EDMConfig().sigmas()
        >>> len(levels), round(levels[0].item(), 3), round(levels[-1].item(), 3)
        (40, 0.002, 80.0)
    """

    sigma_data: float = 0.5
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    levels: int = 40

    def __post_init__(self):
        if not 0 < self.sigma_min < self.sigma_max or self.sigma_data <= 0 or self.rho <= 0 or self.levels < 2:
            raise ValueError(f"need 0 < sigma_min < sigma_max, sigma_data > 0, rho > 0 and levels >= 2: {self}")

    def sigmas(self) -> torch.Tensor:
        """The ``levels`` noise levels of Karras et al., ascending from ``sigma_min`` to ``sigma_max``."""
        ramp = torch.linspace(0, 1, self.levels, dtype=torch.float64)
        low, high = self.sigma_min ** (1 / self.rho), self.sigma_max ** (1 / self.rho)
        return ((low + ramp * (high - low)) ** self.rho).float()

    def scalings(self, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``c_skip, c_out, c_in`` at noise level ``sigma``."""
        sd, shifted = self.sigma_data, sigma - self.sigma_min
        c_skip = sd**2 / (shifted**2 + sd**2)
        c_out = shifted * sd / (sigma**2 + sd**2).sqrt()
        c_in = 1 / (sigma**2 + sd**2).sqrt()
        return c_skip, c_out, c_in


class FourierTime(nn.Module):
    """Sinusoidal features of the noise-level input ``250 ln sigma`` (as EDM conditions its network)."""

    def __init__(self, dim: int = 16):
        super().__init__()
        self.register_buffer("frequencies", torch.exp(-math.log(1e4) * torch.arange(dim // 2) / (dim // 2)))

    def forward(self, time: torch.Tensor) -> torch.Tensor:
        angles = time * self.frequencies
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConsistencyActor(TensorDictModuleBase):
    """A consistency policy: one network evaluation maps Gaussian noise to an action, given the observation.

    Modes follow TorchRL's exploration types. Under ``ExplorationType.RANDOM`` (what collectors set) the action is
    ``f(sigma_max z, sigma_max)`` with fresh noise ``z`` plus exploration noise ``w ~ N(0, exploration_sigma^2 I)``,
    clipped to the bounds. Otherwise (``DETERMINISTIC``, ``MODE``, ``MEAN`` or unset: evaluation) ``z = 0`` and no
    ``w``, so the same observation always gives the same action.

    The backbone is any TensorDict module writing a ``[*batch, feature_dim]`` feature vector (see
    ``kf_torchrl.modules.backbone``); the default is ``LatentBackbone``. To use a vision-language-action model,
    wrap it so it writes ``backbone.out_keys[0]`` from TorchRL's VLA keys and give its ``feature_dim``.

    Args:
        backbone: the observation backbone.
        action_dim: action size.
        hidden: widths of the head's hidden layers.
        edm: noise levels and scalings.
        exploration_sigma: standard deviation of the exploration noise ``w``.
        low, high: action bounds (scalars or ``[action_dim]`` tensors).
        action_key: where the action is written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from kf_torchrl.modules import LatentBackbone
        >>> actor = ConsistencyActor(LatentBackbone(("z",), (16,), "proprio", 7, projection_dim=8), action_dim=7)
        >>> td = TensorDict({"z": torch.randn(4, 16), "proprio": torch.randn(4, 7)}, [4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     first, second = actor(td.clone())["action"], actor(td.clone())["action"]
        >>> first.shape, bool((first == second).all()), bool(first.abs().max() <= 1)
        (torch.Size([4, 7]), True, True)
    """

    def __init__(
        self,
        backbone: TensorDictModuleBase,
        action_dim: int,
        hidden: tuple[int, ...] = (256, 256),
        edm: EDMConfig = EDMConfig(),
        exploration_sigma: float = 0.1,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        action_key: NestedKey = "action",
    ):
        super().__init__()
        if action_dim < 1 or not hidden or min(hidden) < 1:
            raise ValueError(f"action_dim and hidden widths must be >= 1, got {action_dim}, {hidden}")
        finite_float("exploration_sigma", exploration_sigma, minimum=0)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if (low >= high).any():
            raise ValueError("every action low bound must be below its high bound")
        self.backbone, self.edm, self.action_dim = backbone, edm, action_dim
        self.exploration_sigma = float(exploration_sigma)
        self.in_keys, self.out_keys = list(backbone.in_keys), [action_key]
        self.register_buffer("low", low.expand(action_dim).clone())
        self.register_buffer("high", high.expand(action_dim).clone())
        self.time = FourierTime()
        # SiLU rather than the released code's Mish: as smooth, and ten times cheaper on a CPU.
        widths = (backbone.feature_dim + action_dim + 16, *hidden)
        layers = []
        for width_in, width_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(width_in, width_out), nn.SiLU()]
        self.head = nn.Sequential(*layers, nn.Linear(widths[-1], action_dim))

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        return backbone_features(self.backbone, tensordict)

    def denoise(self, features: torch.Tensor, noisy_action: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """The consistency function ``f(x, sigma)``; ``sigma`` broadcasts as ``[*batch, 1]``."""
        sigma = torch.as_tensor(sigma, dtype=noisy_action.dtype, device=noisy_action.device).expand(
            *noisy_action.shape[:-1], 1
        )
        c_skip, c_out, c_in = self.edm.scalings(sigma)
        raw = self.head(torch.cat([c_in * noisy_action, self.time(250 * sigma.log()), features], dim=-1))
        return torch.maximum(torch.minimum(c_skip * noisy_action + c_out * raw, self.high), self.low)

    def sample(self, features: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """One-step sampling: ``f(sigma_max * noise, sigma_max)``."""
        return self.denoise(features, self.edm.sigma_max * noise, torch.tensor(self.edm.sigma_max))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        features = self.features(tensordict)
        explore = exploration_type() == ExplorationType.RANDOM
        shape = (*features.shape[:-1], self.action_dim)
        # the noise follows the features' device and dtype, so the actor runs wherever its inputs live
        noise = (
            torch.randn(shape, device=features.device, dtype=features.dtype) if explore else features.new_zeros(shape)
        )
        action = self.sample(features, noise)
        if explore and self.exploration_sigma > 0:
            action = torch.maximum(
                torch.minimum(action + self.exploration_sigma * torch.randn_like(action), self.high), self.low
            )
        return tensordict.set(self.out_keys[0], action)
