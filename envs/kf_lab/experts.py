"""Scripted experts: a stand-in for the human demonstrator and the human intervener.

The task's ``expert_plan`` says where the TCP should go next and what the tool should do, from the current state
only, so the expert can take over from any state an intervener meets. This module turns a plan into an action and
adds the imperfections of a human operator: jitter, hesitations (pauses) and small detours.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np

from .conventions import ACTION_DIM
from .env import LabEnv

# The scripted demonstrator's version, recorded in every demo set it makes: bumped whenever a change to a task's
# expert_plan or to ScriptedExpert changes the actions it takes, so that the artefacts refuse demos of another
# version (recipes/artefacts.py). 2: the descent onto a tip within max(3 mm, the task's alignment tolerance).
EXPERT_VERSION = 2


@dataclass(frozen=True)
class ExpertConfig:
    """How imperfect the scripted demonstrator is.

    Args:
        noise: standard deviation of the Gaussian jitter added to the translation and rotation actions, as a
            fraction of the action range.
        pause_prob: per-step probability of starting a hesitation (the arm holds still, the tool keeps its
            command).
        pause_steps: (min, max) length of a hesitation in steps.
        detour_prob: per-step probability of starting a detour, in which the target is displaced.
        detour_size: largest displacement of a detour target per axis, in metres.
        detour_steps: (min, max) length of a detour in steps.
        gain: proportional gain from position error to action.

    Examples:
        >>> import kf_lab
        >>> config = ExpertConfig(noise=0.1, pause_prob=0.05)
        >>> config.pause_steps, config.detour_prob
        ((2, 5), 0.0)
        >>> env = kf_lab.LabEnv("petri_dish_delidding", obs_mode="state")
        >>> _ = env.reset(seed=0)
        >>> action = kf_lab.ScriptedExpert(env, config, seed=0).act()
        >>> action.shape, action.dtype, bool(abs(action).max() <= 1)
        ((7,), dtype('float32'), True)
        >>> ExpertConfig(pause_steps=(5, 2))
        Traceback (most recent call last):
        ...
        ValueError: ExpertConfig.pause_steps must be (min, max) with 1 <= min <= max, got (5, 2)
    """

    noise: float = 0.0
    pause_prob: float = 0.0
    pause_steps: tuple[int, int] = (2, 5)
    detour_prob: float = 0.0
    detour_size: float = 0.02
    detour_steps: tuple[int, int] = (2, 4)
    gain: float = 1.0

    def __post_init__(self):
        for name in ("noise", "pause_prob", "detour_prob", "detour_size", "gain"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                raise ValueError(f"ExpertConfig.{name} must be a number, got {value!r}")
        if not 0 <= self.noise <= 1:
            raise ValueError(f"ExpertConfig.noise must be in [0, 1], got {self.noise}")
        for name in ("pause_prob", "detour_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"ExpertConfig.{name} must be a probability, got {getattr(self, name)}")
        for name in ("pause_steps", "detour_steps"):
            steps = getattr(self, name)
            try:
                low, high = steps
            except (TypeError, ValueError):
                raise ValueError(
                    f"ExpertConfig.{name} must be (min, max) with 1 <= min <= max, got {steps!r}"
                ) from None
            if not (
                all(isinstance(n, numbers.Integral) and not isinstance(n, bool) for n in (low, high))
                and 1 <= low <= high
            ):
                raise ValueError(f"ExpertConfig.{name} must be (min, max) with 1 <= min <= max, got {(low, high)}")
        if not (math.isfinite(self.detour_size) and self.detour_size >= 0):
            raise ValueError(f"ExpertConfig.detour_size must be finite and >= 0, got {self.detour_size}")
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"ExpertConfig.gain must be finite and > 0, got {self.gain}")


EXPERT = ExpertConfig()
NON_EXPERT = ExpertConfig(noise=0.15, pause_prob=0.05, detour_prob=0.03)
EXPERT_LEVELS = {"expert": EXPERT, "non_expert": NON_EXPERT}
FAILURE_KINDS = ("tool", "up", "stall", "offset")


@dataclass(frozen=True)
class FailureMode:
    """How a scripted demonstrator is taken off course, to record failures of a known kind.

    ``tool``: once stage ``stage`` has lasted ``delay`` steps, the tool action is held at ``value`` (a release or a
    press too early); ``up``: from then on the arm moves straight up instead (a skipped step); ``stall``: from then
    on it holds still, the tool as it is (the episode runs out of time); ``offset``: from the first step it aims
    ``value`` metres beside every target along x (a misjudged position). The demonstrator it is given to applies it
    (the reward benchmark's, on the lab tasks and on Gymnasium-Robotics' Fetch).

    Examples:
        >>> FailureMode("early_drop", "tool", stage=2, delay=3, value=-1.0).delay
        3
        >>> FailureMode("wander", "sideways")
        Traceback (most recent call last):
        ...
        ValueError: unknown failure kind 'sideways'; expected one of ('tool', 'up', 'stall', 'offset')
    """

    name: str
    kind: str
    stage: int = 0
    delay: int = 0
    value: float = 0.0

    def __post_init__(self):
        if self.kind not in FAILURE_KINDS:
            raise ValueError(f"unknown failure kind {self.kind!r}; expected one of {FAILURE_KINDS}")


class ScriptedExpert:
    """Acts in a ``LabEnv`` from privileged state, with configurable human-like imperfections.

    Args:
        env: the environment (a ``LabEnv`` or a Gymnasium wrapper around one).
        config: an ``ExpertConfig`` or a level name, ``"expert"`` or ``"non_expert"`` (the default demonstrator).
        seed: seed of the imperfection noise.

    Attributes:
        target_offset: a displacement (metres, world frame) added to every plan target, zero by default: how an
            operator who misjudges where an object is, is scripted (the reward benchmark's misaligned rollouts).

    Examples:
        >>> import gymnasium as gym, kf_lab
        >>> env = gym.make("kf_lab/PetriDishDelidding-v0", obs_mode="state")
        >>> expert = kf_lab.ScriptedExpert(env, "expert", seed=0)
        >>> obs, info = env.reset(seed=0)
        >>> for _ in range(env.spec.max_episode_steps):
        ...     obs, reward, terminated, truncated, info = env.step(expert.act())
        ...     if terminated or truncated:
        ...         break
        >>> bool(info["is_success"])
        True
    """

    def __init__(self, env, config: ExpertConfig | str = "non_expert", seed: int | None = None):
        if isinstance(config, str):
            if config not in EXPERT_LEVELS:
                raise ValueError(f"unknown expert level {config!r}; expected one of {sorted(EXPERT_LEVELS)}")
            config = EXPERT_LEVELS[config]
        self.env = env.unwrapped
        self.config = config
        self.target_offset = np.zeros(3)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self._pause_left = 0
        self._detour_left = 0
        self._detour = np.zeros(3)

    def act(self) -> np.ndarray:
        """The next action, a float32 vector in [-1, 1]."""
        task, robot, cfg = self.env.task, self.env.robot, self.config
        plan = task.expert_plan()
        action = np.zeros(ACTION_DIM)
        action[6] = plan.tool

        if self._pause_left == 0 and self.rng.random() < cfg.pause_prob:
            self._pause_left = int(self.rng.integers(cfg.pause_steps[0], cfg.pause_steps[1] + 1))
        if self._pause_left > 0:
            self._pause_left -= 1
            # A hesitating human keeps the tool where it is rather than executing the plan's tool change.
            action[6] = self._hold_tool_action()
            return action.astype(np.float32)

        if self._detour_left == 0 and self.rng.random() < cfg.detour_prob:
            self._detour_left = int(self.rng.integers(cfg.detour_steps[0], cfg.detour_steps[1] + 1))
            self._detour = self.rng.uniform(-cfg.detour_size, cfg.detour_size, size=3)
            self._detour[2] = abs(self._detour[2])  # detours go up or sideways, never into the bench
        target = plan.target + self.target_offset
        if self._detour_left > 0:
            self._detour_left -= 1
            target = target + self._detour

        error = (target - robot.tcp_pos) / robot.scale.translation
        norm = np.linalg.norm(error * cfg.gain)
        limit = plan.speed
        action[:3] = error * cfg.gain * (min(1.0, limit / norm) if norm > 0 else 0.0)
        # Bring the commanded orientation back to tool-down. Feeding back the measured angle instead would
        # oscillate: the measurement lags the mocap target by the weld's response time.
        action[3:6] = -robot.target_rpy / robot.scale.rotation
        action[:6] += self.rng.normal(0.0, cfg.noise, size=6) * (cfg.noise > 0)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _hold_tool_action(self) -> float:
        robot = self.env.robot
        if robot.is_gripper:
            return 2.0 * robot.tool_command - 1.0
        return 0.0


@dataclass
class Episode:
    """What ``run_expert_episode`` returns.

    ``observations`` holds the ``length + 1`` observations (the final one included), ``actions``, ``rewards`` and
    ``stages`` (ground-truth stage after each reset or step) one per step and observation respectively, and
    ``frames`` the ``(front, wrist)`` camera frames when recorded.

    Args:
        success: the task's success predicate at the end of the episode.
        length: number of steps taken.
        info: the ``info`` dict of the last step (or of the reset if no step was taken).
        terminated: whether the episode ended by termination rather than truncation.
        observations: the ``length + 1`` observations.
        actions: the ``length`` actions.
        rewards: the ``length`` rewards.
        stages: the ``length + 1`` ground-truth stage indices.
        frames: the ``(front, wrist)`` frames of every observation, or empty when not recorded.

    Examples:
        >>> import kf_lab
        >>> env = kf_lab.LabEnv("petri_dish_delidding", obs_mode="state")
        >>> episode = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "expert"), seed=0)
        >>> episode.success, episode.terminated, episode.info["stage_name"], episode.stages[0], episode.stages[-1]
        (True, True, 'done', 0, 4)
        >>> len(episode.observations) == len(episode.stages) == episode.length + 1 == len(episode.actions) + 1
        True
        >>> episode.frames  # record=True keeps the camera frames
        []
    """

    success: bool
    length: int
    info: dict
    terminated: bool
    observations: list
    actions: list
    rewards: list
    stages: list
    frames: list = dataclasses.field(default_factory=list)


def run_expert_episode(env, expert: ScriptedExpert, seed: int, record: bool = False) -> Episode:
    """Runs one episode of ``expert`` in ``env`` from ``reset(seed=seed)``.

    Args:
        env: a ``LabEnv`` (possibly wrapped; a time limit wrapper ends the episode, otherwise the task's
            ``max_episode_steps`` does).
        expert: the expert, reseeded with ``seed``.
        seed: seed of the env's randomisation and of the expert's imperfections.
        record: keep ``(front, wrist)`` camera frames of every step (rendered whatever the observation mode).
    """
    base = env.unwrapped
    expert.reset(seed)
    obs, info = env.reset(seed=seed)
    observations, actions, rewards, stages = [obs], [], [], [int(info["stage"])]
    frames = [(base.render_camera("front"), base.render_camera("wrist"))] if record else []
    terminated = False
    for _ in range(base.task.max_episode_steps):
        action = expert.act()
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        stages.append(int(info["stage"]))
        if record:
            frames.append((base.render_camera("front"), base.render_camera("wrist")))
        if terminated or truncated:
            break
    return Episode(
        bool(info["is_success"]), len(actions), info, bool(terminated), observations, actions, rewards, stages, frames
    )


def expert_stage_steps(task: str, episodes: int = 5, config: ExpertConfig | str = "expert") -> tuple[int, ...]:
    """The most steps the scripted expert spends in each stage of ``task``, over ``episodes`` seeded episodes.

    A simulated human's patience is relative to these: in petri dish de-lidding the expert itself needs 33 steps
    to carry the lid aside, so a fixed 30-step stall limit takes over from a policy working at the expert's pace.
    Runs on state observations (no rendering), about 0.1 s per episode.

    Examples:
        >>> expert_stage_steps("tip_attachment", episodes=2)
        (18, 4, 7)
    """
    env = LabEnv(task, obs_mode="state")
    expert, most = ScriptedExpert(env, config), {}
    try:
        for seed in range(episodes):
            episode = run_expert_episode(env, expert, seed)
            if not episode.success:
                raise RuntimeError(f"the scripted expert failed {task} (seed {seed}): no stage durations to measure")
            for stage in set(episode.stages[:-1]):
                most[stage] = max(most.get(stage, 0), episode.stages[:-1].count(stage))
    finally:
        env.close()
    return tuple(most[stage] for stage in sorted(most))
