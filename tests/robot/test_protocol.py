"""The wire protocol: framing, validation of every request and reply field, and the documentation of both."""

import importlib
import inspect
import json
import re
import socket
import struct
import time
from pathlib import Path

import kf_robot
from kf_robot import protocol
from kf_robot.protocol import (
    MAGIC,
    MAX_REQUEST_BYTES,
    PREFIX,
    Close,
    Hello,
    MotionLimits,
    PartialMessageTimeout,
    ProtocolError,
    ReadState,
    Reset,
    StateReply,
    Step,
    Stop,
    decode_header,
    encode_message,
    parse_request,
    parse_state_reply,
    recv_message,
    request_header,
    state_reply_message,
)

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
LIMITS = MotionLimits()


@pytest.fixture
def pipe():
    ends = socket.socketpair()
    yield ends
    for end in ends:
        end.close()


def step_header(**fields):
    header = {"type": "step", "id": 1, "delta": [0.01, 0, 0, 0, 0, 0.05], "tool": 0.5, "cameras": ["image"]}
    header.update(fields)
    return header


def raw_message(header_bytes: bytes, payload: bytes = b"", magic: bytes = MAGIC) -> bytes:
    return PREFIX.pack(magic, len(header_bytes), len(payload)) + header_bytes + payload


@pytest.mark.parametrize(
    "request_",
    [
        Hello("0123456789abcdef"),
        Hello(None),
        Reset(seed=2**63 - 1, cameras=("image", "wrist_image")),
        Reset(),
        Step((0.02, -0.02, 0.0, 0.1, -0.1, 0.0), -1.0, ("wrist_image",)),
        ReadState(("image",)),
        Stop(),
        Close(),
    ],
)
def test_every_request_survives_the_wire(pipe, request_):
    protocol.send_message(pipe[0], request_header(request_, request_id=41))
    header, payload = recv_message(pipe[1], MAX_REQUEST_BYTES)
    assert parse_request(header, len(payload), LIMITS) == (41, request_)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"delta": [True, 0, 0, 0, 0, 0]}, r"delta\[0\] must be a number, got bool"),
        ({"delta": ["0.01", 0, 0, 0, 0, 0]}, r"delta\[0\] must be a number, got str"),
        ({"delta": [0, 0, 0, 0, 0]}, r"delta must be a list of 6 numbers"),
        ({"delta": [0, 0, 0.03, 0, 0, 0]}, r"delta\[2\] is 0.03 m, beyond the server's limit of 0.02 m"),
        ({"delta": [0, 0, 0, 0, 0, -0.2]}, r"delta\[5\] is -0.2 rad, beyond the server's limit of 0.1 rad"),
        ({"tool": 1.5}, r"tool must be in \[-1, 1\]"),
        ({"tool": None}, r"tool must be a number, got NoneType"),
        ({"speed": 2}, r"unknown fields \['speed'\]"),
        ({"id": -1}, r"id must be an integer"),
        ({"id": True}, r"id must be an integer"),
        ({"cameras": ["../../etc/passwd"]}, r"cameras\[0\] must match"),
        ({"cameras": ["image", "image"]}, r"names a camera twice"),
        ({"cameras": [f"c{i}" for i in range(9)]}, r"at most 8 camera names"),
        ({"type": "fly"}, r"unknown command 'fly'"),
    ],
)
def test_bad_step_fields_are_refused_with_the_field_named(fields, message):
    with pytest.raises(ProtocolError, match=message):
        parse_request(step_header(**fields), 0, LIMITS)


@pytest.mark.parametrize(
    "header, message",
    [
        ({"type": "step", "id": 1, "tool": 0.0, "cameras": []}, r"step is missing \['delta'\]"),
        ({"type": "reset", "id": 1, "seed": -1, "cameras": []}, r"seed must be an integer in \[0, "),
        ({"type": "reset", "id": 1, "seed": 2**63, "cameras": []}, r"seed must be an integer in \[0, "),
        ({"type": "reset", "id": 1, "seed": 1.5, "cameras": []}, r"seed must be an integer"),
        ({"type": "hello", "id": 0, "protocol": 1, "secret": "x" * 257}, r"secret must be a string of at most 256"),
        ({"type": "hello", "id": 0, "protocol": 1, "secret": 1234}, r"secret must be a string"),
        ({"type": "stop", "id": 3, "now": True}, r"stop has unknown fields \['now'\]"),
    ],
)
def test_bad_fields_of_other_commands_are_refused(header, message):
    with pytest.raises(ProtocolError, match=message):
        parse_request(header, 0, LIMITS)


def test_a_request_with_a_payload_is_refused():
    with pytest.raises(ProtocolError, match="must not carry a payload"):
        parse_request(step_header(), 12, LIMITS)


@pytest.mark.parametrize(
    "text, message",
    [
        (b'{"type": "step", "tool": NaN}', "not a number JSON allows"),
        (b'{"type": "step", "tool": -Infinity}', "not a number JSON allows"),
        (b'{"type": "step", "type": "stop"}', "duplicate keys"),
        (b'["step"]', "must be a JSON object with a string 'type'"),
        (b'{"type": 3}', "must be a JSON object with a string 'type'"),
        (b'{"type": "st\xffep"}', "not valid JSON"),
        (b"{" * 5000, "not valid JSON"),
    ],
)
def test_headers_that_are_not_strict_json_objects_are_refused(text, message):
    with pytest.raises(ProtocolError, match=message):
        decode_header(text)


def test_numbers_that_overflow_to_infinity_are_refused():
    header = decode_header(json.dumps(step_header()).replace("0.05", "1e999").encode())
    with pytest.raises(ProtocolError, match=r"delta\[5\] must be finite"):
        parse_request(header, 0, LIMITS)


@pytest.mark.parametrize(
    "message, error",
    [
        (raw_message(b'{"type": "stop", "id": 0}', magic=b"GET "), "bad magic"),
        (PREFIX.pack(MAGIC, MAX_REQUEST_BYTES + 1, 0), "exceeds the limit"),
        (PREFIX.pack(MAGIC, 100, 2**31), "exceeds the limit"),
        (PREFIX.pack(MAGIC, 0, 0), "exceeds the limit"),
    ],
)
def test_framing_errors_are_caught_before_the_body_is_read(pipe, message, error):
    pipe[0].sendall(message)  # no body follows: reading one would block the test
    with pytest.raises(ProtocolError, match=error) as caught:
        recv_message(pipe[1], MAX_REQUEST_BYTES, deadline=time.monotonic() + 1)
    assert caught.value.code == "bad_framing"


def test_silence_is_a_timeout_and_a_message_cut_short_a_partial_timeout_or_an_eof(pipe):
    started = time.monotonic()
    with pytest.raises(TimeoutError) as silent:
        recv_message(pipe[1], MAX_REQUEST_BYTES, deadline=time.monotonic() + 0.05)
    assert type(silent.value) is TimeoutError and time.monotonic() - started < 0.5  # the stream is still usable
    pipe[0].sendall(raw_message(b'{"type": "stop", "id": 0}')[:-3])
    with pytest.raises(PartialMessageTimeout):  # half a message read: the stream is out of step
        recv_message(pipe[1], MAX_REQUEST_BYTES, deadline=time.monotonic() + 0.05)
    pipe[0].close()
    with pytest.raises(EOFError):
        recv_message(pipe[1], MAX_REQUEST_BYTES, deadline=time.monotonic() + 1)


def test_a_peer_that_closes_mid_message_is_an_eof(pipe):
    pipe[0].sendall(raw_message(b'{"type": "stop", "id": 0}')[:-3])
    pipe[0].close()
    with pytest.raises(EOFError, match="mid-message"):
        recv_message(pipe[1], MAX_REQUEST_BYTES, deadline=time.monotonic() + 1)


def test_state_replies_round_trip_with_their_images():
    images = {
        "image": np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3),
        "wrist_image": np.full((32, 32, 3), 7, np.uint8),
    }
    reply = StateReply(
        np.arange(7, dtype=np.float32),
        {"stage": np.int64(2), "is_success": np.bool_(False), "stage_name": "Lift", "force": 1.5},
        images,
        {"image": 0.01},
    )
    header, payloads = state_reply_message(9, reply)
    message = encode_message(header, payloads)
    assert len(message) == PREFIX.size + len(json.dumps(header, separators=(",", ":"))) + 48 * 64 * 3 + 32 * 32 * 3
    again = parse_state_reply(decode_header(json.dumps(header).encode()), bytearray(b"".join(map(bytes, payloads))))
    np.testing.assert_array_equal(again.proprio, reply.proprio)
    assert again.info == {"stage": 2, "is_success": False, "stage_name": "Lift", "force": 1.5}
    assert again.frame_ages == {"image": 0.01, "wrist_image": 0.0}
    for name, image in images.items():
        np.testing.assert_array_equal(again.images[name], image)
        assert again.images[name].flags.writeable  # torch.as_tensor warns on read-only arrays


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda h, p: (h, p + b"\0"), "bytes beyond the declared images"),
        (lambda h, p: (h, p[:-1]), "too short for the declared images"),
        (lambda h, p: ({**h, "frame_ages": {}}, p), "one age per image"),
        (lambda h, p: ({**h, "frame_ages": {"image": -1.0}}, p), "must be >= 0"),
        (lambda h, p: ({**h, "proprio": [0] * 6}, p), "proprio must be a list of 7"),
        (lambda h, p: ({**h, "images": [{"name": "image", "height": 0, "width": 3}]}, p), "height must be an integer"),
        (lambda h, p: ({**h, "info": {"stage": [1]}}, p), "must be a bool, int, number or string"),
    ],
)
def test_malformed_state_replies_are_refused(change, message):
    header, payloads = state_reply_message(1, StateReply(np.zeros(7), {}, {"image": np.zeros((2, 3, 3), np.uint8)}))
    header, payload = change(header, bytearray(bytes(payloads[0])))
    with pytest.raises(ProtocolError, match=message):
        parse_state_reply(header, payload)


@pytest.mark.parametrize(
    "reply, message",
    [
        (StateReply(np.array([0, 0, 0, 0, 0, 0, np.nan])), "proprio must be 7 finite numbers"),
        (StateReply(np.zeros(7), images={"image": np.zeros((4, 4, 3), np.float32)}), "must give RGB uint8"),
        (StateReply(np.zeros(7), images={"image": np.zeros((4, 4), np.uint8)}), "must give RGB uint8"),
        (StateReply(np.zeros(7), info={"Bad Key": 1}), "info key must match"),
        (StateReply(np.zeros(7), info={"x": float("inf")}), "must be finite"),
    ],
)
def test_a_backend_bug_never_goes_out_as_a_malformed_reply(reply, message):
    with pytest.raises(ProtocolError, match=message):
        state_reply_message(1, reply)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["type", "id", "delta", "tool", "cameras", "seed", "secret", "protocol"]),
        st.one_of(
            st.none(),
            st.booleans(),
            st.integers(),
            st.floats(),
            st.text(max_size=8),
            st.lists(st.one_of(st.floats(), st.integers(), st.text(max_size=4)), max_size=7),
        ),
    ).map(lambda d: {**d, "type": d["type"] if isinstance(d.get("type"), str) else "step"})
)
def test_any_header_either_parses_to_valid_values_or_raises_protocol_error(header):
    try:
        _, request = parse_request(header, 0, LIMITS)
    except ProtocolError:
        return
    if isinstance(request, Step):
        assert np.all(np.isfinite(request.delta)) and -1 <= request.tool <= 1
        assert np.all(np.abs(request.delta[:3]) <= LIMITS.max_translation)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(st.binary(max_size=64))
def test_any_bytes_either_decode_or_raise_protocol_error(data):
    try:
        assert isinstance(decode_header(data), dict)
    except ProtocolError:
        pass


def test_motion_limits_validate():
    assert MotionLimits(0.05, 0.2).max_rotation == 0.2
    for bad in (0, -0.01, float("nan"), True, "0.01"):
        with pytest.raises(ValueError, match="MotionLimits.max_translation must be in"):
            MotionLimits(max_translation=bad)


def test_every_public_class_of_kf_robot_has_a_runnable_example():
    missing = [
        name
        for name in kf_robot.__all__
        if inspect.isclass(getattr(kf_robot, name)) and ">>>" not in (getattr(kf_robot, name).__doc__ or "")
    ]
    assert not missing, f"public classes without an Examples: block: {missing}"


def test_the_doc_page_covers_every_command_and_its_backend_template_is_complete():
    text = (ROOT / "docs" / "robot_protocol.md").read_text()
    for command in protocol.COMMANDS:
        assert f"| `{command}` |" in text, f"docs/robot_protocol.md does not describe {command}"
    for code in protocol.ERROR_CODES:
        assert f"`{code}`" in text, f"docs/robot_protocol.md does not describe the error code {code}"
    template = text.split("## Writing the server for your arm", 1)[1]
    code = re.search(r"```python\n(.*?)```", template, re.S).group(1)
    namespace = {}
    exec(compile(code, "docs/robot_protocol.md", "exec"), namespace)
    backend = namespace["MyArmBackend"]
    assert issubclass(backend, kf_robot.RobotBackend) and not backend.__abstractmethods__
    assert backend.tool in {task.tool for task in importlib.import_module("kf_lab").TASKS.values()}


def test_the_prefix_is_twelve_bytes_big_endian():
    assert PREFIX.size == 12 and PREFIX.pack(MAGIC, 1, 2) == b"KFRB" + struct.pack(">II", 1, 2)
