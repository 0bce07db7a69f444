"""The recipes starting from a LeRobot dataset: collect_demos --from-lerobot / --to-lerobot, and the pipeline's
stages 1-3 trained from an imported dataset (``--demos-from-lerobot``)."""

import json

import numpy as np
import pytest
import torch

from kf_recipes.factories import generator_path
from kf_torchrl.data import DemoWriter, export_lerobot, load_demos, make_episode
from kf_torchrl.encoders import load_checkpoint
from kf_torchrl.modules import load_generator

pytest.importorskip("pyarrow", reason="the lerobot extra")
pytest.importorskip("pandas", reason="the lerobot extra")


def lab_like_demos(path, task="petri_dish_delidding"):
    """Two episodes with the lab's shapes (7-d proprio and action, two cameras), recorded by something else."""
    rng = np.random.default_rng(0)
    with DemoWriter(path, metadata={"task": task, "instruction": "lift the lid off", "control_hz": 10}) as writer:
        for steps in (4, 6):
            observations = [
                {
                    "image": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
                    "wrist_image": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
                    "proprio": rng.normal(size=7).astype(np.float32),
                }
                for _ in range(steps + 1)
            ]
            writer.add_episode(make_episode(observations, rng.uniform(-1, 1, (steps, 7)), np.zeros(steps), True))
    return load_demos(path)


def test_collect_demos_imports_a_lerobot_dataset_and_exports_one(tmp_path, recipe):
    collect = recipe("collect_demos")
    demos = lab_like_demos(tmp_path / "theirs")
    dataset = export_lerobot(demos, tmp_path / "lerobot")
    config = collect.Config(from_lerobot=dataset, output=tmp_path / "demos", to_lerobot=tmp_path / "again")
    imported = load_demos(collect.main(config))
    assert imported.lengths == demos.lengths and all(
        torch.equal(a["image"], b["image"]) for a, b in zip(demos, imported)
    )
    assert imported.metadata["instruction"] == "lift the lid off"  # the dataset's task, not the lab's wording
    assert imported.metadata["stages"] == ["Reach", "Grasp", "Lift", "Relocate"]  # filled in from the lab task
    assert imported.camera_sizes == (16, 8)  # the dataset's cameras, whatever --image-size says
    assert json.loads((tmp_path / "again" / "meta" / "info.json").read_text())["total_frames"] == 12

    with pytest.raises(ValueError, match="holds demos of tip_attachment, not of petri_dish_delidding"):
        collect.main(
            collect.Config(
                from_lerobot=export_lerobot(lab_like_demos(tmp_path / "tip", "tip_attachment"), tmp_path / "tip_lr"),
                output=tmp_path / "refused",
            )
        )
    with pytest.raises(ValueError, match="steps at 10 fps .* the dataset has 30 fps"):
        collect.main(
            collect.Config(from_lerobot=export_lerobot(demos, tmp_path / "fast", fps=30), output=tmp_path / "refused")
        )
    assert not (tmp_path / "refused").exists()


@pytest.mark.slow
def test_the_pipeline_trains_from_an_imported_dataset(tmp_path, recipe):
    """Scripted demos exported to LeRobot, then the pipeline's stages 1-3 from that dataset alone, at toy sizes."""
    collect, pipeline = recipe("collect_demos"), recipe("pipeline")
    collect.main(collect.Config(demos=3, image_size=48, wrist_image_size=32, output=tmp_path / "scripted"))
    dataset = export_lerobot(tmp_path / "scripted", tmp_path / "lerobot")
    sizes = dict(
        task="petri_dish_delidding",  # the collected demos' task
        wrist_pixels=0,
        encoder_steps=5,
        generator_steps=5,
        holdout_demos=1,
        output_dir=tmp_path / "run",
    )
    run = pipeline.prepare(pipeline.Config(demos_from_lerobot=dataset, **sizes))
    demos, scripted = load_demos(run / "demos"), load_demos(tmp_path / "scripted")
    assert demos.lengths == scripted.lengths and demos.camera_sizes == (48, 32)
    assert all(
        torch.equal(a["image"], b["image"]) and torch.equal(a["stage"], b["stage"]) for a, b in zip(demos, scripted)
    )
    assert json.loads((run / "commands" / "collect_demos.json").read_text())["from_lerobot"] == str(dataset.resolve())
    assert load_checkpoint(run / "encoder" / "encoder.pt") is not None
    _, extra = load_generator(generator_path(run, "keyframes"), return_extra=True)
    assert extra["instruction"] == scripted.metadata["instruction"]
    with pytest.raises(ValueError, match="do not come from the scripted demonstrator"):
        pipeline.prepare(pipeline.Config(**sizes))
