"""A learner factory for ``train_online --learner-factory td3bc_learner:make_td3bc`` (this folder on the import path):
TorchRL's ``TD3BCLoss`` on the recipe's backbones, with the consistency actor (deterministic outside
``ExplorationType.RANDOM``, as TD3+BC's actor must be) and one critic that the loss copies into two."""

from __future__ import annotations

from torchrl.objectives import TD3BCLoss

from kf_torchrl.modules import ConsistencyActor, EnsembleCritic

made = []  # every loss this factory made, for the tests to inspect


def make_td3bc(parts):
    """``(actor, TD3BCLoss)`` from a ``kf_recipes.factories.LearnerParts``."""
    cfg, action_dim = parts.cfg, parts.action_spec.shape[-1]
    actor = ConsistencyActor(parts.backbone(), action_dim, hidden=cfg.hidden, exploration_sigma=cfg.exploration_sigma)
    critic = EnsembleCritic(parts.backbone(), action_dim, num_critics=1, hidden=cfg.hidden)
    loss = TD3BCLoss(actor, critic, action_spec=parts.action_spec, num_qvalue_nets=2, alpha=2.5)
    loss.make_value_estimator(gamma=cfg.gamma)
    made.append(loss)
    return actor, loss
