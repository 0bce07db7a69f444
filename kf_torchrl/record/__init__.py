"""Records of runs: training logs and curves, pictures and videos of episodes, and the tables recipes write."""

from .curves import plot_curves
from .loggers import EpisodeLog, Loggers
from .media import picture_strip, save_picture_strip, save_video
from .tables import markdown_table, save_results

__all__ = [
    "EpisodeLog",
    "Loggers",
    "markdown_table",
    "plot_curves",
    "save_results",
    "picture_strip",
    "save_picture_strip",
    "save_video",
]
