"""The checkpoint file convention of the encoders, the keyframe generators and the pixel encoders.

A checkpoint is one ``torch.save``'d dict holding only tensors, containers and plain values, so that it loads with
``torch.load(..., weights_only=True)`` (no pickled code runs). Its ``"format"`` key names what it holds, its
``"extra"`` key holds the caller's JSON-like metadata, and the owner of the format adds the rest (config, weights).

Generator checkpoints saved without the ``"format"`` key still load (``unmarked_keys``); ``fingerprint_content``
leaves their marker out of what a content fingerprint hashes, so the same generator fingerprints alike whether its
file carries the marker or not.

``replace_directory`` and ``recover_directory`` replace a checkpoint folder (an online run's) so that a process
killed at any moment leaves a complete one behind.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Set
from pathlib import Path

import torch

FORMAT_KEY = "format"
ENCODER_FORMAT = "kf_torchrl.vq_autoencoder"
GENERATOR_FORMAT = "kf_torchrl.keyframe_generator"
PIXEL_ENCODER_FORMAT = "kf_torchrl.pixel_encoder"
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


def _sibling(path: Path, suffix: str) -> Path:
    return path.with_name(path.name + suffix)


def sync_tree(path: str | Path) -> None:
    """``fsync`` of every file and folder under ``path`` (and of ``path``): what was written reaches the disk, so
    that a rename published after it survives a power loss with the content it names."""
    for root, _, files in os.walk(path):
        for name in files:
            with open(os.path.join(root, name), "rb") as file:
                os.fsync(file.fileno())
        sync_folder(root)


def sync_folder(path: str | Path) -> None:
    """``fsync`` of a folder: makes the renames and removals of its entries durable."""
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def recover_directory(path: str | Path) -> Path:
    """Puts back the folder ``replace_directory`` was replacing when its process was killed: the previous one, if
    the kill fell between its two renames; the new one's unfinished writing is removed. Returns ``path``.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "checkpoint"
        >>> _ = replace_directory(folder, lambda stage: stage.mkdir() or (stage / "step").write_text("1"))
        >>> _ = folder.rename(folder.with_name("checkpoint.previous"))  # killed between the two renames
        >>> (recover_directory(folder) / "step").read_text()
        '1'
    """
    path = Path(path)
    previous, stage = _sibling(path, ".previous"), _sibling(path, ".partial")
    if previous.exists():
        if path.exists():  # the swap was complete, only the old folder's removal was cut short
            shutil.rmtree(previous)
        else:
            os.replace(previous, path)
    # an unfinished new folder, and what TorchRL's Checkpoint.save stages beside it (".<name>.stage-<uuid>")
    for unfinished in (stage, *path.parent.glob(f".{stage.name}.*")):
        shutil.rmtree(unfinished, ignore_errors=True)
    return path


def replace_directory(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Replaces the folder ``path`` (if any) by the one ``write(stage)`` makes at a stage path beside it, so that
    whenever the process is killed (SIGKILL, power loss) a complete folder is left: the previous one until the new
    one is written and synced, then the new one. Two renames swap them (POSIX cannot rename a folder onto a
    non-empty one); between them the previous folder waits at ``<path>.previous``, where ``recover_directory``
    finds it. ``write`` may be ``torchrl.checkpoint.Checkpoint.save``.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp()) / "checkpoint"
        >>> def writer(step):
        ...     def write(stage):
        ...         stage.mkdir()
        ...         (stage / "step").write_text(str(step))
        ...         if step == 2:
        ...             raise KeyboardInterrupt  # stopped while writing
        ...     return write
        >>> _ = replace_directory(folder, writer(1))
        >>> try:
        ...     _ = replace_directory(folder, writer(2))
        ... except KeyboardInterrupt:
        ...     pass
        >>> (folder / "step").read_text(), sorted(p.name for p in folder.parent.iterdir())
        ('1', ['checkpoint'])
    """
    path = recover_directory(path)
    stage, previous = _sibling(path, ".partial"), _sibling(path, ".previous")
    try:
        write(stage)
        sync_tree(stage)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if path.exists():
        os.replace(path, previous)
    os.replace(stage, path)
    sync_folder(path.parent)
    shutil.rmtree(previous, ignore_errors=True)
    return path
