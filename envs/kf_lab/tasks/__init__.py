"""The laboratory tasks by name: the paper's four (``PAPER_TASKS``, its Table I), the bench protocols that chain
their steps (``PROTOCOL_TASKS``) and difficulty variants of both calibrated for the benchmark (``VARIANT_TASKS``)."""

from __future__ import annotations

import dataclasses

from .base import Difficulty, LabTask, Plan
from .centrifuge_tube import CentrifugeTubeDifficulty, CentrifugeTubeLoading
from .liquid_transfer import LiquidTransfer, LiquidTransferDifficulty
from .petri_dish import PetriDishDelidding, PetriDishDifficulty
from .pipetting_protocol import PipettingProtocol, PipettingProtocolDifficulty
from .protocol import ProtocolDifficulty, ProtocolStep, ProtocolTask
from .sample_run import SampleRun, SampleRunDifficulty
from .tip_attachment import TipAttachment, TipAttachmentDifficulty
from .variants import LiquidTransferWideTube, PetriDishDeliddingTightGrasp, PipettingProtocolWideTolerances

TASKS: dict[str, type[LabTask]] = {
    task.name: task
    for task in (
        PetriDishDelidding,
        CentrifugeTubeLoading,
        LiquidTransfer,
        TipAttachment,
        PipettingProtocol,
        SampleRun,
        LiquidTransferWideTube,
        PetriDishDeliddingTightGrasp,
        PipettingProtocolWideTolerances,
    )
}
TASK_NAMES = tuple(TASKS)
PAPER_TASKS = TASK_NAMES[:4]  # the paper's Table I
PROTOCOL_TASKS = TASK_NAMES[4:6]  # long-horizon protocols chaining their steps
VARIANT_TASKS = TASK_NAMES[6:]  # tasks at difficulties calibrated for the benchmark


def make_task(name: str, difficulty: Difficulty | None = None) -> LabTask:
    """Instantiates a task by name, e.g. ``make_task("petri_dish_delidding")``."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    return TASKS[name](difficulty)


def difficulty_record(name: str) -> dict:
    """The difficulty a task's name stands for now, as plain (JSON) numbers: what a demo set records of it, so that
    demos made at another setting of the same name can be told apart.

    Examples:
        >>> difficulty_record("liquid_transfer_wide_tube")["opening_radius"]
        0.01
    """
    return dataclasses.asdict(make_task(name).difficulty)


__all__ = [
    "TASKS",
    "TASK_NAMES",
    "PAPER_TASKS",
    "PROTOCOL_TASKS",
    "VARIANT_TASKS",
    "Difficulty",
    "LabTask",
    "Plan",
    "make_task",
    "difficulty_record",
    "PetriDishDelidding",
    "PetriDishDifficulty",
    "TipAttachment",
    "TipAttachmentDifficulty",
    "LiquidTransfer",
    "LiquidTransferDifficulty",
    "CentrifugeTubeLoading",
    "CentrifugeTubeDifficulty",
    "ProtocolTask",
    "ProtocolStep",
    "ProtocolDifficulty",
    "PipettingProtocol",
    "PipettingProtocolDifficulty",
    "SampleRun",
    "SampleRunDifficulty",
    "LiquidTransferWideTube",
    "PetriDishDeliddingTightGrasp",
    "PipettingProtocolWideTolerances",
]
