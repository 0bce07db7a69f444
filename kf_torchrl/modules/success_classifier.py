"""``SuccessClassifier``: a binary success classifier on frozen image latents, the learned reward of HIL-SERL and
LeRobot, and ``train_success_classifier``, which fits it to demonstrations' end frames against their other frames."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from tqdm import tqdm

from .._validation import positive_int


class _Head(nn.Module):
    def __init__(self, in_dim: int, hidden: int, dropout: float):
        super().__init__()
        # HIL-SERL's and LeRobot's classifier heads: a frozen pretrained vision encoder, then one hidden layer with
        # dropout and layer norm, one logit.
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.Dropout(dropout), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, *latents: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([latent.float() for latent in latents], dim=-1))


class SuccessClassifier(TensorDictModule):
    """P(success) of an observation from its per-view latents: ``[*batch, 1]`` logits under ``out_key``.

    HIL-SERL and LeRobot reward their policies with such a classifier (trained on frames a person labels as
    success, against the rest) instead of a progress reward; ``train_success_classifier`` trains it on demos'
    end frames. Here it reads the frozen encoder's latents, the features the keyframe reward compares.

    Args:
        latent_dims: the size of each latent key's vector.
        latent_keys: the per-view latents to read.
        hidden: width of the hidden layer.
        dropout: dropout of the hidden layer while training.
        out_key: where the logit is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> classifier = SuccessClassifier((4, 2), latent_keys=("front", "wrist"))
        >>> td = TensorDict({"front": torch.randn(3, 4), "wrist": torch.randn(3, 2)}, [3])
        >>> classifier(td)["success_logit"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        latent_dims: Sequence[int],
        latent_keys: Sequence = ("image_latent", "wrist_image_latent"),
        hidden: int = 256,
        dropout: float = 0.1,
        out_key: str = "success_logit",
    ):
        if len(latent_dims) != len(latent_keys):
            raise ValueError(f"one latent size per key: got {len(latent_dims)} sizes for {list(latent_keys)}")
        super().__init__(_Head(sum(latent_dims), positive_int("hidden", hidden), dropout), list(latent_keys), [out_key])


def train_success_classifier(
    classifier: SuccessClassifier,
    frames: TensorDictBase,
    labels: torch.Tensor,
    steps: int = 500,
    lr: float = 3e-4,
    batch_size: int = 256,
    seed: int = 0,
    progress: bool = True,
) -> list[float]:
    """Fits the classifier by binary cross-entropy, the positives weighted up to balance the classes (success
    frames are few). Returns the loss of every step; leaves the classifier in eval mode.

    Args:
        classifier: the classifier to train.
        frames: ``[N]`` frames holding the classifier's latent keys.
        labels: ``[N]`` booleans, True for a success frame (e.g. ``demo_end_labels``).
        steps: gradient steps on batches drawn with replacement.
        lr: Adam learning rate.
        batch_size: frames per step.
        seed: seeds the batch draws and dropout.
        progress: show a progress bar.

    Examples:
        >>> from tensordict import TensorDict
        >>> frames = TensorDict({"z": torch.cat([torch.zeros(20, 2), torch.ones(5, 2)])}, [25])
        >>> labels = torch.arange(25) >= 20
        >>> classifier = SuccessClassifier((2,), latent_keys=("z",), hidden=8)
        >>> _ = train_success_classifier(classifier, frames, labels, steps=200, lr=1e-2, progress=False)
        >>> (classifier(frames)["success_logit"].squeeze(-1) > 0).eq(labels).all().item()
        True
    """
    labels = torch.as_tensor(labels, dtype=torch.bool).reshape(-1)
    if labels.shape[0] != frames.batch_size[0] or labels.all() or not labels.any():
        raise ValueError(f"need one label per frame ({frames.batch_size[0]}), with both classes, got {labels.shape}")
    positive_int("steps", steps)
    rng = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # dropout
    weight = (~labels).sum() / labels.sum()
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=weight.float())
    optimiser = torch.optim.Adam(classifier.parameters(), lr=lr)
    losses, target = [], labels.float().unsqueeze(-1)
    classifier.train()
    for _ in tqdm(range(steps), desc="train success classifier", disable=not progress):
        index = torch.randint(len(labels), (batch_size,), generator=rng)
        loss = loss_fn(classifier(frames[index].clone())[classifier.out_keys[0]], target[index])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    classifier.eval()
    return losses


def demo_end_labels(lengths: Sequence[int], end_frames: int = 5) -> torch.Tensor:
    """Success labels for the frames of demos laid end to end: the last ``end_frames`` of each demo (where it has
    succeeded) True, the rest False, as HIL-SERL and LeRobot label a classifier's training frames.

    Examples:
        >>> demo_end_labels([4, 3], end_frames=2).tolist()
        [False, False, True, True, False, True, True]
    """
    positive_int("end_frames", end_frames)
    return torch.cat([torch.arange(length) >= length - end_frames for length in lengths])
