"""The reward agreement recipe: a finished run's actor rolled out, its episodes relabelled at several thresholds."""

import dataclasses
import json

import numpy as np
import pytest
import torch

TASK = "tip_attachment"  # the shortest episodes


@pytest.mark.slow
def test_scores_a_finished_runs_episodes_at_every_threshold(recipe, tmp_path, toy_sizes):
    benchmark, pipeline, agreement = recipe("benchmark"), recipe("pipeline"), recipe("reward_agreement")
    sweep = benchmark.Config(
        tasks=(TASK,),
        methods=("ours",),
        budget="smoke",
        workers=1,
        artefacts_dir=tmp_path / "artefacts",
        output_dir=tmp_path / "benchmark",
        pipeline=pipeline.Config(**toy_sizes, wrist_pixels=0),
    )
    benchmark.main(sweep)
    cfg = agreement.Config(
        task=TASK,
        method="ours",
        sweep_dir=sweep.output_dir,  # the run's settings (budget, artefacts) are read there
        thresholds=(0.3, 0.95),
        episodes=3,
        output_dir=tmp_path / "agreement",
    )
    assert cfg.thresholds == (0.3, 0.8, 0.95)  # the task's preset is added
    results = agreement.main(cfg)

    # At the env's own theta the offline relabel gives the online returns (main also raises if not).
    rows = results["thresholds"]
    assert np.allclose([row["return"] for row in rows[0.8]["keyframe"]["episodes"]], results["online_returns"])
    # A higher theta never reaches a stage sooner, so never more stages.
    stages = np.array([[row["stages"] for row in rows[theta]["keyframe"]["episodes"]] for theta in cfg.thresholds])
    assert (np.diff(stages, axis=0) <= 0).all()
    # The verified success pays a success the whole bonus and changes nothing for a failure.
    for theta in cfg.thresholds:
        for ok, plain, verified in zip(
            results["success"], rows[theta]["keyframe"]["episodes"], rows[theta]["verified"]["episodes"]
        ):
            assert verified["bonus"] == pytest.approx(10.0 if ok else plain["bonus"], abs=1e-4)
        assert all(0 <= row["bonus"] <= 10 + 1e-4 for row in rows[theta]["keyframe"]["episodes"])

    assert (cfg.output_dir / "agreement.md").read_text().startswith("| theta |")
    # Seeded: the same rollouts, exploration noise included, so the same table every time; also from the sweep's
    # folder moved elsewhere (the run is found where it is now).
    first = agreement.roll_out(cfg, *agreement.load_run(cfg))
    moved = dataclasses.replace(cfg, sweep_dir=sweep.output_dir.rename(tmp_path / "moved"))
    second = agreement.roll_out(moved, *agreement.load_run(moved))
    assert all(torch.equal(a["action"], b["action"]) for a, b in zip(first, second))
    assert set(json.loads((cfg.output_dir / "agreement.json").read_text())["thresholds"]) == {"0.3", "0.8", "0.95"}
    assert (cfg.output_dir / "agreement.png").stat().st_size > 0

    with pytest.raises(FileNotFoundError, match="run the benchmark first"):  # a method that never ran here
        agreement.main(agreement.Config(task=TASK, method="hil_conrft", sweep_dir=moved.sweep_dir))


def test_rejects_bad_settings(recipe):
    agreement = recipe("reward_agreement")
    with pytest.raises(ValueError, match="unknown task"):
        agreement.Config(task="pipetting")
    with pytest.raises(ValueError, match="unknown method"):
        agreement.Config(method="ours_best")
    with pytest.raises(ValueError, match="thresholds"):
        agreement.Config(thresholds=(0.5, 1.5))
