"""What every laboratory task defines: its objects, randomisation, stages, success, failure modes and expert plan.

A task never moves the robot itself: ``SimRobot`` does that from the action. The task only reads the simulation,
switches attachments (grasps, seated tips) and keeps task variables such as liquid volumes.
"""

from __future__ import annotations

import abc
import dataclasses
import numbers
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from ..robot import SimRobot


@dataclass(frozen=True)
class Difficulty:
    """Knobs shared by every task; each task extends it with its own tolerances.

    Args:
        object_range: side of the square (metres) in which the initial object position is drawn uniformly.

    Examples:
        >>> import kf_lab
        >>> Difficulty().object_range
        0.03
        >>> Difficulty(object_range=-0.01)
        Traceback (most recent call last):
        ...
        ValueError: Difficulty.object_range must be finite and >= 0, got -0.01
        >>> Difficulty(object_range=-1)  # ints are checked too
        Traceback (most recent call last):
        ...
        ValueError: Difficulty.object_range must be finite and >= 0, got -1
        >>> easy = kf_lab.tasks.PetriDishDifficulty(object_range=0.0)  # a task's own subclass
        >>> isinstance(easy, Difficulty), kf_lab.make_task("petri_dish_delidding", easy).difficulty.object_range
        (True, 0.0)
    """

    object_range: float = 0.03

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if field.type not in ("float", "int", float, int):
                continue  # a subclass's non-numeric knob: the subclass checks it
            value = getattr(self, field.name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                raise ValueError(f"{type(self).__name__}.{field.name} must be a number, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{type(self).__name__}.{field.name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class Plan:
    """What the scripted expert wants next: a TCP target, a tool action and how fast to get there.

    Args:
        target: TCP position (metres, world frame) to move towards.
        tool: the tool component of the action, in [-1, 1] (see ``conventions``).
        speed: largest translation action magnitude to use, in (0, 1]; lower for precise phases.
    """

    target: np.ndarray
    tool: float
    speed: float = 1.0


class LabTask(abc.ABC):
    """Base class of the four laboratory tasks.

    Subclasses set the class attributes and implement the abstract methods. The base class keeps the episode's
    ground truth: the stage index (advanced in order, latched), the latched failure-mode flags and success.

    Args:
        difficulty: an instance of the task's ``difficulty_class``; by default the task's ``default_difficulty``
            where it sets one (a variant), otherwise the class's defaults, the paper's settings.

    Examples:
        >>> import kf_lab
        >>> task = kf_lab.make_task("petri_dish_delidding")
        >>> isinstance(task, LabTask), task.stages, type(task.difficulty).__name__
        (True, ('Reach', 'Grasp', 'Lift', 'Relocate'), 'PetriDishDifficulty')
        >>> env = kf_lab.LabEnv(task, obs_mode="state")  # the env compiles the scene and binds the task
        >>> _ = env.reset(seed=0)
        >>> info = task.info()
        >>> int(info["stage"]), info["stage_name"], bool(info["is_success"]), sorted(task.failures)
        (0, 'Reach', False, ['base_collision', 'insufficient_lift', 'missed_grasp', 'premature_release'])
        >>> kf_lab.make_task("petri_dish_delidding", Difficulty())
        Traceback (most recent call last):
        ...
        TypeError: petri_dish_delidding expects a PetriDishDifficulty, got Difficulty
    """

    name: ClassVar[str]
    tool: ClassVar[str]
    stages: ClassVar[tuple[str, ...]]
    core_stages: ClassVar[tuple[str, ...]]
    failure_modes: ClassVar[tuple[str, ...]]
    max_episode_steps: ClassVar[int]
    home: ClassVar[tuple[float, float, float]] = (0.0, -0.05, 0.2)
    instruction: ClassVar[str]
    difficulty_class: ClassVar[type[Difficulty]] = Difficulty
    default_difficulty: ClassVar[Difficulty | None] = None  # a variant's own setting; None: difficulty_class()
    demos: ClassVar[int] = 20  # non-expert demos the pipeline and the benchmark collect by default (the paper's 20)

    def __init__(self, difficulty: Difficulty | None = None):
        if difficulty is None:
            difficulty = self.difficulty_class() if self.default_difficulty is None else self.default_difficulty
        if not isinstance(difficulty, self.difficulty_class):
            raise TypeError(f"{self.name} expects a {self.difficulty_class.__name__}, got {type(difficulty).__name__}")
        self.difficulty = difficulty
        self.stage = 0
        self.failures = {mode: False for mode in self.failure_modes}
        self.model: mujoco.MjModel | None = None

    # --- scene -----------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def objects_xml(self) -> str:
        """MJCF bodies of the task's objects, placed at nominal positions."""

    def equalities_xml(self) -> str:
        """MJCF equality constraints, typically inactive welds for grasps or seated tips."""
        return ""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, robot: SimRobot) -> None:
        """Called once the model is compiled: look up ids here (override, calling ``super().bind``)."""
        self.model, self.data, self.robot = model, data, robot

    @abc.abstractmethod
    def reset_objects(self, rng: np.random.Generator) -> None:
        """Randomises the objects (after ``mj_resetData``) and resets task variables."""

    # --- dynamics ---------------------------------------------------------------------------------------------
    def before_physics(self) -> None:
        """Called after the robot took the action and before the physics steps (e.g. to grasp on closing)."""

    def after_physics(self) -> None:
        """Called after the physics stepped (e.g. to move liquid, detect failures)."""

    # --- ground truth -----------------------------------------------------------------------------------------
    @abc.abstractmethod
    def stage_done(self, index: int) -> bool:
        """Whether stage ``index`` is completed in the current state (evaluated only once earlier ones are)."""

    @abc.abstractmethod
    def is_success(self) -> bool:
        """The strict success predicate on the current state."""

    @abc.abstractmethod
    def object_state(self) -> np.ndarray:
        """Privileged object poses and task variables (float32), for the state-only mode and the expert."""

    @abc.abstractmethod
    def expert_plan(self) -> Plan:
        """The scripted expert's next target, computed from the current state only, so it can take over anywhere."""

    # --- book-keeping (not overridden) ------------------------------------------------------------------------
    def start_episode(self, rng: np.random.Generator) -> None:
        self.stage = 0
        self.failures = {mode: False for mode in self.failure_modes}
        self.reset_objects(rng)

    def flag(self, mode: str) -> None:
        """Latches a failure-mode flag for the rest of the episode."""
        if mode not in self.failures:
            raise KeyError(f"{self.name} has no failure mode {mode!r}")
        self.failures[mode] = True

    def update_progress(self) -> None:
        while self.stage < len(self.stages) and self.stage_done(self.stage):
            self.stage += 1

    def info(self) -> dict:
        """The ground truth of the current step, as the env puts it in ``info``.

        Numbers are numpy scalars so that TorchRL's ``default_info_dict_reader`` can copy them into a tensordict.
        """
        info = {
            "stage": np.int64(self.stage),
            "stage_name": self.stage_name(self.stage),
            "is_success": np.bool_(self.is_success()),
        }
        info.update({f"failure_{mode}": np.bool_(flagged) for mode, flagged in self.failures.items()})
        return info

    @classmethod
    def stage_name(cls, stage: int) -> str:
        """The name of stage index ``stage``; ``"done"`` once every stage is (index ``len(stages)``).

        A classmethod: a robot env holds the task's class, not an instance, and names its stages the same way.
        """
        if not 0 <= stage <= len(cls.stages):
            raise IndexError(f"{cls.__name__} has stages 0..{len(cls.stages)} (the last is done), not {stage}")
        return cls.stages[stage] if stage < len(cls.stages) else "done"

    @classmethod
    def random_offset(cls, rng: np.random.Generator, size: float) -> np.ndarray:
        """A uniform (x, y, 0) offset in a square of side ``size`` centred on zero."""
        return np.array([*rng.uniform(-size / 2, size / 2, size=2), 0.0])
