"""The actor/learner split of real-robot RL (HIL-SERL, SERL), over Ray: the robot acts, the GPU box learns.

- :class:`Learner` (learner side, a Ray actor via :func:`launch_learner`): replay, updates, versioned weights,
  checkpoints; built in its own process from a factory returning :class:`LearnerComponents`.
- :class:`ActorLoop` / :func:`run_actor` (robot side): env, policy inference and interventions through a TorchRL
  ``Collector``; transitions go to the learner as non-blocking Ray calls, weights come back on a timed poll, and
  the robot keeps acting on its last weights when the learner is slow or gone.

Ray is optional (``pip install -e ".[sweep]"``): it is imported only to launch a learner or reach one through its
handle; an in-process :class:`Learner` works without it.
"""

from .actor import ActorConfig, ActorLoop, ActorReport, run_actor
from .learner import Learner, LearnerComponents, VersionedWeights
from .ray_learner import launch_learner

__all__ = [
    "ActorConfig",
    "ActorLoop",
    "ActorReport",
    "Learner",
    "LearnerComponents",
    "VersionedWeights",
    "launch_learner",
    "run_actor",
]
