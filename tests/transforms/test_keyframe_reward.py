"""KeyframeProgressReward in TorchRL pipelines: specs, partial resets, collectors, offline relabelling, the math."""

import functools
import itertools

import kf_lab

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from kf_torchrl.reward_metrics import keyframe_progress
from kf_torchrl.transforms import (
    FixedTargets,
    KeyframeProgressReward,
    LatentEncoding,
    demo_thresholds,
    geometric_bonuses,
)

H, SIDE = 4, 16
DIM = 4 * 4 * 3


def pooled(image):
    """A stand-in encoder: 4 x 4 average pooling of the image, as a flat float latent."""
    x = image.float().movedim(-1, -3) / 255
    flat = x.reshape(-1, *x.shape[-3:])
    return torch.nn.functional.adaptive_avg_pool2d(flat, 4).reshape(*x.shape[:-3], DIM)


def encoding():
    module = TensorDictModule(
        lambda front, wrist: (pooled(front), pooled(wrist)),
        ["image", "wrist_image"],
        ["image_latent", "wrist_image_latent"],
    )
    return LatentEncoding(module, latent_dims=(DIM, DIM))


def random_targets(seed=0):
    generator = torch.Generator().manual_seed(seed)
    return TensorDict({key: torch.rand(H, DIM, generator=generator) for key in ("image_latent", "wrist_image_latent")})


def reward(threshold=0.95, **kwargs):
    return KeyframeProgressReward(FixedTargets(random_targets()), horizon=H, threshold=threshold, **kwargs)


def base_env():
    return GymEnv(kf_lab.ENV_IDS["petri_dish_delidding"], image_size=SIDE, wrist_image_size=SIDE)


def lab_env(**kwargs):
    return TransformedEnv(base_env(), Compose(encoding(), reward(**kwargs)))


def test_check_env_specs_on_a_transformed_lab_env():
    env = lab_env()
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td["keyframe_targets", "image_latent"].shape == (5, H, DIM)
    assert td["next", "keyframe_stage"].dtype == torch.long
    # cosine similarity of non-negative latents is positive: with theta = -0.9 every step advances a stage
    fast = lab_env(threshold=-0.9).rollout(6, break_when_any_done=False)
    assert fast["next", "keyframe_stage"].squeeze(-1).tolist() == [1, 2, 3, 4, 4, 4]
    assert fast["next", "keyframe_success"][-1].item()


@pytest.mark.parametrize("where", ["outside", "inside", "parallel"])
def test_partial_reset_keeps_the_other_envs_state(where):
    if where == "outside":
        env = TransformedEnv(SerialEnv(2, base_env), Compose(encoding(), reward(threshold=-0.9)))
    elif where == "inside":
        env = SerialEnv(2, functools.partial(lab_env, threshold=-0.9))
    else:  # worker processes: the episode state must travel as declared state
        env = ParallelEnv(2, functools.partial(lab_env, threshold=-0.9))
        check_env_specs(env, seed=0)
    td = env.reset()
    for _ in range(2):
        td = env.step(td.set("action", env.action_spec.rand()))
        td = td["next"].clone().set("action", env.action_spec.rand())
    assert td["keyframe_stage"].squeeze(-1).tolist() == [2, 2]
    before = td["keyframe_targets"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert td["keyframe_stage"].squeeze(-1).tolist() == [0, 2]
    torch.testing.assert_close(td["keyframe_targets"][1], before[1])
    env.close()


def test_online_and_offline_relabelling_agree_exactly():
    env = lab_env(threshold=0.8)
    online = env.rollout(30, break_when_any_done=False)
    assert online["next", "keyframe_stage"].max() > 0, "the test needs some progress to be meaningful"
    stored = online.clone()
    for key in ("reward", "keyframe_stage", "keyframe_similarity", "keyframe_success"):
        stored["next", key] = torch.zeros_like(stored["next", key])
    # a replay buffer whose sampling transform is the env's reward transform relabels what it returns
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100),
        transform=env.transform[-1].clone(),
        sampler=SamplerWithoutReplacement(),
        batch_size=30,
    )
    buffer.extend(stored)
    sample = buffer.sample()
    relabelled = sample[torch.argsort(sample["index"])]
    for key in ("reward", "keyframe_stage", "keyframe_similarity", "keyframe_success"):
        torch.testing.assert_close(relabelled["next", key], online["next", key], rtol=0, atol=0)


def test_inside_a_collector():
    env = lab_env(threshold=-0.9)
    collector = Collector(env, None, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["next", "keyframe_stage"].shape == (8, 1)


def test_reward_sums_to_budget_minus_penalties_when_every_target_is_hit():
    targets = random_targets()
    transform = KeyframeProgressReward(FixedTargets(targets), horizon=H, threshold=0.999)

    # a trajectory that waits two steps, then reaches each target in turn, then stays at the goal
    def frame(h):
        return {key: targets[key][h] if h >= 0 else torch.full((DIM,), 0.5) - targets[key][0] for key in targets.keys()}

    frames = [frame(-1)] * 2 + [frame(h) for h in range(H)] + [frame(H - 1)] * 2
    state = transform._reset(TensorDict(), TensorDict(frames[0]))
    total, steps = 0.0, 0
    for latents in frames[1:]:
        step = TensorDict({**latents, "reward": torch.zeros(1)})
        state = transform._step(state, step)
        total += state["reward"].item()
        steps += 1
    assert state["keyframe_success"].item()
    assert total == pytest.approx(10.0 - 0.05 * steps, abs=1e-5)


def test_a_verified_success_completes_the_remaining_stages():
    targets = random_targets()
    transform = KeyframeProgressReward(FixedTargets(targets), horizon=H, threshold=0.999, verified_key="is_success")
    bonuses = geometric_bonuses(H)
    away = {key: torch.full((DIM,), 0.5) - targets[key][0] for key in targets.keys()}
    # two envs: env 0 reaches target 0, then succeeds (verified) at a frame far from every later target; env 1
    # reaches target 0, then stays away unverified
    state = transform._reset(TensorDict(), TensorDict({key: value.expand(2, DIM) for key, value in away.items()}, [2]))
    rewards = []
    for latents, verified in (
        ({key: targets[key][0].expand(2, DIM) for key in targets.keys()}, [False, False]),
        ({key: value.expand(2, DIM) for key, value in away.items()}, [True, False]),
    ):
        step = TensorDict({**latents, "is_success": torch.tensor(verified), "reward": torch.zeros(2, 1)}, [2])
        state = transform._step(state, step)
        rewards.append(state["reward"].squeeze(-1))
    assert state["keyframe_stage"].squeeze(-1).tolist() == [H, 1]
    assert state["keyframe_success"].squeeze(-1).tolist() == [True, False]
    torch.testing.assert_close(rewards[0], torch.full((2,), bonuses[0].item() - 0.05))
    torch.testing.assert_close(rewards[1], torch.tensor([bonuses[1:].sum().item() - 0.05, -0.05]))
    # in all, a verified success earns the whole budget
    assert rewards[0][0] + rewards[1][0] == pytest.approx(10.0 - 0.1, abs=1e-5)
    with pytest.raises(KeyError, match="verified_key"):
        transform._step(state, TensorDict({**away, "reward": torch.zeros(1)}))


def test_geometric_bonuses_and_bad_inputs():
    bonuses = geometric_bonuses(8, 10.0, 1.3)
    torch.testing.assert_close(bonuses[1:] / bonuses[:-1], torch.full((7,), 1.3))
    with pytest.raises(ValueError, match="theta"):
        reward(threshold=1.5)
    with pytest.raises(ValueError, match="theta"):
        reward(threshold=-1.0)
    with pytest.raises(ValueError, match="horizon"):
        geometric_bonuses(0)
    with pytest.raises(ValueError, match="budget"):
        geometric_bonuses(8, total=0.0)
    with pytest.raises(ValueError, match="ratio"):
        geometric_bonuses(8, ratio=-1.0)
    with pytest.raises(ValueError, match="one view weight"):
        reward(view_weights=(1.0,))
    wrong = KeyframeProgressReward(FixedTargets(random_targets()), horizon=H + 1)
    with pytest.raises(ValueError, match="expected"):
        TransformedEnv(base_env(), Compose(encoding(), wrong)).reset()
    front_only = LatentEncoding(TensorDictModule(pooled, ["image"], ["image_latent"]), latent_dims=(DIM,))
    with pytest.raises(KeyError, match="wrist_image_latent"):
        TransformedEnv(base_env(), Compose(front_only, reward())).reset()
    with pytest.raises(ValueError, match="no preset"):
        KeyframeProgressReward.from_preset("juggling", FixedTargets(random_targets()))
    preset = KeyframeProgressReward.from_preset("tip_attachment", FixedTargets(random_targets()), horizon=H)
    assert preset.threshold == 0.8 and preset.view_weights.tolist() == pytest.approx([0.3, 0.7])


def test_fixed_targets_move_with_to():
    source = FixedTargets(random_targets())
    transform = KeyframeProgressReward(source, horizon=H)
    assert transform.to(torch.float64) is transform
    assert all(target.dtype == torch.float64 for target in source.targets.values())
    transform.to("meta")  # any device: the targets follow the module, as its buffers do
    assert all(target.device.type == "meta" for target in source.targets.values())
    assert transform.bonuses.device.type == "meta"
    assert source(TensorDict(batch_size=[2]))["keyframe_targets", "image_latent"].device.type == "meta"
    assert not source.state_dict()  # the targets are still not part of the state dict


def test_the_centre_moves_with_to():
    transform = KeyframeProgressReward(
        FixedTargets(random_targets()),
        horizon=H,
        centre={key: torch.zeros(DIM) for key in ("image_latent", "wrist_image_latent")},
    )
    transform.to(torch.float64)
    assert all(value.dtype == torch.float64 for value in transform.centre.values())
    assert not transform.state_dict().keys() - {"view_weights", "bonuses"}  # still not in the state dict


def test_centring_changes_what_counts_as_similar():
    targets = TensorDict({"z": torch.tensor([[1.0, 1.0, 0.0]])})
    latent = TensorDict({"z": torch.tensor([1.0, 0.9, 0.1])})
    plain = KeyframeProgressReward(FixedTargets(targets), horizon=1, latent_keys=("z",), view_weights=(1.0,))
    centred = KeyframeProgressReward(
        FixedTargets(targets),
        horizon=1,
        latent_keys=("z",),
        view_weights=(1.0,),
        centre={"z": torch.tensor([0.9, 0.9, 0.0])},
    )
    stage = torch.zeros(1, dtype=torch.long)
    assert plain.similarity(latent, targets, stage).item() > 0.95
    # relative to the shared offset, latent and target point 60 degrees apart: (0.1, 0, 0.1) vs (0.1, 0.1, 0)
    assert centred.similarity(latent, targets, stage).item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="centre has no entry"):
        KeyframeProgressReward(
            FixedTargets(targets), horizon=1, latent_keys=("z",), view_weights=(1.0,), centre={"other": torch.zeros(3)}
        )


def test_partial_reset_asks_the_target_source_only_for_the_envs_being_reset():
    sizes = []
    fixed = FixedTargets(random_targets())

    def source(tensordict):
        sizes.append(tensordict.batch_size[0])
        return fixed(tensordict)

    env = TransformedEnv(SerialEnv(3, base_env), Compose(encoding(), KeyframeProgressReward(source, horizon=H)))
    td = env.reset()
    td = env.step(td.set("action", env.action_spec.rand()))["next"].clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    env.reset(td)
    assert sizes == [3, 1]
    env.close()


def assert_counterfactual_matches_online(transform, online):
    """Row m = the visited stage of ``transform.counterfactual`` is the online transition, bit for bit."""
    crm = transform.counterfactual(online)
    assert crm.batch_size == (H + 1, *online.batch_size)
    visited = online["keyframe_stage"].unsqueeze(0)  # [1, *batch, 1]: the machine state the rollout was in
    keys = ["reward", "keyframe_stage", "keyframe_success", "keyframe_similarity"]
    keys += ["terminated", "done"] if transform.terminate_on_success else []
    for key in keys:
        value = crm["next", key]
        picked = value.gather(0, visited.expand(1, *value.shape[1:])).squeeze(0)
        torch.testing.assert_close(picked, online["next", key], rtol=0, atol=0, msg=key)
    torch.testing.assert_close(crm["keyframe_stage"][:, ..., 0].flatten(1)[:, 0], torch.arange(H + 1))


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("kwargs", [{}, {"terminate_on_success": True}])
def test_counterfactual_relabelling_agrees_with_the_online_reward_for_the_visited_state(batched, kwargs):
    make = functools.partial(lab_env, threshold=0.8, **kwargs)
    env = SerialEnv(2, make) if batched else make()
    online = env.rollout(30, break_when_any_done=False)
    env.close()
    assert online["next", "keyframe_stage"].max() > 0 and online["keyframe_stage"].min() == 0
    assert online["next", "keyframe_similarities"].shape == (*online.batch_size, H)
    transform = reward(threshold=0.8, **kwargs)
    assert_counterfactual_matches_online(transform, online)
    # one machine state per row (CRM on a replay batch): with the visited states, the stored labels come back
    relabelled = transform.relabel_machine_state(online.clone(), stage=online["keyframe_stage"].clone())
    for key in ("reward", "keyframe_stage", "keyframe_success"):
        torch.testing.assert_close(relabelled["next", key], online["next", key], rtol=0, atol=0)
    drawn = transform.relabel_machine_state(online.clone(), generator=torch.Generator().manual_seed(0))
    assert set(drawn["keyframe_stage"].unique().tolist()) == set(range(H + 1))  # every machine state is drawn
    assert (drawn["next", "keyframe_stage"] >= drawn["keyframe_stage"]).all()


def test_counterfactual_applies_the_verified_rule_and_reads_only_the_stored_similarities():
    transform = reward(threshold=0.999, verified_key="is_success")
    similarities = torch.zeros(2, H)  # no target is reached; row 1 is a verified success
    batch = TensorDict(
        {"keyframe_stage": torch.zeros(2, 1, dtype=torch.long), "next": {"keyframe_similarities": similarities}}, [2]
    )
    batch["next", "is_success"] = torch.tensor([[False], [True]])
    crm = transform.counterfactual(batch)
    bonuses = geometric_bonuses(H)
    assert crm["next", "keyframe_stage"][:, 1].flatten().tolist() == [H] * (H + 1)
    # from stage m a verified success pays the bonuses of stages m + 1..H; from stage H nothing is left
    expected = [bonuses[m:].sum().item() - 0.05 for m in range(H + 1)]
    assert crm["next", "reward"][:, 1].flatten().tolist() == pytest.approx(expected, abs=1e-6)
    assert crm["next", "reward"][:, 0].flatten().tolist() == pytest.approx([-0.05] * (H + 1))
    with pytest.raises(KeyError, match="keyframe_similarities"):
        transform.counterfactual(batch.exclude(("next", "keyframe_similarities")))


@pytest.mark.parametrize("where", ["single", "serial", "parallel"])
def test_the_episode_rule_ends_episodes_when_all_stages_are_completed(where):
    # theta = -0.9: every step completes a stage, so episodes end after exactly H steps, then start again
    make = functools.partial(lab_env, threshold=-0.9, terminate_on_success=True)
    env = {"single": make, "serial": lambda: SerialEnv(2, make), "parallel": lambda: ParallelEnv(2, make)}[where]()
    try:
        td = env.rollout(2 * H + 1, break_when_any_done=False)
    finally:
        env.close()
    done, stage = td["next", "done"].squeeze(-1), td["next", "keyframe_stage"].squeeze(-1)
    if where == "single":
        done, stage = done.unsqueeze(0), stage.unsqueeze(0)
    expected_done = [step % H == H - 1 for step in range(2 * H + 1)]
    assert done.tolist() == [expected_done] * done.shape[0]
    assert (stage[:, H - 1] == H).all() and (
        td["next", "terminated"].squeeze(-1) == td["next", "done"].squeeze(-1)
    ).all()
    # after the automatic reset the next episode starts again from stage 0
    first_of_second = td["keyframe_stage"].squeeze(-1)
    assert (first_of_second.reshape(-1, 2 * H + 1)[:, H] == 0).all()


def test_the_episode_rule_keeps_the_envs_own_end():
    """The env's success (in simulation the human's verification) ends the episode whatever the stage."""
    transform = reward(threshold=0.999, terminate_on_success=True)
    targets = random_targets()
    away = {key: torch.full((DIM,), 0.5) - targets[key][0] for key in targets.keys()}
    state = transform._reset(TensorDict(), TensorDict(away))
    for env_end in (False, True):
        step = TensorDict(
            {**away, "reward": torch.zeros(1), "done": torch.tensor([env_end]), "terminated": torch.tensor([env_end])}
        )
        out = transform._step(state.clone(), step)
        assert out["keyframe_stage"].item() == 0 and out["terminated"].item() == out["done"].item() == env_end


def test_cell_masks_make_a_change_in_few_cells_count_and_crm_still_matches_online():
    """Per-cell cosine over the masked cells: a frame that differs from the target in one masked cell of two is at
    half similarity instead of 0.875 (one cosine over all cells); the online stage and the counterfactual
    relabelling agree with it."""
    channels, cells = 2, 8
    target = torch.ones(1, channels * cells)
    frame = target.clone()
    frame[0, 7] = -1.0  # cell 7's channel 0 turned around (channels first: index c * cells + cell)
    mask = torch.zeros(cells, dtype=torch.bool)
    mask[6:] = True
    plain = KeyframeProgressReward(
        FixedTargets({"z": target}), horizon=1, latent_keys=("z",), view_weights=(1.0,), threshold=0.8
    )
    masked = KeyframeProgressReward(
        FixedTargets({"z": target}),
        horizon=1,
        latent_keys=("z",),
        view_weights=(1.0,),
        threshold=0.9,
        cell_masks={"z": mask},
    )
    step = TensorDict(
        {
            "z": frame[0],
            "reward": torch.zeros(1),
            "done": torch.zeros(1, dtype=torch.bool),
            "terminated": torch.zeros(1, dtype=torch.bool),
        }
    )
    for reward, stage in ((plain, 1), (masked, 0)):
        state = reward._reset(TensorDict(), TensorDict({"z": torch.zeros(channels * cells)}))
        out = reward._step(state, step.clone())
        assert out["keyframe_stage"].item() == stage
        crm = reward.counterfactual(TensorDict({"keyframe_stage": torch.tensor([0]), "next": out}, []))
        assert crm["next", "keyframe_stage"][0].item() == stage
    assert masked._step(masked._reset(TensorDict(), TensorDict({"z": torch.zeros(16)})), step.clone())[
        "keyframe_similarity"
    ].item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="at least one cell"):
        KeyframeProgressReward(
            FixedTargets({"z": target}),
            horizon=1,
            latent_keys=("z",),
            view_weights=(1.0,),
            cell_masks={"z": torch.zeros(cells, dtype=torch.bool)},
        )
    with pytest.raises(ValueError, match="no entry"):
        KeyframeProgressReward(
            FixedTargets({"z": target}), horizon=1, latent_keys=("z",), view_weights=(1.0,), cell_masks={"w": mask}
        )


def test_one_threshold_per_stage():
    # [theta] * H is the scalar theta, bit for bit, online and in the counterfactual relabelling
    env = lab_env(threshold=0.8)
    online = env.rollout(30, break_when_any_done=False)
    assert online["next", "keyframe_stage"].max() > 0, "the test needs some progress to be meaningful"
    per_stage = reward(threshold=[0.8] * H)
    assert per_stage.threshold == (0.8,) * H and not per_stage.state_dict().keys() - {"view_weights", "bonuses"}
    relabelled = per_stage(online.clone())
    for key in ("reward", "keyframe_stage", "keyframe_success"):
        torch.testing.assert_close(relabelled["next", key], online["next", key], rtol=0, atol=0)
    # the CRM row of the stored machine state is what the per-stage rule pays from it
    transform = reward(threshold=(0.9, 0.3, 0.5, 0.7))
    assert_counterfactual_matches_online(transform, transform(online.clone()))
    # stage h advances where the similarity to target h reaches theta_h, whatever the other thetas are
    similarities = torch.tensor([[0.85, 0.0, 0.0, 0.0], [0.0, 0.35, 0.0, 0.0], [0.0, 0.0, 0.45, 0.0]])
    batch = TensorDict(
        {"keyframe_stage": torch.arange(3).unsqueeze(-1), "next": {"keyframe_similarities": similarities}}, [3]
    )
    out = transform.relabel_machine_state(batch, stage=torch.arange(3).unsqueeze(-1))
    assert out["next", "keyframe_stage"].flatten().tolist() == [0, 2, 2]
    assert transform.to(torch.float64).stage_thresholds.dtype == torch.float64
    with pytest.raises(ValueError, match="one threshold per stage"):
        reward(threshold=(0.5, 0.5))
    with pytest.raises(ValueError, match="theta"):
        reward(threshold=(0.5, 0.5, 1.2, 0.5))


def demo_episode(generator, frames=12):
    """A demo's latents: a random walk through both views' latent spaces."""
    steps = torch.randn(frames, 2, DIM, generator=generator).cumsum(0)
    return TensorDict({"image_latent": steps[:, 0], "wrist_image_latent": steps[:, 1]}, [frames])


def test_demo_thresholds_let_every_demo_complete_every_stage():
    generator = torch.Generator().manual_seed(0)
    demos = [demo_episode(generator) for _ in range(5)]
    targets = {key: torch.stack([demos[0][key][3 * h + 2] for h in range(H)]) for key in demos[0].keys()}
    make = functools.partial(KeyframeProgressReward, FixedTargets(targets), horizon=H)
    thetas = demo_thresholds(make(), demos)
    assert len(thetas) == H and all(-1 < theta <= 1 for theta in thetas)
    calibrated = make(threshold=thetas)
    assert all(keyframe_progress(demo, calibrated)[0][-1] == H for demo in demos)
    # each theta is the lowest, over the demos, of the similarity at their best in-order match (brute force here)
    curves = [make().similarities(demo[1:], TensorDict(targets).unsqueeze(0)) for demo in demos]
    best = [
        max(itertools.combinations(range(len(c)), H), key=lambda t: sum(c[t[h], h] for h in range(H))) for c in curves
    ]
    expected = [min(float(c[t[h], h]) for c, t in zip(curves, best)) for h in range(H)]
    assert thetas == pytest.approx(expected, abs=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        demo_thresholds(make(), [])
    with pytest.raises(ValueError, match="frames after its first"):
        demo_thresholds(make(), [demos[0][:H]])
