"""Frames per second of the frozen visual encoder (``LatentEncoder``) on this CPU, both views per frame.

A frame is one front and one wrist image at the camera sizes of the demos (256 and 128 px by default), so the
resize to the model's resolution is part of the measured cost, as it is in use. Each setting is timed ``repeats``
times after a warm-up; the best (least disturbed) time is reported, with the median beside it.

Beside the frames per second, the convolutions' floating-point operations per frame (torch's ``FlopCounterMode``,
2 per multiply-add) and what they come to per second, against a large matrix product's GFLOP/s at the same
threads in the same run (about what this CPU can do): how near that the network already runs shows what a faster
runtime could still gain and what only a smaller network can.

The runtimes (torch, ONNX Runtime) are timed side by side, one batch size at a time, so both see the same moments
of a drifting host.

Run: ``.venv/bin/python benchmarks/encoder_speed.py [--checkpoint outputs/encoder/<task>/encoder.pt] [--threads 1]``
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, VQConfig, load_checkpoint


@dataclass
class Config:
    """Encoder speed benchmark."""

    checkpoint: Path | None = None
    """trained encoder to time (default: untrained models of the default configs; speed does not depend on
    the weights)"""
    quantizers: tuple[str, ...] = ("vq", "fsq")
    """quantisers to time when no checkpoint is given"""
    batch_sizes: tuple[int, ...] = (1, 64)
    """frames per call"""
    image_size: int = 256
    """front camera side in pixels"""
    wrist_image_size: int = 128
    """wrist camera side in pixels"""
    repeats: int = 5
    """timed calls per setting"""
    min_seconds: float = 0.5
    """each timed measurement loops calls until it lasts at least this long"""
    runtimes: tuple[str, ...] = ("torch", "onnxruntime")
    """LatentEncoder runtimes to time, side by side"""
    threads: int = 0
    """torch CPU threads (0: leave torch's default)"""

    def __post_init__(self):
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ValueError(f"batch_sizes must be positive, got {self.batch_sizes}")
        if self.repeats < 1 or self.threads < 0 or self.min_seconds <= 0:
            raise ValueError("repeats must be >= 1, threads >= 0 and min_seconds > 0")


def frames_per_second(encoder: LatentEncoder, batch: int, cfg: Config) -> tuple[float, float]:
    """Best and median frames per second of ``encoder`` on ``batch`` random two-view frames."""
    td = TensorDict(
        {
            "image": torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8),
            "wrist_image": torch.randint(
                0, 256, (batch, cfg.wrist_image_size, cfg.wrist_image_size, 3), dtype=torch.uint8
            ),
        },
        batch_size=[batch],
    )
    for _ in range(3):
        encoder(td)
    rates = []
    for _ in range(cfg.repeats):
        calls, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < cfg.min_seconds or calls == 0:
            encoder(td)
            calls += 1
        rates.append(calls * batch / elapsed)
    return max(rates), statistics.median(rates)


def conv_flops(model: VQAutoencoder) -> int:
    """Floating-point operations of the convolutional encoder on one frame's two views at the model's resolution."""
    size = model.config.image_size
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model.encoder(torch.zeros(2, 3, size, size))
    return counter.get_total_flops()


def matmul_gflops(cfg: Config, n: int = 1024) -> float:
    """Best GFLOP/s of an ``n x n`` float32 matrix product (torch), the reference for the convolutions' rate."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = 0.0
    for _ in range(cfg.repeats + 1):  # the first is a warm-up
        calls, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < cfg.min_seconds or calls == 0:
            torch.mm(a, b)
            calls += 1
        best = max(best, 2 * n**3 * calls / elapsed / 1e9)
    return best


def main(cfg: Config) -> list[dict]:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.checkpoint is not None:
        models = {str(cfg.checkpoint): load_checkpoint(cfg.checkpoint)}
    else:
        models = {quantizer: VQAutoencoder(VQConfig(quantizer=quantizer)) for quantizer in cfg.quantizers}
    rows = []
    for name, model in models.items():
        encoders = {runtime: LatentEncoder(model, runtime=runtime) for runtime in cfg.runtimes}
        flops = conv_flops(model)
        for batch in cfg.batch_sizes:
            for runtime, encoder in encoders.items():
                best, median = frames_per_second(encoder, batch, cfg)
                rows.append(
                    {
                        "encoder": name,
                        "runtime": runtime,
                        "S": model.config.image_size,
                        "D": model.latent_dim,
                        "batch": batch,
                        "best": best,
                        "median": median,
                        "gflop": flops / 1e9,
                    }
                )
    print(
        f"\nLatentEncoder frames/s (front {cfg.image_size} px + wrist {cfg.wrist_image_size} px per frame), "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads:"
    )
    print(
        "| encoder | runtime | model px | D per view | batch | frames/s (best) | frames/s (median) | "
        "conv GFLOP per frame | conv GFLOP/s (best) |\n|---|---|---|---|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['encoder']} | {r['runtime']} | {r['S']} | {r['D']} | {r['batch']} | {r['best']:.0f} | "
            f"{r['median']:.0f} | {r['gflop']:.4f} | {r['gflop'] * r['best']:.1f} |"
        )
    print(f"\nreference: a 1024 x 1024 float32 matrix product, {matmul_gflops(cfg):.1f} GFLOP/s (best)")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Config))
