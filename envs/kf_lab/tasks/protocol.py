"""Bench protocols: the lab tasks' steps chained in one scene, the way a lab chains them.

A protocol composes the four tasks rather than copying them. Its parts are task instances placed at their own
stations on one bench (``PetriDishDelidding(dish_centre=...)``), plus a ``ProtocolStep`` for what none of the four
does; its difficulty (a ``ProtocolDifficulty``) holds each part's knobs. The protocol builds the scene from the parts' objects and forwards the dynamics hooks to every part on every
step, so each failure mode is watched for the whole episode, not only during its own step; the parts share the
protocol's one dict of latched failure flags. Stage ``k`` of the protocol is a stage of one part, judged by that
part, and the stages advance in order as in every task.

The scripted expert follows the plan of the part whose work is next (``next_part``), chosen from the current state
(so it can take over anywhere). A part marks its precision moves by planning them below full speed; in a protocol they run at
``careful_speed`` times that speed, as an operator slows down where one slip spoils a long run.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import Difficulty, LabTask, Plan


@dataclass(frozen=True)
class ProtocolDifficulty(Difficulty):
    """Difficulty knobs of a protocol: its own, and one field of knobs per task it composes.

    Subclasses name those fields and their classes in ``part_knobs``, which are checked. A part is built from
    ``of_part``: its knobs with the protocol's ``object_range`` instead of their own.

    Examples:
        >>> from kf_lab.tasks import PetriDishDifficulty
        >>> @dataclass(frozen=True)
        ... class Bench(ProtocolDifficulty):
        ...     part_knobs = {"delid": PetriDishDifficulty}
        ...     delid: PetriDishDifficulty = PetriDishDifficulty(object_range=0.05)
        >>> Bench(object_range=0.01).of_part("delid").object_range
        0.01
        >>> Bench(delid=Difficulty())
        Traceback (most recent call last):
        ...
        ValueError: Bench.delid must be a PetriDishDifficulty, got Difficulty
    """

    part_knobs: ClassVar[dict[str, type]] = {}

    def __post_init__(self):
        super().__post_init__()
        for name, kind in self.part_knobs.items():
            if not isinstance(getattr(self, name), kind):
                raise ValueError(
                    f"{type(self).__name__}.{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}"
                )

    def of_part(self, name: str) -> Difficulty:
        """The knobs in field ``name``, at the protocol's ``object_range``."""
        return dataclasses.replace(getattr(self, name), object_range=self.object_range)


class ProtocolStep:
    """A step of a protocol that none of the four tasks provides, with the hooks of a ``LabTask``.

    It has no scene or expert of its own unless it says so: override the hooks it needs. Its flags are latched in
    the protocol's dict (``failures``) once the protocol has reset it.

    Args:
        difficulty: the protocol's difficulty, whose knobs the step reads.

    Examples:
        >>> class Wait(ProtocolStep):
        ...     name, stages, failure_modes = "wait", ("Wait",), ("impatience",)
        >>> step = Wait(None)
        >>> step.stage, step.failures, step.object_state().shape
        (0, {'impatience': False}, (0,))
        >>> step.flag("impatience"); step.failures
        {'impatience': True}
    """

    name: ClassVar[str]
    stages: ClassVar[tuple[str, ...]]
    failure_modes: ClassVar[tuple[str, ...]]

    def __init__(self, difficulty):
        self.difficulty = difficulty
        self.stage = 0
        self.failures = dict.fromkeys(self.failure_modes, False)

    def objects_xml(self) -> str:
        return ""

    def equalities_xml(self) -> str:
        return ""

    def bind(self, model, data, robot) -> None:
        self.model, self.data, self.robot = model, data, robot

    def reset_objects(self, rng: np.random.Generator) -> None:
        pass

    def before_physics(self) -> None:
        pass

    def after_physics(self) -> None:
        pass

    def stage_done(self, index: int) -> bool:
        raise NotImplementedError

    def object_state(self) -> np.ndarray:
        return np.zeros(0, dtype=np.float32)

    def expert_plan(self) -> Plan:
        raise NotImplementedError

    flag = LabTask.flag  # the same latching, in the dict the protocol shares with the step


class ProtocolTask(LabTask):
    """Base class of the bench protocols: parts (tasks at their stations, protocol steps) chained in one scene.

    Subclasses set the class attributes of a ``LabTask`` (``stages`` names every part's stages in order,
    ``failure_modes`` are the parts' modes) and implement ``make_parts``, ``is_success`` and ``next_part``; the
    expert runs the next part's plan ``careful``.

    Args:
        difficulty: an instance of the protocol's ``difficulty_class``.

    Examples:
        >>> import kf_lab
        >>> task = kf_lab.make_task("sample_run")
        >>> isinstance(task, ProtocolTask), [type(part).__name__ for part in task.parts]
        (True, ['PetriDishDelidding', 'CentrifugeTubeLoading', 'LidClosing'])
        >>> [task.part_of_stage(k)[1] for k in (0, 4, 8)]  # the local stage index within the part
        [0, 0, 0]
        >>> task.careful(Plan(np.ones(3), 1.0, speed=0.6))  # precise moves run slower
        Plan(target=array([1., 1., 1.]), tool=1.0, speed=0.3)
    """

    careful_speed: ClassVar[float] = 0.5

    def __init__(self, difficulty=None):
        super().__init__(difficulty)
        self.parts = tuple(self.make_parts())
        self._first_stage = np.cumsum([0] + [len(part.stages) for part in self.parts])
        modes = [mode for part in self.parts for mode in part.failure_modes]
        if self._first_stage[-1] != len(self.stages) or sorted(modes) != sorted(self.failure_modes):
            raise TypeError(f"{self.name}: stages and failure_modes must be the parts' own, in order")

    @abc.abstractmethod
    def make_parts(self) -> tuple:
        """The parts, in protocol order: ``LabTask`` instances at their stations and ``ProtocolStep`` s."""

    def part_of_stage(self, index: int) -> tuple:
        """The part that judges protocol stage ``index``, and the index of that stage within the part."""
        part = int(np.searchsorted(self._first_stage, index, side="right")) - 1
        return self.parts[part], index - int(self._first_stage[part])

    # --- scene and dynamics: every part, every step ---------------------------------------------------------
    def objects_xml(self) -> str:
        return "".join(part.objects_xml() for part in self.parts)

    def equalities_xml(self) -> str:
        return "\n".join(xml for xml in (part.equalities_xml() for part in self.parts) if xml)

    def bind(self, model, data, robot) -> None:
        super().bind(model, data, robot)
        for part in self.parts:
            part.bind(model, data, robot)

    def reset_objects(self, rng) -> None:
        for part in self.parts:
            part.failures = self.failures  # one latched dict: a part's flag is the protocol's
            part.stage = 0
            part.reset_objects(rng)

    def before_physics(self) -> None:
        for part in self.parts:
            part.before_physics()

    def after_physics(self) -> None:
        for part in self.parts:
            part.after_physics()

    # --- ground truth -----------------------------------------------------------------------------------------
    def update_progress(self) -> None:
        super().update_progress()
        # A part's own success predicate asks whether its stages are done: keep its stage index with the protocol's.
        for part, first in zip(self.parts, self._first_stage):
            part.stage = int(min(max(self.stage - first, 0), len(part.stages)))

    def stage_done(self, index: int) -> bool:
        part, local = self.part_of_stage(index)
        return bool(part.stage_done(local))

    def object_state(self) -> np.ndarray:
        return np.concatenate([part.object_state() for part in self.parts]).astype(np.float32)

    # --- expert ---------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def next_part(self):
        """The part whose work is next, judged from the current state."""

    def expert_plan(self) -> Plan:
        return self.careful(self.next_part().expert_plan())

    def careful(self, plan: Plan) -> Plan:
        """A part's plan as the protocol's expert runs it: precision moves at ``careful_speed``."""
        speed = plan.speed * self.careful_speed if plan.speed < 1.0 else plan.speed
        return Plan(plan.target, plan.tool, speed)
