"""ConRFTLoss: the Bellman target (min over two target critics), where the actor's and the critic's gradients go,
Q normalisation, the BC mask, configurable keys, target updates, and what each BC loss does to bimodal demos."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
from kf_torchrl.objectives import ConRFTLoss

LATENT, ACTION, BATCH = 8, 2, 8
# The critic's body for hidden=(16,) is [EnsembleLinear, LayerNorm, ReLU, EnsembleLinear]: its output layer's
# parameters are these leaves of the (target_)qvalue_network_params TensorDictParams (see `.keys(True, True)`).
OUTPUT_WEIGHT, OUTPUT_BIAS = ("body", "3", "weight"), ("body", "3", "bias")


pytestmark = [
    pytest.mark.usefixtures("one_thread"),  # tiny networks: a second thread only slows them
    # target parameters are read without an updater in most tests here; TorchRL warns about that every time
    pytest.mark.filterwarnings("ignore:No target network updater"),
]


def backbone():
    return LatentBackbone(("z",), (LATENT,), None, projection_dim=4)


def make_loss(num_critics=2, seed=0, **kwargs):
    torch.manual_seed(seed)
    actor = ConsistencyActor(backbone(), ACTION, hidden=(16,))
    critic = EnsembleCritic(backbone(), ACTION, num_critics=num_critics, hidden=(16,))
    return ConRFTLoss(actor, critic, **kwargs)


def make_batch(batch=BATCH, seed=0, terminated=(), truncated=()):
    generator = torch.Generator().manual_seed(seed)
    term = torch.zeros(batch, 1, dtype=torch.bool)
    term[list(terminated)] = True
    done = term.clone()
    done[list(truncated)] = True
    return TensorDict(
        {
            "z": torch.randn(batch, LATENT, generator=generator),
            "action": torch.rand(batch, ACTION, generator=generator) * 2 - 1,
            "next": {
                "z": torch.randn(batch, LATENT, generator=generator),
                "reward": torch.randn(batch, 1, generator=generator),
                "done": done,
                "terminated": term,
            },
        },
        [batch],
    )


def set_constant_output(params, values):
    """Makes every member ``e`` of the critic these parameters belong to output ``values[e]`` for any input."""
    assert OUTPUT_WEIGHT in params.keys(True, True)
    with torch.no_grad():
        params.get(OUTPUT_WEIGHT).zero_()
        params.get(OUTPUT_BIAS).copy_(torch.tensor(values, dtype=torch.float32).reshape(-1, 1, 1))


def trainable(params):
    return [p for p in params.values(True, True) if isinstance(p, nn.Parameter)]


def grad_norm(params):
    return sum(p.grad.abs().sum().item() for p in trainable(params) if p.grad is not None)


def no_grads(params):
    return all(p.grad is None or not p.grad.any() for p in trainable(params))


# ---------------------------------------------------------------------------------------------- Bellman target


def test_target_is_the_min_over_two_target_critics():
    gamma = 0.9
    loss = make_loss(num_critics=2, gamma=gamma)
    set_constant_output(loss.target_qvalue_network_params, [1.0, 3.0])
    set_constant_output(loss.qvalue_network_params, [50.0, 60.0])  # the online critic must not enter the target
    batch = make_batch(terminated=(1, 5), truncated=(2,))  # row 2 is truncated, not terminated: it bootstraps
    out = loss(batch)
    reward, terminated = batch["next", "reward"].squeeze(-1), batch["next", "terminated"].squeeze(-1).float()
    target = reward + gamma * (1 - terminated) * 1.0
    torch.testing.assert_close(out["target_value"], target.mean(), rtol=1e-6, atol=1e-6)
    # terminated rows do not bootstrap, so their target is the reward alone; so is the per-row TD error
    torch.testing.assert_close(batch["td_error"], 60.0 - target)
    torch.testing.assert_close(out["loss_qvalue"], ((50.0 - target) ** 2 + (60.0 - target) ** 2).mean())
    torch.testing.assert_close(out["pred_value"], torch.tensor(55.0))


def test_with_three_critics_the_target_is_the_min_of_a_random_pair():
    loss = make_loss(num_critics=3, gamma=1.0)
    set_constant_output(loss.target_qvalue_network_params, [1.0, 2.0, 3.0])
    batch = make_batch()
    batch["next", "reward"].zero_()
    torch.manual_seed(0)
    targets = [round(loss(batch.clone())["target_value"].item(), 5) for _ in range(30)]
    # pairs {0,1} and {0,2} give 1, pair {1,2} gives 2; the max member (3) is never the target
    assert set(targets) == {1.0, 2.0}
    assert 2 <= targets.count(2.0) <= 20  # the pair {1,2} is drawn about a third of the time


# ---------------------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
@pytest.mark.parametrize("term", ["q", "bc"])
def test_actor_gradients_flow_through_each_term_and_never_into_the_critic(bc_loss, term):
    weights = {"bc_weight": 0.0, "q_weight": 1.0} if term == "q" else {"bc_weight": 1.0, "q_weight": 0.0}
    loss = make_loss(bc_loss=bc_loss, **weights)
    out = loss(make_batch())
    out["loss_actor"].backward()
    assert grad_norm(loss.actor_network_params) > 0
    head = loss.actor_network_params.get(("head", "0", "weight"))
    assert head.grad.abs().sum() > 0
    assert no_grads(loss.qvalue_network_params)


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
def test_critic_loss_gives_no_gradient_to_the_actor(bc_loss):
    loss = make_loss(bc_loss=bc_loss)
    loss(make_batch())["loss_qvalue"].backward()
    assert grad_norm(loss.qvalue_network_params) > 0
    assert no_grads(loss.actor_network_params)


def test_q_term_moves_the_actor_uphill_on_a_fixed_critic():
    loss = make_loss(bc_weight=0.0, q_weight=1.0)
    optimiser = torch.optim.Adam(trainable(loss.actor_network_params), lr=1e-2)
    batch = make_batch(batch=32)
    torch.manual_seed(1)
    history = []
    for _ in range(30):
        out = loss(batch.clone())
        optimiser.zero_grad()
        out["loss_actor"].backward()
        optimiser.step()
        history.append(out["q_policy"].item())
    assert sum(history[-5:]) / 5 > sum(history[:5]) / 5


# ---------------------------------------------------------------------------------------------- Q normalisation


def test_q_scale_is_the_inverse_mean_absolute_q():
    loss = make_loss(q_weight=1.0)
    set_constant_output(loss.qvalue_network_params, [-2.0, -6.0])  # Q(s, pi(s)) = -4 for every row
    out = loss(make_batch())
    assert out["q_scale"].item() == pytest.approx(0.25)
    assert not out["q_scale"].requires_grad
    # with the network's own weights and all-positive values, mean |Q| is the reported mean Q
    loss = make_loss(q_weight=1.0)
    with torch.no_grad():
        loss.qvalue_network_params.get(OUTPUT_BIAS).fill_(10.0)
    out = loss(make_batch())
    assert 5 < out["q_policy"].item() < 15
    assert out["q_scale"].item() == pytest.approx(1 / out["q_policy"].item(), rel=1e-5)


def test_without_normalize_q_the_scale_is_one():
    loss = make_loss(normalize_q=False)
    set_constant_output(loss.qvalue_network_params, [-2.0, -6.0])
    assert loss(make_batch())["q_scale"].item() == 1.0


def test_q_term_is_scaled_by_q_scale_in_the_actor_loss():
    for normalize_q, expected in ((True, -1.0), (False, -4.0)):
        loss = make_loss(bc_weight=0.0, q_weight=1.0, normalize_q=normalize_q)
        set_constant_output(loss.qvalue_network_params, [4.0, 4.0])
        assert loss(make_batch())["loss_actor"].item() == pytest.approx(expected)


# ---------------------------------------------------------------------------------------------- BC mask


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
def test_bc_term_only_sees_the_masked_rows(bc_loss):
    loss = make_loss(bc_loss=bc_loss, bc_mask_key="from_demo")
    batch = make_batch()
    demo = torch.zeros(BATCH, 1, dtype=torch.bool)
    demo[[1, 4]] = True
    batch["from_demo"] = demo

    def bc_loss_of(td):
        torch.manual_seed(7)
        return loss(td)["bc_loss"].item()

    reference = bc_loss_of(batch.clone())
    other_rows = batch.clone()
    other_rows["action"][~demo.squeeze(-1)] = torch.rand(BATCH - 2, ACTION) * 2 - 1
    assert bc_loss_of(other_rows) == reference
    demo_rows = batch.clone()
    demo_rows["action"][demo.squeeze(-1)] = torch.rand(2, ACTION) * 2 - 1
    assert bc_loss_of(demo_rows) != reference
    none = batch.clone().set("from_demo", torch.zeros(BATCH, 1, dtype=torch.bool))
    assert bc_loss_of(none) == 0.0


# ---------------------------------------------------------------------------------------------- keys, targets


def test_set_keys_renames_the_action():
    loss = make_loss()
    batch = make_batch()
    torch.manual_seed(3)
    reference = loss(batch.clone())
    loss.set_keys(action="act", priority="priority")
    assert "act" in loss.in_keys and "action" not in loss.in_keys
    renamed = batch.clone().rename_key_("action", "act")
    torch.manual_seed(3)
    out = loss(renamed)
    for key in ("loss_actor", "loss_qvalue", "bc_loss", "target_value"):
        torch.testing.assert_close(out[key], reference[key])
    assert renamed["priority"].shape == (BATCH,)
    with pytest.raises(KeyError, match="'act'"):
        loss(batch.clone())  # the old key is no longer read


def test_soft_update_moves_the_targets_toward_the_online_parameters():
    loss = make_loss(bc_loss="consistency")
    updater = SoftUpdate(loss, tau=0.5)
    optimiser = torch.optim.Adam(loss.parameters(), lr=0.05)
    names = ("actor_network_params", "qvalue_network_params")
    before = {name: getattr(loss, "target_" + name).detach().clone() for name in names}
    out = loss(make_batch())
    optimiser.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    optimiser.step()
    for name in names:  # the optimiser step moves only the online parameters
        assert (getattr(loss, "target_" + name) == before[name]).all()
        assert not (getattr(loss, name).detach() == before[name]).all()
    updater.step()
    for name in names:
        online, target = getattr(loss, name).detach(), getattr(loss, "target_" + name)
        for key, value in before[name].items(True, True):
            torch.testing.assert_close(target.get(key), value + 0.5 * (online.get(key) - value))


def test_the_loss_leaves_the_online_actor_in_place():
    # after an update the target actor differs from the online one; the consistency loss evaluates both, and
    # the actor module must hold the online parameters afterwards
    loss = make_loss(bc_loss="consistency")
    updater = SoftUpdate(loss, tau=0.5)
    optimiser = torch.optim.Adam(loss.parameters(), lr=0.05)
    out = loss(make_batch())
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    optimiser.step()
    updater.step()
    actor, td = loss.actor_network, make_batch(seed=1).select("z")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        before = actor(td.clone())["action"]
        loss(make_batch())
        after = actor(td.clone())["action"]
        with loss.target_actor_network_params.to_module(actor):
            with_target = actor(td.clone())["action"]
    assert torch.equal(before, after)
    assert not torch.allclose(after, with_target)


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
def test_the_loss_runs_on_the_device_of_its_modules(bc_loss):
    # the meta device stands in for a GPU here: a tensor made on the CPU inside the loss or the actor fails
    loss = make_loss(bc_loss=bc_loss).to("meta")
    out = loss(make_batch().to("meta"))
    assert out["loss_actor"].device.type == "meta" and out["loss_qvalue"].device.type == "meta"


# ---------------------------------------------------------------------------------------------- bimodal demos


def train_on_bimodal_demos(bc_loss, steps=400, seed=0):
    """BC only on a constant observation whose demo actions are +0.8 or -0.8; returns 200 one-step samples."""
    torch.manual_seed(seed)

    def one_dim():
        return LatentBackbone(("obs",), (1,), None, projection_dim=8)

    actor = ConsistencyActor(one_dim(), 1, hidden=(64, 64), exploration_sigma=0.0)
    loss = ConRFTLoss(
        actor, EnsembleCritic(one_dim(), 1, hidden=(8,)), bc_weight=1.0, q_weight=0.0, sample_bc=False, bc_loss=bc_loss
    )
    updater = SoftUpdate(loss, tau=0.05)  # the EMA target of consistency training (mu = 0.95)
    optimiser = torch.optim.Adam(trainable(loss.actor_network_params), lr=1e-3)
    batch = 128
    demos = torch.full((batch, 1), 0.8)
    demos[batch // 2 :] = -0.8
    td = TensorDict(
        {
            "obs": torch.ones(batch, 1),
            "action": demos,
            "next": {
                "obs": torch.ones(batch, 1),
                "reward": torch.zeros(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )
    for _ in range(steps):
        out = loss(td)
        optimiser.zero_grad()
        out["loss_actor"].backward()
        optimiser.step()
        updater.step()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        return actor(TensorDict({"obs": torch.ones(200, 1)}, [200]))["action"].squeeze(-1)


@pytest.mark.slow
def test_bimodal_demos_reconstruction_collapses_consistency_spreads_over_both_modes():
    reconstruction = train_on_bimodal_demos("reconstruction")
    consistency = train_on_bimodal_demos("consistency")
    for name, samples in (("reconstruction", reconstruction), ("consistency", consistency)):
        print(
            f"{name}: |a| > 0.4 in {(samples.abs() > 0.4).float().mean():.3f}, a > 0.4 in "
            f"{(samples > 0.4).float().mean():.3f}, a < -0.4 in {(samples < -0.4).float().mean():.3f}, "
            f"std {samples.std():.3f}"
        )
    # the reconstruction loss regresses to the mean of the demos (0): nearly every sample is near 0
    assert (reconstruction.abs() > 0.4).float().mean() < 0.05
    assert (reconstruction.abs() < 0.2).float().mean() > 0.9
    # the consistency loss puts a good share of the samples out toward both modes (at this small budget the
    # distribution is broad rather than two sharp peaks: about 40 % of |a| > 0.4 after 400 steps, 60 % after 1000)
    assert (consistency.abs() > 0.4).float().mean() > 0.25
    assert (consistency > 0.4).float().mean() > 0.1 and (consistency < -0.4).float().mean() > 0.1
    assert consistency.std() > 3 * reconstruction.std()


# ---------------------------------------------------------------------------------------------- bad arguments


@pytest.mark.parametrize(
    "kwargs",
    [
        {"bc_loss": "l2"},
        {"bc_weight": -0.1},
        {"q_weight": -1.0},
        {"bc_weight": 0.0, "q_weight": 0.0},
        {"gamma": 1.5},
        {"gamma": -0.1},
    ],
)
def test_rejects_bad_hyperparameters(kwargs):
    with pytest.raises(ValueError):
        make_loss(**kwargs)


def test_rejects_wrong_network_types():
    actor = ConsistencyActor(backbone(), ACTION, hidden=(16,))
    critic = EnsembleCritic(backbone(), ACTION, hidden=(16,))
    plain = TensorDictModule(nn.Linear(LATENT, ACTION), ["z"], ["action"])
    with pytest.raises(TypeError):
        ConRFTLoss(critic, actor)
    with pytest.raises(TypeError):
        ConRFTLoss(plain, critic)
    with pytest.raises(TypeError):
        ConRFTLoss(actor, plain)


def test_sample_bc_adds_the_one_step_samples_weighted_imitation_error():
    batch = make_batch()
    with_sample, without = make_loss(sample_bc=True), make_loss(sample_bc=False)
    torch.manual_seed(3)
    added = with_sample(batch.clone())["bc_loss"]
    torch.manual_seed(3)
    plain = without(batch.clone())["bc_loss"]
    # the same draws: the sample the policy acts with is f(sigma_max z, sigma_max) with the loss's third draw of z
    actor, edm = without.actor_network, without.edm
    torch.manual_seed(3)
    torch.randn_like(batch["action"])  # next action (critic target)
    torch.randn_like(batch["action"])  # BC noise
    torch.randint(len(without.sigmas), (BATCH, 1))  # BC noise level
    with without.actor_network_params.to_module(actor):
        sample = actor.sample(actor.features(batch), torch.randn_like(batch["action"]))
    expected = ((sample - batch["action"]) ** 2).mean(-1).mean() * (1 / edm.sigma_max**2 + 1 / edm.sigma_data**2)
    torch.testing.assert_close(added - plain, expected.detach(), rtol=1e-4, atol=1e-6)


def make_bc_loss(seed=0, **kwargs):
    torch.manual_seed(seed)
    return ConRFTLoss(ConsistencyActor(backbone(), ACTION, hidden=(16,)), None, q_weight=0.0, **kwargs)


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
def test_without_a_critic_the_loss_is_the_bc_term_alone(bc_loss):
    bc_only, batch = make_bc_loss(bc_loss=bc_loss), make_batch()
    assert set(bc_only.in_keys) == {"action", "z"}  # no reward, done or next observation needed
    out = bc_only(batch.select("z", "action"))
    assert sorted(out.keys()) == ["bc_loss", "loss_actor"] == sorted(bc_only.out_keys)
    torch.testing.assert_close(out["loss_actor"], 0.5 * out["bc_loss"])
    out["loss_actor"].backward()
    assert all(p.grad is not None for p in trainable(bc_only.actor_network_params))


def test_bc_only_loss_matches_the_full_loss_bc_term_on_the_same_draws():
    full, bc_only = make_loss(q_weight=0.0), make_bc_loss()
    bc_only.actor_network_params.data.copy_(full.actor_network_params.data)
    batch = make_batch()
    torch.manual_seed(4)
    expected = full(batch.clone())["bc_loss"]
    torch.manual_seed(4)
    torch.randn_like(batch["action"])  # the full loss's first draw: the next action of the critic target
    torch.testing.assert_close(bc_only(batch.clone())["bc_loss"], expected)


def test_bc_only_needs_q_weight_zero_and_soft_updates_its_ema_actor():
    with pytest.raises(ValueError, match="q_weight=0"):
        ConRFTLoss(ConsistencyActor(backbone(), ACTION, hidden=(16,)), None)
    loss = make_bc_loss()
    updater = SoftUpdate(loss, tau=0.5)
    before = loss.target_actor_network_params.detach().clone()
    with torch.no_grad():
        for p in trainable(loss.actor_network_params):
            p.add_(1.0)
    updater.step()
    online, target = loss.actor_network_params.detach(), loss.target_actor_network_params
    for key, value in before.items(True, True):
        torch.testing.assert_close(target.get(key), value + 0.5 * (online.get(key) - value))


def with_returns(batch, value):
    batch["mc_return"] = torch.full((batch.shape[0], 1), float(value))
    return batch


def test_calql_adds_a_term_that_pushes_sampled_actions_down_and_data_actions_up():
    loss, batch = make_loss(calql_weight=1.0), with_returns(make_batch(), -1e6)  # a floor that never binds
    assert "calql_loss" in loss(batch.clone()).keys() and "calql_loss" not in make_loss()(batch.clone()).keys()
    features, values = critic_parts(loss, batch)

    def term(values):
        torch.manual_seed(1)  # the same sampled actions each time
        return loss._calql_term(actor_parts(loss, batch), features, values, batch)

    # raising the data actions' Q lowers the term one for one per member: minimising it pushes them up
    torch.testing.assert_close(term(values + 1.0), term(values) - loss.num_critics)
    # a shift of the whole critic moves the sampled actions' log-mean-exp and the data actions' Q alike
    params, critic = loss.qvalue_network_params, loss.qvalue_network
    with params.to_module(critic):
        shifted = critic.values(features, batch["action"])
        term(shifted).backward()
    torch.testing.assert_close(
        params.get(OUTPUT_BIAS).grad, torch.zeros_like(params.get(OUTPUT_BIAS)), atol=1e-5, rtol=0
    )


def critic_parts(loss, batch):
    critic = loss.qvalue_network
    with loss.qvalue_network_params.to_module(critic):
        features = critic.features(batch)
        return features, critic.values(features, batch["action"])


def actor_parts(loss, batch):
    actor = loss.actor_network
    with loss.actor_network_params.to_module(actor):
        return actor.features(batch).detach()


def test_calql_floor_lifts_policy_values_to_the_monte_carlo_return():
    loss = make_loss(calql_weight=1.0)
    set_constant_output(loss.qvalue_network_params, [0.0, 0.0])  # every Q is 0
    low = loss(with_returns(make_batch(), -5.0))["calql_loss"]  # floor below Q: log mean exp 0 - 0 = 0
    high = loss(with_returns(make_batch(), 3.0))["calql_loss"]  # policy values floored at 3: log((n + n e^3)/2n)
    torch.testing.assert_close(low, torch.tensor(0.0), atol=1e-6, rtol=0)
    expected = 2 * torch.log((1 + torch.exp(torch.tensor(3.0))) / 2)  # summed over the two members
    torch.testing.assert_close(high, expected, atol=1e-5, rtol=1e-5)


def test_calql_needs_the_return_key_and_a_critic():
    with pytest.raises(KeyError, match="mc_return"):
        make_loss(calql_weight=1.0)(make_batch())
    with pytest.raises(ValueError, match="calql_weight"):
        ConRFTLoss(ConsistencyActor(backbone(), ACTION, hidden=(16,)), None, q_weight=0.0, calql_weight=1.0)
    with pytest.raises(ValueError):
        make_loss(calql_weight=-1.0)
    loss = make_loss(calql_weight=1.0)
    loss.set_keys(mc_return="return_to_go")
    batch = make_batch()
    batch["return_to_go"] = torch.zeros(BATCH, 1)
    assert "calql_loss" in loss(batch).keys()


# ---------------------------------------------------------------------------------------------- actor_loss, qvalue_loss


ACTOR_KEYS = ("loss_actor", "bc_loss", "q_policy", "q_scale")
QVALUE_KEYS = ("loss_qvalue", "pred_value", "target_value")


def skip_next_action_draw(batch):
    """``forward``'s first random draw, the next action's noise, which ``actor_loss`` does not make."""
    torch.randn_like(batch["action"])


@pytest.mark.parametrize("bc_loss", ["reconstruction", "consistency"])
@pytest.mark.parametrize("sample_bc", [True, False])
def test_forward_is_actor_loss_and_qvalue_loss_on_the_same_draws(bc_loss, sample_bc):
    # forward draws: the next action, the BC term, the policy sample, then the critic pair (irrelevant with two
    # critics); qvalue_loss makes the first of them and actor_loss the others, so seeding each call aligns them
    loss, batch = make_loss(bc_loss=bc_loss, sample_bc=sample_bc, q_weight=0.3), make_batch()
    with torch.no_grad():  # a target actor apart from the online one, for the consistency loss
        for p in loss.target_actor_network_params.values(True, True):
            p.add_(0.1)
    torch.manual_seed(5)
    joint = batch.clone()
    out = loss(joint)
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    parameters = trainable(loss.actor_network_params) + trainable(loss.qvalue_network_params)
    joint_grads = [p.grad.clone() for p in parameters]
    loss.zero_grad()
    separate = batch.clone()
    torch.manual_seed(5)
    loss_qvalue, qvalue_info = loss.qvalue_loss(separate)
    torch.manual_seed(5)
    skip_next_action_draw(batch)
    loss_actor, actor_info = loss.actor_loss(separate)
    assert sorted(actor_info) == sorted(ACTOR_KEYS[1:]) and sorted(qvalue_info) == sorted(QVALUE_KEYS[1:])
    separate_out = {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, **actor_info, **qvalue_info}
    assert list(out.keys()) == list(separate_out)  # the same keys in the same order
    for key in out.keys():
        assert torch.equal(out[key], separate_out[key]), key
        assert not separate_out[key].requires_grad or key.startswith("loss_")
    assert torch.equal(joint["td_error"], separate["td_error"])
    (loss_actor + loss_qvalue).backward()
    assert all(torch.equal(p.grad, g) for p, g in zip(parameters, joint_grads, strict=True))


def test_each_method_moves_its_own_network_only():
    loss, batch = make_loss(), make_batch()
    loss.actor_loss(batch)[0].backward()
    assert grad_norm(loss.actor_network_params) > 0 and no_grads(loss.qvalue_network_params)
    loss.zero_grad()
    loss.qvalue_loss(batch)[0].backward()
    assert grad_norm(loss.qvalue_network_params) > 0 and no_grads(loss.actor_network_params)


def test_actor_loss_with_q_weight_zero_is_the_bc_term_alone_and_needs_no_critic_keys():
    # the critic reads a key the batch lacks: with q_weight=0 it is neither needed nor evaluated
    torch.manual_seed(0)
    actor = ConsistencyActor(backbone(), ACTION, hidden=(16,))
    critic = EnsembleCritic(LatentBackbone(("w",), (LATENT,), None, projection_dim=4), ACTION, hidden=(16,))
    loss, batch = ConRFTLoss(actor, critic, bc_weight=0.5, q_weight=1.0), make_batch()
    batch["w"], batch["next", "w"] = torch.randn(BATCH, LATENT), torch.randn(BATCH, LATENT)
    torch.manual_seed(2)
    expected = loss(batch.clone())["bc_loss"]
    torch.manual_seed(2)
    skip_next_action_draw(batch)
    loss_actor, info = loss.actor_loss(batch.select("z", "action"), q_weight=0.0)
    assert list(info) == ["bc_loss"]
    assert torch.equal(info["bc_loss"], expected)
    torch.testing.assert_close(loss_actor, 0.5 * expected)
    loss_actor.backward()
    assert grad_norm(loss.actor_network_params) > 0
    with pytest.raises(KeyError, match="'w'"):  # with the Q term, the critic's observation is needed
        loss.actor_loss(batch.select("z", "action"))
    _, info = loss.actor_loss(batch.select("z", "w", "action"))  # and nothing under "next"
    assert sorted(info) == ["bc_loss", "q_policy", "q_scale"]


def test_actor_loss_q_weight_override_matches_a_loss_built_with_it():
    batch = make_batch()
    default, built = make_loss(q_weight=1.0), make_loss(q_weight=0.25)
    results = []
    for loss, kwargs in ((default, {"q_weight": 0.25}), (built, {})):
        torch.manual_seed(3)
        results.append(loss.actor_loss(batch.clone(), **kwargs))
    (overridden, info), (reference, reference_info) = results
    assert torch.equal(overridden, reference)
    for key in reference_info:
        assert torch.equal(info[key], reference_info[key])
    expected = 0.5 * info["bc_loss"] - 0.25 * info["q_scale"] * info["q_policy"]
    torch.testing.assert_close(overridden.detach(), expected)


def test_qvalue_loss_calql_weight_override_matches_a_loss_built_with_it():
    batch = with_returns(make_batch(), 0.0)
    default, built = make_loss(), make_loss(calql_weight=0.5)
    results = []
    for loss, kwargs in ((default, {"calql_weight": 0.5}), (built, {})):
        torch.manual_seed(6)
        results.append((*loss.qvalue_loss(td := batch.clone(), **kwargs), td["td_error"]))
    (overridden, info, priority), (reference, reference_info, reference_priority) = results
    assert sorted(info) == ["calql_loss", "pred_value", "target_value"]
    assert torch.equal(overridden, reference) and torch.equal(priority, reference_priority)
    for key in reference_info:
        assert torch.equal(info[key], reference_info[key])
    # the Bellman part is the loss without Cal-QL (same next-action draw), and forward uses the attribute
    torch.manual_seed(6)
    bellman, plain_info = default.qvalue_loss(batch.clone())
    assert "calql_loss" not in plain_info
    torch.testing.assert_close(overridden, bellman + 0.5 * info["calql_loss"])
    assert "calql_loss" in built(batch.clone()).keys() and "calql_loss" not in default(batch.clone()).keys()
    with pytest.raises(KeyError, match="mc_return"):
        default.qvalue_loss(make_batch(), calql_weight=0.5)


def test_overrides_leave_the_attributes_unchanged():
    loss, batch = make_loss(q_weight=0.7, calql_weight=0.2), with_returns(make_batch(), 0.0)
    loss.actor_loss(batch, q_weight=0.0)
    loss.actor_loss(batch, q_weight=3.0)
    loss.qvalue_loss(batch, calql_weight=0.0)
    loss.qvalue_loss(batch, calql_weight=5.0)
    assert (loss.q_weight, loss.calql_weight) == (0.7, 0.2)
    out = loss(batch)  # forward keeps the defaults
    assert "calql_loss" in out.keys()
    expected = 0.5 * out["bc_loss"] - 0.7 * out["q_scale"] * out["q_policy"]
    torch.testing.assert_close(out["loss_actor"].detach(), expected)


def test_bad_overrides_and_a_bc_only_qvalue_loss_raise():
    loss, bc_only, batch = make_loss(), make_bc_loss(), make_batch()
    with pytest.raises(RuntimeError, match="no critic"):
        bc_only.qvalue_loss(batch)
    with pytest.raises(ValueError, match="q_weight"):
        bc_only.actor_loss(batch, q_weight=0.5)
    with pytest.raises(ValueError, match="q_weight"):
        loss.actor_loss(batch, q_weight=-1.0)
    with pytest.raises(ValueError, match="calql_weight"):
        loss.qvalue_loss(batch, calql_weight=-1.0)
    with pytest.raises(KeyError, match="'next', 'reward'"):
        loss.qvalue_loss(batch.exclude(("next", "reward")))
    loss_actor, info = bc_only.actor_loss(batch.select("z", "action"))  # the BC-only loss's own actor loss
    assert list(info) == ["bc_loss"]
    torch.testing.assert_close(loss_actor, 0.5 * info["bc_loss"])
