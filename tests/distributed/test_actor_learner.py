"""The actor/learner split: the learner's versioned weights in-process, then robot and learner in two processes
over Ray on loopback, and a learner that stalls and dies under a robot that keeps acting."""

import logging
import os
import threading
import time
from functools import partial
from pathlib import Path

import kf_lab

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.objectives import SoftUpdate

from kf_torchrl.data import DemoOnlineReplay
from kf_torchrl.distributed import ActorConfig, ActorLoop, Learner, LearnerComponents, launch_learner
from kf_torchrl.hil import Intervener, InterventionPolicy
from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone
from kf_torchrl.objectives import ConRFTLoss

TASK = "petri_dish_delidding"
OBJECT_STATE_DIM = 9  # petri dish de-lidding's object_state in kf_lab's state mode
SENT = (
    "proprio",
    "object_state",
    "action",
    *(("next", key) for key in ("proprio", "object_state", "reward", "done", "terminated")),
)


def backbone():
    return LatentBackbone(("object_state",), (OBJECT_STATE_DIM,), "proprio", 7, projection_dim=8)


def make_actor(seed=None):
    if seed is not None:
        torch.manual_seed(seed)
    return ConsistencyActor(backbone(), kf_lab.conventions.ACTION_DIM, hidden=(16,))


def make_components(seed=0, online_capacity=1000):
    """A tiny ConRFT learner; module-level so that a Ray worker can import it (the fixture puts this folder on
    the workers' PYTHONPATH)."""
    torch.manual_seed(seed)
    actor = make_actor()
    loss = ConRFTLoss(actor, EnsembleCritic(backbone(), kf_lab.conventions.ACTION_DIM, hidden=(16,)))
    return LearnerComponents(
        loss,
        torch.optim.Adam(loss.parameters(), lr=1e-2),
        DemoOnlineReplay(demo_capacity=16, online_capacity=online_capacity, batch_size=16),
        actor,
        SoftUpdate(loss, tau=0.1),
    )


def make_env(seed=0):
    env = TransformedEnv(GymEnv(kf_lab.ENV_IDS[TASK], obs_mode="state"), InitTracker())
    env.set_seed(seed)
    return env


def transitions(n, intervened=False):
    return TensorDict(
        {
            "proprio": torch.randn(n, 7),
            "object_state": torch.randn(n, OBJECT_STATE_DIM),
            "action": torch.rand(n, 7) * 2 - 1,
            "intervened": torch.full((n, 1), intervened),
            "next": {
                "proprio": torch.randn(n, 7),
                "object_state": torch.randn(n, OBJECT_STATE_DIM),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def params_of(module):
    return TensorDict.from_module(module).data.clone()


def assert_same(first, second):
    for key in first.keys(True, True):
        torch.testing.assert_close(first[key], second[key], rtol=0, atol=0)


def differ(first, second):
    return any(not torch.equal(first[key], second[key]) for key in first.keys(True, True))


class NeverIntervene(Intervener):
    def __call__(self, tensordict):
        return None

    def reset(self):
        pass


# --------------------------------------------------------------------------------------------------- in-process


@pytest.mark.usefixtures("one_thread")
def test_weights_are_versioned_by_updates_and_a_poll_for_the_held_version_returns_none():
    learner = Learner(make_components, min_transitions=32)
    initial = learner.get_weights()  # newer_than=-1: whatever the learner has
    assert initial.version == 0 and learner.get_weights(newer_than=0) is None
    assert_same(initial.weights, params_of(learner.components.actor))

    learner.add_transitions(transitions(16))
    assert learner.update(5) == 0  # 16 of the 32 transitions needed
    assert learner.get_weights(newer_than=0) is None and learner.stats()["updates_done"] == 0

    assert learner.add_transitions(transitions(16, intervened=True)) == 32
    assert learner.update(3) == 3
    published = learner.get_weights(newer_than=0)
    assert published.version == 3 == learner.weights_version
    assert learner.get_weights(newer_than=3) is None
    assert differ(published.weights, initial.weights)
    # a copy, not the live parameters: later updates leave what was handed out unchanged
    handed_out = published.weights.clone()
    assert learner.update(2) == 2
    assert_same(published.weights, handed_out)
    assert learner.get_weights(newer_than=3).version == 5
    stats = learner.stats()
    assert (stats["transitions_received"], stats["batches_received"], stats["updates_done"]) == (32, 2, 5)
    assert (stats["online_rows"], stats["demo_rows"]) == (32, 16)  # intervened rows went to the demo buffer too
    assert {"loss_actor", "loss_qvalue"} <= stats["losses"].keys()


@pytest.mark.usefixtures("one_thread")
def test_no_update_on_an_empty_replay_but_demos_alone_allow_pre_training():
    learner = Learner(make_components)  # min_transitions=0
    assert learner.update(4) == 0 and learner.run(total_updates=0) == 0
    learner.components.replay.add_demos(transitions(8, intervened=True))
    assert learner.run(total_updates=7, updates_per_publish=3) == 7  # publishes after 3, 6 and 7 updates
    assert learner.weights_version == 7 and learner.stats()["transitions_received"] == 0


@pytest.mark.usefixtures("one_thread")
def test_run_keeps_to_its_update_to_data_ratio():
    learner = Learner(make_components)
    learner.add_transitions(transitions(8))  # received before the run: not counted against its ratio
    updates = []
    thread = threading.Thread(
        target=lambda: updates.append(
            learner.run(  # daemon: a failed test must not hang
                total_updates=6, updates_per_publish=4, max_updates_per_transition=0.5
            )
        ),
        daemon=True,
    )
    thread.start()
    learner.add_transitions(transitions(6))  # allows 3 updates
    deadline = time.monotonic() + 10
    while learner.stats()["updates_done"] < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)  # room for a 4th update, which the ratio must refuse
    assert learner.stats()["updates_done"] == 3 and thread.is_alive()
    learner.add_transitions(transitions(10))  # allows 5 more, of which the run's budget takes 3
    thread.join(timeout=10)
    assert updates == [6] and learner.stats()["updates_done"] == 6
    with pytest.raises(ValueError, match="max_updates_per_transition"):
        learner.run(total_updates=1, max_updates_per_transition=-1.0)


@pytest.mark.usefixtures("one_thread")
def test_checkpoint_restores_weights_counters_and_replay(tmp_path):
    learner = Learner(make_components, min_transitions=8)
    learner.add_transitions(transitions(24))
    learner.update(4)
    learner.save(tmp_path / "learner")

    restored = Learner(partial(make_components, seed=1), min_transitions=8)  # other initial weights
    restored.restore(tmp_path / "learner")
    assert restored.get_weights(newer_than=3).version == 4
    assert_same(restored.get_weights().weights, learner.get_weights().weights)
    assert {key: restored.stats()[key] for key in ("transitions_received", "updates_done", "online_rows")} == {
        "transitions_received": 24,
        "updates_done": 4,
        "online_rows": 24,
    }
    assert restored.update(1) == 1 and restored.weights_version == 5


@pytest.mark.usefixtures("one_thread")
def test_actor_loop_loads_the_weights_into_the_actor_an_intervention_policy_wraps():
    learner = Learner(make_components, min_transitions=20)
    actor = make_actor(seed=5)
    policy = InterventionPolicy(actor, NeverIntervene(), low=-torch.ones(7), high=torch.ones(7))
    config = ActorConfig(frames_per_batch=10, poll_every=10, weights_submodule="policy")
    with ActorLoop(make_env(), policy, learner, config, send_keys=SENT) as loop:
        batch = loop.step()
        assert "intervened" in batch.keys() and loop.report.weights_version == 0
        assert_same(params_of(actor), learner.get_weights().weights)
        loop.run(20)
        assert learner.update(2) == 2
        report = loop.run(10)
    assert (report.steps, report.delivered, report.weights_version, report.weight_loads) == (40, 40, 2, 2)
    assert_same(params_of(actor), learner.get_weights().weights)
    assert set(learner.components.replay.sample(4).keys(True, True)) >= set(SENT)


@pytest.mark.usefixtures("one_thread")
def test_weights_that_do_not_fit_the_policy_and_refused_batches_raise():
    learner = Learner(make_components)
    wrong_module = TensorDictModule(torch.nn.Linear(7, 7), in_keys=["proprio"], out_keys=["action"])
    with ActorLoop(make_env(), wrong_module, learner, ActorConfig(frames_per_batch=5)) as loop:
        with pytest.raises(ValueError, match="do not fit"):
            loop.step()

    learner = Learner(make_components)
    learner.add_transitions(transitions(4))  # the replay now expects these entries, and no others
    with ActorLoop(make_env(), make_actor(), learner, ActorConfig(frames_per_batch=5)) as loop:
        with pytest.raises(RuntimeError, match="refused a batch of 5"):
            loop.step()  # every entry the collector writes: not what the replay holds
        assert loop.report.dropped == 5 and loop.report.steps == 5


# --------------------------------------------------------------------------------------------------- over Ray


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    # "local": a cluster of our own, never one another run on this machine started.
    path = os.pathsep.join(filter(None, [str(Path(__file__).parent), os.environ.get("PYTHONPATH")]))
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    yield ray
    ray.shutdown()


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_transitions_reach_the_learner_and_its_new_weights_reach_the_robot(ray_cluster):
    ray = ray_cluster
    learner = launch_learner(make_components, min_transitions=40)
    initial = ray.get(learner.get_weights.remote())  # nothing sent yet: no update can have happened
    assert initial.version == 0
    training = learner.run.remote(total_updates=30, updates_per_publish=10)
    actor = make_actor(seed=3)
    assert differ(params_of(actor), initial.weights)
    config = ActorConfig(frames_per_batch=20, poll_every=20, poll_timeout_s=5.0)
    with ActorLoop(make_env(), actor, learner, config, send_keys=SENT) as loop:
        loop.run(100)
        assert ray.get(training, timeout=120) == 30  # the learner trained on what the robot sent
        loop.run(20)  # the poll after this batch finds version 30
        report = loop.finish(timeout_s=30)
    stats = ray.get(learner.stats.remote())
    assert report.steps == report.delivered == stats["transitions_received"] == stats["online_rows"] == 120
    assert (report.in_flight, report.kept, report.dropped, report.learner_outages) == (0, 0, 0, 0)
    assert stats["updates_done"] == report.weights_version == 30 and report.weight_loads >= 2
    assert_same(params_of(actor), ray.get(learner.get_weights.remote()).weights)
    assert differ(params_of(actor), initial.weights)
    ray.kill(learner)


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_robot_keeps_acting_on_its_last_weights_when_the_learner_stalls_then_dies(ray_cluster, caplog):
    ray = ray_cluster
    # max_concurrency=1: once the learner's endless run() starts, every other call waits behind it (a stalled
    # learner), until it is killed.
    learner = launch_learner(make_components, min_transitions=0, max_concurrency=1)
    ray.get(learner.stats.remote())  # started: a poll from now on is answered at once
    actor = make_actor(seed=4)
    config = ActorConfig(
        frames_per_batch=20, poll_every=20, poll_timeout_s=2.0, max_in_flight=2, backlog_capacity=100, retry_every=40
    )
    caplog.set_level(logging.WARNING, logger="kf_torchrl.distributed")
    with ActorLoop(make_env(), actor, learner, config, send_keys=SENT) as loop:
        loop.run(40)
        assert loop.finish(timeout_s=30).delivered == 40 and loop.report.weights_version == 0
        last_weights = params_of(actor)

        learner.run.remote()  # never returns: from here on the learner answers nothing
        loop.config.poll_timeout_s = 0.2
        loop.run(60)
        assert loop.report.slow_polls >= 1 and loop.report.learner_outages == 0

        ray.kill(learner)
        tail = [loop.step() for _ in range(5)]  # 100 more steps with the learner dead
        report = loop.finish(timeout_s=30)
        kept = loop.kept_transitions()

    assert report.steps == 200 and report.learner_outages == 1 and not report.learner_reachable
    assert report.weights_version == 0
    assert_same(params_of(actor), last_weights)  # acted on the last weights throughout
    # every step accounted for: 40 delivered, the 160 others kept up to the bound, the oldest 60 dropped
    assert (report.delivered, report.in_flight, report.kept, report.dropped) == (40, 0, 100, 60)
    assert kept.batch_size == (100,) and set(kept.keys(True, True)) == set(SENT)
    assert_same(kept, torch.cat(tail).select(*SENT))  # what is kept is the newest rows
    warnings = [record.getMessage() for record in caplog.records if record.levelno == logging.WARNING]
    for message in ("did not answer a weights poll", "learner is gone", "backlog is full"):
        assert sum(message in warning for warning in warnings) == 1, (message, warnings)
