"""Pictures and videos of episodes, and the tables recipes write."""

from .media import picture_strip, save_picture_strip, save_video
from .tables import markdown_table, save_results

__all__ = ["markdown_table", "save_results", "picture_strip", "save_picture_strip", "save_video"]
