"""The whole method on one lab task: demos -> VQ encoder -> keyframes -> generator -> HIL-ConRFT -> evaluation.

Each stage is one of the other recipes, run as a command with this run's paths (the settings it was started with are
kept in ``commands/``), and is skipped when its output is already on disk (so an interrupted run picks up where it
stopped; ``train_online`` resumes from its checkpoint):

1. ``collect_demos``: non-expert scripted demos (imperfect, like a human's), or with ``--demos-from-lerobot PATH``
   the demos of a LeRobot dataset (docs/lerobot.md);
2. ``train_encoder``: the VQ encoder on their front and wrist frames;
3. ``train_generator``: anchor-centric keyframe sequences of every demo, the flow-matching generator trained on
   them and evaluated on held-out demos; with ``--wrist-pixels 64``, ``train_wrist_encoder`` too (a wrist-camera CNN
   the online stage reads, frozen, beside the latents);
4. ``train_online``: the keyframe reward with generated targets, the consistency actor trained online with the
   scripted intervener, evaluated in deterministic mode; prints the success rate and where the figures are.

Run (the README's main command): ``kf-pipeline`` or ``.venv/bin/python recipes/pipeline.py`` (petri dish de-lidding with
a tight grasp and the wrist encoder; README for the time it takes); ``--task``, ``--wrist-pixels 0`` (none),
``--demos``, ``--encoder-steps``, ``--generator-steps``, ``--online.frames`` size it;
``--encoder.hidden-channels 16 32 32`` trains a lighter encoder (about a quarter of the multiply-adds, for the
reward's per-step cost; docs/reward.md).
``--prepare-only --generators keyframes uniform`` stops after stage 3 and prints the fingerprints of what it made
(``kf_torchrl.runs.content_fingerprint``: the content, not the paths the checkpoints record): the artefacts a benchmark
sweep reads (``--artefacts-dir``), which its runs record and compare.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from kf_recipes import factories
from kf_recipes.artefacts import ArtefactsConfig, prepare
from kf_recipes.commands import config_to_json, recipe_cli, run_recipe
from kf_recipes.factories import OnlineConfig


@dataclass
class Config(ArtefactsConfig):
    """The whole pipeline on one task."""

    # The main job's task: the one where online training lifts the offline start (from 0.38 to 0.66 over 6000 steps;
    # docs/pipeline.md, "Which task the main job runs"), with the wrist encoder its precision needs.
    task: str = "petri_dish_delidding_tight_grasp"
    """lab task"""
    wrist_pixels: int = 64
    """train a wrist-camera PixelEncoder at this side in px (train_wrist_encoder.py), which the online stage reads;
    0: none"""
    prepare_only: bool = False
    """stop after the generators and print the artefacts' fingerprints (what a benchmark sweep reads)"""
    online: OnlineConfig = field(default_factory=lambda: OnlineConfig(final_eval_episodes=50))
    """online training (its task and paths are set from this run)"""


def main(cfg: Config) -> dict:
    run = prepare(cfg)  # stages 1-3
    wrist_encoder = cfg.online.wrist_encoder or bool(cfg.wrist_pixels)
    if cfg.prepare_only:
        # what a run on these artefacts records in its settings.json, so that artefacts made again can be compared
        fingerprints = {}
        for kind in cfg.generators:
            read = dataclasses.replace(cfg.online, run_dir=run, targets=kind, wrist_encoder=wrist_encoder)
            fingerprints |= factories.input_fingerprints(read)
        print(f"\nartefacts in {run}, fingerprints: " + ", ".join(f"{k} {v[:8]}" for k, v in fingerprints.items()))
        return fingerprints
    encoder, generator = run / "encoder", factories.generator_path(run, "keyframes").parent
    online = dataclasses.replace(
        cfg.online,
        task=cfg.task,
        run_dir=run,
        output_dir=run / "online",
        resume=True,
        wrist_encoder=wrist_encoder,
    )
    run_recipe("train_online", config_to_json(online), run / "commands" / "train_online.json")
    summary = json.loads((online.output_dir / "summary.json").read_text())
    print(
        f"\n{cfg.task}: success rate {summary['final_success_rate']:.2f} over {summary['final_eval_episodes']} "
        f"held-out episodes after {summary['frames']} online env steps ({summary['minutes']:.1f} min online).\n"
        f"Pictures: {encoder / 'reconstructions.png'} (encoder), {online.output_dir / 'curves.png'} "
        f"(learning curves), {online.output_dir / 'eval_episode.gif'} (an evaluation episode, both cameras); "
        f"tables in {generator / 'evaluation.md'} and {online.output_dir / 'summary.md'}"
    )
    return summary


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
