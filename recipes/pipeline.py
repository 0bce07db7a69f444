"""The whole method on one lab task: demos -> VQ encoder -> keyframes -> generator -> HIL-ConRFT -> evaluation.

Each stage is one of the other recipes, called with this run's paths, and is skipped when its output is already on
disk (so an interrupted run picks up where it stopped; ``train_online`` resumes from its checkpoint):

1. ``collect_demos``: non-expert scripted demos (imperfect, like a human's);
2. ``train_encoder``: the VQ encoder on their front and wrist frames;
3. ``train_generator``: anchor-centric keyframe sequences of every demo, the flow-matching generator trained on
   them and evaluated on held-out demos;
4. ``train_online``: the keyframe reward with generated targets, the consistency actor trained online with the
   scripted intervener, evaluated in deterministic mode; prints the success rate and where the figures are.

Run (the README's main command): ``.venv/bin/python recipes/pipeline.py`` (petri dish de-lidding: 10-20 minutes
on a 2-core CPU, measured); ``--task``, ``--demos``, ``--encoder-steps``, ``--generator-steps``, ``--online.frames``
size it; ``--encoder.hidden-channels 16 32 32`` trains a lighter encoder (about a quarter of the multiply-adds, for
the reward's per-step cost; README, Reward cost). ``--prepare-only --generators keyframes uniform`` stops after
stage 3 and prints the fingerprints of what it made (``train_online.content_fingerprint``: the content, not the
paths the checkpoints record): the artefacts a benchmark sweep reads (``--artefacts-dir``), which its runs record and
compare.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import collect_demos
import kf_lab
import train_encoder
import train_generator
import train_online
import tyro

from kf_torchrl.encoders import VQConfig, load_checkpoint


@dataclass
class Config:
    """The whole pipeline on one task."""

    task: str = "petri_dish_delidding"
    """lab task"""
    demos: int = 20
    """non-expert demos"""
    image_size: int = 256
    wrist_image_size: int = 128
    encoder_steps: int = 600
    encoder: VQConfig = field(default_factory=VQConfig)
    """the encoder's architecture and quantiser"""
    encoder_threads: int = 2
    """torch CPU threads while the encoder trains (its weights depend on it; train_encoder --threads)"""
    generator_steps: int = 1000
    holdout_demos: int = 5
    """held-out demos for the generator's evaluation"""
    generators: tuple[str, ...] = ("keyframes",)
    """generators to train, by target kind: keyframes (w/ KE, always: the actor's task vector), uniform (w/o KE)"""
    prepare_only: bool = False
    """stop after the generators and print the artefacts' fingerprints (what a benchmark sweep reads)"""
    online: train_online.Config = field(default_factory=lambda: train_online.Config(final_eval_episodes=50))
    """online training (its task and paths are set from this run)"""
    output_dir: Path | None = None
    """default outputs/pipeline/<task>"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if min(self.demos, self.encoder_steps, self.encoder_threads, self.generator_steps, self.holdout_demos) < 1:
            raise ValueError("demos, encoder_steps, encoder_threads, generator_steps and holdout_demos must be >= 1")
        if "keyframes" not in self.generators or not set(self.generators) <= set(train_online.GENERATOR_DIRS):
            raise ValueError(f"generators must include keyframes and be among {tuple(train_online.GENERATOR_DIRS)}, "
                             f"got {self.generators}")
        self.output_dir = self.output_dir or Path("outputs/pipeline") / self.task


def prepare(cfg: Config) -> Path:
    """Stages 1-3 for ``cfg.task`` under ``cfg.output_dir``: demos, encoder, and one generator per kind in
    ``cfg.generators``; each stage is skipped when its output is on disk. Returns the run directory
    ``train_online`` reads."""
    run = cfg.output_dir
    demos, encoder = run / "demos", run / "encoder" / "encoder.pt"
    if not (demos / "manifest.json").exists():
        collect_demos.main(collect_demos.Config(task=cfg.task, demos=cfg.demos, output=demos,
                                                image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size))
    if not encoder.exists():
        train_encoder.main(train_encoder.Config(task=cfg.task, demos_path=demos, output_dir=encoder.parent,
                                                model=cfg.encoder, steps=cfg.encoder_steps,
                                                threads=cfg.encoder_threads))
    trained, extra = load_checkpoint(encoder, return_extra=True)
    if trained.config != cfg.encoder or extra.get("steps") != cfg.encoder_steps:
        # a skipped stage must not hand the next ones an encoder other than the one asked for
        raise ValueError(f"{encoder} was trained with {trained.config}, {extra.get('steps')} steps, not the "
                         f"{cfg.encoder}, {cfg.encoder_steps} steps asked for: pick another --output-dir")
    for kind in cfg.generators:
        generator = train_online.generator_path(run, kind)
        if not generator.exists():
            train_generator.main(train_generator.Config(task=cfg.task, demos_path=demos, encoder_path=encoder,
                                                        targets=kind, steps=cfg.generator_steps,
                                                        holdout_demos=cfg.holdout_demos,
                                                        output_dir=generator.parent))
    return run


def main(cfg: Config) -> dict:
    run = prepare(cfg)
    if cfg.prepare_only:
        # what a run on these artefacts records in its settings.json, so that artefacts made again can be compared
        fingerprints = {}
        for kind in cfg.generators:
            fingerprints |= train_online.input_fingerprints(dataclasses.replace(cfg.online, run_dir=run, targets=kind))
        print(f"\nartefacts in {run}, fingerprints: " + ", ".join(f"{k} {v[:8]}" for k, v in fingerprints.items()))
        return fingerprints
    encoder, generator = run / "encoder", train_online.generator_path(run, "keyframes").parent
    online = dataclasses.replace(cfg.online, task=cfg.task, run_dir=run, output_dir=run / "online", resume=True)
    summary = train_online.main(online)
    print(f"\n{cfg.task}: success rate {summary['final_success_rate']:.2f} over {summary['final_eval_episodes']} "
          f"held-out episodes after {summary['frames']} online env steps ({summary['minutes']:.1f} min online).\n"
          f"Pictures: {encoder / 'reconstructions.png'} (encoder), {online.output_dir / 'curves.png'} "
          f"(learning curves), {online.output_dir / 'eval_episode.gif'} (an evaluation episode, both cameras); "
          f"tables in {generator / 'evaluation.md'} and {online.output_dir / 'summary.md'}")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Config))
