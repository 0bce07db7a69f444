"""What the pipeline and the benchmark share: the artefacts an online run reads (demos, encoder, generators, and
optionally the wrist encoder), how they are sized (``ArtefactsConfig``), and ``prepare``, which makes those not yet
on disk by running the collect_demos, train_encoder, train_generator and train_wrist_encoder recipes as commands."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

from kf_recipes.commands import config_to_json, run_recipe
from kf_recipes.factories import GENERATOR_DIRS, generator_path, wrist_encoder_path
from kf_torchrl._validation import finite_float, positive_int
from kf_torchrl.encoders import VQConfig, load_checkpoint
from kf_torchrl.modules import load_pixel_encoder


@dataclass
class ArtefactsConfig:
    """The demos, encoder and generators of one task."""

    task: str = "petri_dish_delidding"
    """lab task"""
    demos: int | None = None
    """non-expert demos; default the task's own (``kf_lab`` task's ``demos``: 20, the paper's, on most tasks)"""
    demos_from_lerobot: Path | None = None
    """start from the demos of this LeRobot dataset (v3.0) instead of scripted ones (docs/lerobot.md)"""
    image_size: int = 256
    wrist_image_size: int = 128
    encoder_steps: int = 600
    encoder: VQConfig = field(default_factory=VQConfig)
    """the encoder's architecture and quantiser"""
    encoder_time_contrastive_weight: float = 0.0
    """weight of the encoder's time-contrastive term (train_encoder --time-contrastive-weight); 0: none"""
    encoder_threads: int = 2
    """torch CPU threads while the encoder trains (its weights depend on it; train_encoder --threads)"""
    generator_steps: int = 1000
    holdout_demos: int = 5
    """held-out demos for the generator's evaluation"""
    generators: tuple[str, ...] = ("keyframes",)
    """generators to train, by target kind: keyframes (w/ KE, always: the actor's task vector), uniform (w/o KE)"""
    wrist_pixels: int = 0
    """train a wrist-camera PixelEncoder at this side in px (train_wrist_encoder.py), which online runs with
    --wrist-encoder read; 0: none"""
    wrist_updates: int = 3000
    """its BC updates"""
    seed: int = 0
    """the artefacts' draw: the demos' first env seed is 1000 * seed, and the encoder, the generators and the wrist
    encoder train with this seed (the held-out demos stay those of seeds 50000 on)"""
    output_dir: Path | None = None
    """default outputs/pipeline/<task>"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if self.demos is not None:
            positive_int("demos", self.demos)
        for name in ("encoder_steps", "encoder_threads", "generator_steps", "holdout_demos", "wrist_updates"):
            positive_int(name, getattr(self, name))
        positive_int("seed", self.seed, minimum=0)
        finite_float("encoder_time_contrastive_weight", self.encoder_time_contrastive_weight, minimum=0)
        if self.wrist_pixels < 0 or self.wrist_pixels % 16:
            raise ValueError(f"wrist_pixels must be 0 (none) or a multiple of 16, got {self.wrist_pixels}")
        if "keyframes" not in self.generators or not set(self.generators) <= set(GENERATOR_DIRS):
            raise ValueError(
                f"generators must include keyframes and be among {tuple(GENERATOR_DIRS)}, got {self.generators}"
            )
        self.output_dir = self.output_dir or Path("outputs/pipeline") / self.task

    @property
    def demo_count(self) -> int:
        """``demos``, or the task's own count where it is not given (resolved here, not at construction, because the
        benchmark replaces ``task`` in one config for every task)."""
        return kf_lab.TASKS[self.task].demos if self.demos is None else self.demos


def seeded(cfg: ArtefactsConfig, seed: int) -> dict:
    """A recipe's ``seed`` setting for the artefacts' draw; none for draw 0 (the recipes' default), so that the
    records of the artefacts made before draws existed are what they always were."""
    return {"seed": seed} if cfg.seed else {}


def demo_settings(cfg: ArtefactsConfig, output: Path) -> dict:
    """``collect_demos``' settings for the scripted demos of ``cfg``'s task and draw, written to ``output``."""
    return {
        "task": cfg.task,
        "demos": cfg.demo_count,
        "output": str(output),
        "image_size": cfg.image_size,
        "wrist_image_size": cfg.wrist_image_size,
    } | seeded(cfg, 1000 * cfg.seed)


def check_demos(cfg: ArtefactsConfig, run: Path, source: str | None) -> None:
    """Raises if the demos in ``run`` are not the ones ``cfg`` asks for (their source, draw, count, difficulty or
    scripted expert's version; warns where the demos predate the version's record): other demos must not feed the
    next stages."""
    demos, recorded = run / "demos", run / "commands" / "collect_demos.json"
    if recorded.exists():
        recorded = json.loads(recorded.read_text())
        if recorded.get("from_lerobot") != source:
            raise ValueError(
                f"the demos in {demos} do not come from {source or 'the scripted demonstrator'}: pick another "
                "--output-dir"
            )
        if source is None and recorded.get("seed", 0) != 1000 * cfg.seed:
            raise ValueError(f"the demos in {demos} are not draw {cfg.seed}'s: pick another --output-dir")
        if source is None and recorded.get("demos", cfg.demo_count) != cfg.demo_count:
            raise ValueError(
                f"the demos in {demos} are {recorded['demos']}, not the {cfg.demo_count} asked for: pick another "
                "--output-dir"
            )
    manifest = demos / "manifest.json"
    metadata = json.loads(manifest.read_text())["metadata"] if manifest.exists() else {}
    made_at, asked = metadata.get("difficulty"), kf_lab.difficulty_record(cfg.task)
    if made_at is not None and made_at != asked:  # demo sets made before the metadata held it are the paper's
        raise ValueError(
            f"the demos in {demos} were made at {cfg.task}'s difficulty {made_at}, not at its {asked} now: pick "
            "another --output-dir"
        )
    if source is None and manifest.exists():
        version = metadata.get("expert_version")
        if version is None:  # made before demo sets recorded it: the expert may have changed since
            warnings.warn(
                f"the demos in {demos} do not record their scripted expert's version; they may be an older "
                f"expert's than kf_lab's {kf_lab.EXPERT_VERSION} (make them again in another --output-dir to be sure)",
                stacklevel=2,
            )
        elif version != kf_lab.EXPERT_VERSION:
            raise ValueError(
                f"the demos in {demos} were made by scripted expert version {version}, not kf_lab's "
                f"{kf_lab.EXPERT_VERSION} now: pick another --output-dir"
            )


def prepare(cfg: ArtefactsConfig) -> Path:
    """Demos, encoder, and one generator per kind in ``cfg.generators`` for ``cfg.task`` under ``cfg.output_dir``;
    each is made (by its recipe, as a command) only when it is not on disk. The settings each recipe was started
    with are kept under ``commands/``. With ``wrist_pixels``, also the wrist encoder. Returns the run directory the
    online recipes read (``run_dir``)."""
    run = cfg.output_dir
    demos, encoder, commands = run / "demos", run / "encoder" / "encoder.pt", run / "commands"
    contrast = cfg.encoder_time_contrastive_weight
    source = None if cfg.demos_from_lerobot is None else str(Path(cfg.demos_from_lerobot).resolve())
    if not (demos / "manifest.json").exists():
        settings = demo_settings(cfg, demos)
        if source is not None:  # only then, so a scripted run's record is what it always was
            settings["from_lerobot"] = source
        run_recipe("collect_demos", settings, commands / "collect_demos.json")
    check_demos(cfg, run, source)
    if not encoder.exists():
        run_recipe(
            "train_encoder",
            {
                "task": cfg.task,
                "demos_path": str(demos),
                "output_dir": str(encoder.parent),
                "model": config_to_json(cfg.encoder),
                "steps": cfg.encoder_steps,
                "threads": cfg.encoder_threads,
            }
            | seeded(cfg, cfg.seed)
            # only where set, so a run without it records the command it always did
            | ({"time_contrastive_weight": contrast} if contrast else {}),
            commands / "train_encoder.json",
        )
    trained, extra = load_checkpoint(encoder, return_extra=True)
    made = (extra.get("steps"), extra.get("seed", 0), extra.get("time_contrastive_weight", 0.0))
    if trained.config != cfg.encoder or made != (cfg.encoder_steps, cfg.seed, contrast):
        # a skipped stage must not hand the next ones an encoder other than the one asked for
        raise ValueError(
            f"{encoder} was trained with {trained.config}, {made[0]} steps, seed {made[1]}, time-contrastive weight "
            f"{made[2]}, not the {cfg.encoder}, {cfg.encoder_steps} steps, seed {cfg.seed}, weight {contrast} asked "
            "for: pick another --output-dir"
        )
    for kind in cfg.generators:
        generator = generator_path(run, kind)
        if not generator.exists():
            run_recipe(
                "train_generator",
                {
                    "task": cfg.task,
                    "demos_path": str(demos),
                    "encoder_path": str(encoder),
                    "targets": kind,
                    "steps": cfg.generator_steps,
                    "holdout_demos": cfg.holdout_demos,
                    "output_dir": str(generator.parent),
                }
                | seeded(cfg, cfg.seed),
                commands / f"train_generator_{kind}.json",
            )
    if cfg.wrist_pixels:
        prepare_wrist_encoder(cfg, run)
    return run


def prepare_wrist_encoder(cfg: ArtefactsConfig, run: Path) -> None:
    """The wrist encoder of ``run`` (train_wrist_encoder, as a command), unless one of the asked size is there."""
    path = wrist_encoder_path(run)
    if not path.exists():
        run_recipe(
            "train_wrist_encoder",
            {"run_dir": str(run), "side": cfg.wrist_pixels, "updates": cfg.wrist_updates} | seeded(cfg, cfg.seed),
            run / "commands" / "train_wrist_encoder.json",
        )
    extra = load_pixel_encoder(path, return_extra=True)[1]
    made = extra.get("side"), extra.get("updates"), extra.get("seed")
    if made != (cfg.wrist_pixels, cfg.wrist_updates, cfg.seed):
        raise ValueError(
            f"{path} was trained at {made[0]} px for {made[1]} updates, seed {made[2]}, not the {cfg.wrist_pixels} "
            f"px, {cfg.wrist_updates} updates, seed {cfg.seed} asked for: pick another --output-dir"
        )
