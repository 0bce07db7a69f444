"""The reward benchmark's measures: the clock, the rewards of a progress sequence, rank correlation and AUC, the
success classifier's progress and the tables."""

import math

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.reward_metrics import (
    benchmark_tables,
    classifier_progress,
    clock_progress,
    encode_episodes,
    goal,
    measures,
    rank_correlation,
    stage_rewards,
    success_auc,
)
from kf_torchrl.transforms import geometric_bonuses


def test_stage_rewards_pay_each_bonus_once_and_refuse_a_falling_progress():
    bonuses = geometric_bonuses(8)
    rewards = stage_rewards(torch.tensor([0, 3, 3, 8, 8]), bonuses)
    assert float(rewards.sum()) == pytest.approx(10 - 5 * 0.05, abs=1e-5)
    assert float(rewards[1]) == pytest.approx(float(bonuses[:3].sum()) - 0.05, abs=1e-6)
    with pytest.raises(ValueError, match="never decrease"):
        stage_rewards(torch.tensor([0, 2, 1]), bonuses)
    with pytest.raises(ValueError, match="0..8"):
        stage_rewards(torch.tensor([0, 9]), bonuses)


def test_clock_passes_every_stage_over_the_given_length():
    progress = clock_progress(40, horizon=8, length=20)
    assert progress[19] == 8 and progress[:19].max() < 8 and (progress.diff() >= 0).all()
    with pytest.raises(ValueError, match="length"):
        clock_progress(4, horizon=8, length=0)


def test_auc_and_rank_correlation_edge_cases():
    assert success_auc([2.0, 3.0], [0.0, 1.0]) == 1.0 and success_auc([0.0], [1.0]) == 0.0
    assert success_auc([1.0], [1.0]) == 0.5 and math.isnan(success_auc([], [1.0]))
    assert rank_correlation([0, 1, 2], [0, 1, 2]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same shape"):
        rank_correlation([0, 1], [0, 1, 2])


def test_the_classifier_progress_jumps_to_h_and_does_not_depend_on_the_global_rng():
    def episode(length, seed):
        generator = torch.Generator().manual_seed(seed)
        return TensorDict({"a": torch.randn(length, 3, generator=generator), "b": torch.randn(length, 2)}, [length])

    demos, episodes = [episode(12, 0), episode(9, 1)], [episode(7, 2), episode(5, 3)]
    runs = []
    for state in (1, 2):
        torch.manual_seed(state)  # what ran before the benchmark
        runs.append(classifier_progress(demos, episodes, horizon=8, latent_keys=("a", "b"), end_frames=3, steps=5)[0])
    assert all(torch.equal(first, again) for first, again in zip(*runs))
    for progress, scored in zip(runs[0], episodes):
        assert len(progress) == len(scored) - 1 and set(progress.tolist()) <= {0, 8} and (progress.diff() >= 0).all()


def test_episodes_paid_the_same_stages_tie_whatever_their_length():
    """A long failure that completes every stage is paid exactly a short success's bonus: the AUC counts the tie as
    a tie, not as a win decided by the rounding of a long float32 sum."""
    bonuses = geometric_bonuses(8)
    short = {"kind": "success", "success": True, "stage": torch.arange(9)}
    long = {"kind": "skipped", "success": False, "stage": torch.zeros(401, dtype=torch.long)}
    progress = [torch.arange(1, 9), torch.cat([torch.arange(1, 9), torch.full((392,), 8)])]
    out = measures([short, long], progress, bonuses)
    assert [e["bonus"] for e in out["episodes"]] == [10.0, 10.0]
    assert out["auc_bonus"] == 0.5 and out["false_completion"] == 1.0
    assert out["episodes"][1]["return"] == round(10.0 - 0.05 * 400, 6)
    paid = stage_rewards(progress[1], bonuses)  # what the transform pays, summed in float32
    assert abs(float(paid.sum()) - out["episodes"][1]["return"]) < 1e-4


def test_the_tables_have_a_row_per_reward_and_a_goal_row_per_goal():
    episodes = [
        {"kind": "success", "success": True, "stage": torch.tensor([0, 1, 2])},
        {"kind": "stall", "success": False, "stage": torch.tensor([0, 0, 0])},
    ]
    progress = {"ours": [torch.tensor([1, 2]), torch.tensor([0, 1])], "clock": [torch.tensor([1, 2])] * 2}
    rows = {
        name: measures(episodes, series, torch.tensor([4.0, 6.0])) | {"seconds_per_step": 0.002}
        for name, series in progress.items()
    }
    text = benchmark_tables(rows, {"ours": goal(rows, "ours", peers=("clock",))})
    main, _, modes, _, goals = text.split("\n\n")
    assert [line.split(" | ")[0] for line in main.splitlines()[2:]] == ["| ours", "| clock"]
    assert main.splitlines()[3].endswith("| 2.00 |")  # ms per step
    assert modes.splitlines()[0] == "| reward | stall: bonus / complete |" and "| clock | 10.00 / 1.00 |" in modes
    assert goals.splitlines()[2:] == ["| ours | yes | yes | yes | no | yes |"]  # level with the clock's Spearman


def test_encode_episodes_encodes_each_episode_as_the_encoder_does_frame_by_frame():
    from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, VQConfig

    torch.manual_seed(0)
    encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))

    def episode(length):
        images = {
            "image": torch.randint(0, 256, (length, 32, 32, 3), dtype=torch.uint8),
            "wrist_image": torch.randint(0, 256, (length, 24, 24, 3), dtype=torch.uint8),
            "stage": torch.zeros(length, dtype=torch.long),  # not read
        }
        return TensorDict(images, [length])

    episodes = [episode(4), episode(6)]
    latents, seconds = encode_episodes(encoder, episodes, timed_frames=3)
    assert [latent.batch_size[0] for latent in latents] == [4, 6] and seconds > 0
    assert set(latents[1].keys()) == {"image_latent", "wrist_image_latent"}
    alone = encoder(episodes[1][2:3].select("image", "wrist_image").clone())
    for key in ("image_latent", "wrist_image_latent"):
        assert torch.allclose(latents[1][key][2:3], alone[key], atol=1e-6)
    assert "image_latent" not in episodes[0].keys()  # the episodes are left as they were
