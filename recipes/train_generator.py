"""Trains the diffusion keyframe generator on a task's demos and evaluates it on held-out initial states.

Each training demo gives one example: its initial frame's latents, the instruction, and the latents of its H-frame
stage-target sequence (``--targets keyframes``: the anchor-centric keyframe sequence, "w/ KE"; ``uniform``: evenly
spaced frames, "w/o KE"). Held-out demos (new seeds, so new object positions inside the randomisation range) give
the real sequence to compare with what the generator predicts from their first frame, against two baselines: the
sequence of the training demo whose first frame is nearest, and the mean training sequence. Similarity is the
fused multi-view cosine of the reward (the task preset's view weights; the reward's defaults for a task without
one), on latents centred on the mean demo frame.

Run: ``.venv/bin/python recipes/train_generator.py --task petri_dish_delidding``
(demos and encoder default to those made by ``keyframe_table.py`` for seed 0), or with ``--demos-path``,
``--encoder-path`` and ``--holdout-path`` for demos of any task, which their metadata names.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field, replace
from pathlib import Path

import kf_lab

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.record.loggers import CSVLogger

from kf_recipes.commands import demos_task, recipe_cli, run_recipe
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import LatentEncoder, load_checkpoint
from kf_torchrl.keyframes import TARGET_KINDS, KeyframeConfig, demo_sequences
from kf_torchrl.modules import (
    GeneratorConfig,
    GeneratorTargets,
    KeyframeGenerator,
    TaskEmbedding,
    load_generator,
    save_generator,
    train_generator,
)
from kf_torchrl.record import markdown_table, save_results
from kf_torchrl.transforms import TASK_PRESETS, KeyframeProgressReward, fused_similarity

VIEWS = ("image_latent", "wrist_image_latent")


@dataclass
class Config:
    """Keyframe generator training and held-out evaluation."""

    task: str | None = None
    """the demos' task: names the default paths, the env the held-out demos are collected in and the preset of the
    view weights (default: the task the demos record)"""
    demos_path: Path | None = None
    """training demos (default outputs/keyframes/<task>/seed0/demos)"""
    encoder_path: Path | None = None
    """frozen encoder checkpoint (default outputs/keyframes/<task>/seed0/encoder/encoder.pt)"""
    targets: str = "keyframes"
    """what the generator learns to predict: keyframes (w/ KE) or uniform (w/o KE)"""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """keyframe extraction knobs"""
    steps: int = 2000
    """generator training steps"""
    batch_size: int = 64
    """sequences per step (drawn with replacement)"""
    lr: float = 1e-3
    """AdamW learning rate (cosine-decayed)"""
    width: int = 256
    """transformer width"""
    layers: int = 3
    """transformer layers"""
    holdout_path: Path | None = None
    """held-out demos for the evaluation (default <output-dir>/../holdout_demos); where there are none, they are
    collected there in the lab task"""
    holdout_demos: int = 10
    """held-out demos collected (seeds from 50000)"""
    seed: int = 0
    """training seed"""
    output_dir: Path | None = None
    """where the checkpoint, logs and table go (default outputs/generator/<task>/<targets>)"""
    threads: int = 1
    """torch CPU threads"""
    retrain: bool = False
    """train again even if the output directory already holds a generator (otherwise it is only re-evaluated)"""

    def __post_init__(self):
        if self.targets not in TARGET_KINDS:
            raise ValueError(f"targets must be one of {TARGET_KINDS}, got {self.targets!r}")
        positive_int("holdout_demos", self.holdout_demos)
        if self.task is None and self.demos_path is None:
            raise ValueError("give --task or --demos-path (a demo set that records its task)")
        if self.task is not None:  # without it, main takes it from the demos
            run = Path("outputs/keyframes") / self.task / "seed0"
            self.demos_path = self.demos_path or run / "demos"
            self.encoder_path = self.encoder_path or run / "encoder" / "encoder.pt"
            self.output_dir = self.output_dir or Path("outputs/generator") / self.task / self.targets


def train_or_load(cfg: Config, initial, targets, instruction: str, dims: list[int], centre: torch.Tensor):
    """The generator trained on the demos' (initial latents, target sequence) pairs, or the one already saved
    (unless ``--retrain``), and its training seconds (None when loaded)."""
    checkpoint = cfg.output_dir / "generator.pt"
    if checkpoint.exists() and not cfg.retrain:
        print(f"re-evaluating the generator already trained at {checkpoint} (--retrain to train it again)")
        return load_generator(checkpoint), None
    # torch seeds its global RNG afresh in every process, and the weights are drawn from it here: without this
    # seed the same demos gave another generator (and another fingerprint) in every process
    torch.manual_seed(cfg.seed)
    generator = KeyframeGenerator(
        GeneratorConfig(horizon=cfg.keyframes.horizon, latent_dims=tuple(dims), width=cfg.width, layers=cfg.layers),
        TaskEmbedding([instruction]),
    )
    logger = CSVLogger(exp_name=f"{cfg.task}__generator__{cfg.targets}__{cfg.seed}", log_dir=str(cfg.output_dir))
    history = train_generator(
        initial,
        targets,
        [instruction] * len(initial),
        generator,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=cfg.seed,
        logger_callback=lambda step, row: logger.log_scalar("train/loss", row["loss"], step),
    )
    save_generator(
        generator,
        checkpoint,
        extra={
            "task": cfg.task,
            "targets": cfg.targets,
            "demos": str(cfg.demos_path),
            "encoder": str(cfg.encoder_path),
            "instruction": instruction,  # no timings: the same training writes the same bytes (runs fingerprint it)
            "latent_centre": {view: c.tolist() for view, c in zip(VIEWS, centre.split(dims))},
        },
    )
    return generator, history.seconds


def held_out_demos(cfg: Config, demos):
    """The held-out demos of the task, at ``--holdout-path``; where there are none, collected there once by the
    collect_demos recipe (a lab task's, seeds from 50000, at the training demos' camera sizes)."""
    path = cfg.holdout_path or cfg.output_dir.parent / "holdout_demos"
    if not (path / "manifest.json").exists():
        if cfg.task not in kf_lab.TASK_NAMES:
            raise FileNotFoundError(
                f"no held-out demos at {path}, and {cfg.task!r} is no lab task to collect them in: give --holdout-path"
            )
        image_size, wrist_image_size = demos.camera_sizes
        settings = {
            "task": cfg.task,
            "demos": cfg.holdout_demos,
            "seed": 50_000,
            "output": str(path),
            "image_size": image_size,
            "wrist_image_size": wrist_image_size,
        }
        run_recipe("collect_demos", settings, cfg.output_dir.parent / "commands" / "collect_holdout_demos.json")
    held_out = load_demos(path)
    demos_task(held_out, cfg.task)  # demos of another task would be no test of this generator
    return held_out


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    demos = load_demos(cfg.demos_path, min_length=cfg.keyframes.horizon + 1)
    cfg = replace(cfg, task=demos_task(demos, cfg.task))  # and the default paths from it
    encoder = LatentEncoder(load_checkpoint(cfg.encoder_path))
    instruction = demos.metadata["instruction"]
    initial, targets = demo_sequences(demos, encoder, cfg.targets, cfg.keyframes, VIEWS)
    dims = [encoder.latent_dim] * len(VIEWS)
    centre = torch.cat([initial, targets.flatten(0, 1)]).mean(0)
    generator, seconds = train_or_load(cfg, initial, targets, instruction, dims, centre)

    held_initial, held_targets = demo_sequences(held_out_demos(cfg, demos), encoder, cfg.targets, cfg.keyframes, VIEWS)
    # The same call the reward makes at every reset, averaged samples included.
    generated = GeneratorTargets(generator, instruction, seed=cfg.seed)(
        TensorDict(dict(zip(VIEWS, held_initial.split(dims, -1))), [len(held_initial)])
    )["keyframe_targets"]
    generated = torch.cat([generated[view] for view in VIEWS], dim=-1)
    nearest = targets[torch.cdist(held_initial, initial).argmin(1)]
    mean = targets.mean(0, keepdim=True).expand_as(held_targets)
    default_weights = inspect.signature(KeyframeProgressReward).parameters["view_weights"].default
    weights = TASK_PRESETS[cfg.task]["view_weights"] if cfg.task in TASK_PRESETS else default_weights

    def by_view(x):
        return dict(zip(VIEWS, x.split(dims, -1)))

    table = {
        name: fused_similarity(by_view(prediction), by_view(held_targets), VIEWS, weights, by_view(centre))
        .mean(0)
        .tolist()
        for name, prediction in (("generator", generated), ("nearest demo", nearest), ("mean sequence", mean))
    }
    text = markdown_table(
        ["predictor", *(f"stage {h + 1}" for h in range(cfg.keyframes.horizon)), "mean"],
        [[name, *values, float(np.mean(values))] for name, values in table.items()],
    )
    save_results(cfg.output_dir, "evaluation", text, {"similarity": table, "train_seconds": seconds})
    trained = f"trained {cfg.steps} steps in {seconds:.0f} s" if seconds is not None else "re-evaluated"
    checkpoint = cfg.output_dir / "generator.pt"
    print(
        f"\n{cfg.task}, {cfg.targets} targets, {trained}, {len(initial)} training demos; fused centred cosine to "
        f"the real sequence of {len(held_initial)} held-out demos:"
        f"\n{text}\n\ncheckpoint {checkpoint}"
    )
    return {"table": table, "checkpoint": str(checkpoint)}


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
