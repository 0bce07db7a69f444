"""The quantisers of the VQ auto-encoder, each mapping encoder vectors ``[N, C]`` to quantised vectors, code indices
and an auxiliary loss.

* ``EMAVectorQuantizer`` (``"vq"``): nearest-codebook lookup with the straight-through estimator and a commitment
  loss. The codebook is updated by exponential moving averages of the encoder outputs assigned to each code (as in
  VQ-VAE-2 and SoundStream) rather than by a codebook loss: it needs no learning-rate tuning of its own and
  converges within the few thousand steps a CPU run affords. Encoder outputs and codes are L2-normalised (cosine
  lookup, as in ViT-VQGAN): it raises codebook usage, and it makes every latent cell a unit vector, so the cosine
  similarity of two frames' latents is the mean similarity of their cells: no cell (and no shared offset)
  dominates, which is what the reward's cosine progress tracking needs. Dead codes (unused over
  ``restart_window`` training steps) are re-initialised from random encoder outputs of the current batch.
* ``FiniteScalarQuantizer`` (``"fsq"``): finite scalar quantisation (Mentzer et al., 2023): each channel is
  bounded with a tanh and rounded to one of ``fsq_levels[c]`` values, straight-through. The implicit codebook is
  the product of the levels and has no dead codes to restart, nor any auxiliary loss.

``usage_from_indices`` measures how much of a codebook a batch of code indices uses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class EMAVectorQuantizer(nn.Module):
    """Cosine nearest-code quantisation with straight-through gradients, EMA codebook and dead-code restarts.

    Works on vectors ``[N, C]``; ``VQAutoencoder`` flattens its latent grid into them. In training mode a forward
    pass updates the codebook and the usage counts; in eval mode it changes nothing.

    Args:
        num_codes: K.
        dim: C.
        decay: EMA decay of the codebook.
        restart_window: forward passes per usage window (0: never restart).
        dead_code_threshold: assignments per window below which a code is restarted.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> quantizer = EMAVectorQuantizer(16, 4)
        >>> quantized, indices, commitment = quantizer(torch.randn(10, 4))
        >>> quantized.shape, indices.shape, bool(torch.allclose(quantized.norm(dim=1), torch.ones(10)))
        (torch.Size([10, 4]), torch.Size([10]), True)
    """

    def __init__(
        self, num_codes: int, dim: int, decay: float = 0.99, restart_window: int = 25, dead_code_threshold: float = 1.0
    ):
        super().__init__()
        self.num_codes, self.dim, self.decay = num_codes, dim, decay
        self.restart_window, self.dead_code_threshold = restart_window, dead_code_threshold
        codebook = F.normalize(torch.randn(num_codes, dim), dim=1)
        self.register_buffer("codebook", codebook)
        self.register_buffer("ema_count", torch.ones(num_codes))
        self.register_buffer("ema_sum", codebook.clone())
        self.register_buffer("window_count", torch.zeros(num_codes))
        self.register_buffer("window_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))
        self.last_restarted = 0

    def lookup(self, vectors: torch.Tensor) -> torch.Tensor:
        """Index of the nearest code (highest cosine) of each ``[N, C]`` vector."""
        return (F.normalize(vectors, dim=1) @ self.codebook.T).argmax(dim=1)

    def forward(self, vectors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantised vectors (straight-through), code indices and the commitment loss."""
        unit = F.normalize(vectors, dim=1)
        indices = (unit @ self.codebook.T).argmax(dim=1)
        codes = self.codebook[indices]
        if self.training:
            self._update(unit.detach(), indices)
        commitment = F.mse_loss(unit, codes.detach())
        return unit + (codes - unit).detach(), indices, commitment

    @torch.no_grad()
    def _update(self, unit: torch.Tensor, indices: torch.Tensor) -> None:
        if not self.initialised:
            # Data-dependent start: codes drawn from the first batch's encoder outputs, not from a random sphere
            # that the encoder outputs may never get near.
            picks = torch.randint(unit.shape[0], (self.num_codes,), device=unit.device)
            self.codebook.copy_(unit[picks])
            self.ema_sum.copy_(unit[picks])
            self.initialised.fill_(True)
            indices = self.lookup(unit)
        onehot = F.one_hot(indices, self.num_codes).type_as(unit)
        counts = onehot.sum(0)
        self.ema_count.mul_(self.decay).add_(counts, alpha=1 - self.decay)
        self.ema_sum.mul_(self.decay).add_(onehot.T @ unit, alpha=1 - self.decay)
        self.codebook.copy_(F.normalize(self.ema_sum, dim=1))
        self.window_count.add_(counts)
        self.window_steps.add_(1)
        self.last_restarted = 0
        if self.restart_window and int(self.window_steps) >= self.restart_window:
            self.last_restarted = self.restart_dead_codes(unit)

    @torch.no_grad()
    def restart_dead_codes(self, recent: torch.Tensor) -> int:
        """Re-initialises codes used less than the threshold in the window from random ``recent`` vectors.

        The vectors are drawn with probability growing with their quantisation error (k-means++ style), so
        revived codes go where the codebook is worst (a gripper, a moved object) rather than duplicating the
        background that dominates every frame. Starts a new usage window and returns how many codes were
        restarted. The restarted codes' EMA state is reset to the new vector with a unit count, so the next
        updates move them like any other code.
        """
        dead = torch.nonzero(self.window_count < self.dead_code_threshold).flatten()
        if dead.numel():
            unit = F.normalize(recent, dim=1)
            error = (1 - (unit @ self.codebook.T).max(dim=1).values).clamp_min(0) + 1e-6
            picks = torch.multinomial(error, dead.numel(), replacement=dead.numel() > unit.shape[0])
            fresh = unit[picks]
            self.codebook[dead] = fresh
            self.ema_sum[dead] = fresh
            self.ema_count[dead] = 1.0
        self.window_count.zero_()
        self.window_steps.zero_()
        return int(dead.numel())


class FiniteScalarQuantizer(nn.Module):
    """Finite scalar quantisation: channel ``c`` is bounded by a tanh and rounded to ``levels[c]`` values.

    The rounding passes gradients straight through; outputs are rescaled to ``[-1, 1]``. The implicit codebook has
    ``prod(levels)`` codes, all reachable, so there are no dead codes and no auxiliary loss.

    Args:
        levels: quantisation levels per channel.

    Examples:
        >>> quantizer = FiniteScalarQuantizer((8, 5, 5, 5))
        >>> quantized, indices, loss = quantizer(torch.randn(6, 4) * 3)
        >>> quantized.shape, bool(quantized.abs().max() <= 1), int(indices.max()) < 1000, loss.item()
        (torch.Size([6, 4]), True, True, 0.0)
    """

    def __init__(self, levels: Sequence[int]):
        super().__init__()
        levels_t = torch.tensor(list(levels), dtype=torch.float32)
        self.register_buffer("levels", levels_t, persistent=False)
        basis = torch.cumprod(torch.tensor([1] + list(levels[:-1]), dtype=torch.long), dim=0)
        self.register_buffer("basis", basis, persistent=False)
        self.num_codes = math.prod(levels)

    def forward(self, vectors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantised vectors in ``[-1, 1]`` (straight-through), code indices and a zero auxiliary loss."""
        half_l = (self.levels - 1) * (1 - 1e-3) / 2
        offset = torch.where(self.levels % 2 == 0, 0.5, 0.0)
        shift = torch.atanh(offset / half_l)
        bounded = torch.tanh(vectors + shift) * half_l - offset
        rounded = bounded + (bounded.round() - bounded).detach()
        half_width = torch.div(self.levels, 2, rounding_mode="floor")
        indices = ((rounded.detach() + half_width).long() * self.basis).sum(dim=1)
        return rounded / half_width, indices, vectors.new_zeros(())


def usage_from_indices(indices: torch.Tensor, num_codes: int) -> dict[str, float]:
    """Fraction of ``num_codes`` codes that appear in ``indices`` and the perplexity of their histogram.

    Examples:
        >>> usage_from_indices(torch.tensor([0, 0, 1, 1]), 4)
        {'usage': 0.5, 'perplexity': 2.0}
    """
    counts = torch.bincount(indices.flatten(), minlength=num_codes).float()
    probs = counts / counts.sum()
    entropy = -(probs[probs > 0] * probs[probs > 0].log()).sum()
    return {"usage": float((counts > 0).float().mean()), "perplexity": round(float(entropy.exp()), 4)}
