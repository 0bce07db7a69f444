"""Data: demonstrations on disk."""

from .demos import DemoFormatError, DemoSet, DemoWriter, load_demos, make_episode

__all__ = ["DemoFormatError", "DemoSet", "DemoWriter", "load_demos", "make_episode"]
