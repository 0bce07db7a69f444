"""The four laboratory tasks of the paper, by name."""

from __future__ import annotations

from .base import Difficulty, LabTask, Plan
from .centrifuge_tube import CentrifugeTubeDifficulty, CentrifugeTubeLoading
from .liquid_transfer import LiquidTransfer, LiquidTransferDifficulty
from .petri_dish import PetriDishDelidding, PetriDishDifficulty
from .tip_attachment import TipAttachment, TipAttachmentDifficulty

TASKS: dict[str, type[LabTask]] = {
    task.name: task for task in (PetriDishDelidding, CentrifugeTubeLoading, LiquidTransfer, TipAttachment)
}
TASK_NAMES = tuple(TASKS)


def make_task(name: str, difficulty: Difficulty | None = None) -> LabTask:
    """Instantiates a task by name, e.g. ``make_task("petri_dish_delidding")``."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    return TASKS[name](difficulty)


__all__ = [
    "TASKS",
    "TASK_NAMES",
    "Difficulty",
    "LabTask",
    "Plan",
    "make_task",
    "PetriDishDelidding",
    "PetriDishDifficulty",
    "TipAttachment",
    "TipAttachmentDifficulty",
    "LiquidTransfer",
    "LiquidTransferDifficulty",
    "CentrifugeTubeLoading",
    "CentrifugeTubeDifficulty",
]
