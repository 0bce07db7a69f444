"""The wrist encoder: trained by BC on the demos, saved, then read frozen by the online run's env, learner and
replay."""

import importlib
import json
import shutil

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from kf_recipes import factories
from kf_torchrl.modules import load_pixel_encoder

TASK = "tip_attachment"  # the run_dir fixture's task


@pytest.fixture(scope="module")
def trained(run_dir):
    """The toy artefacts with a wrist encoder trained for three updates."""
    train = importlib.import_module("kf_recipes.train_wrist_encoder")
    summary = train.main(train.Config(run_dir=run_dir, side=16, updates=3, threads=1))
    return run_dir, summary


def test_the_wrist_encoder_is_saved_with_its_settings(trained):
    run_dir, summary = trained
    encoder, extra = load_pixel_encoder(factories.wrist_encoder_path(run_dir), return_extra=True)
    assert extra == {"task": TASK, "side": 16, "updates": 3, "seed": 0}
    assert encoder.side == 16 and encoder.bottleneck and not any(p.requires_grad for p in encoder.parameters())
    assert len(summary["bc_loss_every_100_updates"]) == 1 and summary["bc_loss_every_100_updates"][0] > 0
    recorded = json.loads((factories.wrist_encoder_path(run_dir).parent / "summary.json").read_text())
    assert recorded["side"] == 16 and recorded["task"] == TASK


def test_an_online_run_reads_the_frozen_features_through_declared_specs(trained):
    """The env declares and writes the features at reset and every step, they are the frozen encoder's output on
    the wrist image, the actor's and critic's backbones read them, and the replay and the demo rows keep them."""
    run_dir, _ = trained
    cfg = factories.OnlineConfig(task=TASK, run_dir=run_dir, wrist_encoder=True, reward="sparse", hidden=(8,))
    encoder, generator, extra, demos, task_vector = factories.load_inputs(cfg)
    assert "wrist_encoder" in factories.input_fingerprints(cfg)
    env = factories.make_env(cfg, encoder, factories.make_reward(cfg, generator, extra, seed=0), demos.camera_sizes)
    actor, loss = factories.make_learner(cfg, encoder, task_vector)
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(3, actor)
    finally:
        env.close()
    wrist = factories.load_wrist_encoder(cfg)
    with torch.no_grad():
        expected = wrist(rollout.select("wrist_image"))[factories.WRIST_FEATURES]
    torch.testing.assert_close(rollout[factories.WRIST_FEATURES], expected)  # one frame at a time there: rounding
    assert rollout["next", factories.WRIST_FEATURES].shape == (3, wrist.module.out_dim)
    for backbone in (actor.backbone, loss.qvalue_network.backbone):
        assert factories.WRIST_FEATURES in backbone.in_keys
    assert factories.WRIST_FEATURES in factories.stored_keys(cfg)
    assert ("next", factories.WRIST_FEATURES) in factories.stored_keys(cfg)
    rows = factories.demo_buffer_rows(demos, encoder, factories.make_reward(cfg, generator, extra, seed=0), cfg)
    first = demos[0].to_tensordict()
    with torch.no_grad():
        frames = wrist(first.select("wrist_image"))[factories.WRIST_FEATURES]
    assert torch.equal(rows[: len(first) - 1][factories.WRIST_FEATURES], frames[:-1])
    assert torch.equal(rows[: len(first) - 1]["next", factories.WRIST_FEATURES], frames[1:])


def test_a_run_with_the_option_and_no_encoder_is_told_how_to_make_one(run_dir, tmp_path):
    cfg = factories.OnlineConfig(task=TASK, run_dir=tmp_path, wrist_encoder=True)
    with pytest.raises(FileNotFoundError, match="kf-train-wrist-encoder"):
        factories.load_wrist_encoder(cfg)
    assert factories.load_wrist_encoder(factories.OnlineConfig(run_dir=tmp_path)) is None  # off: nothing read
    train = importlib.import_module("kf_recipes.train_wrist_encoder")
    with pytest.raises(ValueError, match="multiple of 16"):
        train.Config(run_dir=run_dir, side=24)


def test_the_pipeline_stage_makes_the_wrist_encoder_once_and_refuses_another_size(trained, tmp_path):
    artefacts = importlib.import_module("kf_recipes.artefacts")
    run = tmp_path / TASK
    shutil.copytree(trained[0], run, ignore=shutil.ignore_patterns("wrist_encoder"))
    asked = artefacts.ArtefactsConfig(task=TASK, wrist_pixels=16, wrist_updates=2)
    artefacts.prepare_wrist_encoder(asked, run)  # as a command, its settings kept
    assert json.loads((run / "commands" / "train_wrist_encoder.json").read_text())["side"] == 16
    made = factories.wrist_encoder_path(run).stat().st_mtime_ns
    artefacts.prepare_wrist_encoder(asked, run)  # there already: kept
    assert factories.wrist_encoder_path(run).stat().st_mtime_ns == made
    with pytest.raises(ValueError, match="not the 32 px, 2 updates"):
        artefacts.prepare_wrist_encoder(artefacts.ArtefactsConfig(task=TASK, wrist_pixels=32, wrist_updates=2), run)
    with pytest.raises(ValueError, match="multiple of 16"):
        artefacts.ArtefactsConfig(wrist_pixels=24)
