"""Picture strips and videos of two-camera episodes, written with imageio (GIF needs no ffmpeg binary)."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np


def _stack_views(front: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """Puts the wrist view under the front view, left-aligned and padded to the front view's width."""
    if wrist.shape[1] > front.shape[1]:
        raise ValueError(f"wrist image {wrist.shape} is wider than the front image {front.shape}")
    pad = np.full((wrist.shape[0], front.shape[1] - wrist.shape[1], 3), 255, dtype=np.uint8)
    return np.concatenate([front, np.concatenate([wrist, pad], axis=1)], axis=0)


def picture_strip(frames: list[tuple[np.ndarray, np.ndarray]], count: int = 8) -> np.ndarray:
    """``count`` evenly spaced (front, wrist) frames side by side, the wrist view below each front view.

    Args:
        frames: the episode's frames, each a pair of ``uint8`` images of shape ``(H, W, 3)``.
        count: how many frames to show; the first and the last are always included.

    Examples:
        >>> import numpy as np
        >>> frames = [(np.zeros((64, 64, 3), np.uint8), np.zeros((32, 32, 3), np.uint8))] * 10
        >>> picture_strip(frames, count=4).shape
        (96, 256, 3)
    """
    if not frames:
        raise ValueError("picture_strip needs at least one frame")
    picks = np.unique(np.linspace(0, len(frames) - 1, num=min(count, len(frames))).round().astype(int))
    return np.concatenate([_stack_views(*frames[i]) for i in picks], axis=1)


def save_picture_strip(frames, path: str | Path, count: int = 8) -> Path:
    """Writes ``picture_strip(frames, count)`` as a PNG and returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, picture_strip(frames, count))
    return path


def save_video(frames, path: str | Path, fps: int = 10) -> Path:
    """Writes the (front, wrist) frames as an animated GIF, wrist view below the front view."""
    if not frames:
        raise ValueError("save_video needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack([_stack_views(*pair) for pair in frames]), duration=1000 / fps, loop=0)
    return path
