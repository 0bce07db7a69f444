"""Demo reproducibility across machines: the first demos of an artefact draw, collected here as the pipeline collects
them, against the records other machines left of the same demos.

A sweep's runs of one task and seed must read the same artefacts, and the artefacts are made again on every new
machine; demos that come out different there strand the runs kept from the earlier one (docs/reproducibility.md).
Each record holds the demos' manifest (every array's CRC-32) and the machine (``kf_torchrl.runs.machine_record``),
so a comparison says which arrays moved, the physics (proprio, action) or the images alone, and what differed
between the machines (CPU vector flags, library and Mesa versions).

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/demo_reproducibility.py [--task T] [--draw 1] [--demos 5] [--keep]``
(compares with every record in ``results/demo_reproducibility/<task>_draw<k>_<n>demos/``; ``--keep`` adds this
machine's).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from kf_recipes.artefacts import ArtefactsConfig, demo_settings
from kf_recipes.commands import run_recipe
from kf_torchrl._validation import positive_int
from kf_torchrl.data import manifest_differences
from kf_torchrl.runs import machine_record, settings_differences


@dataclass
class Config:
    """Demo reproducibility."""

    task: str = "pipetting_protocol_wide_tolerances"
    draw: int = 1
    """the artefacts' draw (``pipeline.py --seed``, a sweep's seed with ``--artefacts-per-seed``)"""
    demos: int = 5
    """the draw's first demos to collect (the whole draw: the task's demo count)"""
    image_size: int = ArtefactsConfig.image_size
    wrist_image_size: int = ArtefactsConfig.wrist_image_size
    records_dir: Path = field(default_factory=lambda: Path("results/demo_reproducibility"))
    keep: bool = False
    """add this machine's record to the records"""

    def __post_init__(self):
        positive_int("demos", self.demos)
        positive_int("draw", self.draw, minimum=0)


def machine_differences(kept: dict, here: dict) -> list[str]:
    """The entries of two ``machine_record``s that differ, as ``key: kept -> here`` lines."""
    return [
        f"{key}: only kept {sorted(set(before) - set(after))}, only here {sorted(set(after) - set(before))}"
        if isinstance(before, list) and isinstance(after, list)
        else f"{key}: {before} -> {after}"
        for key, (before, after) in settings_differences(kept, here).items()
    ]


def main(cfg: Config) -> dict:
    pipeline = ArtefactsConfig(
        task=cfg.task, demos=cfg.demos, image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size, seed=cfg.draw
    )
    with tempfile.TemporaryDirectory() as scratch:
        demos = Path(scratch) / "demos"
        run_recipe("collect_demos", demo_settings(pipeline, demos), Path(scratch) / "collect_demos.json")
        record = {"machine": machine_record(), "manifest": json.loads((demos / "manifest.json").read_text())}
    folder = cfg.records_dir / f"{cfg.task}_draw{cfg.draw}_{cfg.demos}demos"
    if cfg.image_size != ArtefactsConfig.image_size or cfg.wrist_image_size != ArtefactsConfig.wrist_image_size:
        folder = folder.with_name(f"{folder.name}_{cfg.image_size}px_{cfg.wrist_image_size}px")
    comparisons = {}
    for path in sorted(folder.glob("*.json")):
        kept = json.loads(path.read_text())
        differences = manifest_differences(kept["manifest"], record["manifest"])
        comparisons[path.name] = differences
        print(f"\nagainst {path}: " + ("the same demos" if not differences else "other demos"))
        print("\n".join(f"  {line}" for line in differences))
        if differences:
            print("  the machines differ in:")
            print("\n".join(f"    {line}" for line in machine_differences(kept["machine"], record["machine"])))
    if not comparisons:
        print(f"\nno record in {folder} to compare with (--keep adds this machine's)")
    if cfg.keep:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.json"
        path.write_text(json.dumps(record, indent=1))
        print(f"\nthis machine's record: {path}")
    return comparisons


if __name__ == "__main__":
    main(tyro.cli(Config))
