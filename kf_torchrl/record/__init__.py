"""Records of runs: training logs and curves, episodes' progress, pictures and videos of episodes, and the tables
recipes write."""

from .curves import plot_curves, plot_progress
from .loggers import EpisodeLog, Loggers
from .media import picture_strip, save_picture_strip, save_video
from .tables import markdown_table, save_results

__all__ = [
    "EpisodeLog",
    "Loggers",
    "markdown_table",
    "plot_curves",
    "plot_progress",
    "save_results",
    "picture_strip",
    "save_picture_strip",
    "save_video",
]
