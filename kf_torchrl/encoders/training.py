"""Training of the VQ auto-encoder on uint8 frames of both views: ``prepare_frames``, ``train_vq``, ``TrainHistory``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tqdm import tqdm

from .._validation import positive_int
from .autoencoder import VQAutoencoder, VQConfig
from .quantizers import usage_from_indices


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
            out.append(model.resize(images[start : start + chunk]).contiguous())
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


def train_vq(
    frames,
    config: VQConfig | None = None,
    steps: int = 2000,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    log_every: int = 50,
    logger_callback: Callable[[int, dict], None] | None = None,
    progress: bool = True,
    model: VQAutoencoder | None = None,
) -> tuple[VQAutoencoder, TrainHistory]:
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
    for name, value in (("steps", steps), ("batch_size", batch_size), ("log_every", log_every)):
        positive_int(name, value)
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
            row = {
                "step": step,
                **{key: value / count for key, value in sums.items()},
                **usage_from_indices(out["indices"], model.config.num_codes),
                "restarted_codes": restarted,
                "lr": schedule.get_last_lr()[0],
                "seconds": time.perf_counter() - start,
            }
            rows.append(row)
            sums, restarted = {}, 0
            bar.set_postfix(
                recon=f"{row['loss_reconstruction']:.4f}", usage=f"{row['usage']:.2f}", ppl=f"{row['perplexity']:.0f}"
            )
            if logger_callback is not None:
                logger_callback(step, row)
    model.eval()
    return model, TrainHistory(rows, time.perf_counter() - start)
