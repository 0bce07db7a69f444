"""Fixtures of the kf_robot tests: simulated backends with faults to order, served on port 0 in a thread.

Imported by the test files rather than kept in a ``conftest.py``: under ``--doctest-modules`` two sibling
``conftest.py`` files (``tests/recipes`` has one) clash when both folders are named on the command line.
"""

import threading
import time

from kf_robot import RobotBackend, RobotServer, RobotState, ServerConfig, SimulatedRobotBackend

import numpy as np
import pytest

TASK = "petri_dish_delidding"
IMAGE_SIZE, WRIST_IMAGE_SIZE = (48, 64), (32, 32)


class FaultyBackend(SimulatedRobotBackend):
    """A simulated arm that records what reaches it and misbehaves on request.

    Attributes:
        commands: every (delta, tool) that ``apply`` received.
        stops: how many times ``stop`` was called; ``stopped`` is set on the first.
        stall_s: ``apply`` sleeps this long first (a stalled controller), outside the simulator's thread.
        frame_age_s: the age ``frame_ages`` reports for every camera (stale cameras).
        apply_error: ``apply`` raises this.
    """

    def __init__(self, can_reset=True, **kwargs):
        self.commands, self.stops, self.stopped = [], 0, threading.Event()
        self.stall_s, self.frame_age_s, self.apply_error = 0.0, 0.0, None
        self.can_reset = can_reset
        super().__init__(TASK, IMAGE_SIZE, WRIST_IMAGE_SIZE, seed=0, **kwargs)

    def apply(self, delta, tool):
        self.commands.append((np.array(delta), tool))
        time.sleep(self.stall_s)
        if self.apply_error is not None:
            raise self.apply_error
        return super().apply(delta, tool)

    def stop(self):
        self.stops += 1
        self.stopped.set()
        super().stop()

    def frame_ages(self):
        return {name: self.frame_age_s for name in self.camera_sizes()}


class BareArm(RobotBackend):
    """What a real arm's backend gives: a pose that follows the commands, no task facts, no scene reset."""

    tool = "gripper"

    def __init__(self):
        self.pose = np.array([0.0, -0.05, 0.2, 0.0, 0.0, 0.0, 0.0])
        self.stops = 0

    def camera_sizes(self):
        return {"image": IMAGE_SIZE, "wrist_image": WRIST_IMAGE_SIZE}

    def reset(self, seed=None):
        self.pose[:6] = (0.0, -0.05, 0.2, 0.0, 0.0, 0.0)
        return self.read_state()

    def apply(self, delta, tool):
        self.pose[:6] += delta
        self.pose[6] = (tool + 1) / 2
        return self.read_state()

    def read_state(self):
        return RobotState(self.pose)

    def stop(self):
        self.stops += 1

    def cameras(self):
        return {name: np.full((*size, 3), 100, np.uint8) for name, size in self.camera_sizes().items()}


@pytest.fixture
def faulty_backend():
    """Makes ``FaultyBackend`` instances, closed after the test."""
    made = []

    def make(**kwargs):
        made.append(FaultyBackend(**kwargs))
        return made[-1]

    yield make
    for backend in made:
        backend.close()


@pytest.fixture
def serve():
    """Serves a backend on 127.0.0.1, a free port, in a thread; the server is closed after the test."""
    servers = []

    def start(backend, **config):
        servers.append(RobotServer(backend, ServerConfig(port=0, **config)).start())
        return servers[-1]

    yield start
    for server in servers:
        server.close()


@pytest.fixture
def bare_arm():
    return BareArm()
