"""The link under hostile input, layer by layer: TCP bytes, ZeroMQ frames, JSON, the schemas; a second client,
half-open connections and a client that vanishes mid-step. Each gets a clear refusal (an error reply, or its
connection closed), the simulated arm does not move, and the server goes on serving a legitimate client. Loopback
only; every case is bounded in count and time."""

import json
import socket
import struct
import subprocess
import sys
import time

from kf_robot import RobotClient, RobotConnectionError, RobotError, RobotServer, ServerConfig

import numpy as np
import pytest

from robot_fixtures import (  # noqa: F401  (fixtures)
    IMAGE_SIZE,
    FaultyBackend,
    RawClient,
    faulty_backend,
    raw_client,
    relay,
    serve,
)

HANDSHAKE_S = 0.3  # the handshake timeout of the servers here: a connection that never completes it is closed
HELLO = {"type": "hello", "protocol": 2}
VALID = {"type": "step", "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0.0, "cameras": ["image"]}
LEGITIMATE_DELTA = np.array([0.005, 0, 0, 0, 0, 0])


def as_json(message: dict) -> bytes:
    return json.dumps(message).encode()


@pytest.fixture(scope="module")
def target():
    """One simulated arm behind one server for the cases that each leave it as they found it."""
    backend = FaultyBackend()
    server = RobotServer(backend, ServerConfig(port=0, handshake_timeout_s=HANDSHAKE_S)).start()
    yield server, backend
    server.close()
    backend.close()


class Still:
    """Asserts that the arm did not move: no command reached ``apply`` and the pose read back is unchanged, or, with
    ``legitimate`` steps of ``serves_a_legitimate_client`` in between, that only those reached it."""

    def __init__(self, backend):
        self.backend, self.commands = backend, len(backend.commands)
        self.pose = backend.read_state().proprio.copy()

    def check(self, legitimate: int = 0):
        commands = self.backend.commands[self.commands :]
        assert len(commands) == legitimate, f"{len(commands) - legitimate} hostile inputs reached apply"
        assert all(delta[0] == LEGITIMATE_DELTA[0] for delta, _ in commands)
        if not legitimate:
            np.testing.assert_array_equal(self.backend.read_state().proprio, self.pose)


def serves_a_legitimate_client(port: int, backend) -> bool:
    """A new client takes the robot, steps it once and gets the camera frame; the step reaches the arm."""
    before = len(backend.commands)
    client = RobotClient(port=port, connect_timeout=2.0)
    try:
        reply = client.step(LEGITIMATE_DELTA, 0.0, cameras=("image",), timeout=2.0)
    finally:
        client.close()
    return reply.images["image"].shape == (*IMAGE_SIZE, 3) and len(backend.commands) == before + 1


HOSTILE = {
    "not json": (b"GET / HTTP/1.1\r\nHost: robot\r\n\r\n", "bad_message", "Invalid JSON"),
    "empty": (b"", "bad_message", "Invalid JSON"),
    "utf-8 garbage": (b'{"type": "st\xff\xfeep"}', "bad_message", "Invalid JSON"),
    "truncated": (as_json(VALID)[:25], "bad_message", "EOF while parsing"),
    "trailing bytes": (as_json(VALID) + b"\x00\x01", "bad_message", "trailing characters"),
    "NaN": (as_json(VALID).replace(b"0.01", b"NaN"), "bad_message", r"step.delta[0]: Input should be a finite"),
    "Infinity": (as_json(VALID).replace(b"0.0,", b"-Infinity,"), "bad_message", "Input should be a finite number"),
    "1e999": (as_json(VALID).replace(b"0.01", b"1e999"), "bad_message", "Input should be a finite number"),
    "duplicate keys": (
        b'{"type": "step", "delta": [0.5, 0, 0, 0, 0, 0], "delta": [0, 0, 0, 0, 0, 0], "tool": 0}',
        "bad_message",
        "duplicate keys",
    ),
    "unknown field": (as_json({**VALID, "speed": 9}), "bad_message", "step.speed: Extra inputs are not permitted"),
    "unknown command": (as_json({"type": "teleport"}), "bad_message", "Input tag 'teleport'"),
    "unknown camera": (as_json({**VALID, "cameras": ["top"]}), "unknown_camera", "no camera ['top']"),
    "camera path": (as_json({**VALID, "cameras": ["../../etc/passwd"]}), "bad_message", "should match pattern"),
    "deep nesting": (b'{"type": "step", "delta": ' + b"[" * 7000 + b"]" * 7000 + b"}", "bad_message", "recursion"),
    "huge integer": (as_json({"type": "reset", "seed": 10**300}), "bad_message", "reset.seed"),
    "number as text": (as_json({**VALID, "tool": "0.5"}), "bad_message", "step.tool: Input should be a valid number"),
    "bool as number": (as_json({**VALID, "delta": [True, 0, 0, 0, 0, 0]}), "bad_message", "valid number"),
    "over the limits": (as_json({**VALID, "delta": [0, 0, 0.5, 0, 0, 0]}), "bad_message", "beyond the server's"),
    "tool out of range": (as_json({**VALID, "tool": -3}), "bad_message", "greater than or equal to -1"),
    "short delta": (as_json({**VALID, "delta": [0, 0, 0]}), "bad_message", "step.delta[3]: Field required"),
    "not an object": (b"[1, 2, 3]", "bad_message", "Input should be an object"),
    "second hello": (as_json({"type": "hello", "protocol": 2}), "bad_message", "hello was already accepted"),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_a_hostile_request_is_refused_with_no_motion_and_the_session_goes_on(target, name):
    server, backend = target
    data, code, fragment = HOSTILE[name]
    raw = RawClient(server.port)
    try:
        still = Still(backend)
        reply = raw.request(data)
        assert (reply["type"], reply["code"]) == ("error", code) and fragment in reply["message"], reply
        still.check()
        assert "proprio" in raw.request(VALID), "the same session goes on"
        assert raw.request({"type": "close"}) == {"type": "ok"}
    finally:
        raw.close()
    assert serves_a_legitimate_client(server.port, backend)


def test_requests_of_several_frames_are_refused(target, raw_client):
    server, backend = target
    raw = raw_client(server.port)
    still = Still(backend)
    for frames in ((as_json(VALID), as_json(VALID)), (as_json(VALID), b"\0" * 64), (b"",) * 6):
        reply = raw.request(*frames)
        assert reply["code"] == "bad_message" and "one frame of JSON" in reply["message"]
    still.check()
    assert raw.request({"type": "close"}) == {"type": "ok"}
    assert serves_a_legitimate_client(server.port, backend)


def test_a_burst_of_random_frames_is_refused_frame_by_frame(target, raw_client):
    server, backend = target
    raw = raw_client(server.port)
    still = Still(backend)
    rng = np.random.default_rng(0)
    burst = [rng.integers(0, 256, size=int(rng.integers(1, 4000)), dtype=np.uint8).tobytes() for _ in range(100)]
    for frame in burst:  # all sent before any reply is read
        raw.send(frame)
    codes = [raw.receive()["code"] for _ in burst]
    assert codes == ["bad_message"] * len(burst)
    still.check()
    assert raw.request({"type": "close"}) == {"type": "ok"}
    assert serves_a_legitimate_client(server.port, backend)


def test_an_oversize_message_closes_its_connection_unread_and_stops_the_robot(target, raw_client):
    server, backend = target
    raw = raw_client(server.port)
    still, stops = Still(backend), backend.stops
    raw.send(b'{"type": "state", "pad": "' + b"x" * (20 * 1024) + b'"}')  # over the 16 KiB of a request
    assert raw.dropped_within(1.0), "libzmq closes a connection whose frame is over ZMQ_MAXMSGSIZE"
    assert raw.nothing_arrives(0.1)
    still.check()
    assert backend.stops > stops, "the client that held the robot is gone: the robot is stopped"
    assert serves_a_legitimate_client(server.port, backend)


LEGACY_HELLO = b"\x01\x00" + bytes([len(as_json(HELLO)) + 1, 0]) + as_json(HELLO)  # ZMTP 1.0: identity, message


@pytest.mark.parametrize(
    "garbage",
    [b"\x00", b"\x01", b"\x05\x00abcd", LEGACY_HELLO, *np.random.default_rng(1).bytes(3000).split(b"\xff")[:3]],
    ids=["zero", "one", "legacy frame", "legacy hello", "random", "random 2", "random 3"],
)
def test_tcp_garbage_is_dropped_at_the_zeromq_handshake(target, garbage):
    server, backend = target
    still = Still(backend)
    with socket.create_connection(("127.0.0.1", server.port), timeout=2) as stranger:
        stranger.sendall(garbage)
        assert closed_by_server(stranger, within=1.0), "ZMTP 1.0 peers are refused (the ZAP domain), garbage too"
    still.check()
    assert serves_a_legitimate_client(server.port, backend)


def closed_by_server(sock: socket.socket, within: float) -> bool:
    sock.settimeout(within)
    try:
        while sock.recv(4096):  # the server's greeting, if it sent one
            pass
        return True
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


@pytest.mark.parametrize(
    "sent", [b"", b"\xff\x00\x00\x00\x00\x00\x00\x00\x01\x7f\x03"], ids=["nothing", "half a greeting"]
)
def test_a_half_open_connection_is_closed_after_the_handshake_timeout_and_blocks_nobody(target, sent):
    server, backend = target
    still = Still(backend)
    with socket.create_connection(("127.0.0.1", server.port), timeout=2) as stranger:
        stranger.sendall(sent)
        opened = time.monotonic()
        assert serves_a_legitimate_client(server.port, backend), "the half-open connection holds nothing"
        assert closed_by_server(stranger, within=HANDSHAKE_S + 1.5)
        assert time.monotonic() - opened >= HANDSHAKE_S * 0.5
    still.check(legitimate=1)


def zmtp_null_handshake(sock: socket.socket) -> None:
    """A ZeroMQ (ZMTP 3.0) greeting and READY for a DEALER with no security, written by hand so that the test can
    then break the framing that libzmq would never break."""
    sock.sendall(b"\xff" + b"\x00" * 8 + b"\x7f" + b"\x03\x00" + b"NULL".ljust(20, b"\x00") + b"\x00" * 32)
    name, value = b"Socket-Type", b"DEALER"
    body = b"\x05READY" + bytes([len(name)]) + name + struct.pack(">I", len(value)) + value
    sock.sendall(b"\x04" + bytes([len(body)]) + body)


def test_a_message_cut_short_after_the_handshake_is_dropped_by_the_heartbeat(target):
    server, backend = target
    still = Still(backend)
    with socket.create_connection(("127.0.0.1", server.port), timeout=2) as stranger:
        zmtp_null_handshake(stranger)
        stranger.sendall(b"\x00\xc8" + as_json(VALID)[:10])  # a frame of 200 bytes, 10 of them sent
        cut = time.monotonic()
        assert serves_a_legitimate_client(server.port, backend), "the stalled connection holds nothing"
        assert closed_by_server(stranger, within=2.0), "no answer to the server's heartbeats: dropped"
        assert time.monotonic() - cut < 1.5
    still.check(legitimate=1)


def test_a_second_client_is_refused_and_cannot_move_the_robot(faulty_backend, serve, raw_client):
    backend = faulty_backend()
    srv = serve(backend)
    first = RobotClient(port=srv.port)
    still = Still(backend)
    with pytest.raises(RobotConnectionError, match="busy: another client holds this robot"):
        RobotClient(port=srv.port)
    intruder = raw_client(srv.port, hello=False)
    for request in (VALID, {"type": "stop"}, {"type": "close"}, {"type": "reset"}):
        reply = intruder.request(request)
        assert (reply["code"], reply["message"]) == ("busy", "another client holds this robot")
    still.check()
    assert backend.stops == 0, "nor stop it: only the client holding the robot commands it"
    assert first.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0).proprio.shape == (7,)
    first.close()
    assert serves_a_legitimate_client(srv.port, backend)


def take_robot_when_free(port: int, since: float, limit: float) -> tuple[RobotClient, float]:
    """Asks for the robot until it is given; returns the client and the seconds since ``since``."""
    while True:
        try:
            client = RobotClient(port=port, connect_timeout=limit)
            return client, time.monotonic() - since
        except RobotConnectionError as error:
            assert "busy" in str(error)
            assert time.monotonic() - since < limit, f"still busy after {limit} s"
            time.sleep(0.01)


def test_a_client_gone_silent_loses_the_robot_and_another_takes_it_within_a_second(faulty_backend, serve, relay):
    backend = faulty_backend()
    srv = serve(backend)  # lease_s 0.5
    link = relay(srv.port)
    first = RobotClient(port=link.port)
    first.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0)
    link.silent.set()  # the cable is pulled: nothing crosses, nothing is closed
    silenced, stops = time.monotonic(), backend.stops
    second, took = take_robot_when_free(srv.port, silenced, limit=1.0)
    assert took < 1.0 and backend.stops > stops, f"the robot was given to the next client after {took:.3f} s"
    assert second.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0).proprio.shape == (7,)
    with pytest.raises(RobotError):
        first.step(np.zeros(6), 0.0)  # the silent client finds its session gone
    assert len(backend.commands) == 2
    second.close()


VANISHING_CLIENT = """
import sys, zmq
sock = zmq.Context().socket(zmq.REQ)
sock.connect(sys.argv[1])
sock.send(b'{"type": "hello", "protocol": 2}')
assert b'"ok"' in sock.recv()
sock.send(b'{"type": "step", "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0.0}')
print("stepping", flush=True)
sock.poll(30000)
"""


def test_a_client_killed_mid_step_stops_the_robot_at_once_and_frees_it(faulty_backend, serve):
    backend = faulty_backend()
    backend.stall_s = 1.0  # the step is still running when the client dies
    srv = serve(backend)
    process = subprocess.Popen(
        [sys.executable, "-c", VANISHING_CLIENT, f"tcp://127.0.0.1:{srv.port}"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert process.stdout.readline().strip() == "stepping"
        deadline = time.monotonic() + 5
        while not backend.commands and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(backend.commands) == 1, "the step reached apply"
        killed = time.monotonic()
        process.kill()
        assert backend.stopped.wait(1.0) and time.monotonic() - killed < 0.5, "stopped while apply still ran"
        client, took = take_robot_when_free(srv.port, killed, limit=1.0)
        assert took < 1.0, f"the robot was given to the next client {took:.3f} s after the kill"
        backend.stall_s = 0.0
        reply = client.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0, timeout=3.0)  # waits out the killed one's step
        assert reply.proprio.shape == (7,) and len(backend.commands) == 2
        client.close()
    finally:
        process.kill()
        process.wait(timeout=5)
