import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import pytest  # noqa: E402
import torch  # noqa: E402

# tyro collects the hashable values of builtins when it is imported, and a doctest that prints a tuple of lists
# leaves it in builtins._, which then fails that import (TypeError: unhashable type): import it before any doctest.
import tyro  # noqa: E402, F401


@pytest.fixture
def one_thread():
    """Small networks run faster on one thread, and much faster when the CPU is shared (use with usefixtures)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
