"""Smoke runs of the recipes at tiny sizes: they must run end to end and write what they promise."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from kf_torchrl.data import load_demos

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def recipe(name):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_scripted_rollout(tmp_path):
    rollout = recipe("scripted_rollout")
    results = rollout.main(rollout.Config(tasks=("petri_dish_delidding",), episodes=2, image_size=48,
                                          wrist_image_size=32, output_dir=tmp_path))
    assert results["petri_dish_delidding"]["expert"]["success_rate"] == 1.0
    assert (tmp_path / "petri_dish_delidding_strip.png").stat().st_size > 0
    assert (tmp_path / "petri_dish_delidding.gif").stat().st_size > 0
    assert json.loads((tmp_path / "results.json").read_text()) == results


@pytest.mark.slow
def test_collect_demos_stores_loadable_labelled_demos(tmp_path):
    collect = recipe("collect_demos")
    path = collect.main(collect.Config(demos=2, image_size=32, wrist_image_size=24, output=tmp_path / "demos"))
    demos = load_demos(path, min_length=8)
    assert len(demos) == 2 and demos.metadata["stages"] == ["Reach", "Grasp", "Lift", "Relocate"]
    episode = demos[0]
    assert episode["image"].shape[1:] == (32, 32, 3) and episode["wrist_image"].shape[1:] == (24, 24, 3)
    assert episode["stage"][0] == 0 and episode["stage"][-1] == 4 and episode["is_terminal"][-1]
    with pytest.raises(FileExistsError):
        collect.main(collect.Config(demos=1, output=tmp_path / "demos"))


@pytest.mark.slow
def test_calibrate_difficulty(tmp_path):
    calibrate = recipe("calibrate_difficulty")
    results = calibrate.main(calibrate.Config(tasks=("tip_attachment",), noise_levels=(0.0,), expert_episodes=2,
                                              demos=2, bc_steps=20, eval_episodes=2, output_dir=tmp_path))
    assert results["tip_attachment"]["expert@0"] == 1.0
    assert 0.0 <= results["tip_attachment"]["BC (2 demos)"] <= 1.0
    assert (tmp_path / "calibration.md").read_text().startswith("| task |")
