import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kf_torchrl.keyframes import (
    KeyframeConfig,
    anchor_centric_sequence,
    composite_feature,
    extract_keyframes,
    extract_keyframes_batch,
    find_peaks,
    gaussian_smooth,
    latent_kinematics,
    select_keyframes,
    uniform_sequence,
)


def piecewise_latents(transitions, length=120, dim=16, noise=0.01, seed=0):
    """Latents that hold still between ``transitions`` and move quickly (over ~3 frames) at each of them."""
    generator = torch.Generator().manual_seed(seed)
    directions = torch.randn(len(transitions), dim, generator=generator)
    t = torch.arange(length, dtype=torch.float32)[:, None]
    latents = sum(torch.sigmoid(2.0 * (t - c)) * d for c, d in zip(transitions, directions))
    return latents + noise * torch.randn(length, dim, generator=generator)


@pytest.mark.parametrize("seed", range(5))
def test_recovers_known_transition_points(seed):
    transitions = [12, 30, 47, 66, 85, 104]
    front = piecewise_latents(transitions, seed=seed)
    wrist = piecewise_latents(transitions, dim=8, seed=seed + 100)
    keyframes = extract_keyframes(front, wrist)["keyframes"]
    assert len(keyframes) == 6
    for found, true in zip(keyframes.tolist(), transitions):
        assert abs(found - true) <= 2, (keyframes.tolist(), transitions)


def test_batch_of_different_lengths_and_short_demo_error():
    demos = [piecewise_latents([10, 20, 30, 40, 50, 60], length=length) for length in (70, 90)]
    results = extract_keyframes_batch(demos, demos)
    assert [r["velocity"].shape[0] for r in results] == [70, 90]
    with pytest.raises(ValueError, match="demo 1"):
        extract_keyframes_batch([demos[0], demos[0][:5]], [demos[0], demos[0][:5]])


@settings(max_examples=200, deadline=None)
@given(length=st.integers(8, 200), horizon=st.integers(2, 8), data=st.data())
def test_anchor_centric_sequence_is_h_distinct_sorted_with_final(length, horizon, data):
    count = data.draw(st.integers(1, horizon - 1))
    keyframes = torch.tensor(
        data.draw(st.lists(st.integers(0, length - 1), min_size=count, max_size=count, unique=True))
    )
    for fill in ("even", "random"):
        sequence = anchor_centric_sequence(keyframes, length, horizon, fill, torch.Generator().manual_seed(0))
        assert sequence.numel() == horizon
        assert torch.unique(sequence).numel() == horizon
        assert torch.all(sequence[1:] > sequence[:-1])
        assert sequence[-1].item() == length - 1
        assert set(keyframes.tolist()) <= set(sequence.tolist())


def test_select_keyframes_respects_budget_and_separation():
    # peaks at 1 (5.0), 3 (4.5), 6 (3.0), 10 (2.0); 3 is too close to 1 for a separation of 3
    velocity = torch.tensor([0, 5, 1, 4.5, 0, 0, 3, 0, 0, 1, 2, 0], dtype=torch.float32)
    acceleration = torch.zeros_like(velocity)
    chosen = select_keyframes(velocity, acceleration, 3, min_separation=3)
    assert chosen.tolist() == [1, 6, 10]
    # a still trajectory has no peaks: the budget is still filled with distinct frames
    still = select_keyframes(torch.zeros(10), torch.zeros(10), 4, min_separation=3)
    assert torch.unique(still).numel() == 4


def test_building_blocks():
    feature = composite_feature(torch.ones(5, 2, 2), torch.ones(5, 3), view_weight=2.0)
    assert feature.shape == (5, 7) and feature[0, -1] == 2.0
    smooth = gaussian_smooth(torch.ones(20, 3), sigma=2.0)
    torch.testing.assert_close(smooth, torch.ones(20, 3))  # a constant stays constant, ends included
    velocity, acceleration = latent_kinematics(torch.tensor([[0.0], [1.0], [3.0], [3.0]]))
    assert velocity.tolist() == [0, 1, 2, 0] and acceleration.tolist() == [0, 0, 1, -2]
    assert find_peaks(torch.tensor([0.0, 1, 0, 2, 2, 0])).tolist() == [1, 3]
    assert uniform_sequence(17, 8).tolist() == [2, 4, 6, 8, 10, 12, 14, 16]


def test_bad_inputs():
    with pytest.raises(ValueError, match="horizon"):
        KeyframeConfig(num_keyframes=8, horizon=8)
    with pytest.raises(ValueError, match="fill"):
        KeyframeConfig(fill="nearest")
    with pytest.raises(ValueError, match="different numbers of frames"):
        composite_feature(torch.zeros(5, 2), torch.zeros(6, 2))
    with pytest.raises(ValueError, match="cannot give"):
        extract_keyframes(torch.randn(5, 4), torch.randn(5, 4))
    with pytest.raises(ValueError, match="cannot give"):
        uniform_sequence(8, 8)


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_keyframes", 2.5),
        ("num_keyframes", True),
        ("horizon", 8.0),
        ("min_separation", 2.5),
        ("min_separation", "3"),
    ],
)
def test_config_integer_fields_must_be_ints(field, value):
    with pytest.raises(ValueError, match=f"{field} must be an int, got {value!r}"):
        KeyframeConfig(**{field: value})


def test_normalised_score_lets_acceleration_peaks_compete():
    velocity = torch.tensor([0, 4.0, 3.5, 3.8, 0, 0, 0, 0, 0])
    acceleration = torch.tensor([0, 0, 0, 0, 0, 0, 0.5, 0, 0])  # a small but sharp change at frame 6
    assert select_keyframes(velocity, acceleration, 2, 2, score="raw").tolist() == [1, 3]
    assert select_keyframes(velocity, acceleration, 2, 2, score="normalised").tolist() == [1, 6]
    with pytest.raises(ValueError, match="score"):
        KeyframeConfig(score="median")
