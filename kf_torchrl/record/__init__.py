"""Pictures and videos of episodes."""

from .media import picture_strip, save_picture_strip, save_video

__all__ = ["picture_strip", "save_picture_strip", "save_video"]
