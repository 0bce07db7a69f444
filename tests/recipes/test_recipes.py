"""Smoke runs of the recipes at tiny sizes: they must run end to end and write what they promise."""

import json

import kf_lab

import numpy as np
import pytest
import torch

from kf_torchrl.data import DemoWriter, load_demos, make_episode
from kf_torchrl.encoders import load_checkpoint
from kf_torchrl.modules import load_generator


@pytest.mark.slow
def test_scripted_rollout(tmp_path, recipe):
    rollout = recipe("scripted_rollout")
    results = rollout.main(
        rollout.Config(
            tasks=("petri_dish_delidding",), episodes=2, image_size=48, wrist_image_size=32, output_dir=tmp_path
        )
    )
    assert results["petri_dish_delidding"]["expert"]["success_rate"] == 1.0
    assert (tmp_path / "petri_dish_delidding_strip.png").stat().st_size > 0
    assert (tmp_path / "petri_dish_delidding.gif").stat().st_size > 0
    assert json.loads((tmp_path / "success_rates.json").read_text()) == results


@pytest.mark.slow
def test_collect_demos_stores_loadable_labelled_demos(tmp_path, recipe):
    collect = recipe("collect_demos")
    path = collect.main(collect.Config(demos=2, image_size=32, wrist_image_size=24, output=tmp_path / "demos"))
    demos = load_demos(path, min_length=8)
    assert len(demos) == 2 and demos.metadata["stages"] == ["Reach", "Grasp", "Lift", "Relocate"]
    assert demos.metadata["expert_version"] == kf_lab.EXPERT_VERSION  # what the artefacts check
    episode = demos[0]
    assert episode["image"].shape[1:] == (32, 32, 3) and episode["wrist_image"].shape[1:] == (24, 24, 3)
    assert episode["stage"][0] == 0 and episode["stage"][-1] == 4 and episode["is_terminal"][-1]
    with pytest.raises(FileExistsError):
        collect.main(collect.Config(demos=1, output=tmp_path / "demos"))
    assert demos.camera_sizes == (32, 24)  # what every later recipe builds its env at


def test_collect_demos_collects_the_tasks_own_count_unless_given(recipe):
    collect = recipe("collect_demos")
    assert collect.Config().demos == 20 and collect.Config(task="pipetting_protocol_wide_tolerances").demos == 40
    assert collect.Config(task="pipetting_protocol_wide_tolerances", demos=5).demos == 5
    assert collect.Config(task="pipetting_protocol_wide_tolerances").max_attempts == 120


def test_camera_sizes_names_what_the_demos_lack(tmp_path):
    with DemoWriter(tmp_path / "demos", metadata={"task": "toy", "image_size": 32}) as writer:
        writer.add_episode(
            make_episode([{"proprio": np.zeros(7, np.float32)}] * 3, np.zeros((2, 7)), np.zeros(2), terminated=True)
        )
    with pytest.raises(KeyError, match="wrist_image_size"):
        load_demos(tmp_path / "demos").camera_sizes


@pytest.mark.slow
def test_train_encoder_gives_the_same_weights_again(tmp_path, recipe):
    """The same demos and threads give the same weights: what lets another machine rebuild a kept artefact."""
    collect, train = recipe("collect_demos"), recipe("train_encoder")
    demos = collect.main(collect.Config(demos=2, image_size=32, wrist_image_size=24, output=tmp_path / "demos"))
    weights = []
    for run in ("first", "second"):
        train.main(train.Config(demos_path=demos, output_dir=tmp_path / run, steps=5, log_every=5, picture_frames=2))
        weights.append(load_checkpoint(tmp_path / run / "encoder.pt").state_dict())
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][name], weights[1][name]) for name in weights[0])
    # with the time-contrastive term: other weights, and the checkpoint says how they were made
    summary = train.main(
        train.Config(
            demos_path=demos,
            output_dir=tmp_path / "tcn",
            steps=5,
            log_every=5,
            picture_frames=2,
            time_contrastive_weight=0.5,
        )
    )
    model, extra = load_checkpoint(tmp_path / "tcn" / "encoder.pt", return_extra=True)
    assert extra["time_contrastive_weight"] == 0.5 and "loss_time_contrastive" in summary["final_train"]
    assert not all(torch.equal(weights[0][name], model.state_dict()[name]) for name in weights[0])
    assert "time_contrastive_weight" not in load_checkpoint(tmp_path / "first" / "encoder.pt", return_extra=True)[1]
    with pytest.raises(ValueError, match="threads"):
        train.Config(threads=0)


@pytest.mark.slow
def test_calibrate_difficulty(tmp_path, recipe):
    calibrate = recipe("calibrate_difficulty")
    results = calibrate.main(
        calibrate.Config(
            tasks=("tip_attachment",),
            noise_levels=(0.0,),
            expert_episodes=2,
            demos=2,
            bc_steps=20,
            eval_episodes=2,
            output_dir=tmp_path,
        )
    )
    assert results["tip_attachment"]["expert@0"] == 1.0
    assert 0.0 <= results["tip_attachment"]["BC (2 demos)"] <= 1.0
    assert (tmp_path / "calibration.md").read_text().startswith("| task |")


@pytest.mark.slow
def test_keyframe_pipeline_end_to_end(tmp_path, recipe):
    """Demos -> encoder -> keyframe table -> generator -> reward validation, at toy sizes."""
    table = recipe("keyframe_table")
    results = table.main(
        table.Config(
            tasks=("petri_dish_delidding",),
            seeds=(0,),
            demos=3,
            image_size=48,
            wrist_image_size=32,
            encoder_steps=30,
            output_dir=tmp_path / "keyframes",
        )
    )
    methods = results["petri_dish_delidding"]
    assert (
        set(methods) == {"w/ KE", "w/ KE, normalised score", "w/o KE"} and 0 <= methods["w/ KE"]["core_recall@2"] <= 1
    )
    assert (tmp_path / "keyframes" / "petri_dish_delidding.png").stat().st_size > 0
    run = tmp_path / "keyframes" / "petri_dish_delidding" / "seed0"

    generator = recipe("train_generator")
    evaluation = generator.main(
        generator.Config(
            demos_path=run / "demos",
            encoder_path=run / "encoder" / "encoder.pt",
            steps=20,
            width=32,
            layers=1,
            holdout_demos=2,
            output_dir=tmp_path / "generator" / "petri_dish_delidding" / "keyframes",
        )
    )
    assert set(evaluation["table"]) == {"generator", "nearest demo", "mean sequence"}
    assert all(len(values) == 8 for values in evaluation["table"].values())
    # trained again in a process whose global RNG is elsewhere: the same weights (what lets a kept one be rebuilt);
    # a sibling folder, so the held-out demos collected above are reused
    _ = torch.manual_seed(12345)
    trained = tmp_path / "generator" / "petri_dish_delidding"
    generator.main(
        generator.Config(
            demos_path=run / "demos",
            encoder_path=run / "encoder" / "encoder.pt",
            steps=20,
            width=32,
            layers=1,
            holdout_demos=2,
            output_dir=trained / "keyframes_again",
        )
    )
    first, again = (
        load_generator(trained / folder / "generator.pt").state_dict() for folder in ("keyframes", "keyframes_again")
    )
    assert first.keys() == again.keys() and all(torch.equal(first[name], again[name]) for name in first)


def test_a_recorded_config_starts_a_recipe_again(tmp_path):
    """``--config`` reads a config (a run's settings.json among them, less what it records beside the settings);
    later flags override it; a setting the recipe does not have is an error."""
    from kf_recipes import commands, factories

    config = factories.OnlineConfig(
        task="tip_attachment",
        frames=123,
        hidden=(16, 16),
        run_dir=tmp_path / "run",
        output_dir=tmp_path / "out",
        intervention=factories.InterventionConfig(tool_patience=2),
    )
    path = tmp_path / "settings.json"
    path.write_text(json.dumps(factories.settings(config, inputs=False) | {"inputs": {"demos": "abc"}}))
    again = commands.parse(factories.OnlineConfig, ["--config", str(path)])
    assert again == factories.OnlineConfig(**{**vars(config), "run_dir": config.run_dir.resolve()})
    assert commands.parse(factories.OnlineConfig, ["--config", str(path), "--frames", "7"]).frames == 7
    path.write_text(json.dumps({"task": "tip_attachment", "framse": 1}))
    with pytest.raises(ValueError, match=r"no setting \['framse'\]"):
        commands.parse(factories.OnlineConfig, ["--config", str(path)])


def toy_demos(path, metadata, episodes=3, length=12):
    """Demos of random 32 / 24 px frames, with the metadata given (no lab task needed)."""
    rng = np.random.default_rng(len(str(path)))
    with DemoWriter(path, metadata={"instruction": "do the toy task"} | metadata) as writer:
        for _ in range(episodes):
            observations = [
                {
                    "image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                    "wrist_image": rng.integers(0, 256, (24, 24, 3), dtype=np.uint8),
                }
                for _ in range(length)
            ]
            writer.add_episode(make_episode(observations, np.zeros((length - 1, 7)), np.zeros(length - 1), True))
    return path


def test_the_encoder_and_generator_take_the_task_from_the_demos(tmp_path, recipe):
    """Demos of a task that is not a lab task: the task comes from their metadata, the held-out demos from
    --holdout-path, the view weights are the reward's defaults (the task has no preset)."""
    encoder_recipe, generator_recipe = recipe("train_encoder"), recipe("train_generator")
    demos = toy_demos(tmp_path / "demos", {"task": "toy_task"})
    held_out = toy_demos(tmp_path / "held_out", {"task": "toy_task"}, episodes=2)
    summary = encoder_recipe.main(
        encoder_recipe.Config(
            demos_path=demos, output_dir=tmp_path / "e", steps=2, batch_size=8, log_every=1, picture_frames=2
        )
    )
    assert summary["config"]["task"] == "toy_task"
    options = {"demos_path": demos, "encoder_path": tmp_path / "e" / "encoder.pt", "steps": 2, "width": 16}
    options |= {"layers": 1, "output_dir": tmp_path / "g" / "keyframes"}
    evaluation = generator_recipe.main(generator_recipe.Config(holdout_path=held_out, **options))
    assert set(evaluation["table"]) == {"generator", "nearest demo", "mean sequence"}
    assert load_generator(evaluation["checkpoint"], return_extra=True)[1]["task"] == "toy_task"
    with pytest.raises(FileNotFoundError, match="no lab task to collect them in: give --holdout-path"):
        generator_recipe.main(generator_recipe.Config(**options))  # none beside the generator, none to collect


def test_the_encoder_and_generator_say_when_the_task_is_not_known(tmp_path, recipe):
    encoder_recipe, generator_recipe = recipe("train_encoder"), recipe("train_generator")
    for config in (encoder_recipe.Config, generator_recipe.Config):
        with pytest.raises(ValueError, match="give --task or --demos-path"):
            config()
    unlabelled = toy_demos(tmp_path / "unlabelled", {})
    with pytest.raises(ValueError, match="do not record their task: give --task"):
        encoder_recipe.main(encoder_recipe.Config(demos_path=unlabelled, output_dir=tmp_path / "e", steps=1))
    labelled = toy_demos(tmp_path / "labelled", {"task": "toy_task"})
    with pytest.raises(ValueError, match="are of 'toy_task', not of --task 'tip_attachment'"):
        generator_recipe.main(generator_recipe.Config(task="tip_attachment", demos_path=labelled, steps=1))
