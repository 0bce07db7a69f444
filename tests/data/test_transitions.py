"""Demo episodes as transitions, and their rewards relabelled by the online reward transform."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.data import episode_transitions, make_episode, relabel_rewards
from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward

H, DIM = 3, 5


def keyframe_episode():
    """Latents that wait one step, reach each of H orthogonal targets in turn, then stay at the goal."""
    targets = torch.eye(DIM)[:H]
    frames = [torch.full((DIM,), -1.0)] * 2 + [targets[h] for h in range(H)] + [targets[-1]] * 2
    observations = [{"z": f.numpy(), "proprio": np.full(7, t, np.float32)} for t, f in enumerate(frames)]
    steps = len(frames) - 1
    return make_episode(observations, np.zeros((steps, 7)), np.zeros(steps), terminated=True), targets


def test_transitions_pair_each_observation_with_the_next_and_the_episode_flags():
    episode, _ = keyframe_episode()
    steps = episode_transitions(episode, ["z", "proprio"])
    assert steps.batch_size == (episode.batch_size[0] - 1,)
    torch.testing.assert_close(steps["next", "proprio"], episode["proprio"][1:])
    torch.testing.assert_close(steps["proprio"], episode["proprio"][:-1])
    assert steps["next", "done"].squeeze(-1).tolist() == [False] * (len(steps) - 1) + [True]
    assert steps["next", "terminated"][-1].item() and not steps["next", "truncated"].any()
    assert steps["intervened"].all()
    truncated = episode.clone()
    truncated["is_terminal"] = torch.zeros_like(truncated["is_terminal"])
    last = episode_transitions(truncated, ["z"])["next"][-1]
    assert last["done"].item() and last["truncated"].item() and not last["terminated"].item()


def test_relabelled_demo_earns_the_budget_minus_penalties_when_it_hits_every_target():
    episode, targets = keyframe_episode()
    reward = KeyframeProgressReward(
        FixedTargets(TensorDict({"z": targets}, [])), horizon=H, latent_keys=("z",), view_weights=(1.0,), threshold=0.99
    )
    relabelled = relabel_rewards(episode_transitions(episode, ["z"]), reward, ["z"])
    steps = relabelled.batch_size[0]
    assert relabelled["next", "keyframe_stage"].squeeze(-1).tolist() == [0, 1, 2, 3, 3, 3][:steps]
    assert relabelled["next", "reward"].sum().item() == pytest.approx(10.0 - 0.05 * steps, abs=1e-5)
    assert relabelled["next", "keyframe_success"][-1].item()
    # each row also carries the episode state at t, as a collector's rows do: the learner may observe the stage
    stages = relabelled["keyframe_stage"].squeeze(-1).tolist()
    assert stages == [0, *relabelled["next", "keyframe_stage"].squeeze(-1).tolist()[:-1]]
    assert relabelled["next", "keyframe_similarities"].shape == (steps, H)


def test_missing_keys_and_empty_episodes_are_errors():
    episode, _ = keyframe_episode()
    with pytest.raises(KeyError, match="wrist"):
        episode_transitions(episode, ["wrist"])
    with pytest.raises(ValueError, match="two rows"):
        episode_transitions(episode[:1], ["z"])
