"""``SparseSuccessReward``: the paper's baseline reward, a step penalty and a bonus on success."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from .._validation import finite_float


class SparseSuccessReward(Transform):
    """``step_penalty`` every step plus ``success_bonus`` on a step where ``success_key`` is true.

    Success comes from the env (the lab tasks' ``is_success``, read from ``info``) or, on a robot, from a human's
    verdict written to the same key.

    Args:
        success_key: boolean entry of the next tensordict that marks success.
        step_penalty: reward added every step.
        success_bonus: reward added on success.
        reward_key: where the reward is written (it replaces the env's reward).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> sparse = SparseSuccessReward()
        >>> step = TensorDict({"is_success": torch.tensor([True]), "reward": torch.zeros(1)})
        >>> sparse._step(TensorDict(), step)["reward"].item()
        9.949999809265137
    """

    def __init__(
        self,
        success_key: NestedKey = "is_success",
        step_penalty: float = -0.05,
        success_bonus: float = 10.0,
        reward_key: NestedKey = "reward",
    ):
        super().__init__(in_keys=[success_key], out_keys=[reward_key])
        self.success_key, self.reward_key = success_key, reward_key
        self.step_penalty = finite_float("step_penalty", step_penalty)
        self.success_bonus = finite_float("success_bonus", success_bonus)

    def _reward(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.success_key not in next_tensordict.keys(include_nested=True):
            raise KeyError(
                f"SparseSuccessReward needs {self.success_key!r} in the step's tensordict (for the lab "
                f"tasks, read it from info with a TorchRL info dict reader)"
            )
        success = next_tensordict.get(self.success_key).to(torch.float32)
        reward = self.step_penalty + self.success_bonus * success
        shape = next_tensordict.get(self.reward_key).shape if self.reward_key in next_tensordict.keys() else None
        next_tensordict.set(self.reward_key, reward.reshape(shape) if shape is not None else reward)
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._reward(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels stored transitions (with a ``"next"`` entry)."""
        self._reward(tensordict.get("next"))
        return tensordict
