"""The visual encoder E of section III-A: a small vector-quantised auto-encoder trained on the demo frames.

One model serves both cameras. Every image is resized (with antialiasing) to ``image_size`` inside the model, run
through a few stride-2 convolutions to an ``g x g`` grid of ``code_dim`` channels, and quantised cell by cell (by
a quantiser of ``kf_torchrl.encoders.quantizers``); the latent ``E(o)`` of a frame is that quantised grid
flattened, ``D = g * g * code_dim`` floats. ``VQConfig`` holds the architecture, ``VQAutoencoder`` is the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from .._validation import finite_float, positive_int
from .quantizers import EMAVectorQuantizer, FiniteScalarQuantizer, usage_from_indices

QUANTIZERS = ("vq", "fsq")


@dataclass(frozen=True)
class VQConfig:
    """Architecture and quantiser of the VQ auto-encoder.

    Args:
        image_size: side S in pixels that both views are resized to inside the model.
        hidden_channels: channels of the stride-2 convolutions, one entry per halving of the resolution, so the
            latent grid is ``S / 2 ** len(hidden_channels)`` cells on a side.
        latent_channels: dimension of a codebook vector (``"vq"``); ``"fsq"`` uses ``len(fsq_levels)``.
        quantizer: ``"vq"`` (learned codebook, straight-through) or ``"fsq"`` (finite scalar quantisation).
        codebook_size: number of codes K (``"vq"``).
        fsq_levels: quantisation levels per latent channel (``"fsq"``); the implicit codebook has their product.
        commitment_weight: beta, weight of the commitment loss ``||z - sg(q)||^2`` (``"vq"``).
        codebook_decay: EMA decay of the codebook updates (``"vq"``).
        restart_window: training steps over which code usage is counted; codes used fewer than
            ``dead_code_threshold`` times in a window are re-initialised at its end (0 disables restarts).
        dead_code_threshold: assignments per window below which a code counts as dead.

    Examples:
        >>> config = VQConfig()
        >>> config.grid_size, config.code_dim, config.latent_dim
        (8, 8, 512)
        >>> VQConfig(quantizer="fsq", fsq_levels=(8, 5, 5, 5)).latent_dim
        256
        >>> VQConfig(image_size=60)
        Traceback (most recent call last):
        ...
        ValueError: image_size (60) must be divisible by 2 ** len(hidden_channels) = 8
    """

    image_size: int = 64
    hidden_channels: tuple[int, ...] = (32, 64, 64)
    latent_channels: int = 8
    quantizer: str = "vq"
    codebook_size: int = 256
    fsq_levels: tuple[int, ...] = (8, 5, 5, 5)
    commitment_weight: float = 0.25
    codebook_decay: float = 0.99
    restart_window: int = 25
    dead_code_threshold: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "hidden_channels", tuple(int(c) for c in self.hidden_channels))
        object.__setattr__(self, "fsq_levels", tuple(int(level) for level in self.fsq_levels))
        if self.quantizer not in QUANTIZERS:
            raise ValueError(f"quantizer must be one of {QUANTIZERS}, got {self.quantizer!r}")
        if not self.hidden_channels or any(c < 1 for c in self.hidden_channels):
            raise ValueError(f"hidden_channels must be a non-empty tuple of positive ints, got {self.hidden_channels}")
        factor = 2 ** len(self.hidden_channels)
        if self.image_size < factor or self.image_size % factor:
            raise ValueError(
                f"image_size ({self.image_size}) must be divisible by 2 ** len(hidden_channels) = {factor}"
            )
        positive_int("latent_channels", self.latent_channels)
        positive_int("codebook_size", self.codebook_size, minimum=2)
        if not self.fsq_levels or any(level < 2 for level in self.fsq_levels):
            raise ValueError(f"fsq_levels must be a non-empty tuple of ints >= 2, got {self.fsq_levels}")
        finite_float("commitment_weight", self.commitment_weight, minimum=0)
        if not 0 <= self.codebook_decay < 1:
            raise ValueError(f"codebook_decay must be in [0, 1), got {self.codebook_decay}")
        positive_int("restart_window", self.restart_window, minimum=0)
        finite_float("dead_code_threshold", self.dead_code_threshold, minimum=0, inclusive=False)

    @property
    def grid_size(self) -> int:
        """Cells on a side of the latent grid."""
        return self.image_size // 2 ** len(self.hidden_channels)

    @property
    def code_dim(self) -> int:
        """Channels of one quantised latent cell."""
        return self.latent_channels if self.quantizer == "vq" else len(self.fsq_levels)

    @property
    def num_codes(self) -> int:
        """Size of the (explicit or implicit) codebook."""
        return self.codebook_size if self.quantizer == "vq" else math.prod(self.fsq_levels)

    @property
    def latent_dim(self) -> int:
        """D, floats in the flattened latent of one image."""
        return self.grid_size**2 * self.code_dim


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.SiLU(), nn.Conv2d(channels, channels, 3, padding=1), nn.SiLU(), nn.Conv2d(channels, channels, 1)
        )

    def forward(self, x):
        return x + self.body(x)


class VQAutoencoder(nn.Module):
    """Small convolutional VQ auto-encoder over both camera views.

    Args:
        config: architecture and quantiser; defaults to ``VQConfig()``.

    Inputs are ``uint8`` images ``[B, H, W, 3]`` of any size (resized with antialiasing to ``image_size``) or
    float images ``[B, 3, S, S]`` in ``[0, 1]`` already at the model's resolution.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> model = VQAutoencoder(VQConfig(image_size=32, hidden_channels=(8, 16), latent_channels=4))
        >>> images = torch.randint(0, 256, (2, 48, 40, 3), dtype=torch.uint8)
        >>> model.encode(images).shape
        torch.Size([2, 256])
        >>> out = model(images)
        >>> out["reconstruction"].shape, sorted(k for k in out.keys() if k.startswith("loss"))
        (torch.Size([2, 3, 32, 32]), ['loss', 'loss_commitment', 'loss_reconstruction'])
    """

    def __init__(self, config: VQConfig | None = None):
        super().__init__()
        self.config = config = config or VQConfig()
        layers, channels = [], 3
        for hidden in config.hidden_channels:
            layers += [nn.Conv2d(channels, hidden, 4, stride=2, padding=1), nn.SiLU()]
            channels = hidden
        self.encoder = nn.Sequential(
            *layers, _ResidualBlock(channels), nn.SiLU(), nn.Conv2d(channels, config.code_dim, 1)
        )
        layers = [nn.Conv2d(config.code_dim, channels, 3, padding=1), _ResidualBlock(channels)]
        for hidden in reversed((3,) + config.hidden_channels[:-1]):
            layers += [nn.SiLU(), nn.ConvTranspose2d(channels, hidden, 4, stride=2, padding=1)]
            channels = hidden
        self.decoder = nn.Sequential(*layers)
        if config.quantizer == "vq":
            self.quantizer = EMAVectorQuantizer(
                config.codebook_size,
                config.code_dim,
                config.codebook_decay,
                config.restart_window,
                config.dead_code_threshold,
            )
        else:
            self.quantizer = FiniteScalarQuantizer(config.fsq_levels)

    @property
    def latent_dim(self) -> int:
        """D, the length of ``encode``'s output per image."""
        return self.config.latent_dim

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``uint8 [B, H, W, 3]`` or ``float [B, 3, S, S]`` images to ``float [B, 3, S, S]`` in ``[0, 1]``."""
        size = self.config.image_size
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"images must be a torch.Tensor, got {type(images).__name__}")
        if images.dtype == torch.uint8:
            return self.resize(images).float().div_(255)
        if images.is_floating_point():
            if images.ndim != 4 or tuple(images.shape[1:]) != (3, size, size):
                raise ValueError(
                    f"float images must be [B, 3, {size}, {size}] in [0, 1], got "
                    f"{tuple(images.shape)}; pass uint8 [B, H, W, 3] images to have them resized"
                )
            return images.float()
        raise TypeError(f"images must be uint8 [B, H, W, 3] or float [B, 3, S, S], got dtype {images.dtype}")

    def resize(self, images: torch.Tensor) -> torch.Tensor:
        """``uint8 [B, H, W, 3]`` images to ``uint8 [B, 3, S, S]`` at the model's resolution (antialiased bilinear).

        The resize stays in uint8: torch's vectorised uint8 kernel is about 6x faster than the float one at
        256 -> 64 px, this runs at every env step, and training frames (``prepare_frames``) are stored as uint8
        anyway, so training and inference see the same pixels.
        """
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(
                f"uint8 images must be [B, H, W, 3] (channels last), got {images.dtype} {tuple(images.shape)}"
            )
        size = self.config.image_size
        x = images.permute(0, 3, 1, 2)
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        return x

    def quantize(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Preprocessed input, quantised grid ``[B, C, g, g]``, code indices ``[B, g, g]`` and commitment loss."""
        x = self.preprocess(images)
        return (x, *self.quantize_features(self.encoder(x * 2 - 1)))

    def quantize_features(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantised grid ``[B, C, g, g]``, code indices ``[B, g, g]`` and commitment loss of the convolutional
        encoder's output ``z = encoder(2x - 1)``, ``[B, C, g, g]``."""
        b, c, g, _ = z.shape
        quantized, indices, commitment = self.quantizer(z.permute(0, 2, 3, 1).reshape(-1, c))
        return quantized.view(b, g, g, c).permute(0, 3, 1, 2), indices.view(b, g, g), commitment

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """The latent ``E(o)``: the quantised grid flattened to ``float32 [B, D]``."""
        return self.quantize(images)[1].flatten(1)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Images ``[B, 3, S, S]`` in ``[0, 1]`` (clamped) from latents ``[B, D]`` or grids ``[B, C, g, g]``."""
        g, c = self.config.grid_size, self.config.code_dim
        grid = latent.view(-1, c, g, g) if latent.ndim == 2 else latent
        return ((self.decoder(grid) + 1) / 2).clamp(0, 1)

    def forward(self, images: torch.Tensor) -> TensorDict:
        """Reconstruction in ``[0, 1]``, its target, code indices, the latents ``E(o)`` (with their gradient,
        straight-through) and the loss terms, as a TensorDict.

        ``loss = loss_reconstruction + commitment_weight * loss_commitment``; the reconstruction loss is the mean
        squared error in ``[-1, 1]`` pixel units. In training mode a ``"vq"`` forward also updates the codebook.
        """
        x, quantized, indices, commitment = self.quantize(images)
        raw = self.decoder(quantized)
        reconstruction_loss = F.mse_loss(raw, x * 2 - 1)
        loss = reconstruction_loss + self.config.commitment_weight * commitment
        return TensorDict(
            {
                "reconstruction": ((raw.detach() + 1) / 2).clamp(0, 1),
                "target": x,
                "indices": indices,
                "latent": quantized.flatten(1),
                "loss": loss,
                "loss_reconstruction": reconstruction_loss,
                "loss_commitment": commitment,
            },
            batch_size=[],
        )

    @torch.no_grad()
    def codebook_usage(self, images: torch.Tensor) -> dict[str, float]:
        """Fraction of the codebook used on a batch of images and the perplexity of the code histogram.

        Perplexity is ``exp(entropy)`` of the code frequencies: the effective number of codes in use (at most
        ``num_codes``, and at most the number of latent cells in the batch).

        Examples:
            >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,), codebook_size=8))
            >>> usage = model.codebook_usage(torch.zeros(2, 16, 16, 3, dtype=torch.uint8))
            >>> usage["usage"], usage["perplexity"]
            (0.125, 1.0)
        """
        was_training = self.training
        self.eval()
        try:
            indices = self.quantize(images)[2].flatten()
        finally:
            self.train(was_training)
        return usage_from_indices(indices, self.config.num_codes)
