import pytest
import torch

from kf_torchrl.keyframes import boundary_f1, core_milestone_recall, milestone_times, stepwise_coverage


def test_milestone_times_from_stage_labels():
    assert milestone_times(torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 4])).tolist() == [3, 5, 8, 8]
    with pytest.raises(ValueError, match="never decrease"):
        milestone_times(torch.tensor([0, 1, 0]))


def test_recall_is_one_to_one():
    # one selected frame near two milestones can only recall one of them
    assert core_milestone_recall([20], [19, 21], tolerance=1) == 0.5
    assert core_milestone_recall([18, 20], [19, 21], tolerance=1) == 1.0
    assert core_milestone_recall([10], [13], tolerance=2) == 0.0
    assert core_milestone_recall([10], [12], tolerance=2) == 1.0


def test_coverage_hand_computed():
    milestones = [10, 20, 40, 50]  # stages (-1,10], (10,20], (20,40], (40,50]
    assert stepwise_coverage([5, 15, 45], milestones, tolerance=0) == 0.75
    assert stepwise_coverage([5, 21], milestones, tolerance=0) == 0.5
    assert stepwise_coverage([5, 21], milestones, tolerance=1) == 0.75  # 21 now also covers (10, 20]


def test_boundary_f1_hand_computed():
    assert boundary_f1([10, 20], [10, 20], tolerance=0) == 1.0
    assert boundary_f1([1, 2, 3], [50], tolerance=5) == 0.0
    assert boundary_f1([10, 30], [11, 50, 70], tolerance=1) == pytest.approx(2 * 0.5 * (1 / 3) / (0.5 + 1 / 3))


def test_bad_inputs():
    with pytest.raises(ValueError, match="tolerance"):
        core_milestone_recall([1], [1], tolerance=-1)
    with pytest.raises(ValueError, match="no core milestones"):
        core_milestone_recall([1], [], tolerance=1)
    with pytest.raises(ValueError, match="no milestones"):
        stepwise_coverage([1], [], tolerance=1)
