"""The success classifier: trained on demos' end frames, it tells them from the rest; bad labels are refused."""

import pytest
import torch
from tensordict import TensorDict

from kf_torchrl.modules import SuccessClassifier, demo_end_labels, train_success_classifier


def test_the_classifier_learns_end_frames_from_two_views():
    torch.manual_seed(0)
    lengths = [12, 10, 14]
    labels = demo_end_labels(lengths, end_frames=3)
    front = torch.randn(sum(lengths), 6) + 2.0 * labels[:, None]  # end frames differ in the front view only
    frames = TensorDict({"front": front, "wrist": torch.randn(sum(lengths), 4)}, [sum(lengths)])
    classifier = SuccessClassifier((6, 4), latent_keys=("front", "wrist"), hidden=16)
    losses = train_success_classifier(classifier, frames, labels, steps=300, lr=1e-2, progress=False)
    assert losses[-1] < losses[0] and not classifier.training
    with torch.no_grad():
        predicted = classifier(frames.clone())["success_logit"].squeeze(-1) >= 0
    assert (predicted == labels).float().mean() > 0.9


def test_labels_must_hold_both_classes_one_per_frame():
    classifier = SuccessClassifier((2,), latent_keys=("z",), hidden=4)
    frames = TensorDict({"z": torch.zeros(4, 2)}, [4])
    for labels in (torch.zeros(4, dtype=torch.bool), torch.ones(4, dtype=torch.bool), torch.tensor([True, False])):
        with pytest.raises(ValueError, match="both classes"):
            train_success_classifier(classifier, frames, labels, steps=1, progress=False)
    with pytest.raises(ValueError, match="one latent size per key"):
        SuccessClassifier((2, 3), latent_keys=("z",))
