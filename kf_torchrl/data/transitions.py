"""Demo episodes (RLDS-style rows) as TorchRL transitions, with rewards from the same transform as online."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform


def episode_transitions(
    episode: TensorDictBase, observation_keys: Sequence[NestedKey], intervened: bool = True
) -> TensorDict:
    """The ``T`` transitions of a ``T + 1``-row demo episode, in TorchRL's layout.

    Row ``t`` holds the observation, ``action`` and (under ``"next"``) the next observation, ``reward``, ``done``
    and ``terminated`` (from the episode's ``is_last`` / ``is_terminal`` flags). ``intervened`` marks the rows as
    human actions, like interventions collected online, so demo and online rows share one set of keys.

    Examples:
        >>> import numpy as np
        >>> from kf_torchrl.data import make_episode
        >>> episode = make_episode([{"proprio": np.full(7, t, np.float32)} for t in range(4)], np.ones((3, 7)),
        ...                        np.zeros(3), terminated=True)
        >>> steps = episode_transitions(episode, ["proprio"])
        >>> steps.batch_size, steps["next", "proprio"][:, 0].tolist(), steps["next", "terminated"].squeeze(-1).tolist()
        (torch.Size([3]), [1.0, 2.0, 3.0], [False, False, True])
    """
    missing = [
        key
        for key in (*observation_keys, "action", "reward", "is_last", "is_terminal")
        if key not in episode.keys(True)
    ]
    if missing:
        raise KeyError(f"the demo episode has no {missing}; it has {sorted(map(str, episode.keys(True, True)))}")
    steps = episode.batch_size[0] - 1
    if steps < 1:
        raise ValueError("an episode needs at least two rows (one transition)")
    now, later = episode[:-1], episode[1:]
    terminated = later["is_terminal"].bool().reshape(steps, 1)
    next_td = later.select(*observation_keys).to_tensordict()
    next_td.update(
        {
            "reward": now["reward"].float().reshape(steps, 1),
            "terminated": terminated,
            "done": later["is_last"].bool().reshape(steps, 1) | terminated,
            "truncated": later["is_last"].bool().reshape(steps, 1) & ~terminated,
        }
    )
    transitions = now.select(*observation_keys, "action").to_tensordict()
    transitions.update({"next": next_td, "intervened": torch.full((steps, 1), intervened)})
    return transitions


def relabel_rewards(transitions: TensorDictBase, reward: Transform, reset_keys: Sequence[NestedKey]) -> TensorDict:
    """Replays one episode's transitions through an env reward transform, step by step, and returns them with its
    rewards (and any episode state it writes) under ``"next"``, and that state at t on each row, as a collector
    gives it.

    This is how demos get exactly the reward an online episode through the same transform would earn: the
    transform is reset on the first observation (``reset_keys`` of row 0; e.g. the generator samples the
    keyframe targets there) and then stepped on every transition.

    Examples:
        >>> import numpy as np
        >>> from kf_torchrl.data import make_episode
        >>> from kf_torchrl.transforms import SparseSuccessReward
        >>> episode = make_episode([{"proprio": np.zeros(7, np.float32)}] * 3, np.ones((2, 7)), np.zeros(2),
        ...                        terminated=True)
        >>> steps = episode_transitions(episode, ["proprio"])
        >>> steps["next", "is_success"] = steps["next", "terminated"].clone()
        >>> relabel_rewards(steps, SparseSuccessReward(), ["proprio"])["next", "reward"].squeeze(-1).tolist()
        [-0.05000000074505806, 9.949999809265137]
    """
    state = reward._reset(TensorDict(), transitions[0].select(*reset_keys).to_tensordict())
    # The transform's episode state (e.g. keyframe_stage): each row carries it at t too, as a collector's rows do,
    # so a learner that observes it (or relabels under another state) finds it in the demo rows.
    state_keys = list(state.exclude(*reset_keys).keys())
    rows = []
    for t in range(transitions.batch_size[0]):
        row = transitions[t].to_tensordict()
        current = state.update(row.exclude("next"))
        row.update(current.select(*state_keys).clone())
        next_td = reward._step(current, row["next"].clone())
        row["next"] = next_td
        rows.append(row)
        state = next_td.exclude("reward", "done", "terminated", "truncated").clone()
    return torch.stack(rows)


def monte_carlo_returns(transitions: TensorDictBase, gamma: float, out_key: NestedKey = "mc_return") -> TensorDict:
    """Writes each row's discounted return-to-go ``sum_k gamma^k r_{t+k}`` over the rest of its episode.

    Episodes end where ``("next", "done")`` is set; a return does not run past an episode's end. A final episode
    that is cut off (no ``done`` on its last row) is treated as if it ended there, which under-estimates its
    returns. Cal-QL lower-bounds the critic's values of policy actions by these returns
    (``ConRFTLoss(calql_weight=...)``).

    Examples:
        >>> import torch
        >>> rows = TensorDict({"next": {"reward": torch.tensor([[1.0], [1.0], [2.0], [4.0]]),
        ...                             "done": torch.tensor([[False], [True], [False], [True]])}}, [4])
        >>> monte_carlo_returns(rows, gamma=0.5)["mc_return"].squeeze(-1).tolist()
        [1.5, 1.0, 4.0, 4.0]
    """
    if not 0 <= gamma <= 1:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    reward = transitions["next", "reward"].reshape(-1)
    done = transitions["next", "done"].reshape(-1)
    returns, running = torch.empty_like(reward), torch.zeros(())
    for t in range(reward.numel() - 1, -1, -1):  # backwards: one pass, O(T)
        running = reward[t] + gamma * running * (~done[t])
        returns[t] = running
    transitions.set(out_key, returns.reshape(*transitions.batch_size, 1))
    return transitions
