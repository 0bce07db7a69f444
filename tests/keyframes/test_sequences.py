import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from kf_torchrl.keyframes import demo_mean_sequence, demo_sequences, extract_keyframes
from tests.keyframes.test_extraction import piecewise_latents


def demo(seed):
    """One demo whose "encoder" reads its latents straight from the episode, and a feature that is the frame index."""
    front, wrist = piecewise_latents([30, 60, 90], seed=seed), piecewise_latents([20, 50, 80], seed=seed + 100)
    index = torch.arange(len(front), dtype=torch.float32)[:, None]
    return TensorDict({"front_in": front, "wrist_in": wrist, "index_in": index}, [len(front)])


ENCODER = TensorDictModule(lambda *x: x, ["front_in", "wrist_in", "index_in"], ["front", "wrist", "index"])


def test_keyframe_keys_gather_another_feature_at_the_keyframes_found_on_them():
    demos = [demo(0), demo(1)]
    found = [extract_keyframes(d["front_in"], d["wrist_in"])["sequence"] for d in demos]
    initial, sequences = demo_sequences(
        demos, ENCODER, latent_keys=("front", "index"), keyframe_keys=("front", "wrist")
    )
    assert torch.equal(sequences[..., -1], torch.stack(found).float())  # the index feature, at the frames found
    assert torch.equal(initial[:, -1], torch.zeros(2))
    mean = demo_mean_sequence(demos, ENCODER, latent_keys=("front", "index"), keyframe_keys=("front", "wrist"))
    assert torch.equal(mean["index"][:, 0], torch.stack(found).float().mean(0))
    # without keyframe_keys the first and last latent keys are what the keyframes are found on
    by_index = demo_sequences(demos, ENCODER, latent_keys=("front", "index"))[1][..., -1]
    expected = [extract_keyframes(d["front_in"], d["index_in"])["sequence"] for d in demos]
    assert torch.equal(by_index, torch.stack(expected).float()) and not torch.equal(by_index, sequences[..., -1])
