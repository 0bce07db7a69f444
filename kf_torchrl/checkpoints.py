"""The checkpoint file convention of the encoders and the keyframe generators.

A checkpoint is one ``torch.save``'d dict holding only tensors, containers and plain values, so that it loads with
``torch.load(..., weights_only=True)`` (no pickled code runs). Its ``"format"`` key names what it holds, its
``"extra"`` key holds the caller's JSON-like metadata, and the owner of the format adds the rest (config, weights).

Generator checkpoints saved without the ``"format"`` key still load (``unmarked_keys``); ``fingerprint_content``
leaves their marker out of what a content fingerprint hashes, so the same generator fingerprints alike whether its
file carries the marker or not.
"""

from __future__ import annotations

from collections.abc import Set
from pathlib import Path

import torch

FORMAT_KEY = "format"
ENCODER_FORMAT = "kf_torchrl.vq_autoencoder"
GENERATOR_FORMAT = "kf_torchrl.keyframe_generator"
#: Formats whose files also exist without the marker; a content fingerprint does not hash their marker.
UNMARKED_FORMATS = frozenset({GENERATOR_FORMAT})


def save_checkpoint_file(path: str | Path, marker: str, content: dict, extra: dict | None = None) -> Path:
    """Writes ``{"format": marker, **content, "extra": extra or {}}`` to ``path`` (its folder made as needed).

    Examples:
        >>> import tempfile, os
        >>> path = save_checkpoint_file(os.path.join(tempfile.mkdtemp(), "a.pt"), "demo", {"weights": torch.ones(2)})
        >>> sorted(load_checkpoint_file(path, "demo", "demo"))
        ['extra', 'format', 'weights']
    """
    if FORMAT_KEY in content or "extra" in content:
        raise ValueError(f"content may not hold the keys {FORMAT_KEY!r} or 'extra': they are the convention's")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({FORMAT_KEY: marker, **content, "extra": extra or {}}, path)
    return path


def load_checkpoint_file(path: str | Path, marker: str, what: str, unmarked_keys: Set[str] | None = None) -> dict:
    """The dict saved at ``path`` by ``save_checkpoint_file`` with this ``marker``, loaded with ``weights_only``.

    Args:
        path: the checkpoint file.
        marker: the format it must carry under ``"format"``.
        what: what it holds, for the messages (``"encoder"``, ``"generator"``).
        unmarked_keys: a dict without any marker is accepted as this format when its keys are exactly these.

    Raises:
        FileNotFoundError: when there is no file at ``path``.
        ValueError: when the file holds anything else.

    Examples:
        >>> import tempfile, os
        >>> path = save_checkpoint_file(os.path.join(tempfile.mkdtemp(), "a.pt"), "demo", {})
        >>> load_checkpoint_file(path, "other", "other")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ...a.pt: not a other checkpoint
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {what} checkpoint there")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if (
        isinstance(blob, dict)
        and FORMAT_KEY not in blob
        and unmarked_keys is not None
        and set(blob) == set(unmarked_keys)
    ):
        return blob
    if not isinstance(blob, dict) or blob.get(FORMAT_KEY) != marker:
        raise ValueError(f"{path}: not a {marker} checkpoint")
    return blob


def fingerprint_content(blob: dict) -> dict:
    """What a content fingerprint of a loaded checkpoint hashes: ``blob`` less the marker of an ``UNMARKED_FORMATS``
    format, so a file with the marker and one without it fingerprint alike (others' markers stay in).

    Examples:
        >>> sorted(fingerprint_content({"format": GENERATOR_FORMAT, "config": {}, "extra": {}}))
        ['config', 'extra']
        >>> sorted(fingerprint_content({"format": ENCODER_FORMAT, "config": {}, "extra": {}}))
        ['config', 'extra', 'format']
    """
    if isinstance(blob, dict) and blob.get(FORMAT_KEY) in UNMARKED_FORMATS:
        return {key: value for key, value in blob.items() if key != FORMAT_KEY}
    return blob
