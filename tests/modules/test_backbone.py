"""LatentBackbone: the reward machine's stage reaches the features."""

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.modules import LatentBackbone


def test_the_stage_reaches_the_features_and_changes_them():
    torch.manual_seed(0)
    plain = LatentBackbone(("z",), (6,), "proprio", 3, projection_dim=4)
    staged = LatentBackbone(("z",), (6,), "proprio", 3, projection_dim=4, stage_key="keyframe_stage", num_stages=5)
    assert staged.in_keys == ["z", "proprio", "keyframe_stage"] and staged.feature_dim == plain.feature_dim + 5
    td = TensorDict({"z": torch.randn(1, 6).expand(3, 6), "proprio": torch.zeros(3, 3)}, [3])
    td["keyframe_stage"] = torch.tensor([[0], [4], [9]])  # 9 is clamped to the last stage
    features = staged.features(td)
    assert features.shape == (3, staged.feature_dim)
    assert features[:, -5:].argmax(-1).tolist() == [0, 4, 4] and features[:, -5:].sum(-1).tolist() == [1.0] * 3
    assert not torch.equal(features[0], features[1])
    torch.testing.assert_close(features[1], features[2])
    torch.testing.assert_close(features[0, :-5], features[1, :-5])  # the same observation: only the stage differs
    with pytest.raises(ValueError, match="num_stages"):
        LatentBackbone(("z",), (6,), None, stage_key="keyframe_stage")
