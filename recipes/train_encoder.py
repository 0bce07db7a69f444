"""Trains the visual encoder E (a VQ or FSQ auto-encoder) on the front and wrist frames of a demo set.

Saves ``encoder.pt`` (config + weights, loadable with ``kf_torchrl.encoders.load_checkpoint``), a picture of
inputs above their reconstructions for both views, the training losses and codebook usage as CSV
(``torchrl.record.loggers.CSVLogger``), and a ``summary.json``.

Run: ``.venv/bin/python recipes/train_encoder.py --task petri_dish_delidding [--steps 2000] [--model.quantizer fsq]``
(or ``--demos-path D`` for any demo set, whose metadata names its task)
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from torchrl.record.loggers import CSVLogger

from kf_recipes.commands import demos_task, recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import VQAutoencoder, VQConfig, save_checkpoint, train_vq, usage_from_indices


@dataclass
class Config:
    """VQ encoder training on a demo set."""

    task: str | None = None
    """the demos' task, which names the default paths (default: the task the demos record)"""
    demos_path: Path | None = None
    """demo set directory (default outputs/demos/<task>)"""
    output_dir: Path | None = None
    """where encoder.pt, the pictures and the logs go (default outputs/encoder/<task>)"""
    model: VQConfig = field(default_factory=VQConfig)
    """architecture and quantiser (resolution, channels, vq or fsq, codebook size, dead-code restarts)"""
    steps: int = 2000
    """optimiser steps"""
    batch_size: int = 64
    """frames per step (front and wrist frames pooled)"""
    lr: float = 2e-3
    """Adam learning rate (cosine-decayed to a tenth)"""
    seed: int = 0
    """seed of the initialisation and the batch draws"""
    time_contrastive_weight: float = 0.0
    """weight of a time-contrastive term that pulls frames at one normalised time of different demos together
    (``kf_torchrl.encoders.DemoTimes``); 0: reconstruction alone"""
    log_every: int = 50
    """steps between logged rows"""
    picture_frames: int = 8
    """frames per view in the reconstruction picture"""
    threads: int = 2
    """torch CPU threads; fixed rather than the machine's cores because the trained weights depend on it (1 and 2
    threads gave different encoders here), and with 2 another machine rebuilt the kept encoders' weights exactly"""

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "picture_frames", "threads"):
            positive_int(name, getattr(self, name))
        if self.task is None and self.demos_path is None:
            raise ValueError("give --task or --demos-path (a demo set that records its task)")
        if self.task is not None:  # without it, main takes it from the demos
            self.demos_path = self.demos_path or Path("outputs/demos") / self.task
            self.output_dir = self.output_dir or Path("outputs/encoder") / self.task


def gather_frames(demos) -> dict[str, torch.Tensor]:
    """All front and all wrist frames of a demo set, ``uint8 [N, H, W, 3]`` per view."""
    return {key: torch.cat([torch.as_tensor(episode[key]) for episode in demos]) for key in ("image", "wrist_image")}


def reconstruction_picture(model: VQAutoencoder, frames: dict[str, torch.Tensor], count: int) -> np.ndarray:
    """Per view, a row of evenly spaced inputs (at the model's resolution) above a row of their reconstructions."""
    rows = []
    for images in frames.values():
        picks = torch.linspace(0, images.shape[0] - 1, count).round().long()
        with torch.no_grad():
            out = model(images[picks])
        for batch in (out["target"], out["reconstruction"]):
            rows.append(torch.cat(list(batch), dim=2))  # [3, S, count * S]
    picture = torch.cat(rows, dim=1).permute(1, 2, 0).mul(255).round().to(torch.uint8).numpy()
    return picture.repeat(2, axis=0).repeat(2, axis=1)  # nearest-neighbour x2 so 64 px frames are legible


@torch.no_grad()
def evaluate(model: VQAutoencoder, frames: dict[str, torch.Tensor], chunk: int = 256) -> dict:
    """Reconstruction error and codebook usage over every frame, per view and pooled."""
    results, all_indices = {}, []
    for key, images in frames.items():
        errors, indices = [], []
        for start in range(0, images.shape[0], chunk):
            out = model(images[start : start + chunk])
            errors.append(out["loss_reconstruction"].item() * out["indices"].shape[0])
            indices.append(out["indices"].flatten())
        indices = torch.cat(indices)
        all_indices.append(indices)
        results[key] = {
            "loss_reconstruction": sum(errors) / images.shape[0],
            **usage_from_indices(indices, model.config.num_codes),
        }
    results["pooled"] = usage_from_indices(torch.cat(all_indices), model.config.num_codes)
    return results


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    demos = load_demos(cfg.demos_path)
    cfg = replace(cfg, task=demos_task(demos, cfg.task))  # and the default paths from it
    frames = gather_frames(demos)
    print(
        f"{len(demos)} demos from {cfg.demos_path}: "
        + ", ".join(f"{len(v)} {k} frames {tuple(v.shape[1:3])}" for k, v in frames.items())
    )

    run_name = f"{cfg.task}__{cfg.model.quantizer}__{cfg.seed}__{int(time.time())}"
    logger = CSVLogger(exp_name=run_name, log_dir=str(cfg.output_dir / "logs"))

    def log(step: int, row: dict) -> None:
        for name, value in row.items():
            if name != "step":
                logger.log_scalar(f"train/{name}", float(value), step=step)

    model, history = train_vq(
        list(frames.values()),
        cfg.model,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=cfg.seed,
        log_every=cfg.log_every,
        logger_callback=log,
        episode_lengths=[[len(episode[key]) for episode in demos] for key in frames],
        time_contrastive_weight=cfg.time_contrastive_weight,
    )
    metrics = evaluate(model, frames)
    for view in frames:
        for name in ("loss_reconstruction", "usage", "perplexity"):
            logger.log_scalar(f"eval/{view}_{name}", metrics[view][name], step=cfg.steps)

    checkpoint = save_checkpoint(
        model,
        cfg.output_dir / "encoder.pt",
        extra={
            "task": cfg.task,
            "demos_path": str(cfg.demos_path),
            "steps": cfg.steps,
            "seed": cfg.seed,
            "eval": metrics,
        }
        # only where set, so that an encoder without the term keeps the fingerprint it always had
        | ({"time_contrastive_weight": cfg.time_contrastive_weight} if cfg.time_contrastive_weight else {}),
    )  # no timings (they are in summary.json): the same training writes the same bytes
    picture = cfg.output_dir / "reconstructions.png"
    iio.imwrite(picture, reconstruction_picture(model, frames, cfg.picture_frames))
    summary = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "train_seconds": history.seconds,
        "final_train": history.final,
        "eval": metrics,
        "checkpoint": str(checkpoint),
        "picture": str(picture),
        "csv_logs": str(logger.log_dir),
    }
    (cfg.output_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))

    print(
        f"\ntrained {cfg.steps} steps in {history.seconds:.0f} s; codebook of {model.config.num_codes} "
        f"({cfg.model.quantizer}), latent D = {model.latent_dim} per view"
    )
    print("| view | recon MSE ([-1,1] units) | codebook usage | perplexity |\n|---|---|---|---|")
    for view in frames:
        m = metrics[view]
        print(f"| {view} | {m['loss_reconstruction']:.5f} | {m['usage']:.3f} | {m['perplexity']:.1f} |")
    pooled = metrics["pooled"]
    print(f"| both | | {pooled['usage']:.3f} | {pooled['perplexity']:.1f} |")
    print(f"\ncheckpoint {checkpoint}\npicture {picture}\nlogs {logger.log_dir}/{run_name}")
    return summary


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
