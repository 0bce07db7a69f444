"""The robot server: who may connect, what reaches the backend (only valid commands), and when the robot stops."""

import doctest
import importlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

from kf_robot import RobotClient, RobotCommandError, RobotConnectionError, RobotState, ServerConfig, cli, server
from kf_robot.protocol import (
    MAGIC,
    MAX_REQUEST_BYTES,
    PREFIX,
    MotionLimits,
    RobotTimeoutError,
    Step,
    recv_message,
    request_header,
    send_message,
)

import numpy as np
import pytest

from robot_fixtures import bare_arm, faulty_backend, serve  # noqa: F401  (fixtures)

SECRET = "correct-horse-battery-staple"


class RawClient:
    """A client that sends whatever it is told, to see what the server makes of it."""

    def __init__(self, port, secret=None, hello=True):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        if hello:
            assert self.request({"type": "hello", "id": 0, "protocol": 1, "secret": secret})["type"] == "ok"

    def send(self, header):
        send_message(self.sock, header)

    def receive(self):
        return recv_message(self.sock, 1 << 24, time.monotonic() + 2)[0]

    def request(self, header):
        self.send(header)
        return self.receive()

    def is_closed_by_server(self):
        self.sock.settimeout(2)
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:
            return True

    def close(self):
        self.sock.close()


@pytest.mark.parametrize(
    "config, message",
    [
        (dict(host="0.0.0.0"), "not loopback.*pass a secret"),
        (dict(host="192.168.1.20"), "not loopback.*pass a secret"),
        (dict(host=""), "every interface"),
        (dict(host="0.0.0.0", secret="short"), "secret must be a string of 16 to 256 characters"),
        (dict(port=70000), "port must be in"),
        (dict(idle_stop_s=0), "idle_stop_s must be a positive number"),
        (dict(limits=(0.01, 0.1)), "limits must be a MotionLimits"),
    ],
)
def test_the_server_refuses_to_start_unsafely(config, message):
    with pytest.raises(ValueError, match=message):
        ServerConfig(**config)


def test_only_loopback_addresses_count_as_loopback():
    assert all(map(server.is_loopback, ["127.0.0.1", "127.0.0.2", "::1", "localhost"]))
    assert not any(map(server.is_loopback, ["0.0.0.0", "", "::", "10.0.0.1", "robot.local"]))
    assert ServerConfig(host="0.0.0.0", secret=SECRET).secret == SECRET


def test_a_client_without_the_secret_is_refused(faulty_backend, serve):
    srv = serve(faulty_backend(), secret=SECRET)
    for wrong in (None, "correct-horse-battery-stapl", SECRET + "!"):
        with pytest.raises(RobotCommandError, match="unauthorised") as refused:
            RobotClient(port=srv.port, secret=wrong)
        assert refused.value.code == "unauthorised"
    client = RobotClient(port=srv.port, secret=SECRET)
    assert client.server.tool == "gripper"
    client.close()


def test_nothing_but_hello_is_accepted_before_hello(faulty_backend, serve):
    backend = faulty_backend()
    raw = RawClient(serve(backend).port, hello=False)
    reply = raw.request(request_header(Step((0.01, 0, 0, 0, 0, 0), 0.0), request_id=0))
    assert (reply["type"], reply["code"]) == ("error", "hello_first")
    assert raw.is_closed_by_server() and backend.commands == []


def test_a_protocol_version_mismatch_is_refused(faulty_backend, serve):
    raw = RawClient(serve(faulty_backend()).port, hello=False)
    assert raw.request({"type": "hello", "id": 0, "protocol": 2, "secret": None})["code"] == "version"
    assert raw.is_closed_by_server()


@pytest.mark.parametrize(
    "text",
    [
        b'{"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0, NaN], "tool": 0, "cameras": []}',
        b'{"type": "step", "id": 1, "delta": [0.5, 0, 0, 0, 0, 0], "tool": 0, "cameras": []}',
        b'{"type": "step", "id": 1, "delta": ["0.01", 0, 0, 0, 0, 0], "tool": 0, "cameras": []}',
        b'{"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0], "tool": 0, "cameras": []}',
        b'{"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0, "cameras": [], "force": 1}',
        b'{"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0, 0], "tool": 3, "cameras": []}',
        b"not json at all",
    ],
)
def test_a_bad_message_gets_an_error_reply_and_no_motion(faulty_backend, serve, text):
    backend = faulty_backend()
    raw = RawClient(serve(backend).port)
    raw.sock.sendall(PREFIX.pack(MAGIC, len(text), 0) + text)
    reply = raw.receive()
    assert (reply["type"], reply["code"]) == ("error", "bad_message")
    assert backend.commands == []
    reply = raw.request({"type": "state", "id": 2, "cameras": []})  # the connection is still good
    assert reply["type"] == "ok" and len(reply["proprio"]) == 7
    raw.close()


def test_an_oversize_message_ends_the_connection_unread(faulty_backend, serve):
    backend = faulty_backend()
    raw = RawClient(serve(backend).port)
    raw.sock.sendall(PREFIX.pack(MAGIC, MAX_REQUEST_BYTES, 1))
    reply = raw.receive()
    assert (reply["code"], reply["id"]) == ("bad_framing", None) and "exceeds the limit" in reply["message"]
    assert raw.is_closed_by_server() and backend.commands == []
    assert backend.stopped.wait(2), "a client that leaves, for whatever reason, stops the robot"


def test_unknown_cameras_are_refused_before_the_backend_moves(faulty_backend, serve):
    backend = faulty_backend()
    raw = RawClient(serve(backend).port)
    reply = raw.request({"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0, "cameras": ["top"]})
    assert reply["code"] == "unknown_camera" and "wrist_image" in reply["message"]
    assert backend.commands == []


def test_a_second_client_is_told_the_robot_is_busy(faulty_backend, serve):
    srv = serve(faulty_backend())
    first = RobotClient(port=srv.port)
    with pytest.raises(RobotConnectionError, match="busy: another client is connected"):
        RobotClient(port=srv.port)
    first.close()
    RobotClient(port=srv.port).close()  # free again once the first has gone


def test_stop_reaches_the_backend_while_apply_is_still_running(faulty_backend, serve):
    backend = faulty_backend()
    backend.stall_s = 1.0
    raw = RawClient(serve(backend).port)
    raw.send(request_header(Step((0.01, 0, 0, 0, 0, 0), 0.0), request_id=1))
    time.sleep(0.05)
    started = time.monotonic()
    raw.send({"type": "stop", "id": 2})
    first = raw.receive()
    assert time.monotonic() - started < 0.6 and backend.stops == 1
    assert (first["id"], first["type"]) == (2, "ok"), "stop is answered before the stalled step"
    second = raw.receive()
    assert second["id"] == 1 and second["type"] == "ok"


def test_a_command_while_another_runs_is_refused_as_busy(faulty_backend, serve):
    backend = faulty_backend()
    backend.stall_s = 0.3
    raw = RawClient(serve(backend).port)
    raw.send(request_header(Step((0.01, 0, 0, 0, 0, 0), 0.0), request_id=1))
    time.sleep(0.05)
    raw.send(request_header(Step((0.01, 0, 0, 0, 0, 0), 0.0), request_id=2))
    busy = raw.receive()
    assert (busy["id"], busy["code"]) == (2, "busy") and len(backend.commands) == 1
    assert raw.receive()["id"] == 1


def test_the_robot_stops_when_the_client_disconnects(faulty_backend, serve):
    backend = faulty_backend()
    client = RobotClient(port=serve(backend).port)
    client.step(np.zeros(6), 0.0)
    client._sock.close()  # the client's process died: no stop, no close
    assert backend.stopped.wait(2)


def test_the_robot_stops_when_the_client_falls_silent_after_a_step(faulty_backend, serve):
    backend = faulty_backend()
    client = RobotClient(port=serve(backend, idle_stop_s=0.2).port)
    client.step(np.zeros(6), 0.0)
    sent = time.monotonic()
    assert backend.stopped.wait(2) and 0.15 < time.monotonic() - sent < 1.0
    client.close()


def test_a_backend_that_raises_is_stopped_and_the_client_told(faulty_backend, serve):
    backend = faulty_backend()
    backend.apply_error = RuntimeError("joint 4 over its torque limit")
    client = RobotClient(port=serve(backend).port)
    with pytest.raises(RobotCommandError, match="backend_error: RuntimeError: joint 4 over its torque limit"):
        client.step(np.zeros(6), 0.0)
    assert backend.stops == 1
    assert client.read_state().proprio.shape == (7,)  # the session goes on
    client.close()


def test_a_backend_returning_a_wrong_image_is_an_error_reply_not_a_crash(bare_arm, serve):
    bare_arm.cameras = lambda: {"image": np.zeros((4, 4, 3), np.uint8), "wrist_image": np.zeros((32, 32, 3), np.uint8)}
    client = RobotClient(port=serve(bare_arm).port)
    with pytest.raises(RobotCommandError, match=r"camera 'image' gave shape \(4, 4, 3\), not the declared"):
        client.read_state(cameras=("image",))
    client.close()


def test_a_client_past_its_deadline_stops_the_robot_and_drops_the_late_reply(faulty_backend, serve):
    backend = faulty_backend()
    client = RobotClient(port=serve(backend).port)
    backend.stall_s = 0.3
    with pytest.raises(RobotTimeoutError, match="no reply to step within 0.100 s; the robot was stopped"):
        client.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0, timeout=0.1)
    assert backend.stops == 1
    backend.stall_s = 0.0
    reply = client.step(np.zeros(6), 0.0)  # waits out "busy", skips the late reply by its id
    assert reply.proprio.shape == (7,) and len(backend.commands) == 2
    client.close()


def test_the_command_line_server_prints_its_port_and_serves(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "kf_robot.server",
            "--task",
            "tip_attachment",
            "--port",
            "0",
            "--image-size",
            "16",
            "--wrist-image-size",
            "16",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = process.stdout.readline()
        port = int(re.search(r"listening on 127\.0\.0\.1:(\d+)$", line.strip()).group(1))
        client = RobotClient(port=port)
        assert client.server.tool == "pipette" and client.server.cameras == {"image": (16, 16), "wrist_image": (16, 16)}
        client.close()
    finally:
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=20) == 0, process.stderr.read()


def test_the_command_line_server_will_not_listen_off_loopback_without_a_secret(monkeypatch, capsys):
    monkeypatch.delenv("KF_ROBOT_TEST_SECRET", raising=False)
    with pytest.raises(SystemExit):
        cli.main(["--host", "0.0.0.0", "--secret-env", "KF_ROBOT_TEST_SECRET"])
    assert "pass a secret" in capsys.readouterr().err


def test_robot_state_checks_what_a_backend_returns():
    assert RobotState([0, 0, 0.2, 0, 0, 0, 1]).proprio.dtype == np.float32
    with pytest.raises(ValueError, match="proprio must be 7 finite numbers"):
        RobotState(np.zeros(6))
    with pytest.raises(ValueError, match=r"info\['stage'\] must be a bool, int, number or string"):
        RobotState(np.zeros(7), {"stage": [1]})
    assert json.dumps(RobotState(np.zeros(7), {"ok": np.bool_(True)}).info) == '{"ok": true}'


def test_the_server_speaks_the_motion_limits_it_enforces(faulty_backend, serve):
    backend = faulty_backend(limits=MotionLimits(0.05, 0.2))
    raw = RawClient(serve(backend, limits=MotionLimits(0.05, 0.2)).port, hello=False)
    hello = raw.request({"type": "hello", "id": 0, "protocol": 1, "secret": None})
    assert hello["limits"] == {"max_translation": 0.05, "max_rotation": 0.2}
    assert raw.request(request_header(Step((0.05, 0, 0, 0, 0, 0.2), 0.0), 1))["type"] == "ok"
    assert raw.request(request_header(Step((0.0501, 0, 0, 0, 0, 0), 0.0), 2))["code"] == "bad_message"
    assert len(backend.commands) == 1


@pytest.mark.parametrize("module", ["backend", "server", "simulated", "cli"])
def test_examples_in_the_server_docstrings_run(module):
    assert doctest.testmod(importlib.import_module(f"kf_robot.{module}")).failed == 0


def test_a_simulated_backend_with_smaller_limits_than_its_server_refuses_instead_of_clipping(faulty_backend, serve):
    backend = faulty_backend(limits=MotionLimits(0.01, 0.1))
    client = RobotClient(port=serve(backend, limits=MotionLimits(0.02, 0.1)).port)
    with pytest.raises(RobotCommandError, match="give the SimulatedRobotBackend the server's MotionLimits"):
        client.step(np.array([0.015, 0, 0, 0, 0, 0]), 0.0)
    client.close()
