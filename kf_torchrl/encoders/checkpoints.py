"""Encoder checkpoints: ``save_checkpoint`` / ``load_checkpoint`` store and restore a ``VQAutoencoder``'s config and
weights in the ``kf_torchrl.checkpoints`` convention."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from ..checkpoints import ENCODER_FORMAT, load_checkpoint_file, save_checkpoint_file
from .autoencoder import VQAutoencoder, VQConfig

CHECKPOINT_FORMAT = ENCODER_FORMAT


def save_checkpoint(model: VQAutoencoder, path: str | Path, extra: dict | None = None) -> Path:
    """Writes the config, the weights (codebook included) and optional JSON-like ``extra`` metadata.

    Examples:
        >>> import tempfile, os
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
        >>> path = save_checkpoint(model, os.path.join(tempfile.mkdtemp(), "encoder.pt"))
        >>> load_checkpoint(path).config == model.config
        True
    """
    return save_checkpoint_file(
        path, CHECKPOINT_FORMAT, {"config": asdict(model.config), "state_dict": model.state_dict()}, extra
    )


def load_checkpoint(path: str | Path, return_extra: bool = False):
    """The ``VQAutoencoder`` (eval mode) saved at ``path``; with ``return_extra``, also its metadata dict."""
    blob = load_checkpoint_file(path, CHECKPOINT_FORMAT, "encoder")
    model = VQAutoencoder(VQConfig(**blob["config"]))
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return (model, blob["extra"]) if return_extra else model
