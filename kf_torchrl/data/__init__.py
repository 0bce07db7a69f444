"""Data: demonstrations on disk, demo episodes as transitions, and the demo/online replay mix."""

from .demos import DemoFormatError, DemoSet, DemoWriter, load_demos, make_episode
from .replay import DemoOnlineReplay, ExtendCounts
from .transitions import episode_transitions, monte_carlo_returns, relabel_rewards

__all__ = [
    "DemoFormatError",
    "DemoOnlineReplay",
    "DemoSet",
    "DemoWriter",
    "ExtendCounts",
    "episode_transitions",
    "load_demos",
    "make_episode",
    "monte_carlo_returns",
    "relabel_rewards",
]
