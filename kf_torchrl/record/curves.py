"""A training run's learning curves as a figure."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PANELS = (
    ("eval/success_rate", "success rate (eval)"),
    ("train/intervention_rate", "intervention rate"),
    ("train/episode_length", "episode length"),
)


def plot_curves(history: list[dict], path: str | Path, title: str) -> Path:
    """Success rate (evaluation), intervention rate and episode length (training) against env steps, from a
    ``Loggers.history``; per-batch values are drawn faint under their running mean over ten batches.

    Examples:
        >>> import tempfile
        >>> history = [{"frames": 100 * i, "train/intervention_rate": 0.1, "train/episode_length": 50.0}
        ...            for i in range(1, 4)] + [{"frames": 300, "eval/success_rate": 0.5}]
        >>> plot_curves(history, Path(tempfile.mkdtemp()) / "curves.png", "demo").exists()
        True
    """
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for axis, (key, label) in zip(axes, PANELS):
        points = [(row["frames"], row[key]) for row in history if key in row]
        if points and key.startswith("eval"):
            axis.plot(*zip(*points), marker="o")
        elif points:
            frames, values = map(np.asarray, zip(*points))
            axis.plot(frames, values, alpha=0.3, label="per batch")
            window = min(10, len(values))
            axis.plot(
                frames[window - 1 :],
                np.convolve(values, np.ones(window) / window, mode="valid"),
                label=f"mean of {window}",
            )
            axis.legend(fontsize=8)
        axis.set_xlabel("env steps")
        axis.set_title(label)
        axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
