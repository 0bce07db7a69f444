"""Trains the wrist-camera ``PixelEncoder`` that online runs with ``--wrist-encoder`` read, frozen, beside the latents.

The pooled VQ latents place an object to 2-7 mm; the precision tasks forgive 1.5-3 mm (docs/lab_tasks.md#headroom).
A CNN on the wrist camera's pixels places it finer. It is trained the way the headroom measurement trains it: the
online recipe's consistency actor, reading the pooled latents, proprioception, the task vector and the CNN, by
behaviour cloning on the demos (``factories.bc_actor``; actions are the only labels, no simulator state). Only the
CNN is kept: frozen, its features are computed once per env step and stored as the latents are, so online updates
stay as cheap as without it (a CNN trained online costs 8x the updates' time here).

Saves ``wrist_encoder.pt`` (``kf_torchrl.modules.save_pixel_encoder``) and ``summary.json`` (settings, the BC loss
every 100 updates, minutes).

Run: ``kf-train-wrist-encoder --run-dir outputs/pipeline/tip_attachment [--side 64] [--updates 3000]`` (the demos,
encoder and keyframe generator of ``kf-pipeline --prepare-only``; ``kf-pipeline --wrist-pixels 64`` runs it as a
stage), then ``kf-train-online --task tip_attachment --wrist-encoder``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from kf_recipes import factories
from kf_recipes.commands import demos_task, recipe_cli
from kf_recipes.factories import OnlineConfig
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.modules import save_pixel_encoder

LOG_EVERY = 100  # updates per logged mean BC loss


@dataclass
class Config:
    """The wrist encoder of one task's artefacts."""

    run_dir: Path = Path("outputs/pipeline/petri_dish_delidding")
    """the artefacts it trains on (demos, encoder, keyframe generator: kf-pipeline --prepare-only)"""
    side: int = 64
    """the side in px the wrist images are resized to (a multiple of 16; the wrist camera renders 128)"""
    updates: int = 3000
    """BC updates (batches of the online recipe's batch size)"""
    seed: int = 0
    """seed of the initialisation and the batch draws"""
    threads: int = 2
    """torch CPU threads"""
    output_dir: Path | None = None
    """default <run_dir>/wrist_encoder, where online runs with --wrist-encoder read it"""

    def __post_init__(self):
        for name in ("side", "updates", "threads"):
            positive_int(name, getattr(self, name))
        if self.side % 16:
            raise ValueError(f"side must be a multiple of 16 (PixelEncoder's four stride-2 layers), got {self.side}")
        self.output_dir = self.output_dir or factories.wrist_encoder_path(self.run_dir).parent


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    started = time.perf_counter()
    task = demos_task(load_demos(cfg.run_dir / "demos"), None)
    online = OnlineConfig(task=task, run_dir=cfg.run_dir, loss="bc", seed=cfg.seed, wandb=False)
    encoder, _, _, demos, task_vector = factories.load_inputs(online)
    actor, losses = factories.bc_actor(online, encoder, task_vector, demos, cfg.side, cfg.updates)
    path = cfg.output_dir / "wrist_encoder.pt"
    settings = {"task": task, "side": cfg.side, "updates": cfg.updates, "seed": cfg.seed}
    save_pixel_encoder(actor.backbone.pixels, path, extra=settings)
    curve = [sum(losses[i : i + LOG_EVERY]) / len(losses[i : i + LOG_EVERY]) for i in range(0, len(losses), LOG_EVERY)]
    summary = settings | {
        "run_dir": str(cfg.run_dir),
        "threads": cfg.threads,
        "bc_loss_every_100_updates": curve,
        "minutes": (time.perf_counter() - started) / 60,
    }
    (cfg.output_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrist encoder ({cfg.side} px, {task}) in {path}; BC loss {curve[0]:.3f} -> {curve[-1]:.3f}")
    return summary


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
