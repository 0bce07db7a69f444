"""``Learner``: the GPU-box half of an actor/learner split (replay, updates, versioned weights, checkpoints).

The learner owns what the robot does not need: the loss module and its target networks, the optimiser and the
demo/online replay. It is built in its own process from a user factory, so nothing but the factory crosses the
process boundary; the robot sends it transition batches and polls it for the policy's weights.

Weights are versioned by the number of updates they result from. ``get_weights(newer_than=v)`` returns ``None``
while the learner holds nothing newer than version ``v``, so an actor's regular poll costs one small message.

The learner is thread-safe: run as a threaded Ray actor (:func:`~kf_torchrl.distributed.launch_learner`), its
:meth:`Learner.run` loop keeps updating while other calls (transitions in, weights out) are served between two
updates. Weight polls never wait for an update: they return the copy made when the weights were published.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.checkpoint import Checkpoint, GlobalRNGState
from torchrl.objectives import LossModule
from torchrl.objectives.utils import TargetNetUpdater

from kf_torchrl._validation import positive_int
from kf_torchrl.data import DemoOnlineReplay


@dataclass
class LearnerComponents:
    """What a learner factory returns: everything the learner trains, built in the learner's own process.

    Args:
        loss: any TorchRL loss module; each update minimises the sum of its ``loss_*`` outputs.
        optimiser: optimises the loss module's parameters.
        replay: the demo/online replay; transitions the actor sends go through its ``extend`` (intervened rows
            to the demo buffer too). Add the demos in the factory.
        actor: the module whose weights the robot's policy receives (the loss's actor network, e.g. a
            ``ConsistencyActor``: the robot side loads them into its own copy).
        target_updater: steps the target networks after each update (e.g. ``SoftUpdate(loss, tau=0.005)``);
            ``None`` for a loss without targets.

    Examples:
        >>> import torch
        >>> from kf_torchrl.data import DemoOnlineReplay
        >>> from kf_torchrl.modules import ConsistencyActor, LatentBackbone
        >>> from kf_torchrl.objectives import ConRFTLoss
        >>> actor = ConsistencyActor(LatentBackbone(("z",), (4,), None, projection_dim=4), 2, hidden=(8,))
        >>> loss = ConRFTLoss(actor, None, q_weight=0.0)  # BC only: no critic, no targets
        >>> components = LearnerComponents(loss, torch.optim.Adam(loss.parameters()),
        ...                                DemoOnlineReplay(demo_capacity=10, online_capacity=10, batch_size=4), actor)
        >>> components.target_updater is None
        True
    """

    loss: LossModule
    optimiser: torch.optim.Optimizer
    replay: DemoOnlineReplay
    actor: nn.Module
    target_updater: TargetNetUpdater | None = None


@dataclass(frozen=True)
class VersionedWeights:
    """The actor's parameters and buffers (CPU, detached copies) after ``version`` learner updates.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> weights = VersionedWeights(3, TensorDict.from_module(torch.nn.Linear(2, 1)).data)
        >>> weights.version, sorted(weights.weights.keys())
        (3, ['bias', 'weight'])
    """

    version: int
    weights: TensorDictBase


class Learner:
    """Receives transition batches, updates the loss module on replay samples, and hands out versioned weights.

    Built from ``make_components``, a callable taking no argument and returning :class:`LearnerComponents`: in a
    Ray actor the factory travels to the learner's process and builds everything there (on its GPU, if the
    factory puts the modules there; sampled batches are moved to the loss's device).

    Updates start once ``min_transitions`` online transitions have been received (HIL-SERL's
    ``training_starts``) and the replay holds at least one row; before that :meth:`update` does nothing and
    returns 0. With ``min_transitions=0`` and demos in the replay, the learner can pre-train on demos alone.

    Every :meth:`update` call that made at least one update publishes the actor's weights under a new version,
    the total number of updates made (restored from a checkpoint with the rest). Version 0, published at
    construction, is the factory's initial actor: a robot that polls first adopts the learner's starting point.

    Args:
        make_components: builds the loss, optimiser, replay, actor and target updater.
        min_transitions: online transitions to receive before the first update.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from kf_torchrl.data import DemoOnlineReplay
        >>> from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
        >>> from kf_torchrl.objectives import ConRFTLoss
        >>> def make_components():
        ...     backbone = lambda: LatentBackbone(("z",), (4,), None, projection_dim=4)
        ...     actor = ConsistencyActor(backbone(), 2, hidden=(8,))
        ...     loss = ConRFTLoss(actor, EnsembleCritic(backbone(), 2, hidden=(8,)))
        ...     return LearnerComponents(loss, torch.optim.Adam(loss.parameters(), lr=1e-3),
        ...                              DemoOnlineReplay(demo_capacity=8, online_capacity=64, batch_size=8), actor,
        ...                              SoftUpdate(loss, tau=0.05))
        >>> learner = Learner(make_components, min_transitions=16)
        >>> batch = TensorDict({"z": torch.randn(10, 4), "action": torch.rand(10, 2) * 2 - 1, "next": {
        ...     "z": torch.randn(10, 4), "reward": torch.randn(10, 1), "done": torch.zeros(10, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(10, 1, dtype=torch.bool)}}, [10])
        >>> learner.add_transitions(batch)
        10
        >>> learner.update(5)  # 10 of the 16 transitions needed: no update yet
        0
        >>> learner.add_transitions(batch)
        20
        >>> learner.update(5)
        5
        >>> learner.get_weights(newer_than=0).version
        5
        >>> learner.get_weights(newer_than=5) is None  # the robot already acts on the latest weights
        True
    """

    def __init__(self, make_components: Callable[[], LearnerComponents], *, min_transitions: int = 0):
        components = make_components()
        if not isinstance(components, LearnerComponents):
            raise TypeError(f"make_components must return LearnerComponents, got {type(components).__name__}")
        self.components = components
        self.min_transitions = positive_int("min_transitions", min_transitions, minimum=0)
        self.counters = {"transitions_received": 0, "batches_received": 0, "updates_done": 0}
        self.last_losses: dict[str, float] = {}
        # One lock serialises what changes the learner (writes to the replay, update steps, restores); weight
        # polls and counters are read without it, so a robot's poll never waits for an update.
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._device = next(components.loss.parameters()).device
        self._checkpoint = Checkpoint(
            loss=components.loss,
            optimiser=components.optimiser,
            replay=components.replay,
            counters=self.counters,
            rng=GlobalRNGState(),
        )
        self._publish()

    # ----------------------------------------------------------------------------------------------- data in

    def add_transitions(self, batch: TensorDictBase) -> int:
        """Adds a batch of online transitions (any batch shape) to the replay; returns the total received."""
        rows = batch.numel()
        with self._lock:
            self.components.replay.extend(batch)
            self.counters["transitions_received"] += rows
            self.counters["batches_received"] += 1
            return self.counters["transitions_received"]

    def ready(self) -> bool:
        """Whether enough data has arrived for :meth:`update` to update."""
        return self.counters["transitions_received"] >= self.min_transitions and len(self.components.replay) > 0

    # ----------------------------------------------------------------------------------------------- updates

    def update(self, num_updates: int = 1) -> int:
        """Makes up to ``num_updates`` updates, then publishes the weights; returns how many were made.

        Makes none while :meth:`ready` is false. The lock is taken per update, so transitions and other calls
        are served between two updates.
        """
        positive_int("num_updates", num_updates, minimum=0)
        done = 0
        while done < num_updates and self.ready():
            with self._lock:
                self._update_once()
            done += 1
        if done:
            with self._lock:
                self._publish()
        return done

    def _update_once(self) -> None:
        loss, optimiser = self.components.loss, self.components.optimiser
        out = loss(self.components.replay.sample().to(self._device, non_blocking=True))
        terms = [value for key, value in out.items() if key.startswith("loss_")]
        if not terms:
            raise ValueError(f"the loss module returned no loss_* entry, only {sorted(out.keys())}")
        optimiser.zero_grad(set_to_none=True)
        sum(terms).backward()
        optimiser.step()
        if self.components.target_updater is not None:
            self.components.target_updater.step()
        self.counters["updates_done"] += 1
        self.last_losses = {key: value.item() for key, value in out.items() if value.numel() == 1}

    def run(
        self,
        total_updates: int | None = None,
        *,
        updates_per_publish: int = 10,
        max_updates_per_transition: float | None = None,
        idle_sleep_s: float = 0.01,
    ) -> int:
        """The learner's own loop: updates while data is there, publishing every ``updates_per_publish``.

        Waits (``idle_sleep_s`` at a time) while :meth:`ready` is false, and, with ``max_updates_per_transition``
        set, while its updates have reached that many per online transition received since it started: a fast
        learner beside a 10 Hz robot would otherwise make hundreds of updates per step on the first few
        transitions (the update-to-data ratio a single-process run fixes with ``updates_per_frame``). Returns after
        ``total_updates`` updates (``None``: never) or once :meth:`stop` is called from another thread or Ray
        call; returns how many updates it made.
        """
        if total_updates is not None:
            positive_int("total_updates", total_updates, minimum=0)
        positive_int("updates_per_publish", updates_per_publish)
        if max_updates_per_transition is not None and not max_updates_per_transition >= 0:
            raise ValueError(f"max_updates_per_transition must be >= 0 or None, got {max_updates_per_transition}")
        self._stop.clear()
        done, received_before = 0, self.counters["transitions_received"]
        while not self._stop.is_set() and (total_updates is None or done < total_updates):
            chunk = updates_per_publish if total_updates is None else min(updates_per_publish, total_updates - done)
            if max_updates_per_transition is not None:
                received = self.counters["transitions_received"] - received_before
                chunk = min(chunk, int(max_updates_per_transition * received) - done)
            made = self.update(chunk) if chunk > 0 else 0
            done += made
            if not made:
                time.sleep(idle_sleep_s)
        return done

    def stop(self) -> None:
        """Makes a running :meth:`run` return after its current update."""
        self._stop.set()

    # ----------------------------------------------------------------------------------------------- weights out

    def _publish(self) -> None:
        # A detached CPU copy, made once per publish: polls hand out this object, never live parameters.
        weights = TensorDict.from_module(self.components.actor).data.apply(lambda tensor: tensor.to("cpu", copy=True))
        self._published = VersionedWeights(self.counters["updates_done"], weights)

    def get_weights(self, newer_than: int = -1) -> VersionedWeights | None:
        """The latest published weights, or ``None`` if their version is not above ``newer_than``."""
        published = self._published
        return published if published.version > newer_than else None

    @property
    def weights_version(self) -> int:
        """Version of the latest published weights."""
        return self._published.version

    def stats(self) -> dict:
        """Counters (transitions and batches received, updates done), the weights' version, replay sizes and the
        last update's scalar losses."""
        replay = self.components.replay
        return {
            **self.counters,
            "weights_version": self.weights_version,
            "replay_rows": len(replay),
            "demo_rows": replay.num_demo,
            "online_rows": replay.num_online,
            "losses": dict(self.last_losses),
        }

    # ----------------------------------------------------------------------------------------------- checkpoints

    def save(self, path: str | Path) -> None:
        """Saves the loss module (networks and targets), optimiser, replay, counters and RNG states with
        ``torchrl.checkpoint.Checkpoint``, between two updates.

        ``path`` is on the learner's machine; make it absolute, as a Ray worker's working directory need not be the
        driver's.
        """
        with self._lock:
            self._checkpoint.save(Path(path))

    def restore(self, path: str | Path) -> None:
        """Restores what :meth:`save` wrote and republishes the weights under the restored version."""
        with self._lock:
            self._checkpoint.load(Path(path))
            self._publish()
