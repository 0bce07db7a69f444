"""The reward benchmark's measures: the clock, the rewards of a progress sequence, rank correlation and AUC."""

import math

import pytest
import torch

from kf_torchrl.reward_metrics import clock_progress, rank_correlation, stage_rewards, success_auc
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
