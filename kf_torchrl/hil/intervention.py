"""Human-in-the-loop intervention: the policy wrapper that lets an intervener override actions, and a scripted one."""

from __future__ import annotations

import abc
import math
import random
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from .._validation import finite_float, positive_int


def _check_unbatched(tensordict: TensorDictBase, name: str) -> None:
    if tensordict.batch_dims:
        raise ValueError(
            f"{name} steers one env: it needs a tensordict of batch size [], got "
            f"{list(tensordict.batch_size)} (use one intervener per env)"
        )


class Intervener(abc.ABC):
    """Decides, step by step, whether a human (or a scripted stand-in) overrides the policy.

    An intervener sees the tensordict of one env (batch size ``[]``) after the policy has written its proposed
    action under the action key, and returns the action to execute instead, or ``None`` to let the policy act.
    :class:`InterventionPolicy` calls :meth:`reset` at the start of every episode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class KeepClosed(Intervener):  # never lets the policy open the gripper
        ...     def __call__(self, tensordict):
        ...         action = tensordict["action"]
        ...         return torch.cat([action[:6], torch.ones(1)]) if action[6] < 0 else None
        ...     def reset(self):
        ...         pass
        >>> KeepClosed()(TensorDict(action=torch.ones(7))) is None
        True
        >>> KeepClosed()(TensorDict(action=-torch.ones(7))).tolist()
        [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 1.0]
    """

    @abc.abstractmethod
    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """Returns the action to execute instead of the policy's, or ``None``."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Clears the per-episode state; called at the start of every episode."""


class InterventionPolicy(TensorDictModuleBase):
    """Runs a policy, then lets an intervener replace its action; what it writes is what the env executes.

    A TorchRL collector or ``env.rollout`` therefore stores the executed action together with a boolean flag
    ``intervened_key`` of shape ``[*batch, 1]``, which HIL-SERL style learners use to route human transitions.
    The intervener is reset when ``is_init_key`` (written by TorchRL's ``InitTracker``) is true, before it is
    consulted; without an ``InitTracker`` call ``intervener.reset()`` yourself at each episode start. Other
    policy outputs (a log-probability, say) still describe the policy's proposal, not the executed action.

    Args:
        policy: a TensorDict module that writes ``action_key``.
        intervener: decides when and how to override the policy.
        action_key: the action entry, read as the proposal and overwritten with the executed action.
        intervened_key: where the flag is written.
        is_init_key: the episode-start flag.
        low: lower action bound the intervener's action is clipped to (``None``: unbounded).
        high: upper action bound (``None``: unbounded).

    Raises:
        ValueError: at call time, if the intervener returns an action of a shape other than the policy's or with
            NaN or inf entries.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda obs: torch.zeros(7), in_keys=["observation"], out_keys=["action"])
        >>> class Always(Intervener):
        ...     def __call__(self, tensordict):
        ...         return torch.full((7,), 2.0)
        ...     def reset(self):
        ...         pass
        >>> hil = InterventionPolicy(policy, Always(), low=-torch.ones(7), high=torch.ones(7))
        >>> td = hil(TensorDict(observation=torch.zeros(3)))
        >>> td["action"][0].item(), td["intervened"]
        (1.0, tensor([True]))
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        intervener: Intervener,
        action_key: NestedKey = "action",
        intervened_key: NestedKey = "intervened",
        is_init_key: NestedKey = "is_init",
        low: torch.Tensor | None = None,
        high: torch.Tensor | None = None,
    ):
        if not TensorDictModuleBase.is_tdmodule_compatible(policy):
            raise TypeError(f"policy must be a TensorDict module with in_keys and out_keys, got {type(policy)}")
        if not isinstance(intervener, Intervener):
            raise TypeError(f"intervener must be an Intervener, got {type(intervener)}")
        if action_key not in policy.out_keys:
            raise ValueError(f"policy writes {policy.out_keys}, not the action key {action_key!r}")
        low, high = (None if b is None else torch.as_tensor(b, dtype=torch.float32) for b in (low, high))
        if any(b is not None and b.isnan().any() for b in (low, high)):
            raise ValueError("action bounds must not contain NaN")
        if low is not None and high is not None and (low > high).any():
            raise ValueError(f"action bound low {low.tolist()} must not exceed high {high.tolist()}")
        super().__init__()
        self.policy, self.intervener = policy, intervener
        self.action_key, self.intervened_key, self.is_init_key = action_key, intervened_key, is_init_key
        # buffers, so that .to(device) moves the bounds with the module
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys) + [intervened_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None and is_init.any():
            self.intervener.reset()
        proposed = tensordict.get(self.action_key)
        action = self.intervener(tensordict)
        if action is not None:
            action = torch.as_tensor(action, dtype=proposed.dtype, device=proposed.device)
            if action.shape != proposed.shape:
                raise ValueError(
                    f"{type(self.intervener).__name__} returned an action of shape {list(action.shape)}, "
                    f"the policy's has shape {list(proposed.shape)}"
                )
            if not torch.isfinite(action).all():
                raise ValueError(f"{type(self.intervener).__name__} returned NaN or inf: {action.tolist()}")
            if self.low is not None or self.high is not None:
                action = action.clamp(*(None if b is None else b.to(action) for b in (self.low, self.high)))
            tensordict.set(self.action_key, action)
        flag = torch.full((*tensordict.batch_size, 1), action is not None, dtype=torch.bool, device=proposed.device)
        tensordict.set(self.intervened_key, flag)
        return tensordict


@dataclass(frozen=True)
class InterventionConfig:
    """When :class:`ScriptedIntervener` takes over, and for how long.

    Args:
        stall_steps: policy steps without progress after which the expert takes over (the default, 30, is about
            twice the scripted expert's mean stage duration: with 15 a policy working at the expert's pace was taken
            over in ordinary long stages, and the intervention rate could not fall). With the expert's steps per
            stage given to the intervener, a stage's limit is the larger of this and ``stall_factor`` times them.
        stall_factor: a stage's stall limit in multiples of the expert's own steps in it (with ``stage_steps``).
            Without it the lab expert itself, 33 steps carrying the petri dish's lid aside, would be taken over at 30:
            a 24k-step run at 0.98 success had 336 stall takeovers in 321 episodes, 57 with the factor 1.5.
        takeover_steps: the longest a takeover lasts (it ends earlier when progress increases).
        max_takeovers: takeovers allowed per episode.
        intervention_probability: chance that a triggered rule actually starts a takeover.
        tool_tolerance: largest allowed ``|policy tool - expert tool|`` (``None`` disables the rule).
        tool_patience: consecutive policy steps of tool disagreement before the rule fires. 1 fires at the first
            step: a gripper closing one step later than the expert's was taken over, half of all takeovers in a
            petri-dish run; a person reacts after about 0.2-0.3 s, 2-3 steps at 10 Hz. With 3, tool takeovers fell
            from 82 in 6000 online steps to 30 in 24000, at the same success.
        workspace_low: lower corner of the safe tool-centre box (``None`` with ``workspace_high`` disables it).
        workspace_high: upper corner of that box.

    Examples:
        >>> InterventionConfig(workspace_low=[-0.2, -0.2, 0.0], workspace_high=[0.2, 0.2, 0.3]).workspace_high
        (0.2, 0.2, 0.3)
        >>> InterventionConfig(intervention_probability=1.5)
        Traceback (most recent call last):
        ...
        ValueError: intervention_probability must be in [0, 1], got 1.5
    """

    stall_steps: int = 30
    stall_factor: float = 1.5
    takeover_steps: int = 10
    max_takeovers: int = 5
    intervention_probability: float = 1.0
    tool_tolerance: float | None = 1.0
    tool_patience: int = 3
    workspace_low: tuple[float, ...] | None = None
    workspace_high: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("stall_steps", "takeover_steps", "max_takeovers", "tool_patience"):
            positive_int(name, getattr(self, name))
        if not 0.0 <= self.intervention_probability <= 1.0:
            raise ValueError(f"intervention_probability must be in [0, 1], got {self.intervention_probability}")
        finite_float("stall_factor", self.stall_factor, minimum=0, inclusive=False)
        if self.tool_tolerance is not None:
            finite_float("tool_tolerance (or None)", self.tool_tolerance, minimum=0, inclusive=False)
        low, high = self.workspace_low, self.workspace_high
        if (low is None) != (high is None):
            raise ValueError("give both workspace_low and workspace_high, or neither")
        if low is not None:
            if len(low) != len(high) or not all(lo < hi for lo, hi in zip(low, high)):
                raise ValueError(f"workspace_low {low} must be below workspace_high {high} on every axis")
            # tuples, so that the frozen config stays hashable when given lists
            object.__setattr__(self, "workspace_low", tuple(map(float, low)))
            object.__setattr__(self, "workspace_high", tuple(map(float, high)))


@dataclass
class InterventionBudget:
    """A fixed human budget over a run, which :class:`ScriptedIntervener` keeps to: at most ``total_steps`` env
    steps driven by the human, none from online step ``until_step`` on.

    No takeover starts once the budget is spent or past ``until_step``, and one in progress is cut at the step the
    budget runs out, so ``spent <= total_steps`` holds at every step and every human step falls before
    ``until_step``. The budget belongs to the run, not to an episode: ``steps`` (online env steps so far) and
    ``spent`` (the human's among them) advance by one per consulted step (:meth:`advance`). Where the run knows
    better, :meth:`restore` sets them from what it persisted: a run resumed from a checkpoint, or a collector that
    ran the policy outside the run's steps (TorchRL's collectors call it once on a fake tensordict to learn its
    outputs).

    Args:
        total_steps: the most env steps the human may drive over the run (0: none).
        until_step: the online step (counted from 0) from which no takeover starts or continues (``None``: none
            before ``total_steps`` run out).
        steps: online steps taken before (a resumed run's).
        spent: human steps among them.

    Raises:
        ValueError: a count that is not an int >= 0, or more human steps spent than steps taken.

    Examples:
        >>> budget = InterventionBudget(total_steps=2, until_step=4)
        >>> allowed = []
        >>> for _ in range(5):  # a human who would take over at every step
        ...     allowed.append(budget.allows())
        ...     budget.advance(human=allowed[-1])
        >>> allowed, budget.spent, budget.remaining
        ([True, True, False, False, False], 2, 0)
        >>> budget = InterventionBudget.share(frames=24_000, fraction=0.1, until=0.5)  # 10%, none in the 2nd half
        >>> budget.total_steps, budget.until_step, budget.remaining
        (2400, 12000, 2400)
    """

    total_steps: int
    until_step: int | None = None
    steps: int = 0
    spent: int = 0

    def __post_init__(self):
        for name in ("total_steps", "steps", "spent"):
            positive_int(f"InterventionBudget.{name}", getattr(self, name), minimum=0)
        if self.until_step is not None:
            positive_int("InterventionBudget.until_step", self.until_step, minimum=0)
        if self.spent > self.steps:
            raise ValueError(f"InterventionBudget: {self.spent} human steps spent in {self.steps} steps")

    @classmethod
    def share(cls, frames: int, fraction: float, until: float = 1.0) -> InterventionBudget:
        """The budget of a run of ``frames`` online steps: ``fraction`` of them for the human, none from the share
        ``until`` of the run on (both rounded down: the budget is never more than the shares)."""
        if not (0.0 <= fraction <= 1.0 and 0.0 <= until <= 1.0):
            raise ValueError(f"fraction and until must be shares in [0, 1], got {fraction} and {until}")
        # rounded to 1e-6 first, so that 0.29 * 100 = 28.999999999999996 gives 29
        return cls(math.floor(round(fraction * frames, 6)), math.floor(round(until * frames, 6)))

    @property
    def remaining(self) -> int:
        """Human steps that may still be spent."""
        left = self.total_steps - self.spent
        return max(0, left if self.until_step is None else min(left, self.until_step - self.steps))

    def allows(self) -> bool:
        """Whether the human may drive the next step."""
        return self.remaining > 0

    def advance(self, human: bool) -> None:
        """Counts one online step, driven by the human or not."""
        if human and not self.allows():
            raise RuntimeError(f"{self} has no human step left")
        self.steps += 1
        self.spent += bool(human)

    def restore(self, steps: int, spent: int) -> None:
        """Sets where the run stands from what it persisted: ``steps`` online steps, ``spent`` of them human."""
        positive_int("steps", steps, minimum=0)
        positive_int("spent", spent, minimum=0)
        if spent > steps:
            raise ValueError(f"InterventionBudget: {spent} human steps spent in {steps} steps")
        self.steps, self.spent = int(steps), int(spent)


class ScriptedIntervener(Intervener):
    """A simulated human: a reactive scripted expert that takes over when one of three rules fires.

    Rules, checked in this order while no takeover runs (the first that fires names the takeover in
    :attr:`reasons`):

    - ``"unsafe"``: the tool centre, ``position_key[position_slice]``, is outside the box
      ``config.workspace_low`` .. ``config.workspace_high`` (no box: rule off).
    - ``"tool"``: the policy is heading for a failure mode with its tool, ``|policy[tool_index] -
      expert[tool_index]| > config.tool_tolerance`` (with the default 1.0 on a ``[-1, 1]`` command this needs
      opposite signs: opening the gripper while the expert holds the object, say), on ``config.tool_patience``
      consecutive policy steps. ``None`` turns it off.
    - ``"stall"``: the progress scalar ``progress_key`` (int or float, shape ``[]`` or ``[1]``; the lab tasks'
      ``stage``) has not risen above its best value this episode over the last ``config.stall_steps`` policy
      steps, or, given ``stage_steps`` (the expert's most steps in each stage, e.g. ``kf_lab.expert_stage_steps``),
      over ``max(config.stall_steps, ceil(config.stall_factor * stage_steps[stage]))`` steps of the stage being
      worked on (the best progress so far, an int index). The count restarts on progress, after a takeover and
      after a declined trigger.

    A fired rule starts a takeover with probability ``config.intervention_probability`` (a seeded RNG), at most
    ``config.max_takeovers`` times per episode. A takeover returns the expert's action for
    ``config.takeover_steps`` steps, or until progress increases. The expert must be reactive (decide from the
    current state only), since it may take over at any step, as the kf_lab scripted experts do.

    With a ``budget`` (:class:`InterventionBudget`, the run's) the same rules act within it: no takeover starts
    once it is spent or past its last step, one in progress is cut the step it runs out, and the rules are not
    consulted after that (nor the expert). Each call counts one online step against it.

    The tensordict must have batch size ``[]``. Counters for logging: :attr:`takeovers` and
    :attr:`intervened_steps` (this episode, cleared by :meth:`reset`) and :attr:`reasons` (a ``Counter`` of rule
    names over the intervener's lifetime).

    Args:
        expert: returns the expert's action (array-like) for the env's current state.
        config: the rules' parameters.
        seed: seed of the RNG behind ``intervention_probability``.
        progress_key: the progress scalar.
        position_key: the entry holding the tool-centre position.
        position_slice: where the position sits in ``position_key``.
        tool_index: the tool command's index in the action.
        action_key: the policy's proposed action.
        stage_steps: the expert's steps in each stage, scaling each stage's stall limit (``None``: the same
            ``config.stall_steps`` for every stage).
        budget: the human budget of the run the intervener keeps to (``None``: unlimited, the rules alone).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> intervener = ScriptedIntervener(lambda: [0.5] * 7, InterventionConfig(stall_steps=2), seed=0)
        >>> step = TensorDict(stage=torch.tensor(0), proprio=torch.zeros(7), action=torch.zeros(7))
        >>> [intervener(step) is None for _ in range(3)]
        [True, True, False]
        >>> intervener.reasons
        Counter({'stall': 1})
        >>> budgeted = ScriptedIntervener(
        ...     lambda: [0.5] * 7, InterventionConfig(stall_steps=2), seed=0, budget=InterventionBudget(total_steps=1)
        ... )
        >>> [budgeted(step) is None for _ in range(4)], budgeted.budget.spent  # the takeover is cut after 1 step
        ([True, True, False, True], 1)
    """

    def __init__(
        self,
        expert: Callable[[], object],
        config: InterventionConfig = InterventionConfig(),
        *,
        seed: int | None = None,
        progress_key: NestedKey = "stage",
        position_key: NestedKey = "proprio",
        position_slice: slice = slice(0, 3),
        tool_index: int = 6,
        action_key: NestedKey = "action",
        stage_steps: Sequence[int] | None = None,
        budget: InterventionBudget | None = None,
    ):
        if not callable(expert):
            raise TypeError(f"expert must be a callable returning an action, got {type(expert)}")
        if not isinstance(config, InterventionConfig):
            raise TypeError(f"config must be an InterventionConfig, got {type(config)}")
        if budget is not None and not isinstance(budget, InterventionBudget):
            raise TypeError(f"budget must be an InterventionBudget or None, got {type(budget)}")
        if stage_steps is not None:
            if not len(stage_steps):
                raise ValueError("stage_steps needs one entry per stage, got none")
            for n in stage_steps:
                positive_int("every entry of stage_steps", n)
        self.expert, self.config, self.budget = expert, config, budget
        self.stall_limits = (
            None
            if stage_steps is None
            else tuple(max(config.stall_steps, math.ceil(config.stall_factor * n)) for n in stage_steps)
        )
        self.progress_key, self.position_key, self.position_slice = progress_key, position_key, position_slice
        self.tool_index, self.action_key = tool_index, action_key
        self._box = (
            None
            if config.workspace_low is None
            else (torch.tensor(config.workspace_low), torch.tensor(config.workspace_high))
        )
        self._rng = random.Random(seed)
        self.reasons: Counter[str] = Counter()
        self.reset()

    def reset(self) -> None:
        self.takeovers = 0
        self.intervened_steps = 0
        self._best_progress: float | None = None
        self._since_progress = 0  # policy steps since progress, a takeover or a declined trigger
        self._tool_disagreements = 0  # consecutive policy steps of tool disagreement
        self._remaining = 0  # steps left in the running takeover

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        _check_unbatched(tensordict, "ScriptedIntervener")
        if self._observe_progress(tensordict):
            self._since_progress = self._remaining = 0  # the expert's job is done once the task moves on
        allowed = self.budget is None or self.budget.allows()
        if not allowed:
            self._remaining = 0  # the budget ran out: the takeover in progress ends here
        action = self._act(tensordict, allowed)
        if self.budget is not None:
            self.budget.advance(human=action is not None)
        return action

    def _act(self, tensordict: TensorDictBase, allowed: bool) -> torch.Tensor | None:
        """The rules and the running takeover (``allowed``: the budget lets a takeover start)."""
        proposed = tensordict.get(self.action_key)
        expert = None
        if allowed and not self._remaining and self.takeovers < self.config.max_takeovers:
            if self.config.tool_tolerance is not None:
                expert = self._expert_action(proposed)
            reason = self._fired_rule(tensordict, proposed, expert)
            if reason is not None:
                self._tool_disagreements = 0
                if self._rng.random() < self.config.intervention_probability:
                    self._remaining = self.config.takeover_steps
                    self.takeovers += 1
                    self.reasons[reason] += 1
                else:
                    self._since_progress = 0  # declined: the policy gets another stall_steps before the next look
        if not self._remaining:
            self._since_progress += 1
            return None
        self._remaining -= 1
        self.intervened_steps += 1
        self._since_progress = 0
        return expert if expert is not None else self._expert_action(proposed)

    def _observe_progress(self, tensordict: TensorDictBase) -> bool:
        """Reads the progress scalar; true if it beat this episode's best."""
        value = tensordict.get(self.progress_key, None)
        if value is None:
            raise KeyError(
                f"ScriptedIntervener needs the progress entry {self.progress_key!r} (for the lab tasks, "
                f"read 'stage' from info with a TorchRL info dict reader)"
            )
        if value.numel() != 1:
            raise ValueError(f"{self.progress_key!r} must be a scalar of shape [] or [1], got {list(value.shape)}")
        progress, best = float(value.reshape(())), self._best_progress
        if best is None or progress > best:
            self._best_progress = progress
        return best is not None and progress > best

    def _fired_rule(self, tensordict: TensorDictBase, proposed: torch.Tensor, expert: torch.Tensor | None):
        if self._box is not None:
            position = tensordict.get(self.position_key)[self.position_slice].to(torch.float32).cpu()
            low, high = self._box
            if position.shape != low.shape:
                raise ValueError(
                    f"{self.position_key!r}[{self.position_slice}] has shape {list(position.shape)}, "
                    f"the workspace box has {low.numel()} axes"
                )
            if ((position < low) | (position > high)).any():
                return "unsafe"
        if expert is not None:
            tool = abs(float(proposed[self.tool_index]) - float(expert[self.tool_index]))
            self._tool_disagreements = self._tool_disagreements + 1 if tool > self.config.tool_tolerance else 0
            if self._tool_disagreements >= self.config.tool_patience:
                return "tool"
        if self._since_progress >= self._stall_limit():
            return "stall"
        return None

    def _stall_limit(self) -> int:
        if self.stall_limits is None:
            return self.config.stall_steps
        stage = self._best_progress
        if stage != int(stage) or stage < 0:
            raise ValueError(f"with stage_steps the progress {self.progress_key!r} must be a stage index, got {stage}")
        return self.stall_limits[min(int(stage), len(self.stall_limits) - 1)]

    def _expert_action(self, proposed: torch.Tensor) -> torch.Tensor:
        action = torch.as_tensor(self.expert(), dtype=proposed.dtype, device=proposed.device)
        if action.shape != proposed.shape:
            raise ValueError(
                f"the expert returned an action of shape {list(action.shape)}, the policy's has shape "
                f"{list(proposed.shape)}"
            )
        return action
