"""The paper's Table II in simulation: keyframe extraction ("w/ KE") against uniform time sampling ("w/o KE").

For every task and seed: collect non-expert demos (``collect_demos.py``), train the VQ encoder on them
(``train_encoder.py``), encode every frame once, extract the H = 8 anchor-centric stage-target sequence of each
demo, and score it, next to H uniformly spaced frames, against the simulator's ground-truth milestones:
step-wise coverage and core milestone recall at tolerances of 0, 2 and 5 frames and 5% of the demo length, and
event-boundary F1 at 5% of the length. Demos and encoders already on disk are reused, so an interrupted run resumes.

Writes ``table.md``, ``table.json`` and, per task, ``<task>.png``: latent velocity and |acceleration| over one demo
with the ground-truth milestones and the chosen keyframes, above the keyframe thumbnails of both cameras.

Run: ``.venv/bin/python recipes/keyframe_table.py [--seeds 0 1] [--tasks ...] [--demos 20]``
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import matplotlib
import numpy as np
import torch

from kf_recipes.commands import recipe_cli, run_recipe
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import LatentEncoder, load_checkpoint
from kf_torchrl.keyframes import (
    KeyframeConfig,
    boundary_f1,
    core_milestone_recall,
    extract_keyframes,
    milestone_times,
    stepwise_coverage,
    uniform_sequence,
)
from kf_torchrl.record import markdown_table, picture_strip, save_results

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)

FRAME_TOLERANCES = (0, 2, 5)
RELATIVE_TOLERANCE = 0.05  # of the demo length, as GEBD's F1@0.05


@dataclass
class Config:
    """Keyframe extraction against uniform sampling, per task (the paper's Table II)."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    """tasks to evaluate (the paper's four by default)"""
    seeds: tuple[int, ...] = (0, 1)
    """one demo set and one encoder per seed"""
    demos: int = 20
    """non-expert demonstrations per task and seed"""
    image_size: int = 256
    """front camera side of the recorded demos"""
    wrist_image_size: int = 128
    """wrist camera side of the recorded demos"""
    encoder_steps: int = 600
    """VQ training steps per encoder"""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """keyframe extraction knobs (K, H, lambda, smoothing, separation, fill, score)"""
    compare_scores: bool = True
    """also report keyframes chosen by the other transition score (raw / normalised)"""
    output_dir: Path = field(default_factory=lambda: Path("outputs/keyframes"))
    """where demos, encoders, the table and the figures go"""
    threads: int = 1
    """torch CPU threads (1 is fastest on a shared 2-core machine)"""

    def __post_init__(self):
        if not set(self.tasks) <= set(kf_lab.TASK_NAMES):
            raise ValueError(f"unknown tasks {sorted(set(self.tasks) - set(kf_lab.TASK_NAMES))}")
        if not self.seeds:
            raise ValueError("need at least one seed")
        positive_int("demos", self.demos)
        positive_int("encoder_steps", self.encoder_steps)


def prepare(task: str, seed: int, cfg: Config) -> tuple[Path, Path]:
    """Demos and encoder of one task and seed, made unless they are already on disk."""
    run = cfg.output_dir / task / f"seed{seed}"
    demos, encoder = run / "demos", run / "encoder" / "encoder.pt"
    if not (demos / "manifest.json").exists():
        run_recipe(
            "collect_demos",
            {
                "task": task,
                "demos": cfg.demos,
                "seed": 1000 * seed,
                "output": str(demos),
                "image_size": cfg.image_size,
                "wrist_image_size": cfg.wrist_image_size,
            },
            run / "commands" / "collect_demos.json",
        )
    if not encoder.exists():
        run_recipe(
            "train_encoder",
            {
                "task": task,
                "demos_path": str(demos),
                "output_dir": str(encoder.parent),
                "steps": cfg.encoder_steps,
                "seed": seed,
                "threads": cfg.threads,
            },
            run / "commands" / "train_encoder.json",
        )
    return demos, encoder


def score(selected: torch.Tensor, stage: torch.Tensor, core: list[int]) -> dict[str, float]:
    """All metrics of one selection of frames against one demo's ground truth."""
    milestones = milestone_times(stage)
    core_milestones = milestones[core]
    relative = RELATIVE_TOLERANCE * stage.numel()
    tolerances = {f"{w}": w for w in FRAME_TOLERANCES} | {f"{RELATIVE_TOLERANCE:g}T": relative}
    row = {}
    for name, w in tolerances.items():
        row[f"coverage@{name}"] = stepwise_coverage(selected, milestones, w)
        row[f"core_recall@{name}"] = core_milestone_recall(selected, core_milestones, w)
    row[f"boundary_f1@{RELATIVE_TOLERANCE:g}T"] = boundary_f1(selected, milestones, relative)
    return row


def evaluate_task(task: str, cfg: Config) -> tuple[dict, dict]:
    """Mean metrics over demos and seeds for w/ KE and w/o KE, and one demo's curves for the figure."""
    variants = {"w/ KE": cfg.keyframes}
    if cfg.compare_scores:
        other = "normalised" if cfg.keyframes.score == "raw" else "raw"
        variants[f"w/ KE, {other} score"] = dataclasses.replace(cfg.keyframes, score=other)
    rows = {name: [] for name in [*variants, "w/o KE"]}
    example = None
    for seed in cfg.seeds:
        demos_path, encoder_path = prepare(task, seed, cfg)
        demos = load_demos(demos_path, min_length=cfg.keyframes.horizon + 1)
        encoder = LatentEncoder(load_checkpoint(encoder_path))
        core = [demos.metadata["stages"].index(name) for name in demos.metadata["core_stages"]]
        for episode in demos:
            latents = encoder(episode.select("image", "wrist_image").to_tensordict())
            stage = episode["stage"].clone()
            found = {
                name: extract_keyframes(latents["image_latent"], latents["wrist_image_latent"], variant)
                for name, variant in variants.items()
            }
            for name, extracted in found.items():
                rows[name].append(score(extracted["sequence"], stage, core))
            rows["w/o KE"].append(score(uniform_sequence(stage.numel(), cfg.keyframes.horizon), stage, core))
            if example is None:
                example = {
                    "extracted": found["w/ KE"],
                    "stage": stage,
                    "episode": episode,
                    "core": core,
                    "stages": demos.metadata["stages"],
                }
    means = {
        method: {metric: float(np.mean([r[metric] for r in method_rows])) for metric in method_rows[0]}
        for method, method_rows in rows.items()
    }
    return means, example


def draw(task: str, example: dict, path: Path) -> Path:
    """Velocity and |acceleration| with milestones and keyframes, above the keyframe thumbnails."""
    extracted, stage, episode = example["extracted"], example["stage"], example["episode"]
    milestones = milestone_times(stage).tolist()
    sequence = extracted["sequence"].tolist()
    strip = picture_strip(
        [(episode["image"][t].numpy(), episode["wrist_image"][t].numpy()) for t in sequence], count=len(sequence)
    )
    figure, (curves, thumbs) = plt.subplots(2, 1, figsize=(12, 7), gridspec_kw={"height_ratios": [1.2, 1]})
    curves.plot(extracted["velocity"].numpy(), label="latent velocity v")
    curves.plot(extracted["acceleration"].abs().numpy(), label="|acceleration| |a|")
    for index, t in enumerate(milestones):
        core = index in example["core"]
        curves.axvline(
            t,
            color="red" if core else "grey",
            linestyle="--",
            linewidth=2 if core else 1,
            label=("core milestone" if core else "milestone") if index in (example["core"][0], 0) else None,
        )
        curves.text(t, curves.get_ylim()[1] * 0.95, example["stages"][index], rotation=90, va="top", fontsize=8)
    keyframes = extracted["keyframes"].tolist()
    curves.scatter(keyframes, extracted["score"][keyframes].numpy(), color="black", zorder=3, label="keyframes")
    fillers = [t for t in sequence if t not in keyframes]
    curves.scatter(fillers, extracted["score"][fillers].numpy(), marker="x", color="black", label="fillers / final")
    curves.set_xlabel("frame")
    curves.set_title(f"{task}: keyframes of one demo (thumbnails: front above wrist, in sequence order)")
    curves.legend(loc="upper left", fontsize=8)
    thumbs.imshow(strip)
    thumbs.axis("off")
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    results = {}
    for task in cfg.tasks:
        results[task], example = evaluate_task(task, cfg)
        draw(task, example, cfg.output_dir / f"{task}.png")
    metrics = list(next(iter(results.values()))["w/ KE"])
    shown = [m for m in metrics if m.endswith(("@2", "@5", f"@{RELATIVE_TOLERANCE:g}T"))]
    rows = [
        [task, method, *(values[m] for m in shown)]
        for task, methods in results.items()
        for method, values in methods.items()
    ]
    rows += [
        ["mean", method, *(float(np.mean([results[t][method][m] for t in results])) for m in shown)]
        for method in next(iter(results.values()))
    ]
    table = markdown_table(["task", "method", *shown], rows)
    save_results(cfg.output_dir, "table", table, results)
    print(
        f"\nKeyframes vs uniform sampling, mean over {cfg.demos} demos x seeds {list(cfg.seeds)} "
        f"(all tolerances in table.json):\n{table}\n\nfigures in {cfg.output_dir}/<task>.png"
    )
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
