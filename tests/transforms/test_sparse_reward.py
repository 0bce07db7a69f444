import kf_lab

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.utils import check_env_specs

from kf_torchrl.transforms import SparseSuccessReward


def test_in_a_lab_env_with_the_success_flag_read_from_info():
    env = GymEnv(kf_lab.ENV_IDS["tip_attachment"], obs_mode="state")
    env.set_info_dict_reader(
        default_info_dict_reader(["is_success"], spec={"is_success": Categorical(2, shape=(), dtype=torch.bool)})
    )
    env = TransformedEnv(env, SparseSuccessReward())
    check_env_specs(env, seed=0)
    rollout = env.rollout(4)
    torch.testing.assert_close(rollout["next", "reward"], torch.full((4, 1), -0.05))


def test_relabels_stored_transitions_and_rejects_missing_success():
    transitions = TensorDict(
        {"next": {"is_success": torch.tensor([False, True, False]), "reward": torch.zeros(3)}}, [3]
    )
    SparseSuccessReward(step_penalty=-1.0, success_bonus=5.0)(transitions)
    assert transitions["next", "reward"].tolist() == [-1.0, 4.0, -1.0]
    with pytest.raises(KeyError, match="is_success"):
        SparseSuccessReward()._step(TensorDict(), TensorDict({"reward": torch.zeros(1)}))
    with pytest.raises(ValueError, match="finite"):
        SparseSuccessReward(step_penalty=float("nan"))
