"""Evaluation: deterministic rollouts on held-out seeds, failed episodes named by stage, weights swapped in."""

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from kf_torchrl.evaluation import evaluate


class Task:
    stages = ("Reach", "Push")
    failures = {"dropped": True, "collided": False}

    def stage_name(self, stage):
        return (*self.stages, "done")[stage]


class Walk(EnvBase):
    """A 1-d walk from 0 that succeeds at position 2 (stage: the position reached, clipped to 2)."""

    def __init__(self):
        super().__init__()
        self.task = Task()
        self.observation_spec = Composite(
            position=Unbounded((1,)), stage=Unbounded((), dtype=torch.int64), is_success=Unbounded((), dtype=torch.bool)
        )
        self.action_spec = Bounded(-1, 1, (1,))
        self.seeds = []

    def _reset(self, td):
        return TensorDict(
            position=torch.zeros(1),
            stage=torch.zeros((), dtype=torch.int64),
            is_success=torch.zeros((), dtype=torch.bool),
        )

    def _step(self, td):
        position = td["position"] + td["action"]
        success = position[0] >= 2
        return TensorDict(
            position=position,
            stage=position[0].clamp(0, 2).long(),
            is_success=success,
            done=success.reshape(1),
            terminated=success.reshape(1),
            reward=torch.zeros(1),
        )

    def _set_seed(self, seed):
        self.seeds.append(seed)


def test_success_length_failed_stages_and_seeds():
    env, step = Walk(), torch.nn.Linear(1, 1)
    with torch.no_grad():
        step.weight.zero_()
        step.bias.fill_(1.0)
    actor = TensorDictModule(step, ["position"], ["action"])
    result = evaluate(env, actor, episodes=3, seed=100, max_steps=5)
    assert result == {"success_rate": 1.0, "episode_length": 2.0, "failed_episodes": []}
    assert env.seeds == [100, 101, 102]
    # weights swapped in for the evaluation only: a slower walk fails in the task's "Push" stage
    slow = TensorDict({"module": {"weight": torch.zeros(1, 1), "bias": torch.full((1,), 0.4)}}, [])
    result = evaluate(env, actor, episodes=1, seed=0, max_steps=3, weights=slow)
    assert result["success_rate"] == 0.0 and result["episode_length"] == 3.0
    assert result["failed_episodes"] == [{"stage": "Push", "failure_modes": ["dropped"]}]
    assert step.bias.item() == 1.0
