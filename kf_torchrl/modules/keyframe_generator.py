"""The diffusion keyframe generator G (method section III-B): H stage targets from the initial observation.

G models the distribution of the demos' anchor-centric target sequences ``[H, D_front + D_wrist]`` given the initial
frame's latents and the task instruction. It is trained by flow matching (rectified flow): ``x_t = (1 - t) x_0 +
t eps`` with ``t ~ U(0, 1)`` and the network regressing the velocity ``eps - x_0``. At ``t = 1`` the chain is pure
noise by construction, which a DDPM beta schedule only approaches (TorchRL's default linear schedule stops at
``alpha_bar = 0.36``), and a few Euler steps sample it, cheap enough for every reset.

The instruction enters as an embedding (``kf_torchrl.modules.instruction_embedding``). Beside this module:
``generator_targets`` (``GeneratorTargets``, the generator as a reward's target source), ``generator_training``
(``train_generator``) and ``generator_checkpoints`` (``save_generator``, ``load_generator``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from .._validation import finite_float, positive_int


@dataclass(frozen=True)
class GeneratorConfig:
    """Architecture and sampling of the keyframe generator.

    Args:
        horizon: H, stage targets per sequence.
        latent_dims: latent size of each view, in the order of the latent keys (front, wrist).
        width: transformer width.
        layers: transformer layers over the H stage tokens.
        heads: attention heads.
        sampling_steps: Euler steps of the sampler.
        std_floor: smallest per-dimension standard deviation used to normalise latents (dimensions that never
            change in the demos are not blown up).

    Examples:
        >>> config = GeneratorConfig(horizon=4, latent_dims=(64, 64), width=32, heads=4)
        >>> config.horizon, sum(config.latent_dims), config.sampling_steps
        (4, 128, 8)
        >>> GeneratorConfig(width=30, heads=4)
        Traceback (most recent call last):
        ...
        ValueError: width must be a multiple of heads, got width=30, heads=4
        >>> GeneratorConfig(heads=0)
        Traceback (most recent call last):
        ...
        ValueError: heads must be a positive int, got 0
    """

    horizon: int = 8
    latent_dims: tuple[int, ...] = (512, 512)
    width: int = 256
    layers: int = 3
    heads: int = 4
    sampling_steps: int = 8
    std_floor: float = 1e-2

    def __post_init__(self):
        for name in ("horizon", "width", "layers", "heads", "sampling_steps"):
            positive_int(name, getattr(self, name))
        try:
            dims = (
                [positive_int("latent_dims", dim) for dim in self.latent_dims]
                if isinstance(self.latent_dims, (tuple, list))
                else []
            )
        except ValueError:
            dims = []
        if not dims:
            raise ValueError(f"latent_dims must be a non-empty tuple of positive ints, got {self.latent_dims!r}")
        if self.width % self.heads:
            raise ValueError(f"width must be a multiple of heads, got width={self.width}, heads={self.heads}")
        finite_float("std_floor", self.std_floor, minimum=0, inclusive=False)


class KeyframeGenerator(nn.Module):
    """Flow-matching generator of ``[H, sum(latent_dims)]`` target sequences from initial latents and instruction.

    Args:
        config: the architecture.
        instruction_encoder: ``TaskEmbedding`` or ``SentenceEmbedding``.

    Examples:
        >>> from kf_torchrl.modules import TaskEmbedding
        >>> config = GeneratorConfig(horizon=3, latent_dims=(4, 2), width=16, layers=1, heads=2)
        >>> generator = KeyframeGenerator(config, TaskEmbedding(["go"], dim=4))
        >>> initial, targets = torch.randn(5, 6), torch.randn(5, 3, 6)
        >>> generator.fit_normalisation(initial, targets)
        >>> generator.loss(initial, targets, ["go"] * 5).shape
        torch.Size([])
        >>> generator.sample(initial[:2], ["go"] * 2).shape
        torch.Size([2, 3, 6])
    """

    def __init__(self, config: GeneratorConfig, instruction_encoder: nn.Module):
        super().__init__()
        self.config, self.instruction_encoder = config, instruction_encoder
        dim, width = sum(config.latent_dims), config.width
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.input = nn.Linear(dim, width)
        self.stage_embedding = nn.Parameter(torch.randn(config.horizon, width) * 0.02)
        self.time = nn.Sequential(nn.Linear(64, width), nn.SiLU(), nn.Linear(width, width))
        self.condition = nn.Sequential(
            nn.Linear(dim + instruction_encoder.dim, width), nn.SiLU(), nn.Linear(width, width)
        )
        layer = nn.TransformerEncoderLayer(
            width, config.heads, 2 * width, dropout=0.0, batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)
        self.output = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, dim))

    @property
    def latent_dim(self) -> int:
        return sum(self.config.latent_dims)

    def fit_normalisation(self, initial: torch.Tensor, targets: torch.Tensor) -> None:
        """Per-dimension mean and standard deviation of all training frames (initial and target latents)."""
        frames = torch.cat([initial, targets.flatten(0, 1)]).float()
        self.mean.copy_(frames.mean(0))
        self.std.copy_(frames.std(0).clamp(min=self.config.std_floor))

    def _check(self, initial: torch.Tensor, instructions: Sequence[str], targets: torch.Tensor | None = None):
        if initial.dim() != 2 or initial.shape[1] != self.latent_dim:
            raise ValueError(f"initial latents must be [B, {self.latent_dim}], got {tuple(initial.shape)}")
        if len(instructions) != initial.shape[0]:
            raise ValueError(f"{len(instructions)} instructions for a batch of {initial.shape[0]}")
        expected = (initial.shape[0], self.config.horizon, self.latent_dim)
        if targets is not None and tuple(targets.shape) != expected:
            raise ValueError(f"targets must be {expected}, got {tuple(targets.shape)}")

    def velocity(self, noisy: torch.Tensor, t: torch.Tensor, initial: torch.Tensor, instructions) -> torch.Tensor:
        """The network: velocity of normalised ``noisy [B, H, D]`` at times ``t [B]``."""
        frequencies = torch.exp(torch.linspace(0, math.log(1000), 32, device=t.device))
        angles = t[:, None] * frequencies[None] * math.pi
        time = self.time(torch.cat([angles.sin(), angles.cos()], dim=1))
        condition = self.condition(
            torch.cat([(initial - self.mean) / self.std, self.instruction_encoder(instructions)], dim=1)
        )
        tokens = self.input(noisy) + self.stage_embedding + (time + condition)[:, None]
        return self.output(self.blocks(tokens))

    def loss(self, initial: torch.Tensor, targets: torch.Tensor, instructions: Sequence[str]) -> torch.Tensor:
        """Flow-matching regression loss on a batch of (initial latents, target sequence, instruction)."""
        self._check(initial, instructions, targets)
        clean = (targets - self.mean) / self.std
        noise = torch.randn_like(clean)
        t = torch.rand(clean.shape[0], device=clean.device)
        noisy = (1 - t[:, None, None]) * clean + t[:, None, None] * noise
        return (self.velocity(noisy, t, initial, instructions) - (noise - clean)).pow(2).mean()

    @torch.no_grad()
    def sample(
        self,
        initial: torch.Tensor,
        instructions: Sequence[str],
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Target sequences ``[B, H, D]`` (in latent units) by Euler integration from noise at ``t = 1``."""
        self._check(initial, instructions)
        steps = steps or self.config.sampling_steps
        x = torch.randn(initial.shape[0], self.config.horizon, self.latent_dim, generator=generator)
        for i in range(steps, 0, -1):
            t = torch.full((initial.shape[0],), i / steps)
            x = x - self.velocity(x, t, initial, instructions) / steps
        return x * self.std + self.mean
