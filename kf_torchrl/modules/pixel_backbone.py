"""A trainable CNN on one camera's pixels, a backbone that reads it beside the frozen latents, and its checkpoint.

The frozen VQ latents, pooled, place an object to a few millimetres (``recipes/headroom.py``); a CNN on the wrist
camera's own pixels, trained with the actor on the demos, places it finer. ``PixelEncoder`` is written here rather
than taken from torchvision: its models are built for 224 px ImageNet inputs and pool globally, which drops the
position a precision task needs; this one keeps the spatial map to its last layer.

Trained once (``recipes/train_wrist_encoder.py``: behaviour cloning of the online actor through ``ImageBackbone``),
the encoder is frozen and saved (``save_pixel_encoder``); an online run then computes its features once per env
step (``LatentEncoding``) and stores them, as it stores the VQ latents, so the learner's batches carry no images.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

from ..checkpoints import PIXEL_ENCODER_FORMAT, load_checkpoint_file, save_checkpoint_file
from .backbone import LatentBackbone


class PixelEncoder(nn.Module):
    """``uint8 [*batch, H, W, 3]`` images to ``[*batch, out_dim]``: resized to ``side`` (antialiased bilinear), four
    stride-2 convolutions, and a linear read-out of the flattened map (no global pooling, which would drop where
    things are); with ``bottleneck``, the read-out goes through ``LayerNorm -> tanh`` as each latent does in
    ``LatentBackbone``.

    Args:
        side: the side in pixels the images are resized to; a multiple of 16.
        out_dim: output size.
        channels: the four convolutions' widths.
        bottleneck: normalise and squash the output into (-1, 1).

    Examples:
        >>> import torch
        >>> encoder = PixelEncoder(side=32, out_dim=2)
        >>> encoder(torch.zeros(5, 3, 48, 48, 3, dtype=torch.uint8)).shape
        torch.Size([5, 3, 2])
    """

    def __init__(self, side: int, out_dim: int, channels: Sequence[int] = (16, 32, 32, 32), bottleneck: bool = False):
        super().__init__()
        if side < 16 or side % 16 or len(channels) != 4 or min(channels) < 1 or out_dim < 1:
            raise ValueError(
                f"need a side that is a multiple of 16, four channel widths >= 1 and out_dim >= 1; got {side}, "
                f"{tuple(channels)}, {out_dim}"
            )
        self.side, self.out_dim, self.channels, self.bottleneck = side, out_dim, tuple(channels), bottleneck
        layers, width_in = [], 3
        for width in channels:
            layers += [nn.Conv2d(width_in, width, 3, stride=2, padding=1), nn.ReLU()]
            width_in = width
        self.convolutions = nn.Sequential(*layers, nn.Flatten())
        self.read_out = nn.Linear(width_in * (side // 16) ** 2, out_dim)
        self.squash = nn.Sequential(nn.LayerNorm(out_dim), nn.Tanh()) if bottleneck else nn.Identity()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        batch = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2).float() / 255
        if x.shape[-2:] != (self.side, self.side):
            x = F.interpolate(x, (self.side, self.side), mode="bilinear", antialias=True)
        return self.squash(self.read_out(self.convolutions(x))).reshape(*batch, -1)

    def config(self) -> dict:
        """What rebuilds it: ``PixelEncoder(**encoder.config())``."""
        return {
            "side": self.side,
            "out_dim": self.out_dim,
            "channels": list(self.channels),
            "bottleneck": self.bottleneck,
        }


class ImageBackbone(TensorDictModuleBase):
    """A ``LatentBackbone``'s features with a trainable ``PixelEncoder`` of one camera appended, through the same
    ``Linear -> LayerNorm -> tanh`` bottleneck as each latent (the encoder's read-out is the Linear).

    Args:
        latent: the backbone of the frozen latents, proprioception and task vector.
        image_key: the camera's ``uint8 [*batch, H, W, 3]`` key.
        side: the side the images are resized to (``PixelEncoder``).
        projection_dim: the image's share of the features.
        features_key: where the features are written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> backbone = ImageBackbone(LatentBackbone(("z",), (6,), None, projection_dim=4), side=16, projection_dim=3)
        >>> td = TensorDict({"z": torch.randn(2, 6), "wrist_image": torch.zeros(2, 32, 32, 3, dtype=torch.uint8)}, [2])
        >>> backbone(td)["observation_features"].shape, backbone.feature_dim, backbone.in_keys
        (torch.Size([2, 7]), 7, ['z', 'wrist_image'])
    """

    def __init__(
        self,
        latent: LatentBackbone,
        image_key: NestedKey = "wrist_image",
        side: int = 64,
        projection_dim: int = 64,
        features_key: NestedKey = "observation_features",
    ):
        super().__init__()
        self.latent = latent
        self.image_key = image_key
        self.pixels = PixelEncoder(side, projection_dim, bottleneck=True)
        self.in_keys = [*latent.in_keys, image_key]
        self.out_keys = [features_key]
        self.feature_dim = latent.feature_dim + projection_dim

    def features(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The feature vector ``[*batch, feature_dim]`` of an observation, without writing it."""
        return torch.cat([self.latent.features(tensordict), self.pixels(tensordict.get(self.image_key))], dim=-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], self.features(tensordict))


def save_pixel_encoder(encoder: PixelEncoder, path: str | Path, extra: dict | None = None) -> Path:
    """Saves a ``PixelEncoder``'s config and weights in the ``kf_torchrl.checkpoints`` convention.

    Examples:
        >>> import os, tempfile
        >>> encoder = PixelEncoder(side=16, out_dim=3, bottleneck=True)
        >>> path = save_pixel_encoder(encoder, os.path.join(tempfile.mkdtemp(), "wrist.pt"), extra={"task": "t"})
        >>> loaded, extra = load_pixel_encoder(path, return_extra=True)
        >>> images = torch.zeros(2, 32, 32, 3, dtype=torch.uint8)
        >>> bool(torch.equal(loaded(images), encoder(images))), loaded.training, extra
        (True, False, {'task': 't'})
    """
    return save_checkpoint_file(
        path, PIXEL_ENCODER_FORMAT, {"config": encoder.config(), "state_dict": encoder.state_dict()}, extra
    )


def load_pixel_encoder(path: str | Path, return_extra: bool = False):
    """The ``PixelEncoder`` saved by ``save_pixel_encoder``, in eval mode and frozen (no parameter requires a
    gradient); with ``return_extra``, also its metadata."""
    checkpoint = load_checkpoint_file(path, PIXEL_ENCODER_FORMAT, "pixel encoder")
    encoder = PixelEncoder(**checkpoint["config"])
    encoder.load_state_dict(checkpoint["state_dict"])
    encoder.eval().requires_grad_(False)
    return (encoder, checkpoint["extra"]) if return_extra else encoder
