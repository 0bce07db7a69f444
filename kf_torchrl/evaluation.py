"""Evaluation of a policy: deterministic rollouts on held-out seeds, with where each failed episode stopped."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from kf_torchrl.record import save_video


def evaluate(
    env: EnvBase, actor, episodes: int, seed: int, max_steps: int, weights=None, video: Path | None = None
) -> dict:
    """Deterministic-mode rollouts from seeds ``seed, seed + 1, ...``, no interventions.

    The env writes ``("next", "is_success")`` and ``("next", "stage")`` (the lab env's and the robot env's info).
    ``weights`` (e.g. the EMA actor's, a ``TensorDict`` of parameters) are swapped into the actor for the
    evaluation only; ``video``: where to save the first episode (front view above the wrist view, GIF).

    Returns the success rate, the mean episode length and ``failed_episodes``: for each failed episode the stage it
    stopped in (named by the task's ``stage_name`` where the base env holds a task, else its index) and the
    failure modes the task latched (none where it keeps no such ground truth, as on a robot).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> from torchrl.envs import EnvBase
        >>> class Counter(EnvBase):  # succeeds at its third step
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.observation_spec = Composite(count=Unbounded(()), stage=Unbounded((), dtype=torch.int64),
        ...                                           is_success=Unbounded((), dtype=torch.bool))
        ...         self.action_spec = Bounded(-1, 1, (1,))
        ...     def _reset(self, td):
        ...         return TensorDict(count=torch.zeros(()), stage=torch.zeros((), dtype=torch.int64),
        ...                           is_success=torch.zeros((), dtype=torch.bool))
        ...     def _step(self, td):
        ...         count = td["count"] + 1
        ...         return TensorDict(count=count, stage=count.long(), is_success=count >= 3, done=count >= 3,
        ...                           terminated=count >= 3, reward=torch.zeros(1))
        ...     def _set_seed(self, seed):
        ...         pass
        >>> result = evaluate(Counter(), None, episodes=2, seed=0, max_steps=5)
        >>> result["success_rate"], result["episode_length"], result["failed_episodes"]
        (1.0, 3.0, [])
        >>> evaluate(Counter(), None, episodes=1, seed=0, max_steps=2)["failed_episodes"]
        [{'stage': '2', 'failure_modes': []}]
    """
    successes, lengths, failed = [], [], []
    # The simulated task, with its latched failures; on a robot the task's class: stage names, no failures.
    base = getattr(env, "base_env", env)
    task = getattr(getattr(base, "unwrapped", base), "task", None)
    swap = weights.to_module(actor) if weights is not None else contextlib.nullcontext()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad(), swap:
        for episode in range(episodes):
            env.set_seed(seed + episode)
            data = env.rollout(max_steps, actor, break_when_any_done=True)
            successes.append(bool(data["next", "is_success"].any()))
            lengths.append(data.batch_size[0])
            if not successes[-1]:
                stage = int(data["next", "stage"][-1])
                failed.append(
                    {
                        "stage": task.stage_name(stage) if task is not None else str(stage),
                        "failure_modes": sorted(
                            mode for mode, flagged in getattr(task, "failures", {}).items() if flagged
                        ),
                    }
                )
            if video is not None and episode == 0:
                views = [torch.cat([data[key], data["next", key][-1:]]).numpy() for key in ("image", "wrist_image")]
                save_video(list(zip(*views)), video)
    return {
        "success_rate": float(np.mean(successes)),
        "episode_length": float(np.mean(lengths)),
        "failed_episodes": failed,
    }
