"""The headroom recipe at toy size: the expert's success per misjudged offset, and the probes of the actor's
inputs, labelled by replaying the demos from their recorded seeds."""

import json

import pytest

TASK = "tip_attachment"  # the shortest episodes


@pytest.fixture
def headroom(recipe):
    return recipe("headroom")


def test_headroom_measures_what_the_task_demands_and_what_the_inputs_give(headroom, toy_artefacts, tmp_path):
    cfg = headroom.Config(
        tasks=(TASK,),
        artefacts_dir=toy_artefacts,
        offsets_mm=(0.0, 20.0),
        episodes=2,
        pools=(1, 2),
        cnn_sizes=(32,),
        cnn_steps=3,
        offline_starts=(0, 16),
        offline_updates=2,
        offline_episodes=1,
        output_dir=tmp_path / "headroom",
    )
    result = headroom.main(cfg)[TASK]
    # the expert on course succeeds; 2 cm beside every target it never seats the tip
    assert result["demanded"] == {"0 mm": 1.0, "20 mm": 0.0}
    assert list(result["probes"]) == [
        "proprioception",
        *(f"latents, pool {pool}, {view}" for pool in (1, 2) for view in ("front", "wrist", "both views")),
        "CNN on wrist pixels, 32 px",
    ]
    for probe in result["probes"].values():
        assert probe["all_mm"] >= 0 and (probe["near_mm"] is None or probe["near_mm"] >= 0)
    assert (
        result["probes"]["latents, pool 1, both views"]["dim"] == 2 * result["probes"]["latents, pool 1, wrist"]["dim"]
    )
    assert result["frames"]["train"] > result["frames"]["test"] > 0
    assert list(result["offline_starts"]) == ["latents only", "wrist pixels 16 px"]
    for start in result["offline_starts"].values():
        assert 0 <= start["success_rate"] <= 1 and start["episode_length"] >= 1
    saved = json.loads((tmp_path / "headroom" / "headroom.json").read_text())
    assert saved[TASK]["demanded"] == result["demanded"]
    assert "| tip_attachment | CNN on wrist pixels, 32 px |" in (tmp_path / "headroom" / "headroom.md").read_text()


def test_demos_that_the_replay_does_not_reproduce_have_no_labels(headroom, toy_artefacts):
    from kf_torchrl.data import load_demos

    demos = load_demos(toy_artefacts / TASK / "demos")
    demos.metadata["seeds"] = [seed + 1 for seed in demos.metadata["seeds"]]  # another episode than recorded
    with pytest.raises(ValueError, match="does not reproduce"):
        headroom.relative_positions(TASK, demos)
    with pytest.raises(ValueError, match="must record their task"):
        headroom.relative_positions("liquid_transfer", demos)


@pytest.mark.parametrize(
    "bad",
    [
        {"tasks": ("nope",)},
        {"offsets_mm": (-1.0,)},
        {"cnn_sizes": (40,)},
        {"episodes": 0},
        {"offline_starts": (24,)},
        {"offsets_mm": (), "pools": (), "cnn_sizes": ()},
    ],
)
def test_rejects_bad_settings(headroom, bad):
    with pytest.raises(ValueError):
        headroom.Config(**bad)
