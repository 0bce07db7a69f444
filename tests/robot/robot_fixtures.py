"""Fixtures of the kf_robot tests: simulated backends with faults to order, served on port 0 in a thread; CURVE
keys; a raw ZeroMQ client that sends anything; a TCP relay that records the traffic and can fall silent.

Imported by the test files rather than kept in a ``conftest.py``: under ``--doctest-modules`` two sibling
``conftest.py`` files (``tests/recipes`` has one) clash when both folders are named on the command line.
"""

import json
import select
import socket
import threading
import time

from kf_robot import RobotBackend, RobotServer, RobotState, ServerConfig, SimulatedRobotBackend, create_keys

import numpy as np
import pytest
import zmq
from zmq.utils.monitor import recv_monitor_message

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


@pytest.fixture(scope="session")
def robot_keys(tmp_path_factory):
    """CURVE key folders: ``server``, ``client`` (admitted) and ``stranger`` (its key is not in the server's list)."""
    folders = create_keys(tmp_path_factory.mktemp("robot_keys"), clients=("client", "stranger"))
    (folders["server"] / "clients" / "stranger.key").unlink()
    return folders


class RawClient:
    """A ZeroMQ DEALER that sends whatever frames it is told, with no request/reply lockstep, to see what the
    server makes of them; replies come back as ``(header dict, image frames)``."""

    def __init__(self, port: int, hello: bool = True):
        self.context = zmq.Context()
        self.sock = self.context.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.monitor = self.sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        self.sock.connect(f"tcp://127.0.0.1:{port}")
        if hello:
            reply = self.request({"type": "hello", "protocol": 2})
            assert reply["type"] == "ok", reply

    def send(self, *frames):
        """Sends an empty delimiter (as REQ does), then the frames: dicts as JSON, bytes as they are."""
        self.sock.send_multipart([b"", *(json.dumps(f).encode() if isinstance(f, dict) else f for f in frames)])

    def receive(self, timeout: float = 2.0) -> dict:
        assert self.sock.poll(int(timeout * 1000)), f"no reply within {timeout} s"
        delimiter, header, *images = self.sock.recv_multipart()
        assert delimiter == b""
        return json.loads(header)

    def request(self, *frames) -> dict:
        self.send(*frames)
        return self.receive()

    def nothing_arrives(self, seconds: float) -> bool:
        return not self.sock.poll(int(seconds * 1000))

    def dropped_within(self, seconds: float) -> bool:
        """Whether the server closed this connection within ``seconds``."""
        if not self.monitor.poll(int(seconds * 1000)):
            return False
        return recv_monitor_message(self.monitor)["event"] == zmq.EVENT_DISCONNECTED

    def close(self):
        self.sock.disable_monitor()
        self.monitor.close(linger=0)
        self.sock.close(linger=0)
        self.context.term()


@pytest.fixture
def raw_client():
    """Makes ``RawClient`` instances, closed after the test."""
    made = []

    def make(port, **kwargs):
        made.append(RawClient(port, **kwargs))
        return made[-1]

    yield make
    for client in made:
        client.close()


class Relay:
    """A TCP relay in front of a server, for one connection: it records what crosses it and can go silent without
    closing either side (a cable pulled, a frozen machine), the half-open connection heartbeats exist for.

    Attributes:
        port: where clients connect instead of the server's port.
        captured: every byte that crossed, both ways.
    """

    def __init__(self, server_port: int):
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port, self._server_port = self._listener.getsockname()[1], server_port
        self.captured, self.silent, self._closed = bytearray(), threading.Event(), threading.Event()
        self._sockets = [self._listener]
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        self._listener.settimeout(0.05)  # so that close() ends a relay nobody connected to
        while True:
            try:
                inner, _ = self._listener.accept()
                break
            except TimeoutError:
                if self._closed.is_set():
                    return
        inner.settimeout(None)
        outer = socket.create_connection(("127.0.0.1", self._server_port))
        self._sockets += [inner, outer]
        peers = {inner: outer, outer: inner}
        while not self._closed.is_set():
            if self.silent.is_set():
                self._closed.wait(0.01)  # reads nothing, forwards nothing, closes nothing
                continue
            readable, _, _ = select.select(list(peers), [], [], 0.01)
            for end in readable:
                data = end.recv(1 << 16)
                if not data:
                    return
                self.captured += data
                peers[end].sendall(data)

    def close(self):
        self._closed.set()
        self._thread.join(timeout=2)
        for end in self._sockets:
            end.close()


@pytest.fixture
def relay():
    """Makes ``Relay`` instances, closed after the test."""
    made = []

    def make(server_port):
        made.append(Relay(server_port))
        return made[-1]

    yield make
    for link in made:
        link.close()
