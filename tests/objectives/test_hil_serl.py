"""HILSERLLoss: SACLoss whose critic target leaves out the entropy term, and only that."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SACLoss

from kf_torchrl.modules import EnsembleCritic, LatentBackbone, make_gaussian_actor
from kf_torchrl.objectives import HILSERLLoss

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.filterwarnings("ignore:No target network updater")]
LATENT, ACTION, BATCH = 8, 2, 16


def make_loss(cls, alpha_init):
    torch.manual_seed(0)

    def backbone():
        return LatentBackbone(("z",), (LATENT,), None, projection_dim=4)

    return cls(
        make_gaussian_actor(backbone(), ACTION, hidden=(16,)),
        EnsembleCritic(backbone(), ACTION, num_critics=1, hidden=(16,)),
        num_qvalue_nets=2,
        alpha_init=alpha_init,
        target_entropy=-ACTION / 2,
    )


def batch():
    generator = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "z": torch.randn(BATCH, LATENT, generator=generator),
            "action": torch.rand(BATCH, ACTION) * 2 - 1,
            "next": {
                "z": torch.randn(BATCH, LATENT, generator=generator),
                "reward": torch.randn(BATCH, 1),
                "done": torch.zeros(BATCH, 1, dtype=torch.bool),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool),
            },
        },
        [BATCH],
    )


def target(loss):
    torch.manual_seed(2)
    return loss._compute_target_v2(batch())


def test_the_critic_target_does_not_depend_on_the_temperature():
    torch.testing.assert_close(target(make_loss(HILSERLLoss, 1.0)), target(make_loss(HILSERLLoss, 50.0)))
    # SACLoss's own target does: it backs up -alpha log pi
    assert not torch.allclose(target(make_loss(SACLoss, 1.0)), target(make_loss(SACLoss, 50.0)))


def test_the_target_is_sacs_with_zero_temperature_and_the_actor_loss_still_uses_it():
    torch.testing.assert_close(target(make_loss(HILSERLLoss, 3.0)), target(make_loss(SACLoss, 1e-12)))
    loss = make_loss(HILSERLLoss, 3.0)
    assert loss._alpha.item() == pytest.approx(3.0)  # outside the target, alpha is the learnt temperature
    out = loss(batch())
    assert {"loss_actor", "loss_qvalue", "loss_alpha"} <= set(out.keys())
    hot = make_loss(HILSERLLoss, 50.0)(batch())
    assert not torch.allclose(out["loss_actor"], hot["loss_actor"])
