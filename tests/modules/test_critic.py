"""EnsembleCritic, EnsembleLinear, LatentBackbone and GridPooling: shapes, independence of members, the math."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from kf_torchrl.modules import EnsembleCritic, EnsembleLinear, GridPooling, LatentBackbone, backbone_features

LATENT, ACTION = 16, 3


def make_critic(num_critics=3, seed=0, **kwargs):
    torch.manual_seed(seed)
    backbone = LatentBackbone(("z",), (LATENT,), None, projection_dim=8)
    kwargs.setdefault("hidden", (32, 32))
    return EnsembleCritic(backbone, ACTION, num_critics=num_critics, **kwargs)


def inputs(*batch, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "z": torch.randn(*batch, LATENT, generator=generator),
            "action": torch.rand(*batch, ACTION, generator=generator) * 2 - 1,
        },
        list(batch),
    )


def test_output_is_one_value_per_member():
    critic = make_critic(num_critics=3)
    assert critic(inputs(5))["state_action_value"].shape == (5, 3)
    assert critic(inputs(2, 4))["state_action_value"].shape == (2, 4, 3)
    single = make_critic(num_critics=1)
    assert single(inputs(5))["state_action_value"].shape == (5, 1)
    # members start from different initialisations, so they disagree
    values = critic(inputs(5))["state_action_value"]
    assert not torch.allclose(values[:, 0], values[:, 1])


def test_keys_are_configurable():
    critic = make_critic(action_key="act", value_key=("critic", "q"))
    td = inputs(4).rename_key_("action", "act")
    assert critic.in_keys == ["z", "act"]
    assert critic(td)["critic", "q"].shape == (4, 3)


def test_members_are_independent():
    critic = make_critic(num_critics=3)
    td = inputs(6)
    before = critic(td.clone())["state_action_value"]
    middle = [m for m in critic.body if isinstance(m, EnsembleLinear)][1]
    with torch.no_grad():
        middle.weight[0] += 0.5 * torch.randn_like(middle.weight[0])
    after = critic(td.clone())["state_action_value"]
    assert not torch.allclose(after[:, 0], before[:, 0])
    assert torch.equal(after[:, 1:], before[:, 1:])


def test_members_value_batches_elementwise():
    critic = make_critic()
    td = inputs(8)
    full = critic(td.clone())["state_action_value"]
    halves = torch.cat([critic(td[:4].clone())["state_action_value"], critic(td[4:].clone())["state_action_value"]])
    torch.testing.assert_close(full, halves)


def test_ensemble_linear_equals_a_loop_of_linear_layers():
    torch.manual_seed(0)
    layer = EnsembleLinear(members=4, width_in=5, width_out=3)
    assert layer.weight.shape == (4, 5, 3) and layer.bias.shape == (4, 1, 3)
    x = torch.randn(4, 2, 6, 5)  # [E, *batch, in] with two batch dimensions
    expected = torch.stack([x[e] @ layer.weight[e] + layer.bias[e, 0] for e in range(4)])
    out = layer(x)
    assert out.shape == (4, 2, 6, 3)
    torch.testing.assert_close(out, expected)
    # the initialisation is nn.Linear's, per member: uniform within 1/sqrt(in)
    assert layer.weight.abs().max() <= 1 / 5**0.5


def test_critic_gradients_reach_every_member_and_the_backbone():
    critic = make_critic(num_critics=2)
    critic(inputs(4))["state_action_value"][:, 1].sum().backward()
    first = next(m for m in critic.body if isinstance(m, EnsembleLinear))
    assert first.weight.grad[0].abs().sum() == 0  # member 0 did not contribute to the loss
    assert first.weight.grad[1].abs().sum() > 0
    assert critic.backbone.projections[0][0].weight.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------- LatentBackbone


def test_latent_backbone_concatenates_projections_proprio_and_task_vector():
    torch.manual_seed(0)
    task = torch.arange(4.0)
    backbone = LatentBackbone(("front", "wrist"), (16, 10), "proprio", 7, projection_dim=8, task_vector=task)
    assert backbone.feature_dim == 8 + 8 + 7 + 4
    assert backbone.in_keys == ["front", "wrist", "proprio"]
    td = TensorDict(
        {"front": torch.randn(2, 3, 16), "wrist": torch.randn(2, 3, 10), "proprio": torch.randn(2, 3, 7)}, [2, 3]
    )
    features = backbone(td)["observation_features"]
    assert features.shape == (2, 3, backbone.feature_dim)
    assert torch.equal(features[..., 16:23], td["proprio"])
    assert torch.equal(features[..., -4:], task.expand(2, 3, 4))
    assert (features[..., :16].abs() <= 1).all()  # tanh bottlenecks
    torch.testing.assert_close(features[..., :8], backbone.projections[0](td["front"]))


def test_latent_backbone_without_proprio_or_task():
    backbone = LatentBackbone(("z",), (16,), None, projection_dim=5)
    assert backbone.feature_dim == 5 and backbone.in_keys == ["z"]
    assert backbone(TensorDict({"z": torch.randn(3, 16)}, [3]))["observation_features"].shape == (3, 5)


def test_backbone_features_leaves_the_tensordict_untouched():
    backbone = LatentBackbone(("z",), (16,), None, projection_dim=5)
    td = TensorDict({"z": torch.randn(3, 16)}, [3])
    features = backbone_features(backbone, td)
    assert features.shape == (3, 5) and set(td.keys()) == {"z"}


@pytest.mark.parametrize(
    "args, kwargs",
    [
        ((("a", "b"), (16,)), {}),
        ((("a",), (0,)), {}),
        ((("a",), (16,)), {"projection_dim": 0}),
        ((("a",), (16,), "proprio", 0), {}),
    ],
)
def test_latent_backbone_rejects_bad_arguments(args, kwargs):
    with pytest.raises(ValueError):
        LatentBackbone(*args, **kwargs)


# ---------------------------------------------------------------------------------------------- GridPooling


def test_grid_pooling_equals_avg_pool2d_and_keeps_batch_dims():
    channels, side, pool = 4, 8, 2
    pooling = GridPooling(channels, side, pool)
    assert pooling.out_dim == channels * (side // pool) ** 2
    latents = torch.randn(2, 3, channels * side * side)
    out = pooling(latents)
    assert out.shape == (2, 3, pooling.out_dim)
    expected = nn.functional.avg_pool2d(latents.reshape(6, channels, side, side), pool).reshape(2, 3, -1)
    torch.testing.assert_close(out, expected)
    # one cell by hand: the first output is the mean of the top-left 2 x 2 block of channel 0
    grid = latents[0, 0].reshape(channels, side, side)
    assert out[0, 0, 0].item() == pytest.approx(grid[0, :2, :2].mean().item(), abs=1e-6)
    # several latents at once come back as a tuple, each pooled alike
    first, second = pooling(latents, 2 * latents)
    torch.testing.assert_close(first, out)
    torch.testing.assert_close(second, 2 * out)


@pytest.mark.parametrize("args", [(0, 8, 2), (4, 8, 3), (4, 0, 1), (4, 8, 0)])
def test_grid_pooling_rejects_bad_arguments(args):
    with pytest.raises(ValueError):
        GridPooling(*args)


@pytest.mark.parametrize("kwargs", [{"num_critics": 0}, {"hidden": ()}, {"hidden": (8, 0)}])
def test_critic_rejects_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        make_critic(**kwargs)
    with pytest.raises(ValueError):
        EnsembleCritic(LatentBackbone(("z",), (4,), None, projection_dim=2), action_dim=0)
