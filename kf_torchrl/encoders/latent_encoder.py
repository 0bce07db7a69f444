"""The frozen encoder E as a TensorDictModule writing one latent per camera view, run by torch or ONNX Runtime."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from .autoencoder import VQAutoencoder
from .checkpoints import load_checkpoint
from .onnx_runtime import EncodeAndQuantize, export_onnx, onnx_session

RUNTIMES = ("torch", "onnxruntime")


class _FrozenViews(nn.Module):
    """Runs a frozen auto-encoder's ``encode`` on each view, flattening any leading batch dimensions; the
    convolutions and the quantiser in torch or, exported once to ONNX, in ONNX Runtime (``runtime``)."""

    def __init__(self, autoencoder: VQAutoencoder, runtime: str = "torch"):
        super().__init__()
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        # Channels-last weights match the channels-last images that ``resize`` makes from [H, W, 3] frames: the
        # same latents, about 10% less time per step.
        self.autoencoder = copy.deepcopy(autoencoder).eval().requires_grad_(False).to(memory_format=torch.channels_last)
        self._onnx, self._session = (export_onnx(self.autoencoder) if runtime == "onnxruntime" else None), None

    def train(self, mode: bool = True):
        # Frozen means frozen: a training-mode forward would move the EMA codebook and restart codes.
        return super().train(False)

    def __getstate__(self):
        # An ONNX Runtime session neither pickles nor deep-copies; the exported model does, and makes it again.
        return {**super().__getstate__(), "_session": None}

    def grid(self, x: torch.Tensor) -> torch.Tensor:
        """The quantised grid ``[B, C, g, g]`` of preprocessed images ``x = 2 * preprocess(images) - 1``."""
        if self._onnx is None:
            return EncodeAndQuantize.grid(self.autoencoder, x)
        if self._session is None:
            self._session = onnx_session(self._onnx)
        return torch.from_numpy(self._session.run(None, {"x": x.contiguous().numpy()})[0])

    def forward(self, *views: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # All views go through the network as one batch: at batch 1 a second call costs nearly as much as the
        # first, and this runs at every env step.
        with torch.no_grad():
            leading = [images.shape[:-3] for images in views]
            inputs = [self.autoencoder.preprocess(images.reshape(-1, *images.shape[-3:])) for images in views]
            latents = self.grid(torch.cat(inputs) * 2 - 1).flatten(1).split([x.shape[0] for x in inputs])
        return tuple(latent.reshape(*shape, -1) for latent, shape in zip(latents, leading))


class LatentEncoder(TensorDictModule):
    """The frozen encoder E as a TensorDictModule: reads each view's images and writes one latent per view.

    Keeps its own frozen copy of the auto-encoder (eval mode, no gradients, no codebook updates), so training the
    original further does not change it. Any batch shape works: ``[B]``, ``[B, T]``... are flattened for the
    convolutions and restored on the latents ``[..., D]``. Encoding happens once per call; a pipeline that needs
    the latents of a frame in several places (keyframes, reward, policy) should read the written keys.

    Args:
        autoencoder: the trained ``VQAutoencoder``.
        in_keys: image keys, ``uint8 [..., H, W, 3]`` (each view may have its own size).
        out_keys: latent keys, one per in_key.
        runtime: ``"torch"``, or ``"onnxruntime"`` to run the convolutions and the quantiser in ONNX Runtime (CPU
            only; exported once here, a few seconds; needs the ``onnx`` extra). On a 2-core CPU it encoded 1.4-2x
            the frames per second of torch (``benchmarks/encoder_speed.py``); its latents match torch's to float
            rounding, so a cell whose features lie exactly between two codes may take the other one.

    Raises:
        ValueError: for an unknown ``runtime``, or ``"onnxruntime"`` with an auto-encoder off the CPU.
        ImportError: for ``"onnxruntime"`` without onnxruntime and onnxscript installed.

    Examples:
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.encoders import VQConfig
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4))
        >>> encoder = LatentEncoder(model)
        >>> td = TensorDict({"image": torch.zeros(2, 3, 32, 32, 3, dtype=torch.uint8),
        ...                  "wrist_image": torch.zeros(2, 3, 24, 24, 3, dtype=torch.uint8)}, batch_size=[2, 3])
        >>> out = encoder(td)
        >>> out["image_latent"].shape, out["wrist_image_latent"].shape, out["image_latent"].requires_grad
        (torch.Size([2, 3, 64]), torch.Size([2, 3, 64]), False)
        >>> fast = LatentEncoder(model, runtime="onnxruntime")
        >>> torch.allclose(fast(td.clone())["image_latent"], out["image_latent"], atol=1e-6)
        True
    """

    def __init__(
        self,
        autoencoder: VQAutoencoder,
        in_keys: Sequence = ("image", "wrist_image"),
        out_keys: Sequence = ("image_latent", "wrist_image_latent"),
        runtime: str = "torch",
    ):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if not in_keys or len(in_keys) != len(out_keys):
            raise ValueError(f"need one out_key per in_key, got in_keys={in_keys} and out_keys={out_keys}")
        super().__init__(_FrozenViews(autoencoder, runtime), in_keys=in_keys, out_keys=out_keys)

    @property
    def autoencoder(self) -> VQAutoencoder:
        """The frozen copy in use."""
        return self.module.autoencoder

    @property
    def latent_dim(self) -> int:
        """D per view."""
        return self.autoencoder.latent_dim


def make_latent_encoder(
    autoencoder: VQAutoencoder,
    in_keys: Sequence = ("image", "wrist_image"),
    out_keys: Sequence = ("image_latent", "wrist_image_latent"),
) -> LatentEncoder:
    """``LatentEncoder(autoencoder, in_keys, out_keys)``; also accepts a checkpoint path for ``autoencoder``.

    Examples:
        >>> make_latent_encoder(VQAutoencoder()).out_keys
        ['image_latent', 'wrist_image_latent']
    """
    if isinstance(autoencoder, (str, Path)):
        autoencoder = load_checkpoint(autoencoder)
    return LatentEncoder(autoencoder, in_keys, out_keys)
