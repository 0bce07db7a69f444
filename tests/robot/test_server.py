"""The robot server: who may connect (keys, one client at a time), what reaches the backend (only valid commands),
and when the robot stops."""

import doctest
import importlib
import json
import os
import re
import signal
import subprocess
import sys
import time

from kf_robot import (
    ClientKeys,
    RobotClient,
    RobotCommandError,
    RobotConnectionError,
    RobotState,
    ServerConfig,
    ServerKeys,
    cli,
    create_keys,
    server,
)
from kf_robot.protocol import MotionLimits, RobotTimeoutError

import numpy as np
import pytest

from robot_fixtures import bare_arm, faulty_backend, raw_client, relay, robot_keys, serve  # noqa: F401  (fixtures)

STEP = {"type": "step", "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0.0}


@pytest.mark.parametrize(
    "config, message",
    [
        (dict(host="0.0.0.0"), "not loopback.*make keys with python -m kf_robot.keys DIR"),
        (dict(host="192.168.1.20"), "not loopback.*make keys"),
        (dict(host=""), "every interface"),
        (dict(port=70000), "port must be in"),
        (dict(idle_stop_s=0), "idle_stop_s must be a number of seconds, at least 0.01"),
        (dict(lease_s=float("inf")), "lease_s must be a number of seconds"),
        (dict(limits=(0.01, 0.1)), "limits must be a MotionLimits"),
    ],
)
def test_the_server_refuses_to_start_unsafely(config, message):
    with pytest.raises(ValueError, match=message):
        ServerConfig(**config)


def test_only_loopback_addresses_count_as_loopback(robot_keys):
    assert all(map(server.is_loopback, ["127.0.0.1", "127.0.0.2", "::1", "localhost"]))
    assert not any(map(server.is_loopback, ["0.0.0.0", "", "::", "10.0.0.1", "robot.local"]))
    assert ServerConfig(host="0.0.0.0", keys=robot_keys["server"]).keys == robot_keys["server"]


def test_only_a_client_with_an_admitted_key_reaches_the_robot(faulty_backend, serve, robot_keys, tmp_path):
    backend = faulty_backend()
    srv = serve(backend, keys=robot_keys["server"])
    other = create_keys(tmp_path, clients=("elsewhere",))["elsewhere"]  # admitted by another server
    for keys, refusal in (
        (None, "one side has CURVE keys and the other none"),
        (robot_keys["stranger"], "refused this client's key"),
        (other, "this client's server.key is not that server's"),
    ):
        started = time.monotonic()
        with pytest.raises(RobotConnectionError, match=refusal):
            RobotClient(port=srv.port, keys=keys)
        assert time.monotonic() - started < 1.0, "a refusal is reported at once, not at the connect timeout"
    client = RobotClient(port=srv.port, keys=robot_keys["client"])
    assert client.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.0).proprio.shape == (7,)
    client.close()
    assert len(backend.commands) == 1, "only the admitted client moved the robot"


def test_a_client_with_keys_is_refused_by_a_server_without(faulty_backend, serve, robot_keys):
    with pytest.raises(RobotConnectionError, match="one side has CURVE keys and the other none"):
        RobotClient(port=serve(faulty_backend()).port, keys=robot_keys["client"])


def test_with_keys_no_message_crosses_the_wire_in_plain_text(faulty_backend, serve, relay, robot_keys):
    for keys in (None, robot_keys):
        srv = serve(faulty_backend(), **({} if keys is None else {"keys": keys["server"]}))
        link = relay(srv.port)
        client = RobotClient(port=link.port, keys=None if keys is None else keys["client"])
        client.step(np.array([0.0125, 0, 0, 0, 0, 0]), 0.0)
        client.close()
        plain = b'"protocol":2' in link.captured and b"0.0125" in link.captured and b'"proprio"' in link.captured
        assert plain == (keys is None), "the relay sees the messages without keys, and none with them"


def test_nothing_but_hello_is_accepted_before_hello(faulty_backend, serve, raw_client):
    backend = faulty_backend()
    raw = raw_client(serve(backend).port, hello=False)
    reply = raw.request({"type": "step", "delta": [0.01, 0, 0, 0, 0, 0], "tool": 0.0})
    assert (reply["type"], reply["code"]) == ("error", "hello_first")
    assert backend.commands == []


def test_a_protocol_version_mismatch_is_refused(faulty_backend, serve, raw_client):
    raw = raw_client(serve(faulty_backend()).port, hello=False)
    assert raw.request({"type": "hello", "protocol": 1})["code"] == "version"
    assert raw.request({"type": "state"})["code"] == "hello_first", "a refused hello holds no session"


def test_a_second_client_is_told_the_robot_is_busy(faulty_backend, serve):
    srv = serve(faulty_backend())
    first = RobotClient(port=srv.port)
    with pytest.raises(RobotConnectionError, match="busy: another client holds this robot"):
        RobotClient(port=srv.port)
    first.close()
    RobotClient(port=srv.port).close()  # free again once the first has gone


def test_stop_reaches_the_backend_while_apply_is_still_running(faulty_backend, serve, raw_client):
    backend = faulty_backend()
    backend.stall_s = 1.0
    raw = raw_client(serve(backend).port)
    raw.send(STEP)
    time.sleep(0.05)
    started = time.monotonic()
    raw.send({"type": "stop"})
    first = raw.receive()
    assert time.monotonic() - started < 0.6 and backend.stops == 1
    assert first == {"type": "ok"}, "stop is answered before the stalled step"
    second = raw.receive()
    assert second["type"] == "ok" and len(second["proprio"]) == 7


def test_a_command_while_another_runs_is_refused_as_busy(faulty_backend, serve, raw_client):
    backend = faulty_backend()
    backend.stall_s = 0.3
    raw = raw_client(serve(backend).port)
    raw.send(STEP)
    time.sleep(0.05)
    raw.send(STEP)
    busy = raw.receive()
    assert busy["code"] == "busy" and "still running" in busy["message"] and len(backend.commands) == 1
    assert "proprio" in raw.receive()


def test_the_robot_stops_when_the_client_disconnects(faulty_backend, serve):
    backend = faulty_backend()
    client = RobotClient(port=serve(backend).port)
    client.step(np.zeros(6), 0.0)
    client._drop()  # the client's process died: no stop, no close
    assert backend.stopped.wait(1)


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


def test_the_command_line_server_will_not_listen_off_loopback_without_keys(capsys, tmp_path):
    with pytest.raises(SystemExit):
        cli.main(["--host", "0.0.0.0"])
    assert "make keys with python -m kf_robot.keys DIR" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--host", "0.0.0.0", "--keys", str(tmp_path)])
    assert f"no server.key_secret in {tmp_path}" in capsys.readouterr().err


def test_the_key_command_makes_private_key_pairs_and_adds_clients(capsys, tmp_path):
    cli.keys_main([str(tmp_path / "keys"), "--clients", "laptop"])
    assert "run the server with --keys" in capsys.readouterr().out
    server_secret = (tmp_path / "keys" / "server" / "server.key_secret").read_bytes()
    cli.keys_main([str(tmp_path / "keys"), "--clients", "lab_pc"])  # a second client: the server keeps its key
    assert (tmp_path / "keys" / "server" / "server.key_secret").read_bytes() == server_secret
    assert sorted(p.name for p in (tmp_path / "keys" / "server" / "clients").iterdir()) == ["lab_pc.key", "laptop.key"]
    for secret in (tmp_path / "keys").rglob("*.key_secret"):
        assert secret.stat().st_mode & 0o077 == 0, f"{secret} is readable by others"
    assert ClientKeys.load(tmp_path / "keys" / "lab_pc").server == ServerKeys.load(tmp_path / "keys" / "server").public
    with pytest.raises(SystemExit):
        cli.keys_main([str(tmp_path / "keys"), "--clients", "laptop"])
    assert "exists already" in capsys.readouterr().err


def test_robot_state_checks_what_a_backend_returns():
    assert RobotState([0, 0, 0.2, 0, 0, 0, 1]).proprio.dtype == np.float32
    with pytest.raises(ValueError, match="proprio must be 7 finite numbers"):
        RobotState(np.zeros(6))
    with pytest.raises(ValueError, match=r"info\.stage: must be a bool, an integer, a finite number or a string"):
        RobotState(np.zeros(7), {"stage": [1]})
    assert json.dumps(RobotState(np.zeros(7), {"ok": np.bool_(True)}).info) == '{"ok": true}'


def test_the_server_speaks_the_motion_limits_it_enforces(faulty_backend, serve, raw_client):
    backend = faulty_backend(limits=MotionLimits(0.05, 0.2))
    raw = raw_client(serve(backend, limits=MotionLimits(0.05, 0.2)).port, hello=False)
    hello = raw.request({"type": "hello", "protocol": 2})
    assert hello["limits"] == {"max_translation": 0.05, "max_rotation": 0.2}
    assert raw.request({**STEP, "delta": [0.05, 0, 0, 0, 0, 0.2]})["type"] == "ok"
    assert raw.request({**STEP, "delta": [0.0501, 0, 0, 0, 0, 0]})["code"] == "bad_message"
    assert len(backend.commands) == 1


@pytest.mark.parametrize("module", ["backend", "server", "client", "keys", "protocol", "simulated", "cli"])
def test_examples_in_the_server_docstrings_run(module):
    assert doctest.testmod(importlib.import_module(f"kf_robot.{module}")).failed == 0


def test_a_simulated_backend_with_smaller_limits_than_its_server_refuses_instead_of_clipping(faulty_backend, serve):
    backend = faulty_backend(limits=MotionLimits(0.01, 0.1))
    client = RobotClient(port=serve(backend, limits=MotionLimits(0.02, 0.1)).port)
    with pytest.raises(RobotCommandError, match="give the SimulatedRobotBackend the server's MotionLimits"):
        client.step(np.array([0.015, 0, 0, 0, 0, 0]), 0.0)
    client.close()
