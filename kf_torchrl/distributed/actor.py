"""``ActorLoop``: the robot half of an actor/learner split (env, policy inference, interventions).

The robot's computer steps the env with the policy (an ``InterventionPolicy`` when a human may take over),
sends every batch of transitions to the learner and polls it for new weights, as HIL-SERL and SERL actors do.
Nothing the robot does waits on the learner for long: a send is a Ray future, collected later; a weight poll
waits at most ``poll_timeout_s``. If the learner is slow the robot keeps acting on the weights it has; if the
learner is gone (its process died: Ray's ``RayActorError``) the robot keeps acting, keeps the transitions it
could not deliver and tries the learner again every ``retry_every`` steps. Each condition is logged as a warning
once (a slow poll once per loop, an outage once until the learner answers again); the report counts them all.

Why a TorchRL ``Collector`` rather than ``env.rollout`` steps: it is what the single-process recipe uses, it
resets finished episodes itself (within and across batches), sets the exploration mode and runs the policy
without gradients, and its batches are the natural unit to send. The cost: weights are polled and loaded at
batch boundaries only, so the poll period is counted in whole batches.

Transitions are never lost silently. Each batch waits in a bounded local backlog until it is sent, and is held
while in flight (at most ``max_in_flight`` batches) until the learner acknowledges it; a send that fails because
the learner is gone puts the batch back at the head of the backlog. The backlog holds at most
``backlog_capacity`` rows; beyond that the oldest rows are dropped (the learner's online
replay is first-in first-out too, so the freshest data is what it would keep), with a warning the first time,
and counted. :attr:`ActorLoop.report` accounts for every step: ``steps == delivered + in_flight + kept +
dropped``; :meth:`ActorLoop.kept_transitions` hands the kept rows to the caller (to save them, or send them to a
new learner).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.envs import EnvBase

from .._validation import positive_int
from .learner import Learner, VersionedWeights
from .ray_learner import require_ray

log = logging.getLogger(__name__)


@dataclass
class ActorConfig:
    """How the robot side collects, sends and polls.

    Examples:
        >>> ActorConfig(frames_per_batch=10, poll_every=20).max_in_flight
        4
    """

    frames_per_batch: int = 50
    """env steps per collector batch, the unit sent to the learner (5 s of robot time at 10 Hz)"""
    poll_every: int = 100
    """env steps between weight polls, polled at the first batch boundary at or past each period"""
    poll_timeout_s: float = 0.01
    """longest a weight poll holds the robot; a poll left unanswered is checked again at later steps"""
    max_in_flight: int = 4
    """batches sent and not yet acknowledged; later batches wait in the backlog meanwhile"""
    backlog_capacity: int = 20_000
    """rows kept on the robot while they cannot be sent; beyond it the oldest rows are dropped, and counted"""
    retry_every: int = 200
    """env steps between attempts to reach a learner found gone"""
    weights_submodule: str = ""
    """the module of the policy the learner's weights load into, as ``policy.get_submodule`` names it: "" for the
    policy itself, "policy" for the actor that an ``InterventionPolicy`` wraps"""

    def __post_init__(self):
        for name in ("frames_per_batch", "poll_every", "max_in_flight", "backlog_capacity", "retry_every"):
            positive_int(name, getattr(self, name))
        if not self.poll_timeout_s >= 0:
            raise ValueError(f"poll_timeout_s must be >= 0, got {self.poll_timeout_s!r}")


@dataclass(frozen=True)
class ActorReport:
    """Where every transition the robot collected went, and which weights it acts on.

    ``steps == delivered + in_flight + kept + dropped`` always holds.

    Attributes:
        steps: env steps collected.
        batches: collector batches.
        delivered: rows the learner acknowledged.
        in_flight: rows sent, not yet acknowledged.
        kept: rows in the robot's backlog, not sent yet (see ``ActorLoop.kept_transitions``).
        dropped: rows dropped because the backlog was full.
        weights_version: version of the weights the policy acts on (-1: the policy's own initial weights).
        weight_loads: times new weights were loaded.
        slow_polls: weight polls the learner did not answer within the timeout.
        learner_outages: times the learner was found gone.
        learner_reachable: whether the last call to the learner succeeded.

    Examples:
        >>> report = ActorReport(steps=100, batches=10, delivered=60, in_flight=10, kept=20, dropped=10,
        ...                      weights_version=4, weight_loads=2, slow_polls=0, learner_outages=1,
        ...                      learner_reachable=False)
        >>> report.undelivered
        30
    """

    steps: int
    batches: int
    delivered: int
    in_flight: int
    kept: int
    dropped: int
    weights_version: int
    weight_loads: int
    slow_polls: int
    learner_outages: int
    learner_reachable: bool

    @property
    def undelivered(self) -> int:
        """Rows still on the robot's side: in flight or kept."""
        return self.in_flight + self.kept


class _LocalTransport:
    """An in-process :class:`Learner`: each call runs at once and returns a completed future."""

    def __init__(self, learner: Learner):
        self.learner = learner

    def call(self, method: str, *args, **kwargs) -> Future:
        future = Future()
        try:
            future.set_result(getattr(self.learner, method)(*args, **kwargs))
        except Exception as error:  # handed to the caller through the future, as a Ray call's would be
            future.set_exception(error)
        return future

    @staticmethod
    def unreachable(error: BaseException) -> bool:
        return False


class _RayTransport:
    """A learner running as a Ray actor: each call is a ``.remote()`` future."""

    def __init__(self, handle, ray):
        self.handle = handle
        self._actor_error = ray.exceptions.RayActorError

    def call(self, method: str, *args, **kwargs) -> Future:
        try:
            return getattr(self.handle, method).remote(*args, **kwargs).future()
        except self._actor_error as error:
            future = Future()
            future.set_exception(error)
            return future

    def unreachable(self, error: BaseException) -> bool:
        # The learner's process is dead, restarting or cut off. Anything else (a RayTaskError wrapping the
        # learner's own exception) means it refused the call: resending the same data cannot fix that.
        return isinstance(error, self._actor_error)


def _transport(learner):
    if isinstance(learner, Learner):
        return _LocalTransport(learner)
    ray = require_ray()
    if isinstance(learner, ray.actor.ActorHandle):
        return _RayTransport(learner, ray)
    raise TypeError(f"learner must be a Learner or the Ray actor handle of one, got {type(learner).__name__}")


class ActorLoop:
    """Collects with the policy, sends each batch to the learner without blocking, and loads the weights it
    publishes.

    ``learner`` is a Ray actor handle (:func:`~kf_torchrl.distributed.launch_learner`) or, for tests and
    single-process runs, a :class:`Learner`. The loop is stepped by the caller (:meth:`step`, one collector
    batch; :meth:`run`, a number of env steps), so a recipe keeps its explicit loop and logs what it likes from
    each batch. Call :meth:`finish` at the end to deliver what is left, then :meth:`close`.

    Weights: the first poll (after the first batch) asks for any version and adopts the learner's weights; later
    polls ask for a version above the one the policy holds. After an outage the next poll asks for any version
    again, so that a restarted learner, whose count restarts from its checkpoint, is listened to.

    Args:
        env: the env (on a robot, the hardware env; its transforms run here).
        policy: the policy the env runs; the learner's weights load into its ``config.weights_submodule``.
        learner: a Ray actor handle of a :class:`Learner`, or a :class:`Learner`.
        config: batch size, poll period and timeout, in-flight cap, backlog bound, retry period (default
            ``ActorConfig()``).
        send_keys: the entries sent to the learner (``None``: all the collector writes).

    Examples:
        >>> import kf_lab, torch
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        >>> from torchrl.objectives import SoftUpdate
        >>> from kf_torchrl.data import DemoOnlineReplay
        >>> from kf_torchrl.distributed import Learner, LearnerComponents
        >>> from kf_torchrl.modules import ConsistencyActor, LatentBackbone
        >>> from kf_torchrl.objectives import ConRFTLoss
        >>> def make_actor():  # kf_lab's state mode: proprio (7) and object_state (9)
        ...     return ConsistencyActor(LatentBackbone(("object_state",), (9,), "proprio", 7, projection_dim=8), 7,
        ...                             hidden=(16,))
        >>> def make_components():  # BC only, to keep the example small
        ...     actor = make_actor()
        ...     loss = ConRFTLoss(actor, None, q_weight=0.0)
        ...     return LearnerComponents(loss, torch.optim.Adam(loss.parameters()),
        ...                              DemoOnlineReplay(demo_capacity=10, online_capacity=100, batch_size=8), actor,
        ...                              SoftUpdate(loss, tau=0.05))
        >>> learner = Learner(make_components, min_transitions=20)
        >>> env = TransformedEnv(GymEnv(kf_lab.ENV_IDS["petri_dish_delidding"], obs_mode="state"), InitTracker())
        >>> with ActorLoop(env, make_actor(), learner, ActorConfig(frames_per_batch=10, poll_every=20)) as loop:
        ...     _ = loop.run(40)  # the first poll, after step 10, adopts the learner's version 0
        ...     learner.update(3)
        ...     report = loop.run(20)  # the poll after step 50 loads version 3
        3
        >>> report.steps, report.delivered, report.weights_version, learner.stats()["transitions_received"]
        (60, 60, 3, 60)
    """

    def __init__(
        self,
        env: EnvBase,
        policy: TensorDictModuleBase,
        learner,
        config: ActorConfig | None = None,
        *,
        send_keys: Sequence[NestedKey] | None = None,
    ):
        self.config = config = config or ActorConfig()
        self.policy = policy
        self.weights_module = policy.get_submodule(config.weights_submodule)
        # Live references to the module's parameters and buffers: new weights are copied into them in place.
        self._params = TensorDict.from_module(self.weights_module)
        if self._params.is_empty():
            raise ValueError(f"the policy's module {config.weights_submodule!r} has no parameters to receive")
        self._transport = _transport(learner)
        self.send_keys = None if send_keys is None else list(send_keys)
        self.collector = Collector(env, policy, frames_per_batch=config.frames_per_batch, total_frames=-1)
        self._backlog: deque[TensorDictBase] = deque()
        self._backlog_rows = 0
        self._in_flight: list[tuple[Future, TensorDictBase]] = []
        self._weights_request: Future | None = None
        self._steps = self._batches = self._delivered = self._dropped = 0
        self._weights_version, self._weight_loads, self._slow_polls, self._outages = -1, 0, 0, 0
        self._reachable, self._retry_at, self._adopt_any_version = True, 0, True
        self._next_poll = 0
        self._slow_warned = self._drop_warned = False

    # ----------------------------------------------------------------------------------------------- stepping

    def step(self) -> TensorDictBase:
        """Collects one batch, queues it for the learner, sends what the in-flight cap allows, polls for weights
        when a poll is due; returns the batch (all the collector wrote, whatever ``send_keys``)."""
        batch = self.collector.next()
        self._steps += batch.numel()
        self._batches += 1
        self._keep(batch if self.send_keys is None else batch.select(*self.send_keys))
        self._settle()
        self._send_backlog()
        if self._steps >= self._next_poll:
            self._poll_weights()
            self._next_poll = self._steps + self.config.poll_every
        self._settle()  # acknowledgements that came back meanwhile (an in-process learner's at once)
        return batch

    def run(self, steps: int) -> ActorReport:
        """Steps until ``steps`` more env steps are collected (whole batches: may run past it by less than one)."""
        target = self._steps + steps
        while self._steps < target:
            self.step()
        return self.report

    def finish(self, timeout_s: float = 10.0) -> ActorReport:
        """Sends the backlog and waits, at most ``timeout_s``, for the learner to acknowledge everything in flight.

        A learner found gone gets one more try, whatever ``retry_every``. What could not be delivered is in the
        report (``kept``, ``in_flight``) and in :meth:`kept_transitions`.
        """
        deadline = time.monotonic() + timeout_s
        self._retry_at = min(self._retry_at, self._steps)
        while True:
            self._settle()
            self._send_backlog()
            remaining = deadline - time.monotonic()
            if not self._in_flight or remaining <= 0:
                return self.report
            wait([future for future, _ in self._in_flight], timeout=remaining, return_when=FIRST_COMPLETED)

    def kept_transitions(self) -> TensorDictBase | None:
        """The rows waiting in the backlog, oldest first (``None`` if there are none); they stay kept."""
        return torch.cat(list(self._backlog)) if self._backlog else None

    @property
    def report(self) -> ActorReport:
        """The counters now."""
        return ActorReport(
            steps=self._steps,
            batches=self._batches,
            delivered=self._delivered,
            in_flight=sum(rows.numel() for _, rows in self._in_flight),
            kept=self._backlog_rows,
            dropped=self._dropped,
            weights_version=self._weights_version,
            weight_loads=self._weight_loads,
            slow_polls=self._slow_polls,
            learner_outages=self._outages,
            learner_reachable=self._reachable,
        )

    def close(self) -> None:
        """Shuts the collector down (and closes the env)."""
        self.collector.shutdown()

    def __enter__(self) -> ActorLoop:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------------- sending

    def _may_call(self) -> bool:
        return self._reachable or self._steps >= self._retry_at

    def _keep(self, batch: TensorDictBase) -> None:
        batch = batch.reshape(-1)
        self._backlog.append(batch)
        self._backlog_rows += batch.numel()
        self._trim_backlog()

    def _trim_backlog(self) -> None:
        excess = self._backlog_rows - self.config.backlog_capacity
        if excess > 0 and not self._drop_warned:
            log.warning(
                "the robot's backlog is full (%d rows): dropping the oldest transitions; the report counts them",
                self.config.backlog_capacity,
            )
            self._drop_warned = True
        while excess > 0:
            oldest = self._backlog[0]
            if oldest.numel() <= excess:
                self._backlog.popleft()
                dropped = oldest.numel()
            else:
                self._backlog[0] = oldest[excess:]
                dropped = excess
            self._backlog_rows -= dropped
            self._dropped += dropped
            excess -= dropped

    def _send_backlog(self) -> None:
        # While the learner is thought gone, a due retry sends a single batch: a probe, not the whole backlog.
        cap = self.config.max_in_flight if self._reachable else 1
        while self._backlog and len(self._in_flight) < cap and self._may_call():
            rows = self._backlog.popleft()
            self._backlog_rows -= rows.numel()
            self._in_flight.append((self._transport.call("add_transitions", rows), rows))

    def _settle(self) -> None:
        """Books the finished sends and a finished weight poll; failed sends go back to the head of the backlog."""
        pending, returned, refusal = [], [], None
        for future, rows in self._in_flight:
            if not future.done():
                pending.append((future, rows))
            elif future.exception() is None:
                self._delivered += rows.numel()
                self._contact()
            elif self._transport.unreachable(future.exception()):
                returned.append(rows)
                self._lost_contact(future.exception())
            else:
                self._dropped += rows.numel()
                refusal = refusal or (rows.numel(), future.exception())
        self._in_flight = pending
        if returned:
            self._backlog.extendleft(reversed(returned))  # the oldest rows first, as they were sent
            self._backlog_rows += sum(rows.numel() for rows in returned)
            self._trim_backlog()
        if refusal is not None:
            raise RuntimeError(
                f"the learner refused a batch of {refusal[0]} transitions (counted as dropped): {refusal[1]}"
            ) from refusal[1]
        if self._weights_request is not None and self._weights_request.done():
            self._take_weights()

    def _contact(self) -> None:
        if not self._reachable:
            log.warning("the learner is reachable again: sending the %d transitions kept meanwhile", self._backlog_rows)
        self._reachable = True

    def _lost_contact(self, error: BaseException) -> None:
        if self._reachable:
            self._outages += 1
            log.warning(
                "the learner is gone (%s: %s): acting on weights version %d, keeping transitions on the "
                "robot (at most %d rows) and retrying every %d steps",
                type(error).__name__,
                error,
                self._weights_version,
                self.config.backlog_capacity,
                self.config.retry_every,
            )
        self._reachable = False
        self._retry_at = self._steps + self.config.retry_every
        self._adopt_any_version = True

    # ----------------------------------------------------------------------------------------------- weights

    def _poll_weights(self) -> None:
        if not self._may_call():
            return
        if self._weights_request is None:  # else the last poll is still unanswered: wait for it, ask nothing new
            newer_than = -1 if self._adopt_any_version else self._weights_version
            self._weights_request = self._transport.call("get_weights", newer_than=newer_than)
        done, _ = wait([self._weights_request], timeout=self.config.poll_timeout_s)
        if done:
            self._take_weights()
            return
        self._slow_polls += 1
        if not self._slow_warned:
            log.warning(
                "the learner did not answer a weights poll within %.3f s: acting on weights version %d meanwhile",
                self.config.poll_timeout_s,
                self._weights_version,
            )
            self._slow_warned = True

    def _take_weights(self) -> None:
        request, self._weights_request = self._weights_request, None
        error = request.exception()
        if error is not None:
            if not self._transport.unreachable(error):
                raise RuntimeError(f"the learner failed to hand out its weights: {error}") from error
            self._lost_contact(error)
            return
        self._contact()
        answer = request.result()
        if answer is not None:
            self._load(answer)
        self._adopt_any_version = False

    def _load(self, answer: VersionedWeights) -> None:
        expected, received = set(self._params.keys(True, True)), set(answer.weights.keys(True, True))
        if expected != received:
            raise ValueError(
                f"the learner's weights do not fit the policy's module {self.config.weights_submodule!r}:"
                f" missing {sorted(map(str, expected - received))}, unexpected "
                f"{sorted(map(str, received - expected))}"
            )
        with torch.no_grad():
            self._params.update_(answer.weights)
        self._weights_version = answer.version
        self._weight_loads += 1


def run_actor(
    make_env: Callable[[], EnvBase],
    make_policy: Callable[[EnvBase], TensorDictModuleBase],
    learner,
    steps: int,
    config: ActorConfig | None = None,
    *,
    send_keys: Sequence[NestedKey] | None = None,
    finish_timeout_s: float = 10.0,
) -> tuple[ActorReport, TensorDictBase | None]:
    """The robot side in one call: builds the env and the policy, runs ``steps`` env steps, delivers what it can.

    Run it on the robot's computer (the driver, or a Ray task placed there). ``make_policy`` receives the env
    (its specs size the policy). Returns the report and the transitions that could not be delivered (``None`` if
    all were); save those, they are nowhere else.

    Examples:
        >>> import kf_lab, torch
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        >>> from kf_torchrl.data import DemoOnlineReplay
        >>> from kf_torchrl.distributed import Learner, LearnerComponents
        >>> from kf_torchrl.modules import ConsistencyActor, LatentBackbone
        >>> from kf_torchrl.objectives import ConRFTLoss
        >>> def make_actor(env=None):
        ...     return ConsistencyActor(LatentBackbone(("object_state",), (9,), "proprio", 7, projection_dim=8), 7,
        ...                             hidden=(16,))
        >>> def make_components():
        ...     actor = make_actor()
        ...     loss = ConRFTLoss(actor, None, q_weight=0.0)
        ...     return LearnerComponents(loss, torch.optim.Adam(loss.parameters()),
        ...                              DemoOnlineReplay(demo_capacity=10, online_capacity=100, batch_size=8), actor)
        >>> def make_env():
        ...     return TransformedEnv(GymEnv(kf_lab.ENV_IDS["petri_dish_delidding"], obs_mode="state"), InitTracker())
        >>> report, undelivered = run_actor(make_env, make_actor, Learner(make_components), 20,
        ...                                 ActorConfig(frames_per_batch=10))
        >>> report.delivered, report.weights_version, undelivered is None
        (20, 0, True)
    """
    env = make_env()
    with ActorLoop(env, make_policy(env), learner, config, send_keys=send_keys) as loop:
        loop.run(steps)
        report = loop.finish(finish_timeout_s)
        return report, loop.kept_transitions()
