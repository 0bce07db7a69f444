"""Ray, imported only when a learner is launched or reached through it (an optional dependency: ``[sweep]``)."""

from __future__ import annotations

from collections.abc import Callable

from .learner import Learner, LearnerComponents

INSTALL_HINT = 'the actor/learner split runs over Ray: install it with pip install -e ".[sweep]"'


def require_ray():
    """Imports Ray, or raises an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    return ray


def launch_learner(
    make_components: Callable[[], LearnerComponents],
    *,
    num_cpus: float = 1,
    num_gpus: float = 0,
    max_concurrency: int = 4,
    resources: dict[str, float] | None = None,
    **learner_kwargs,
):
    """Starts a :class:`~kf_torchrl.distributed.Learner` as a Ray actor and returns its handle.

    ``make_components`` is pickled to the learner's process and called there. ``max_concurrency`` above 1 makes
    it a threaded actor, so that a running ``learner.run.remote(...)`` loop does not hold up the transitions and
    weight polls the robot sends (1: every call waits for the one before it, a running loop included).
    ``resources`` places it on a node (e.g. ``{"learner_box": 1}`` for a node started with that resource).
    Call ``ray.init`` first to choose the cluster.

    Raises:
        ImportError: Ray is not installed.
    """
    ray = require_ray()
    options = {"num_cpus": num_cpus, "num_gpus": num_gpus, "max_concurrency": max_concurrency}
    if resources:
        options["resources"] = resources
    return ray.remote(Learner).options(**options).remote(make_components, **learner_kwargs)
