"""The online recipe and the whole pipeline at toy sizes; checkpoints restore the learner exactly."""

import dataclasses
import json
import os
import signal

import kf_lab
from kf_robot import RobotError, RobotServer, ServerConfig, SimulatedRobotBackend

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint, GlobalRNGState
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.objectives import SoftUpdate

from kf_recipes import factories
from kf_torchrl.data import DemoOnlineReplay
from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, VQConfig, save_checkpoint
from kf_torchrl.modules import (
    ConsistencyActor,
    EnsembleCritic,
    GeneratorConfig,
    GeneratorTargets,
    KeyframeGenerator,
    LatentBackbone,
    TaskEmbedding,
)
from kf_torchrl.objectives import ConRFTLoss
from kf_torchrl.runs import machine_record
from kf_torchrl.transforms import DEFAULT_RULE, FixedTargets, KeyframeProgressReward


def learner(seed):
    torch.manual_seed(seed)
    backbone = lambda: LatentBackbone(("z",), (6,), None, projection_dim=4)  # noqa: E731
    loss = ConRFTLoss(ConsistencyActor(backbone(), 2, hidden=(16,)), EnsembleCritic(backbone(), 2, hidden=(16,)))
    optimiser = torch.optim.Adam(loss.parameters(), lr=1e-2)
    replay = DemoOnlineReplay(demo_capacity=64, online_capacity=32, batch_size=16)
    return loss, optimiser, replay, SoftUpdate(loss, tau=0.1)


def transitions(n, intervened):
    return TensorDict(
        {
            "z": torch.randn(n, 6),
            "action": torch.rand(n, 2) * 2 - 1,
            "intervened": torch.full((n, 1), intervened),
            "next": {
                "z": torch.randn(n, 6),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def step(loss, optimiser, replay, updater):
    out = loss(replay.sample())
    optimiser.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    optimiser.step()
    updater.step()


def test_checkpoint_restores_networks_optimiser_buffers_and_rng_so_training_continues_identically(tmp_path):
    loss, optimiser, replay, updater = learner(0)
    replay.add_demos(transitions(20, True))
    replay.extend(transitions(40, False))  # overflows the online buffer: the FIFO cursor must be restored too
    for _ in range(3):
        step(loss, optimiser, replay, updater)
    Checkpoint(loss=loss, optimiser=optimiser, replay=replay, rng=GlobalRNGState()).save(tmp_path / "ckpt")

    restored = learner(1)  # different initial weights: everything must come from the checkpoint
    Checkpoint(loss=restored[0], optimiser=restored[1], replay=restored[2], rng=GlobalRNGState()).load(
        tmp_path / "ckpt"
    )
    assert (restored[2].num_demo, restored[2].num_online) == (replay.num_demo, replay.num_online) == (20, 32)
    original_state = {k: v.clone() for k, v in loss.state_dict().items()}
    for k, v in restored[0].state_dict().items():
        torch.testing.assert_close(v, original_state[k], rtol=0, atol=0)

    more = transitions(5, False)
    torch.manual_seed(7)
    replay.extend(more)
    step(loss, optimiser, replay, updater)
    torch.manual_seed(7)
    restored[2].extend(more)
    step(*restored)
    for (k, a), b in zip(loss.state_dict().items(), restored[0].state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=f"{k} differs after one more update")


def test_q_weight_warms_up_linearly_then_stays():
    cfg = factories.OnlineConfig(q_weight=1.0, q_warmup_frames=1000)
    assert [factories.q_weight_at(frames, cfg) for frames in (0, 250, 1000, 5000)] == [0.0, 0.25, 1.0, 1.0]
    assert factories.q_weight_at(0, factories.OnlineConfig(q_weight=0.5)) == 0.5  # no warm-up: full weight at once
    with pytest.raises(ValueError, match="q_warmup_frames"):
        factories.OnlineConfig(q_warmup_frames=-1)


def test_a_resumed_run_must_keep_its_settings_but_may_change_its_budget(recipe, tmp_path):
    online = recipe("train_online")
    cfg = factories.OnlineConfig(run_dir=tmp_path / "run", output_dir=tmp_path / "out")
    saved = factories.settings(cfg)
    factories.check_resumable(
        factories.OnlineConfig(
            run_dir=tmp_path / "run" / ".." / "run",
            output_dir=tmp_path / "moved",
            frames=24_000,
            threads=1,
            encoder_runtime="onnxruntime",
            resume=True,
        ),
        saved,
    )
    with pytest.raises(ValueError, match="encoder_runtime must be one of"):
        factories.OnlineConfig(encoder_runtime="tensorrt")
    with pytest.raises(ValueError, match=r"reward: 'keyframe' there, 'sparse' now"):
        factories.check_resumable(factories.OnlineConfig(run_dir=tmp_path / "run", reward="sparse"), saved)
    with pytest.raises(ValueError, match="intervention"):  # nested settings count too
        factories.check_resumable(
            factories.OnlineConfig(
                run_dir=tmp_path / "run", intervention=factories.InterventionConfig(tool_patience=2)
            ),
            saved,
        )
    # what the run reads is checked by content: artefacts moved, or made again where their checkpoints record other
    # paths, resume; other weights or other metadata do not
    model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
    encoder = save_checkpoint(model, tmp_path / "run" / "encoder" / "encoder.pt", extra={"demos_path": "run/demos"})
    saved = factories.settings(cfg)
    moved = save_checkpoint(
        model, tmp_path / "moved_run" / "encoder" / "encoder.pt", extra={"demos_path": "/elsewhere/demos"}
    )
    assert moved.read_bytes() != encoder.read_bytes()
    factories.check_resumable(factories.OnlineConfig(run_dir=tmp_path / "moved_run"), saved)
    save_checkpoint(model, moved, extra={"demos_path": "run/demos", "seed": 1})
    with pytest.raises(ValueError, match="inputs"):
        factories.check_resumable(factories.OnlineConfig(run_dir=tmp_path / "moved_run"), saved)
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    save_checkpoint(model, encoder, extra={"demos_path": "run/demos"})
    with pytest.raises(ValueError, match="inputs"):
        factories.check_resumable(cfg, saved)
    factories.check_resumable(cfg, saved, check_inputs=False)
    (tmp_path / "old" / "checkpoint").mkdir(parents=True)  # a run from before settings.json: not resumed blindly
    with pytest.raises(ValueError, match="no settings.json"):
        online.main(
            factories.OnlineConfig(run_dir=tmp_path / "run", output_dir=tmp_path / "old", resume=True, wandb=False)
        )


def test_interveners_by_name():
    assert isinstance(
        factories.make_intervener(factories.OnlineConfig(intervener="none"), env=None), factories.NoIntervention
    )
    with pytest.raises(ValueError, match="intervener must be one of"):
        factories.OnlineConfig(intervener="joystick")
    try:
        import pynput  # noqa: F401
    except ImportError:  # not installed here: the keyboard intervener says what it needs
        with pytest.raises(ImportError, match="pynput"):
            factories.make_intervener(factories.OnlineConfig(intervener="keyboard"), env=None)


def test_the_budgeted_condition_is_a_setting_of_the_run(tmp_path):
    """Assisted (the default) has no budget; budgeted has its shares of --frames; the condition and the budget are
    settings a resumed run must keep (its --frames may grow, and the budget with it); a person is not budgeted."""
    assert factories.intervention_budget(factories.OnlineConfig()) is None
    cfg = factories.OnlineConfig(run_dir=tmp_path, condition="budgeted", frames=24_000)
    budget = factories.intervention_budget(cfg)
    assert (budget.total_steps, budget.until_step, budget.spent) == (2400, 12_000, 0)
    saved = factories.settings(cfg, inputs=False)
    assert list(saved)[list(saved).index("intervention") + 1 : list(saved).index("eval_ema")] == [
        "condition",
        "human_budget",
        "human_until",
    ]
    factories.check_resumable(dataclasses.replace(cfg, frames=48_000), saved, check_inputs=False)
    for change in ({"condition": "assisted"}, {"human_budget": 0.2}, {"human_until": 1.0}):
        with pytest.raises(ValueError, match=next(iter(change))):
            factories.check_resumable(dataclasses.replace(cfg, **change), saved, check_inputs=False)
    for bad in ({"condition": "unlimited"}, {"human_budget": 1.5}, {"human_until": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            factories.OnlineConfig(**bad)
    with pytest.raises(ValueError, match="simulated human"):
        factories.OnlineConfig(condition="budgeted", intervener="keyboard")


def test_the_recipe_env_declares_every_key_it_writes():
    """``check_env_specs`` on the online env (lab task, latents, pooled latents, reward): the info keys the
    intervener and the evaluation read keep their declared shapes inside a collector's preallocated batch."""
    encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))
    cfg = factories.OnlineConfig(reward="sparse")
    env = factories.make_env(cfg, encoder, factories.make_reward(cfg, None, {}, seed=0), sizes=(16, 16))
    try:
        check_env_specs(env, seed=0)
        assert env.rollout(3)["next", "is_success"].shape == (3, *env.observation_spec["is_success"].shape)
    finally:
        env.close()


def test_the_stage_observation_reaches_the_learner_through_declared_specs():
    """With ``stage_observation`` (and the episode rule) the recipe env declares the stage and the similarities to
    every target, the actor's and critic's backbones read the stage, and the replay keeps what CRM relabels from."""
    encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))
    cfg = factories.OnlineConfig(stage_observation=True, crm=True, episode_rule=True)
    horizon, dim = 3, encoder.latent_dim
    targets = FixedTargets({key: torch.rand(horizon, dim) for key in factories.VIEWS})
    reward = KeyframeProgressReward.from_preset(
        cfg.task, targets, horizon=horizon, terminate_on_success=cfg.episode_rule
    )
    env = factories.make_env(cfg, encoder, reward, sizes=(16, 16))
    actor, loss = factories.make_learner(cfg, encoder, torch.zeros(4), horizon)
    try:
        check_env_specs(env, seed=0)
        assert env.observation_spec["keyframe_similarities"].shape[-1] == horizon
        rollout = env.rollout(3, actor)
    finally:
        env.close()
    for backbone in (actor.backbone, loss.qvalue_network.backbone):
        assert "keyframe_stage" in backbone.in_keys and backbone.num_stages == horizon + 1
    rollout["intervened"] = torch.zeros(3, 1, dtype=torch.bool)  # what InterventionPolicy adds in the recipe
    stored = rollout.select(*factories.stored_keys(cfg))
    assert stored["next", "keyframe_similarities"].shape == (3, horizon) and "keyframe_stage" in stored.keys()
    relabelled = reward.relabel_machine_state(stored.clone(), stage=torch.full((3, 1), horizon))
    assert (relabelled["next", "keyframe_success"]).all() and (relabelled["next", "terminated"]).all()
    assert factories.stored_keys(factories.OnlineConfig()) == factories.STORED  # defaults: today's replay
    for bad in (
        {"crm": True},
        {"stage_observation": True, "reward": "sparse"},
        {"episode_rule": True, "reward": "sparse"},
    ):
        with pytest.raises(ValueError):
            factories.OnlineConfig(**bad)


def test_the_evaluation_env_of_a_learner_blind_to_the_stage_has_no_reward_and_the_same_episodes():
    """The keyframe reward changes no action of a learner that does not observe the stage: its evaluation env
    leaves the reward out, and the deterministic episodes are those of the env with the reward."""
    encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))
    cfg, horizon = factories.OnlineConfig(), 3
    targets = FixedTargets({key: torch.rand(horizon, encoder.latent_dim) for key in factories.VIEWS})
    with_reward = factories.make_env(
        cfg, encoder, KeyframeProgressReward.from_preset(cfg.task, targets, horizon=horizon), sizes=(16, 16)
    )
    evaluation = factories.make_evaluation_env(cfg, encoder, None, {}, sizes=(16, 16))
    torch.manual_seed(0)
    actor, _ = factories.make_learner(cfg, encoder, torch.zeros(4), horizon)
    rollouts = []
    try:
        assert not any(isinstance(t, KeyframeProgressReward) for t in evaluation.transform)
        check_env_specs(evaluation, seed=0)
        for env in (with_reward, evaluation):
            env.set_seed(7)
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                rollouts.append(env.rollout(6, actor, break_when_any_done=True))
    finally:
        with_reward.close()
        evaluation.close()
    assert "keyframe_stage" in rollouts[0]["next"].keys() and "keyframe_stage" not in rollouts[1]["next"].keys()
    for key in ("action", ("next", "proprio"), ("next", "stage"), ("next", "is_success")):
        torch.testing.assert_close(rollouts[0][key], rollouts[1][key], rtol=0, atol=0)
    assert rollouts[0]["action"].std() > 0  # the actor acted


def test_the_target_source_validated_reads_the_generators_evaluation(tmp_path):
    """``validated`` picks the mean sequence where the generator's held-out evaluation scores it higher, the
    generator otherwise, and counts the evaluation among the run's inputs; a missing evaluation is an error."""
    cfg = factories.OnlineConfig(run_dir=tmp_path, target_source="validated")
    evaluation = factories.generator_evaluation_path(cfg)
    with pytest.raises(FileNotFoundError, match="evaluation.json"):
        factories.reward_target_source(cfg)
    evaluation.parent.mkdir(parents=True)
    for generated, mean, picked in ((0.6, 0.7, "mean_sequence"), (0.8, 0.7, "generator")):
        table = {"generator": [generated] * 8, "nearest demo": [0.9] * 8, "mean sequence": [mean] * 8}
        evaluation.write_text(json.dumps({"similarity": table}))
        assert factories.reward_target_source(cfg) == picked
    assert factories.input_files(cfg)["generator_evaluation"] == evaluation
    assert "generator_evaluation" not in factories.input_files(factories.OnlineConfig(run_dir=tmp_path))
    assert factories.reward_target_source(factories.OnlineConfig(target_source="mean_sequence")) == "mean_sequence"
    with pytest.raises(ValueError, match="target_source"):
        factories.OnlineConfig(target_source="nearest")
    generator = KeyframeGenerator(GeneratorConfig(latent_dims=(4, 4), width=8, layers=1), TaskEmbedding(["go"], dim=2))
    extra = {"instruction": "go", "latent_centre": None}
    mean = {key: torch.rand(8, 4) for key in factories.VIEWS}
    cfg = factories.OnlineConfig()
    assert isinstance(factories.make_reward(cfg, generator, extra, 0).target_source, GeneratorTargets)
    assert isinstance(
        factories.make_reward(cfg, generator, extra | {"mean_sequence": mean}, 0).target_source, FixedTargets
    )
    frames = {key: torch.randn(30, 4) for key in factories.VIEWS}  # 1 channel x 4 cells
    rule = factories.OnlineConfig(stage_rule="kf_torchrl")
    reward = factories.make_reward(rule, generator, extra | {"demo_latents": frames, "grid_cells": 4}, 0)
    assert reward.threshold == DEFAULT_RULE["threshold"] and all(m.sum() == 2 for m in reward.cell_masks.values())
    assert factories.make_reward(cfg, generator, extra, 0).cell_masks is None  # the paper's rule


@pytest.mark.parametrize(
    "kwargs",
    [
        {"generators": ("uniform",)},
        {"generators": ("keyframes", "random")},
        {"encoder_threads": 0},
        {"encoder_time_contrastive_weight": -1.0},
    ],
)
def test_pipeline_rejects_bad_settings(recipe, kwargs):
    with pytest.raises(ValueError):
        recipe("pipeline").Config(**kwargs)


@pytest.mark.slow
def test_pipeline_end_to_end_and_resume_loses_no_transition(tmp_path, recipe, monkeypatch):
    """Demos -> encoder -> generator and wrist encoder -> online HIL-ConRFT -> evaluation on the main job's task, at
    toy sizes, then a resumed run."""
    pipeline, online = recipe("pipeline"), recipe("train_online")
    small = dict(
        frames=200,
        frames_per_batch=50,
        offline_updates=5,
        batch_size=32,
        hidden=(32, 32),
        eval_every=100,
        eval_episodes=1,
        final_eval_episodes=1,
        checkpoint_every=100,
        wandb=False,
        threads=1,
    )
    summary = pipeline.main(
        pipeline.Config(
            demos=2,
            image_size=48,
            wrist_image_size=32,
            encoder_steps=20,
            generator_steps=10,
            holdout_demos=1,
            wrist_updates=5,
            online=factories.OnlineConfig(**small, calql_weight=1.0),
            output_dir=tmp_path / "run",
        )
    )
    assert summary["frames"] == 200 and 0.0 <= summary["final_success_rate"] <= 1.0
    task = kf_lab.TASKS[pipeline.Config.task]  # each failed evaluation episode: its stage and latched failures
    failed = summary["final_failed_episodes"]
    assert len(failed) == round((1 - summary["final_success_rate"]) * summary["final_eval_episodes"])
    assert all(
        row["stage"] in (*task.stages, "done") and set(row["failure_modes"]) <= set(task.failure_modes)
        for row in failed
    )
    out = tmp_path / "run" / "online"
    assert (out / "curves.png").stat().st_size > 0
    video = iio.imread(out / "eval_episode.gif")  # the first final-evaluation episode, front above wrist view
    assert video.shape[0] == summary["final_episode_length"] + 1 and video.shape[1] == 48 + 32
    assert (out / "summary.md").read_text().startswith("| task |")
    history = json.loads((out / "history.json").read_text())
    assert any("eval/success_rate" in row for row in history)
    assert np.isfinite(history[0]["train/calql_loss"])  # the offline stage ran with Cal-QL
    rates = [row["train/intervention_rate"] for row in history if "train/intervention_rate" in row]
    assert rates and all(0.0 <= r <= 1.0 for r in rates)

    # A second invocation with a larger budget resumes: it continues from 200 steps and stores every new step,
    # here with the encoder in ONNX Runtime (a change of how, not what, it computes).
    resumed = online.main(
        factories.OnlineConfig(
            **{**small, "frames": 300},
            calql_weight=1.0,
            task=pipeline.Config.task,
            wrist_encoder=True,
            run_dir=tmp_path / "run",
            output_dir=out,
            resume=True,
            encoder_runtime="onnxruntime",
        )
    )
    assert resumed["frames"] == 300
    # the machine of each start and resume, beside the settings
    assert json.loads((out / "machine.json").read_text()) == [machine_record()] * 2
    with pytest.raises(ValueError, match="other settings"):  # resuming it as another method is refused
        online.main(
            factories.OnlineConfig(
                **{**small, "frames": 400},
                calql_weight=1.0,
                task=pipeline.Config.task,
                wrist_encoder=True,
                run_dir=tmp_path / "run",
                output_dir=out,
                resume=True,
                reward="sparse",
            )
        )
    made = dict(demos=2, image_size=48, wrist_image_size=32, encoder_steps=20, output_dir=tmp_path / "run")
    for other in ({"encoder": VQConfig(hidden_channels=(16, 32, 32))}, {"encoder_time_contrastive_weight": 0.5}):
        # nor an encoder other than the one there, or one trained without the time-contrastive term asked for
        with pytest.raises(ValueError, match="time-contrastive weight 0.0, not .* pick another --output-dir"):
            pipeline.prepare(pipeline.Config(**made, **other))
    replay = DemoOnlineReplay(demo_capacity=1, online_capacity=1)
    progress = json.loads((out / "progress.json").read_text())
    assert progress["frames"] == 300
    components = Checkpoint(replay=replay)
    with pytest.raises(Exception, match="capacity"):  # capacities are checked before anything is replaced
        components.load(out / "checkpoint", components=["replay"])
    meta = json.loads(next((out / "checkpoint").rglob("demo_online_replay.json")).read_text())
    assert meta["counts"]["online"] == 300

    # The same recipe on a robot: RobotEnv over the protocol to a server whose arm is the simulated task.
    # The server never closes its backend (whoever made it does): a backend left to the garbage collector closes
    # its renderer off the thread that made it (EGL_BAD_ACCESS).
    backend = SimulatedRobotBackend(image_size=48, wrist_image_size=32)
    server = RobotServer(backend, ServerConfig(port=0)).start()
    try:
        robot = online.main(
            factories.OnlineConfig(
                **{**small, "frames": 100},
                robot_port=server.port,
                intervener="none",
                run_dir=tmp_path / "run",
                output_dir=tmp_path / "robot",
            )
        )
    finally:
        server.close()
        backend.close()
    assert robot["frames"] == 100 and 0.0 <= robot["final_success_rate"] <= 1.0
    assert all(row["failure_modes"] == [] for row in robot["final_failed_episodes"])  # no ground truth on a robot
    with pytest.raises(ValueError, match="scripted intervener needs the simulator"):
        factories.OnlineConfig(robot_port=1234)

    # A robot that dies mid-run: a clear error, and the checkpoint holds every transition the buffers had.
    class DyingArm(SimulatedRobotBackend):
        applies = 0

        def apply(self, *args, **kwargs):
            DyingArm.applies += 1
            if DyingArm.applies > 400:  # past the offline evaluation (<= 150 steps) and several online batches
                raise RuntimeError("the arm's controller crashed")
            return super().apply(*args, **kwargs)

    backend = DyingArm(image_size=48, wrist_image_size=32)
    server = RobotServer(backend, ServerConfig(port=0)).start()
    try:
        with pytest.raises(RobotError):
            online.main(
                factories.OnlineConfig(
                    **{**small, "frames": 1000, "eval_every": 1000},
                    robot_port=server.port,
                    intervener="none",
                    run_dir=tmp_path / "run",
                    output_dir=tmp_path / "dying",
                )
            )
    finally:
        server.close()
        backend.close()
    progress = json.loads((tmp_path / "dying" / "progress.json").read_text())
    meta = json.loads(next((tmp_path / "dying" / "checkpoint").rglob("demo_online_replay.json")).read_text())
    assert progress["frames"] >= 250 and meta["counts"]["online"] == progress["frames"]

    # A run stopped with SIGTERM (kill, a scheduler) saves on the way out as well: here the signal comes after the
    # second collector batch, and the handler is the caller's again afterwards.
    def stopped_at(frames, cfg):  # the recipe calls it once per batch, after counting the batch
        if frames >= 100:
            os.kill(os.getpid(), signal.SIGTERM)
        return q_weight_at(frames, cfg)

    q_weight_at, handler = factories.q_weight_at, signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(factories, "q_weight_at", stopped_at)
    with pytest.raises(SystemExit):
        online.main(
            factories.OnlineConfig(
                **{**small, "frames": 1000, "eval_every": 1000},
                run_dir=tmp_path / "run",
                output_dir=tmp_path / "stopped",
            )
        )
    monkeypatch.setattr(factories, "q_weight_at", q_weight_at)
    assert signal.getsignal(signal.SIGTERM) is handler
    progress = json.loads((tmp_path / "stopped" / "progress.json").read_text())
    meta = json.loads(next((tmp_path / "stopped" / "checkpoint").rglob("demo_online_replay.json")).read_text())
    assert progress["frames"] == meta["counts"]["online"] == 100

    # Swapping the loss is one config change: HIL-SERL's SAC on the same observations, with the sparse reward.
    sac = online.main(
        factories.OnlineConfig(
            **{**small, "frames": 100},
            loss="sac",
            reward="sparse",
            run_dir=tmp_path / "run",
            output_dir=tmp_path / "sac",
        )
    )
    assert sac["loss"] == "sac" and sac["frames"] == 100

    # The reward machine's options together: the learner observes the stage, trains on CRM-relabelled batches, and
    # episodes end when all H stages are completed (or on the env's success); episodes.json says what ended each.
    staged = online.main(
        factories.OnlineConfig(
            **{**small, "frames": 100},
            stage_observation=True,
            crm=True,
            episode_rule=True,
            run_dir=tmp_path / "run",
            output_dir=tmp_path / "staged",
        )
    )
    assert staged["frames"] == 100
    ended = [row["ended_by"] for row in json.loads((tmp_path / "staged" / "episodes.json").read_text())]
    assert set(ended) <= {"stages", "success", "time_limit"}
    assert all(row["ended_by"] in ("success", "time_limit") for row in json.loads((out / "episodes.json").read_text()))

    # The keyframe reward with the env's success completing the stages (not the paper's): a demo that succeeds
    # earns the whole bonus, however many of its targets it matched.
    verified = factories.OnlineConfig(**small, reward="keyframe_verified", run_dir=tmp_path / "run")
    encoder, generator, extra, demos, _ = factories.load_inputs(verified)
    rows = factories.demo_buffer_rows(
        demos, encoder, factories.make_reward(verified, generator, extra, seed=0), verified
    )
    ends = (rows["next", "done"].reshape(-1).nonzero().flatten() + 1).tolist()
    episodes = [
        (rows[start:end]["next", "reward"].sum().item(), end - start, rows[end - 1]["next", "terminated"].item())
        for start, end in zip([0, *ends[:-1]], ends)
    ]
    assert len(episodes) == 2 and any(terminated for *_, terminated in episodes)
    for total, length, terminated in episodes:
        if terminated:
            assert total == pytest.approx(10.0 - 0.05 * length, abs=1e-4)

    # The actor/learner split of the recipe (the learner in a Ray process) on the same inputs: the learner keeps
    # to the recipe's update-to-data ratio however fast it is.
    split = recipe("train_actor_learner")
    result = split.main(
        split.Config(
            online=factories.OnlineConfig(**small, run_dir=tmp_path / "run"), frames=100, output_dir=tmp_path / "split"
        )
    )
    assert result["frames"] == result["delivered"] == 100
    assert small["offline_updates"] <= result["learner_updates"] <= small["offline_updates"] + 100
    assert 0.0 <= result["final_success_rate"] <= 1.0
