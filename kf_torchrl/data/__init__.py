"""Data: demonstrations on disk, demo episodes as transitions, the demo/online replay mix, and the journal of an
online run's collector batches."""

from .demos import DemoFormatError, DemoSet, DemoWriter, load_demos, make_episode, manifest_differences
from .journal import BatchJournal, JournalEntry
from .lerobot import LeRobotFormatError, export_lerobot, import_lerobot, lerobot_info
from .replay import DemoOnlineReplay, ExtendCounts
from .transitions import episode_transitions, monte_carlo_returns, relabel_rewards

__all__ = [
    "BatchJournal",
    "DemoFormatError",
    "DemoOnlineReplay",
    "DemoSet",
    "DemoWriter",
    "ExtendCounts",
    "JournalEntry",
    "LeRobotFormatError",
    "episode_transitions",
    "export_lerobot",
    "import_lerobot",
    "lerobot_info",
    "load_demos",
    "make_episode",
    "manifest_differences",
    "monte_carlo_returns",
    "relabel_rewards",
]
