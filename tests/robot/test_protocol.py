"""The message schemas: validation of every request and reply field, strict JSON, and the documentation of both."""

import importlib
import inspect
import json
import re
from pathlib import Path

import kf_robot
from kf_robot import protocol
from kf_robot.protocol import (
    HELLO_REPLY,
    OK_REPLY,
    STATE_REPLY,
    Close,
    ErrorReply,
    Hello,
    MotionLimits,
    ProtocolError,
    ReadState,
    Reset,
    ServerInfo,
    StateReply,
    Step,
    Stop,
    encode,
    parse_reply,
    parse_request,
    parse_state_reply,
    state_reply_frames,
)

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
LIMITS = MotionLimits()


def step_json(**fields) -> bytes:
    header = {"type": "step", "delta": [0.01, 0, 0, 0, 0, 0.05], "tool": 0.5, "cameras": ["image"]}
    header.update(fields)
    return json.dumps(header).encode()


@pytest.mark.parametrize(
    "request_",
    [
        Hello(),
        Reset(seed=2**63 - 1, cameras=("image", "wrist_image")),
        Reset(),
        Step(delta=(0.02, -0.02, 0.0, 0.1, -0.1, 0.0), tool=-1.0, cameras=("wrist_image",)),
        ReadState(cameras=("image",)),
        Stop(),
        Close(),
    ],
)
def test_every_request_survives_encoding(request_):
    assert parse_request(encode(request_), LIMITS) == request_


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"delta": [True, 0, 0, 0, 0, 0]}, r"step\.delta\[0\]: Input should be a valid number"),
        ({"delta": ["0.01", 0, 0, 0, 0, 0]}, r"step\.delta\[0\]: Input should be a valid number"),
        ({"delta": [0, 0, 0, 0, 0]}, r"step\.delta\[5\]: Field required"),
        ({"delta": [0, 0, 0, 0, 0, 0, 0]}, r"step\.delta: Tuple should have at most 6 items"),
        ({"delta": [0, 0, 0.03, 0, 0, 0]}, r"step\.delta: axis 2 is 0\.03 m, beyond the server's limit of 0\.02 m"),
        ({"delta": [0, 0, 0, 0, 0, -0.2]}, r"step\.delta: axis 5 is -0\.2 rad, beyond the server's limit of 0\.1 rad"),
        ({"tool": 1.5}, r"step\.tool: Input should be less than or equal to 1"),
        ({"tool": None}, r"step\.tool: Input should be a valid number"),
        ({"speed": 2}, r"step\.speed: Extra inputs are not permitted"),
        ({"cameras": ["../../etc/passwd"]}, r"step\.cameras\[0\]: String should match pattern"),
        ({"cameras": ["image", "image"]}, r"step\.cameras: names a camera twice"),
        ({"cameras": [f"c{i}" for i in range(9)]}, r"step\.cameras: Tuple should have at most 8 items"),
        ({"type": "fly"}, r"Input tag 'fly' found using 'type' does not match"),
    ],
)
def test_bad_step_fields_are_refused_with_the_field_named(fields, message):
    with pytest.raises(ProtocolError, match=message) as refused:
        parse_request(step_json(**fields), LIMITS)
    assert refused.value.code == "bad_message"


@pytest.mark.parametrize(
    "data, message",
    [
        (b'{"type": "step", "tool": 0.0, "cameras": []}', r"step\.delta: Field required"),
        (b'{"type": "reset", "seed": -1}', r"reset\.seed: Input should be greater than or equal to 0"),
        (b'{"type": "reset", "seed": 9223372036854775808}', r"reset\.seed: Input should be less than"),
        (b'{"type": "reset", "seed": 1.5}', r"reset\.seed: Input should be a valid integer"),
        (b'{"type": "hello", "protocol": "2"}', r"hello\.protocol: Input should be a valid integer"),
        (b'{"type": "hello", "protocol": 2, "secret": "x"}', r"hello\.secret: Extra inputs are not permitted"),
        (b'{"type": "stop", "now": true}', r"stop\.now: Extra inputs are not permitted"),
        (b'{"tool": 1}', r"Unable to extract tag using discriminator 'type'"),
    ],
)
def test_bad_fields_of_other_commands_are_refused(data, message):
    with pytest.raises(ProtocolError, match=message):
        parse_request(data, LIMITS)


@pytest.mark.parametrize(
    "data, message",
    [
        (step_json().replace(b"0.05", b"NaN"), r"step\.delta\[5\]: Input should be a finite number"),
        (step_json().replace(b"0.05", b"-Infinity"), r"step\.delta\[5\]: Input should be a finite number"),
        (step_json().replace(b"0.05", b"1e999"), r"step\.delta\[5\]: Input should be a finite number"),
        (step_json().replace(b'"tool": 0.5', b'"tool": 0.5, "tool": 0.9'), "duplicate keys"),
        (b'["step"]', "Input should be an object"),
        (b'{"type": "st\xffep"}', "Invalid JSON"),
        (b"[" * 5000, "Invalid JSON: recursion limit exceeded"),
        (b'{"type": "stop"} {"type": "step"}', "Invalid JSON: trailing characters"),
        (step_json()[:-7], "Invalid JSON: EOF while parsing"),
        (b"", "Invalid JSON"),
    ],
)
def test_frames_that_are_not_strict_json_objects_are_refused(data, message):
    with pytest.raises(ProtocolError, match=message):
        parse_request(data, LIMITS)


def test_a_duplicate_key_is_refused_even_when_the_last_value_would_pass():
    # the last "delta" is within the limits: a parser that keeps it would accept what another parser sees as 0.5 m
    data = b'{"type": "step", "delta": [0.5, 0, 0, 0, 0, 0], "delta": [0, 0, 0, 0, 0, 0], "tool": 0}'
    with pytest.raises(ProtocolError, match=r"duplicate keys in \['delta', 'delta', 'tool', 'type'\]"):
        parse_request(data, LIMITS)


def state_frames(reply: StateReply) -> list[bytes]:
    return [bytes(frame) for frame in state_reply_frames(reply)]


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
    frames = state_frames(reply)
    assert [len(frame) for frame in frames[1:]] == [48 * 64 * 3, 32 * 32 * 3]  # raw bytes, one frame per image
    again = parse_state_reply(parse_reply(frames, STATE_REPLY), frames[1:])
    np.testing.assert_array_equal(again.proprio, reply.proprio)
    assert again.info == {"stage": 2, "is_success": False, "stage_name": "Lift", "force": 1.5}
    assert type(again.info["stage"]) is int and type(again.info["is_success"]) is bool
    assert again.frame_ages == {"image": 0.01, "wrist_image": 0.0}
    for name, image in images.items():
        np.testing.assert_array_equal(again.images[name], image)
        assert again.images[name].flags.writeable  # torch.as_tensor warns on read-only arrays


def edit_header(frames: list[bytes], **fields) -> list[bytes]:
    return [json.dumps({**json.loads(frames[0]), **fields}).encode(), *frames[1:]]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: [*f, b"\0"], "declares 1 images but carries 2 frames"),
        (lambda f: [f[0], f[1][:-1]], r"image 'image' has 17 bytes, not the \(2, 3, 3\) it declares"),
        (lambda f: edit_header(f, frame_ages={}), "frame_ages must give one age per image"),
        (lambda f: edit_header(f, frame_ages={"image": -1.0}), "greater than or equal to 0"),
        (lambda f: edit_header(f, proprio=[0] * 6), r"proprio\[6\]: Field required"),
        (lambda f: edit_header(f, images=[{"name": "image", "height": 0, "width": 3}]), r"images\[0\]\.height"),
        (lambda f: edit_header(f, info={"stage": [1]}), r"info\.stage: must be a bool, an integer, a finite number"),
        (lambda f: edit_header(f, extra=1), "extra: Extra inputs are not permitted"),
        (lambda f: [f[0].replace(b"0.0,", b"NaN,", 1), f[1]], r"proprio\[0\]: Input should be a finite number"),
    ],
)
def test_malformed_state_replies_are_refused(change, message):
    frames = change(state_frames(StateReply(np.zeros(7), {}, {"image": np.zeros((2, 3, 3), np.uint8)})))
    with pytest.raises(ProtocolError, match=message):
        parse_state_reply(parse_reply(frames, STATE_REPLY), frames[1:])


def test_replies_are_checked_against_what_was_asked():
    info = ServerInfo(can_reset=False, tool=None, cameras={"image": (2, 3)}, limits=MotionLimits(0.05, 0.2))
    assert parse_reply([encode(info)], HELLO_REPLY) == info
    assert parse_reply([encode(ErrorReply.of("busy", "x" * 5000))], OK_REPLY).message == "x" * 1024
    with pytest.raises(ProtocolError, match="carries no frames after its header"):
        parse_reply([b'{"type": "ok"}', b"\0"], OK_REPLY)
    with pytest.raises(ProtocolError, match="code: Input should be"):
        parse_reply([b'{"type": "error", "code": "oops", "message": ""}'], OK_REPLY)
    with pytest.raises(ProtocolError, match=r"limits: Value error, MotionLimits.max_translation must be in"):
        parse_reply([encode(info).replace(b"0.05", b"5.0")], HELLO_REPLY)


@pytest.mark.parametrize(
    "reply, message",
    [
        (StateReply(np.array([0, 0, 0, 0, 0, 0, np.nan])), r"proprio\[6\]: Input should be a finite number"),
        (StateReply(np.zeros(6)), "proprio must be 7 numbers"),
        (StateReply(np.zeros(7), images={"image": np.zeros((4, 4, 3), np.float32)}), "must give RGB uint8"),
        (StateReply(np.zeros(7), images={"image": np.zeros((4, 4), np.uint8)}), "must give RGB uint8"),
        (StateReply(np.zeros(7), images={"Front": np.zeros((4, 4, 3), np.uint8)}), r"state reply: name: String"),
        (StateReply(np.zeros(7), info={"Bad Key": 1}), "String should match pattern"),
        (StateReply(np.zeros(7), info={"x": float("inf")}), r"info\.x: must be a bool, an integer, a finite"),
    ],
)
def test_a_backend_bug_never_goes_out_as_a_malformed_reply(reply, message):
    with pytest.raises(ProtocolError, match=message):
        state_reply_frames(reply)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["type", "delta", "tool", "cameras", "seed", "protocol"]),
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
def test_any_request_either_parses_to_valid_values_or_raises_protocol_error(header):
    try:
        request = parse_request(json.dumps(header).encode(), LIMITS)
    except ProtocolError:
        return
    if isinstance(request, Step):
        assert np.all(np.isfinite(request.delta)) and -1 <= request.tool <= 1
        assert np.all(np.abs(request.delta[:3]) <= LIMITS.max_translation)
        assert np.all(np.abs(request.delta[3:]) <= LIMITS.max_rotation)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(st.binary(max_size=64))
def test_any_bytes_either_parse_or_raise_protocol_error(data):
    try:
        request = parse_request(data, LIMITS)
    except ProtocolError:
        return
    assert isinstance(request, (Hello, Reset, Step, ReadState, Stop, Close))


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


def test_every_command_has_one_schema():
    schemas = {cls.model_fields["type"].default: cls for cls in (Hello, Reset, Step, ReadState, Stop, Close)}
    assert tuple(schemas) == protocol.COMMANDS
    for schema in schemas.values():
        assert schema.model_config["extra"] == "forbid" and schema.model_config["allow_inf_nan"] is False
