"""``HILSERLLoss``: TorchRL's ``SACLoss`` with HIL-SERL's critic target, the baseline learner of the paper."""

from __future__ import annotations

import contextlib

from tensordict import TensorDictBase
from torch import Tensor
from torchrl.objectives import SACLoss


class HILSERLLoss(SACLoss):
    """SAC as HIL-SERL runs it: the critic target has no entropy term (``backup_entropy=False`` in its code).

    TorchRL's ``SACLoss`` always backs up ``min Q'(s', a') - alpha log pi(a'|s')`` and has no switch for it, so this
    subclass computes the target with ``alpha = 0``; the actor and temperature losses are SACLoss's own. Everything
    else (critic ensemble of ``num_qvalue_nets`` with a min target, TD(0) estimator, ``set_keys``, soft updates
    with ``SoftUpdate``) is unchanged. HIL-SERL's target entropy is ``-action_dim / 2``.

    Args:
        *args, **kwargs: as for ``torchrl.objectives.SACLoss``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.modules import EnsembleCritic, LatentBackbone, make_gaussian_actor
        >>> def backbone():
        ...     return LatentBackbone(("z",), (8,), None, projection_dim=4)
        >>> loss = HILSERLLoss(make_gaussian_actor(backbone(), 2, hidden=(16,)),
        ...                    EnsembleCritic(backbone(), 2, num_critics=1, hidden=(16,)), num_qvalue_nets=2,
        ...                    target_entropy=-1.0)
        >>> batch = TensorDict({"z": torch.randn(6, 8), "action": torch.rand(6, 2) * 2 - 1, "next": {
        ...     "z": torch.randn(6, 8), "reward": torch.randn(6, 1), "done": torch.zeros(6, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(6, 1, dtype=torch.bool)}}, [6])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    _backing_up = False

    @property
    def _alpha(self):
        return 0.0 if self._backing_up else super()._alpha

    @contextlib.contextmanager
    def _without_entropy_backup(self):
        self._backing_up = True
        try:
            yield
        finally:
            self._backing_up = False

    def _compute_target_v2(self, tensordict: TensorDictBase) -> Tensor:
        with self._without_entropy_backup():
            return super()._compute_target_v2(tensordict)
