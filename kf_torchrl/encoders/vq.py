"""The visual encoder E of section III-A: a small vector-quantised auto-encoder trained on the demo frames.

One model serves both cameras. Every image is resized (with antialiasing) to ``image_size`` inside the model, run
through a few stride-2 convolutions to an ``g x g`` grid of ``code_dim`` channels, and quantised cell by cell;
the latent ``E(o)`` of a frame is that quantised grid flattened, ``D = g * g * code_dim`` floats.

Two quantisers:

* ``"vq"``: nearest-codebook lookup with the straight-through estimator and a commitment loss. The codebook is
  updated by exponential moving averages of the encoder outputs assigned to each code (as in VQ-VAE-2 and
  SoundStream) rather than by a codebook loss: it needs no learning-rate tuning of its own and converges within
  the few thousand steps a CPU run affords. Encoder outputs and codes are L2-normalised (cosine lookup, as in
  ViT-VQGAN): it raises codebook usage, and it makes every latent cell a unit vector, so the cosine similarity of
  two frames' latents is the mean similarity of their cells: no cell (and no shared offset) dominates, which is
  what the reward's cosine progress tracking needs. Dead codes (unused over ``restart_window`` training steps)
  are re-initialised from random encoder outputs of the current batch.
* ``"fsq"``: finite scalar quantisation (Mentzer et al., 2023): each channel is bounded with a tanh and rounded
  to one of ``fsq_levels[c]`` values, straight-through. The implicit codebook is the product of the levels and
  has no dead codes to restart, nor any auxiliary loss.

``LatentEncoder`` wraps a frozen copy as a ``TensorDictModule`` writing one latent per view; ``train_vq`` trains
a model on uint8 frames; ``save_checkpoint`` / ``load_checkpoint`` store and restore config and weights.
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from tqdm import tqdm

CHECKPOINT_FORMAT = "kf_torchrl.vq_autoencoder"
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
            raise ValueError(f"image_size ({self.image_size}) must be divisible by 2 ** len(hidden_channels) = "
                             f"{factor}")
        if self.latent_channels < 1:
            raise ValueError(f"latent_channels must be >= 1, got {self.latent_channels}")
        if self.codebook_size < 2:
            raise ValueError(f"codebook_size must be >= 2, got {self.codebook_size}")
        if not self.fsq_levels or any(level < 2 for level in self.fsq_levels):
            raise ValueError(f"fsq_levels must be a non-empty tuple of ints >= 2, got {self.fsq_levels}")
        if not (math.isfinite(self.commitment_weight) and self.commitment_weight >= 0):
            raise ValueError(f"commitment_weight must be finite and >= 0, got {self.commitment_weight}")
        if not 0 <= self.codebook_decay < 1:
            raise ValueError(f"codebook_decay must be in [0, 1), got {self.codebook_decay}")
        if self.restart_window < 0:
            raise ValueError(f"restart_window must be >= 0 (0 disables restarts), got {self.restart_window}")
        if not (math.isfinite(self.dead_code_threshold) and self.dead_code_threshold > 0):
            raise ValueError(f"dead_code_threshold must be finite and > 0, got {self.dead_code_threshold}")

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
        return self.grid_size ** 2 * self.code_dim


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

    def __init__(self, num_codes: int, dim: int, decay: float = 0.99, restart_window: int = 25,
                 dead_code_threshold: float = 1.0):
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


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(nn.SiLU(), nn.Conv2d(channels, channels, 3, padding=1), nn.SiLU(),
                                  nn.Conv2d(channels, channels, 1))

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
        self.encoder = nn.Sequential(*layers, _ResidualBlock(channels), nn.SiLU(),
                                     nn.Conv2d(channels, config.code_dim, 1))
        layers = [nn.Conv2d(config.code_dim, channels, 3, padding=1), _ResidualBlock(channels)]
        for hidden in reversed((3,) + config.hidden_channels[:-1]):
            layers += [nn.SiLU(), nn.ConvTranspose2d(channels, hidden, 4, stride=2, padding=1)]
            channels = hidden
        self.decoder = nn.Sequential(*layers)
        if config.quantizer == "vq":
            self.quantizer = EMAVectorQuantizer(config.codebook_size, config.code_dim, config.codebook_decay,
                                                config.restart_window, config.dead_code_threshold)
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
                raise ValueError(f"float images must be [B, 3, {size}, {size}] in [0, 1], got "
                                 f"{tuple(images.shape)}; pass uint8 [B, H, W, 3] images to have them resized")
            return images.float()
        raise TypeError(f"images must be uint8 [B, H, W, 3] or float [B, 3, S, S], got dtype {images.dtype}")

    def resize(self, images: torch.Tensor) -> torch.Tensor:
        """``uint8 [B, H, W, 3]`` images to ``uint8 [B, 3, S, S]`` at the model's resolution (antialiased bilinear).

        The resize stays in uint8: torch's vectorised uint8 kernel is about 6x faster than the float one at
        256 -> 64 px, this runs at every env step, and training frames (``prepare_frames``) are stored as uint8
        anyway, so training and inference see the same pixels.
        """
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"uint8 images must be [B, H, W, 3] (channels last), got {images.dtype} "
                             f"{tuple(images.shape)}")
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
        """Reconstruction in ``[0, 1]``, its target, code indices and the loss terms, as a TensorDict.

        ``loss = loss_reconstruction + commitment_weight * loss_commitment``; the reconstruction loss is the mean
        squared error in ``[-1, 1]`` pixel units. In training mode a ``"vq"`` forward also updates the codebook.
        """
        x, quantized, indices, commitment = self.quantize(images)
        raw = self.decoder(quantized)
        reconstruction_loss = F.mse_loss(raw, x * 2 - 1)
        loss = reconstruction_loss + self.config.commitment_weight * commitment
        return TensorDict({
            "reconstruction": ((raw.detach() + 1) / 2).clamp(0, 1), "target": x, "indices": indices,
            "loss": loss, "loss_reconstruction": reconstruction_loss, "loss_commitment": commitment,
        }, batch_size=[])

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


RUNTIMES = ("torch", "onnxruntime")


class _FrozenViews(nn.Module):
    """Runs a frozen auto-encoder's ``encode`` on each view, flattening any leading batch dimensions; the
    convolutions and the quantiser in torch or, exported once to ONNX, in ONNX Runtime (``runtime``)."""

    def __init__(self, autoencoder: VQAutoencoder, runtime: str = "torch"):
        super().__init__()
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        # Channels-last weights match the channels-last images that ``resize`` makes from [H, W, 3] frames: the
        # same latents, about 10% less time per step.
        self.autoencoder = copy.deepcopy(autoencoder).eval().requires_grad_(False).to(memory_format=torch.channels_last)
        self._onnx, self._session = (_export_onnx(self.autoencoder) if runtime == "onnxruntime" else None), None

    def train(self, mode: bool = True):
        # Frozen means frozen: a training-mode forward would move the EMA codebook and restart codes.
        return super().train(False)

    def __getstate__(self):
        # An ONNX Runtime session neither pickles nor deep-copies; the exported model does, and makes it again.
        return {**super().__getstate__(), "_session": None}

    def grid(self, x: torch.Tensor) -> torch.Tensor:
        """The quantised grid ``[B, C, g, g]`` of preprocessed images ``x = 2 * preprocess(images) - 1``."""
        if self._onnx is None:
            return _EncodeAndQuantize.grid(self.autoencoder, x)
        if self._session is None:
            self._session = _onnx_session(self._onnx)
        return torch.from_numpy(self._session.run(None, {"x": x.contiguous().numpy()})[0])

    def forward(self, *views: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # All views go through the network as one batch: at batch 1 a second call costs nearly as much as the
        # first, and this runs at every env step.
        with torch.no_grad():
            leading = [images.shape[:-3] for images in views]
            inputs = [self.autoencoder.preprocess(images.reshape(-1, *images.shape[-3:])) for images in views]
            latents = self.grid(torch.cat(inputs) * 2 - 1).flatten(1).split([x.shape[0] for x in inputs])
        return tuple(latent.reshape(*shape, -1) for latent, shape in zip(latents, leading))


class _EncodeAndQuantize(nn.Module):
    """What ONNX Runtime runs: the convolutions and the quantiser, eval mode (in one call: at batch 1 the
    quantiser's dozen small torch ops cost a good part of what the convolutions do)."""

    def __init__(self, autoencoder: VQAutoencoder):
        super().__init__()
        self.autoencoder = autoencoder

    @staticmethod
    def grid(autoencoder: VQAutoencoder, x: torch.Tensor) -> torch.Tensor:
        """The quantised grid, as both runtimes compute it."""
        return autoencoder.quantize_features(autoencoder.encoder(x))[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.grid(self.autoencoder, x)


def _export_onnx(autoencoder: VQAutoencoder) -> bytes:
    """The encoder's convolutions and quantiser as an ONNX model with a dynamic batch dimension (input ``x``,
    output the quantised grid)."""
    try:
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
    except ImportError as error:
        raise ImportError("runtime='onnxruntime' needs onnxruntime and onnxscript: pip install 'kf_torchrl[onnx]'"
                          ) from error
    if any(p.device.type != "cpu" for p in autoencoder.parameters()):
        raise ValueError("runtime='onnxruntime' runs on the CPU: give it an auto-encoder on the CPU")
    size = autoencoder.config.image_size
    example = torch.zeros(2, 3, size, size)
    # The exporter prints its steps and logs ops it skips (torchvision's, not used here): keep the caller's
    # output clean.
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(_EncodeAndQuantize(autoencoder).eval(), (example,), input_names=["x"],
                                        dynamo=True, dynamic_shapes=({0: torch.export.Dim.DYNAMIC},))
    finally:
        exporter_log.setLevel(level)
    return program.model_proto.SerializeToString()


def _onnx_session(model: bytes):
    import onnxruntime

    options = onnxruntime.SessionOptions()
    # As many threads as torch has, and none left spinning between calls: rendering shares these cores.
    options.intra_op_num_threads, options.inter_op_num_threads = torch.get_num_threads(), 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return onnxruntime.InferenceSession(model, options, providers=["CPUExecutionProvider"])


class LatentEncoder(TensorDictModule):
    """The frozen encoder E as a TensorDictModule: reads each view's images and writes one latent per view.

    Keeps its own frozen copy of the auto-encoder (eval mode, no gradients, no codebook updates), so training the
    original further does not change it. Any batch shape works: ``[B]``, ``[B, T]``... are flattened for the
    convolutions and restored on the latents ``[..., D]``. Encoding happens once per call; a pipeline that needs
    the latents of a frame in several places (keyframes, reward, policy) should read the written keys.

    Args:
        autoencoder: the trained ``VQAutoencoder``.
        in_keys: image keys, ``uint8 [..., H, W, 3]`` (each view may have its own size).
        out_keys: latent keys, one per in_key.
        runtime: ``"torch"``, or ``"onnxruntime"`` to run the convolutions and the quantiser in ONNX Runtime (CPU
            only; exported once here, a few seconds; needs the ``onnx`` extra). On a 2-core CPU it encoded 1.4-2x
            the frames per second of torch (``benchmarks/encoder_speed.py``); its latents match torch's to float
            rounding, so a cell whose features lie exactly between two codes may take the other one.

    Raises:
        ValueError: for an unknown ``runtime``, or ``"onnxruntime"`` with an auto-encoder off the CPU.
        ImportError: for ``"onnxruntime"`` without onnxruntime and onnxscript installed.

    Examples:
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4))
        >>> encoder = LatentEncoder(model)
        >>> td = TensorDict({"image": torch.zeros(2, 3, 32, 32, 3, dtype=torch.uint8),
        ...                  "wrist_image": torch.zeros(2, 3, 24, 24, 3, dtype=torch.uint8)}, batch_size=[2, 3])
        >>> out = encoder(td)
        >>> out["image_latent"].shape, out["wrist_image_latent"].shape, out["image_latent"].requires_grad
        (torch.Size([2, 3, 64]), torch.Size([2, 3, 64]), False)
        >>> fast = LatentEncoder(model, runtime="onnxruntime")
        >>> torch.allclose(fast(td.clone())["image_latent"], out["image_latent"], atol=1e-6)
        True
    """

    def __init__(self, autoencoder: VQAutoencoder, in_keys: Sequence = ("image", "wrist_image"),
                 out_keys: Sequence = ("image_latent", "wrist_image_latent"), runtime: str = "torch"):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if not in_keys or len(in_keys) != len(out_keys):
            raise ValueError(f"need one out_key per in_key, got in_keys={in_keys} and out_keys={out_keys}")
        super().__init__(_FrozenViews(autoencoder, runtime), in_keys=in_keys, out_keys=out_keys)

    @property
    def autoencoder(self) -> VQAutoencoder:
        """The frozen copy in use."""
        return self.module.autoencoder

    @property
    def latent_dim(self) -> int:
        """D per view."""
        return self.autoencoder.latent_dim


def make_latent_encoder(autoencoder: VQAutoencoder, in_keys: Sequence = ("image", "wrist_image"),
                        out_keys: Sequence = ("image_latent", "wrist_image_latent")) -> LatentEncoder:
    """``LatentEncoder(autoencoder, in_keys, out_keys)``; also accepts a checkpoint path for ``autoencoder``.

    Examples:
        >>> make_latent_encoder(VQAutoencoder()).out_keys
        ['image_latent', 'wrist_image_latent']
    """
    if isinstance(autoencoder, (str, Path)):
        autoencoder = load_checkpoint(autoencoder)
    return LatentEncoder(autoencoder, in_keys, out_keys)


def prepare_frames(model: VQAutoencoder, frames, chunk: int = 256) -> torch.Tensor:
    """Resizes uint8 frames ``[N, H, W, 3]`` (a tensor or a list of them, e.g. memmapped views of several
    sizes) once to the model's resolution, as ``uint8 [N_total, 3, S, S]``, so training does not resize per step.

    Examples:
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
        >>> prepare_frames(model, [torch.zeros(5, 32, 32, 3, dtype=torch.uint8),
        ...                        torch.zeros(3, 20, 24, 3, dtype=torch.uint8)]).shape
        torch.Size([8, 3, 16, 16])
    """
    sets = [frames] if isinstance(frames, torch.Tensor) else list(frames)
    if not sets:
        raise ValueError("prepare_frames needs at least one set of frames")
    out = []
    for images in sets:
        images = torch.as_tensor(images)
        for start in range(0, images.shape[0], chunk):
            out.append(model.resize(images[start:start + chunk]).contiguous())
    return torch.cat(out)


@dataclass
class TrainHistory:
    """What ``train_vq`` measured: one row per logged step.

    Args:
        rows: one dict per logged step: ``step``, the averaged losses, codebook ``usage`` and ``perplexity``,
            ``restarted_codes``, ``lr`` and ``seconds`` since the start.
        seconds: wall-clock duration of the whole run.

    Examples:
        >>> frames = torch.randint(0, 256, (8, 16, 16, 3), dtype=torch.uint8)
        >>> config = VQConfig(image_size=8, hidden_channels=(4,), latent_channels=2, codebook_size=4)
        >>> _, history = train_vq(frames, config, steps=3, batch_size=2, log_every=2, progress=False)
        >>> [row["step"] for row in history.rows], history.final["step"], history.seconds > 0
        ([2, 3], 3, True)
        >>> TrainHistory(rows=[{"step": 1, "loss": 0.5}, {"step": 2, "loss": 0.25}], seconds=1.0).final["loss"]
        0.25
    """

    rows: list[dict]
    seconds: float

    @property
    def final(self) -> dict:
        """The last logged row."""
        return self.rows[-1]


def train_vq(frames, config: VQConfig | None = None, steps: int = 2000, batch_size: int = 64, lr: float = 1e-3,
             seed: int = 0, log_every: int = 50, logger_callback: Callable[[int, dict], None] | None = None,
             progress: bool = True, model: VQAutoencoder | None = None) -> tuple[VQAutoencoder, TrainHistory]:
    """Trains a ``VQAutoencoder`` on uint8 frames of both views with Adam; returns it (eval mode) and the history.

    Args:
        frames: ``uint8 [N, H, W, 3]`` frames or a list of such tensors (front and wrist frames, of any sizes).
        config: model configuration (ignored when ``model`` is given).
        steps: optimiser steps.
        batch_size: frames per step, drawn uniformly with replacement.
        lr: Adam learning rate (cosine-decayed to a tenth over the run).
        seed: seeds the initialisation and the batch draws.
        log_every: steps between logged rows (losses averaged over them, usage measured on the last batch).
        logger_callback: called with ``(step, metrics)`` for every logged row, e.g. to write a CSV logger.
        progress: show a tqdm progress bar.
        model: continue training this model instead of building one from ``config``.

    Examples:
        >>> frames = torch.randint(0, 256, (16, 24, 24, 3), dtype=torch.uint8)
        >>> config = VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4, codebook_size=16)
        >>> model, history = train_vq(frames, config, steps=4, batch_size=4, log_every=2, progress=False)
        >>> [row["step"] for row in history.rows], sorted(history.final)[:3]
        ([2, 4], ['loss', 'loss_commitment', 'loss_reconstruction'])
    """
    if steps < 1 or batch_size < 1 or log_every < 1:
        raise ValueError(f"steps, batch_size and log_every must be >= 1, got {steps}, {batch_size}, {log_every}")
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr}")
    torch.manual_seed(seed)
    model = model if model is not None else VQAutoencoder(config)
    data = prepare_frames(model, frames)
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps, eta_min=lr / 10)
    model.train()
    rows, sums, restarted, start = [], {}, 0, time.perf_counter()
    bar = tqdm(range(1, steps + 1), desc=f"train {model.config.quantizer} encoder", disable=not progress)
    for step in bar:
        batch = data[torch.randint(data.shape[0], (batch_size,), generator=generator)].float().div_(255)
        out = model(batch)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        optimizer.step()
        schedule.step()
        for key in ("loss", "loss_reconstruction", "loss_commitment"):
            sums[key] = sums.get(key, 0.0) + out[key].item()
        restarted += getattr(model.quantizer, "last_restarted", 0)
        if step % log_every == 0 or step == steps:
            count = step - (rows[-1]["step"] if rows else 0)
            row = {"step": step, **{key: value / count for key, value in sums.items()},
                   **usage_from_indices(out["indices"], model.config.num_codes), "restarted_codes": restarted,
                   "lr": schedule.get_last_lr()[0], "seconds": time.perf_counter() - start}
            rows.append(row)
            sums, restarted = {}, 0
            bar.set_postfix(recon=f"{row['loss_reconstruction']:.4f}", usage=f"{row['usage']:.2f}",
                            ppl=f"{row['perplexity']:.0f}")
            if logger_callback is not None:
                logger_callback(step, row)
    model.eval()
    return model, TrainHistory(rows, time.perf_counter() - start)


def save_checkpoint(model: VQAutoencoder, path: str | Path, extra: dict | None = None) -> Path:
    """Writes the config, the weights (codebook included) and optional JSON-like ``extra`` metadata.

    Examples:
        >>> import tempfile, os
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
        >>> path = save_checkpoint(model, os.path.join(tempfile.mkdtemp(), "encoder.pt"))
        >>> load_checkpoint(path).config == model.config
        True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": CHECKPOINT_FORMAT, "config": asdict(model.config), "state_dict": model.state_dict(),
                "extra": extra or {}}, path)
    return path


def load_checkpoint(path: str | Path, return_extra: bool = False):
    """The ``VQAutoencoder`` (eval mode) saved at ``path``; with ``return_extra``, also its metadata dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no encoder checkpoint there")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    model = VQAutoencoder(VQConfig(**blob["config"]))
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return (model, blob["extra"]) if return_extra else model
