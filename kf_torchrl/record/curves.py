"""Curves as figures: a training run's learning curves, and episodes' progress against time under each reward."""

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


def plot_progress(
    episodes: list[dict], progress: dict, horizon: int, stages: int, path: str | Path, title: str
) -> Path:
    """Progress against time under each reward, and the true stage, for the first episode of each kind: one panel
    per reward, three a row; the first success is drawn wide and on top (failures often share its first stages).

    Args:
        episodes: one dict per episode, as ``kf_torchrl.reward_metrics.measures`` reads them: ``kind``, ``success``
            and ``stage`` (the true stage of each of its ``T + 1`` frames).
        progress: reward name -> each episode's stage after each of its ``T`` steps.
        horizon: H, the rewards' stages (the panels' height).
        stages: the task's true stages (the true-stage panel's height).
        path: the figure's file.
        title: the figure's title.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> episodes = [{"kind": "success", "success": True, "stage": torch.tensor([0, 1, 2])},
        ...             {"kind": "stall", "success": False, "stage": torch.tensor([0, 1, 1])}]
        >>> progress = {"clock": [torch.tensor([1, 2]), torch.tensor([1, 2])]}
        >>> plot_progress(episodes, progress, 2, 2, Path(tempfile.mkdtemp()) / "progress.png", "demo").exists()
        True
    """
    shown = {}
    for i, episode in enumerate(episodes):
        shown.setdefault(episode["kind"], i)
    panels = {"true stage": [episode["stage"][1:] for episode in episodes], **progress}
    columns = 3
    rows = -(-len(panels) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 2.8 * rows), sharex=True, squeeze=False)
    axes = axes.flatten()
    for axis in axes[len(panels) :]:
        axis.axis("off")
    for axis, (name, series) in zip(axes, panels.items()):
        for kind, i in shown.items():
            wide = episodes[i]["success"]
            steps = range(1, len(series[i]) + 1)
            axis.step(steps, series[i], where="post", label=kind, lw=2.2 if wide else 1.4, zorder=3 if wide else 2)
        top = stages if name == "true stage" else horizon
        axis.set(title=name, xlabel="step", ylim=(-0.3, top + 0.3))
    for axis in axes[::columns]:
        axis.set_ylabel("stage")
    axes[0].legend(fontsize=7, loc="upper left")
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
