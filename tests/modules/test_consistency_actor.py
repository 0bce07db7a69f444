"""ConsistencyActor and EDMConfig: the noise schedule, the boundary condition, exploration modes, pluggable
backbones (TorchRL's VLA keys) and a rollout in a TorchRL env."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from kf_torchrl.modules import ConsistencyActor, EDMConfig, EnsembleCritic, LatentBackbone

LATENT, PROPRIO, ACTION = 16, 7, 7


def latent_backbone():
    return LatentBackbone(("z",), (LATENT,), "proprio", PROPRIO, projection_dim=8)


def make_actor(seed=0, **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("hidden", (32, 32))
    return ConsistencyActor(latent_backbone(), action_dim=ACTION, **kwargs)


def observations(batch=4, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "z": torch.randn(batch, LATENT, generator=generator),
            "proprio": torch.randn(batch, PROPRIO, generator=generator),
        },
        [batch],
    )


# ---------------------------------------------------------------------------------------------- EDMConfig


def test_sigmas_follow_the_karras_schedule_ascending():
    edm = EDMConfig()
    sigmas = edm.sigmas()
    assert sigmas.shape == (40,)
    assert sigmas[0].item() == pytest.approx(0.002, rel=1e-6)
    assert sigmas[-1].item() == pytest.approx(80.0, rel=1e-6)
    assert (sigmas[1:] > sigmas[:-1]).all()
    # NOTES: sigma_i = (sigma_max^(1/rho) + i/(N-1) (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho is descending in
    # i; the module returns the same levels ascending, so its entry N-1-i is sigma_i.
    n, rho, i = 40, 7.0, 13
    sigma_i = (80.0 ** (1 / rho) + i / (n - 1) * (0.002 ** (1 / rho) - 80.0 ** (1 / rho))) ** rho
    assert sigmas[n - 1 - i].item() == pytest.approx(sigma_i, rel=1e-6)
    assert len(EDMConfig(levels=5).sigmas()) == 5


def test_scalings_at_sigma_min_are_the_identity():
    edm = EDMConfig()
    c_skip, c_out, c_in = edm.scalings(torch.tensor(edm.sigma_min))
    assert c_skip.item() == 1.0 and c_out.item() == 0.0
    assert c_in.item() == pytest.approx(1 / math.sqrt(edm.sigma_min**2 + edm.sigma_data**2))
    # far from sigma_min the skip connection vanishes and the network output dominates
    c_skip, c_out, _ = edm.scalings(torch.tensor(edm.sigma_max))
    assert c_skip.item() < 1e-4 and c_out.item() == pytest.approx(edm.sigma_data, rel=1e-3)


def test_denoise_at_sigma_min_returns_its_input_clipped_to_the_bounds():
    actor = make_actor(low=-1.0, high=torch.linspace(0.5, 1.0, ACTION))
    features = actor.features(observations(6))
    inside = torch.rand(6, ACTION) * 0.9 - 0.45  # within [-1, 0.5] for every dimension
    out = actor.denoise(features, inside, torch.tensor(actor.edm.sigma_min))
    assert torch.equal(out, inside)
    outside = torch.full((6, ACTION), 3.0)
    outside[::2] = -3.0
    out = actor.denoise(features, outside, torch.tensor(actor.edm.sigma_min))
    assert torch.equal(out[1::2], actor.high.expand(3, -1))
    assert torch.equal(out[::2], torch.full((3, ACTION), -1.0))
    # at a larger level the output is not the input: the boundary condition is specific to sigma_min
    assert not torch.allclose(actor.denoise(features, inside, torch.tensor(1.0)), inside)


# ---------------------------------------------------------------------------------------------- exploration


def test_deterministic_mode_is_repeatable_and_uses_zero_noise():
    actor = make_actor()
    td = observations()
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(mode):
            first, second = actor(td.clone())["action"], actor(td.clone())["action"]
        assert torch.equal(first, second)
    expected = actor.sample(actor.features(td), torch.zeros(4, ACTION))
    assert torch.equal(first, expected)
    assert torch.equal(actor(td.clone())["action"], expected)  # no exploration context: evaluation behaviour


def test_random_mode_samples_differ_and_stay_within_bounds():
    low, high = torch.full((ACTION,), -0.05), torch.linspace(0.02, 0.1, ACTION)
    actor = make_actor(low=low, high=high, exploration_sigma=0.5)
    td = observations(256)
    with set_exploration_type(ExplorationType.RANDOM):
        first, second = actor(td.clone())["action"], actor(td.clone())["action"]
    assert not torch.equal(first, second)
    for action in (first, second):
        assert (action >= low).all() and (action <= high).all()
    # with such tight bounds and large exploration noise, both bounds are actually reached (clipping happens)
    assert (first == low).any() and (first == high).any()


def test_exploration_sigma_sets_the_spread_around_the_noise_free_sample():
    actor = make_actor(low=-5.0, high=5.0, exploration_sigma=0.0)
    td = observations(512)
    features = actor.features(td)

    def random_action(sigma):
        actor.exploration_sigma = sigma
        torch.manual_seed(123)
        with set_exploration_type(ExplorationType.RANDOM):
            return actor(td.clone())["action"]

    torch.manual_seed(123)
    noise_free = actor.sample(features, torch.randn(512, ACTION))  # the draw the actor makes first
    assert torch.equal(random_action(0.0), noise_free)
    residual = random_action(0.3) - noise_free
    assert residual.abs().min() > 0
    assert residual.std().item() == pytest.approx(0.3, rel=0.05)
    assert residual.mean().abs().item() < 0.03


def test_actor_follows_the_device_of_its_inputs():
    # the meta device stands in for a GPU on a CPU-only machine: any tensor made on the CPU inside the actor
    # (noise, noise levels) makes these calls fail
    actor = make_actor().to("meta")
    td = observations().to("meta")
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        with set_exploration_type(mode):
            action = actor(td.clone())["action"]
        assert action.device.type == "meta" and action.shape == (4, ACTION)
    features = actor.features(td)
    assert actor.denoise(features, torch.zeros(4, ACTION, device="meta"), 1.0).device.type == "meta"


# ---------------------------------------------------------------------------------------------- backbones


class TinyVision(nn.Module):
    """A stand-in for a VLA backbone: a conv over the uint8 image plus the state, to a 12-d feature."""

    feature_dim = 12

    def __init__(self, state_dim=5):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, kernel_size=4, stride=4)
        self.out = nn.Linear(4 * 2 * 2 + state_dim, self.feature_dim)

    def forward(self, image, state):
        pixels = image.float().movedim(-1, -3) / 255
        return self.out(torch.cat([self.conv(pixels).flatten(-3), state], dim=-1))


VLA_KEYS = [("observation", "image"), ("observation", "state")]


def vla_backbone():
    return TensorDictModule(TinyVision(), VLA_KEYS, ["observation_features"])


def vla_observations(batch=3):
    return TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (batch, 8, 8, 3), dtype=torch.uint8),
                "state": torch.randn(batch, 5),
            }
        },
        [batch],
    )


def test_actor_runs_on_a_custom_backbone_with_vla_keys():
    torch.manual_seed(0)
    backbone = vla_backbone()
    assert backbone.feature_dim == 12
    actor = ConsistencyActor(backbone, action_dim=3, hidden=(16,))
    assert actor.in_keys == VLA_KEYS
    td = vla_observations()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td)
    assert out["action"].shape == (3, 3)
    assert "observation_features" not in out  # features are computed on a selection, not written back
    # the backbone is trained through the actor
    out["action"].sum().backward()
    assert backbone.module.conv.weight.grad.abs().sum() > 0


def test_critic_runs_on_a_custom_backbone_with_vla_keys():
    torch.manual_seed(0)
    critic = EnsembleCritic(vla_backbone(), action_dim=3, num_critics=2, hidden=(16,))
    assert critic.in_keys == [*VLA_KEYS, "action"]
    td = vla_observations().set("action", torch.rand(3, 3))
    assert critic(td)["state_action_value"].shape == (3, 2)


# ---------------------------------------------------------------------------------------------- in an env


def test_actor_in_a_torchrl_rollout():
    env = ContinuousActionVecMockEnv()
    env.set_seed(0)
    torch.manual_seed(0)
    actor = ConsistencyActor(
        LatentBackbone(("observation",), (7,), None, projection_dim=8),
        action_dim=7,
        hidden=(16,),
        exploration_sigma=0.2,
    )
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(5, actor)
    assert rollout["action"].shape == (5, 7)
    assert env.action_spec.is_in(rollout["action"][0])
    assert (rollout["action"].abs() <= 1).all()
    assert not torch.equal(rollout["action"][0], rollout["action"][1])  # fresh noise every step


# ---------------------------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs",
    [
        {"action_dim": 0},
        {"exploration_sigma": -0.1},
        {"exploration_sigma": float("nan")},
        {"low": 1.0, "high": 1.0},
        {"low": torch.zeros(ACTION), "high": torch.cat([torch.ones(ACTION - 1), torch.zeros(1)])},
        {"hidden": ()},
    ],
)
def test_actor_rejects_bad_arguments(kwargs):
    kwargs = {"action_dim": ACTION, **kwargs}
    with pytest.raises(ValueError):
        ConsistencyActor(latent_backbone(), **kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"sigma_min": 80.0, "sigma_max": 80.0},
        {"sigma_min": 1.0, "sigma_max": 0.5},
        {"sigma_min": 0.0},
        {"levels": 1},
        {"rho": 0.0},
    ],
)
def test_edm_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        EDMConfig(**kwargs)
