"""The kf_robot messages: what a ``RobotEnv`` (the client) and a ``RobotServer`` next to the arm say to each other.

Every message schema is here, as a pydantic model that forbids unknown fields and non-finite numbers; the transport
is ZeroMQ (``kf_robot.server``, ``kf_robot.client``), which frames, sizes, matches and encrypts the messages.

Transport
    The server binds a ZeroMQ ``ROUTER`` socket; a client connects a ``REQ`` socket with ``ZMQ_REQ_CORRELATE`` and
    ``ZMQ_REQ_RELAXED``, so that libzmq matches each reply to its request and drops a reply that comes after the
    client gave up on it. Off loopback the link is encrypted and authenticated with CURVE keys
    (``kf_robot.keys``). A request is one frame of JSON, at most ``MAX_REQUEST_BYTES`` (the server's
    ``ZMQ_MAXMSGSIZE``: a larger message closes the connection unread). A reply is one frame of JSON, then one
    frame of raw RGB ``uint8`` bytes per image it declares, in the declared order. Nothing is ever unpickled.

Requests (client to server), ``{"type": COMMAND, ...}``; unknown fields and missing required ones are errors
    ``hello``  ``protocol`` (int, ``PROTOCOL_VERSION``). Must come first; it takes the robot for this client.
    ``reset``  ``seed`` (int in ``[0, 2**63)`` or null), ``cameras`` (list of camera names to send back).
               The robot goes to its start pose; a backend with ``can_reset`` also resets the scene.
    ``step``   ``delta`` (6 numbers: end-effector translation increment x, y, z in metres and rotation
               increment roll, pitch, yaw in radians, about the world axes), ``tool`` (the normalised tool command
               of ``conventions``, in ``[-1, 1]``), ``cameras``.
    ``state``  ``cameras``: read back the state without moving.
    ``stop``   halt all motion now (the tool keeps its command, so a held object is not dropped).
    ``close``  stop, then give the robot up; the server waits for the next client.

Replies (server to client), ``{"type": "ok" | "error", ...}``
    to ``hello``: ``protocol``, ``can_reset`` (bool), ``tool`` (string or null), ``cameras`` (name to
        ``[height, width]``), ``limits`` (``max_translation``, ``max_rotation``: the largest ``delta`` per axis);
    to ``reset``, ``step``, ``state``: ``proprio`` (7 numbers, as ``conventions`` defines them), ``info`` (name
        to bool, int, number or string: the lab env's ``stage``, ``is_success``... where the server knows them,
        nothing on a real robot), ``images`` (list of ``{"name", "height", "width"}``), ``frame_ages`` (name to
        seconds since that frame was captured, on the server's clock);
    to ``stop`` and ``close``: nothing more;
    an error: ``code`` (one of ``ERROR_CODES``) and ``message`` (text for a human).

Safety rules
    A request is validated in full (types, lengths, finite numbers, ranges, the server's motion limits) before
    anything moves; a bad one gets an error reply and no motion. A ``delta`` larger than the server's
    ``MotionLimits`` on any axis is refused, not clipped: the client clips, the server checks.

Examples:
    >>> request = parse_request(encode(Step(delta=(0.01, 0, 0, 0, 0, 0), tool=-1.0)), MotionLimits())
    >>> request.delta[0], request.tool, request.cameras
    (0.01, -1.0, ())
    >>> parse_request(b'{"type": "step", "delta": [1.0, 0, 0, 0, 0, 0], "tool": 0.0}', MotionLimits())
    Traceback (most recent call last):
    ...
    kf_robot.protocol.ProtocolError: step.delta: axis 0 is 1.0 m, beyond the server's limit of 0.02 m per step
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    WrapValidator,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

PROTOCOL_VERSION = 2
DEFAULT_PORT = 50007

MAX_REQUEST_BYTES = 16 * 1024  # requests are a few hundred bytes: a small limit bounds what a stranger can make us read
MAX_REPLY_BYTES = 64 * 1024 * 1024
MAX_IMAGE_SIDE = 2048
MAX_CAMERAS = 8
MAX_INFO_ENTRIES = 64
MAX_TEXT_CHARS = 256
MAX_SEED = 2**63
PROPRIO_DIM = 7
DELTA_DIM = 6

COMMANDS = ("hello", "reset", "step", "state", "stop", "close")
ERROR_CODES = ("bad_message", "hello_first", "version", "busy", "unknown_camera", "backend_error")


# --- errors ------------------------------------------------------------------------------------------------------
class ProtocolError(ValueError):
    """A message that breaks the protocol; ``code`` (one of ``ERROR_CODES``) is sent back in the error reply.

    Args:
        message: what is wrong, for a human.
        code: which rule was broken.

    Examples:
        >>> error = ProtocolError("step.tool is missing")
        >>> error.code, isinstance(error, ValueError)
        ('bad_message', True)
    """

    def __init__(self, message: str, code: str = "bad_message"):
        super().__init__(message)
        self.code = code


class RobotError(RuntimeError):
    """Base class of the faults a client sees: the robot did not do what was asked, or cannot be reached.

    Examples:
        >>> issubclass(RobotTimeoutError, RobotError), issubclass(RobotConnectionError, ConnectionError)
        (True, True)
    """


class RobotTimeoutError(RobotError, TimeoutError):
    """The watchdog fired: a reply or a camera frame was older than its limit. ``stop`` was sent first.

    Examples:
        >>> str(RobotTimeoutError("no reply to step within 0.500 s"))
        'no reply to step within 0.500 s'
    """


class RobotConnectionError(RobotError, ConnectionError):
    """The server cannot be reached, refused this client, lost it, or sent something that is not the protocol.

    Examples:
        >>> isinstance(RobotConnectionError("the server closed the connection"), ConnectionError)
        True
    """


class RobotCommandError(RobotError):
    """The server refused a command with an error reply; ``code`` is one of ``ERROR_CODES``.

    Args:
        code: the error reply's code.
        message: the error reply's message.

    Examples:
        >>> error = RobotCommandError("unknown_camera", "no camera ['top']")
        >>> error.code, str(error)
        ('unknown_camera', "unknown_camera: no camera ['top']")
    """

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


# --- limits ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MotionLimits:
    """Largest end-effector increment per step, per axis: the client clips to it, the server refuses more.

    The caps on the caps (0.1 m and 0.5 rad per 0.1 s step) catch unit mistakes such as millimetres for metres.

    Args:
        max_translation: metres per step on each of x, y, z.
        max_rotation: radians per step on each of roll, pitch, yaw.

    Examples:
        >>> MotionLimits().max_translation
        0.02
        >>> MotionLimits(max_translation=5.0)
        Traceback (most recent call last):
        ...
        ValueError: MotionLimits.max_translation must be in (0, 0.1] (metres per step), got 5.0
    """

    max_translation: float = 0.02
    max_rotation: float = 0.1

    def __post_init__(self):
        for name, cap, unit in (("max_translation", 0.1, "metres"), ("max_rotation", 0.5, "radians")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= cap:
                raise ValueError(f"MotionLimits.{name} must be in (0, {cap}] ({unit} per step), got {value!r}")


# --- field types -------------------------------------------------------------------------------------------------
def _distinct(names: tuple[str, ...]) -> tuple[str, ...]:
    if len(set(names)) != len(names):
        raise PydanticCustomError("distinct", "names a camera twice")
    return names


def _info_value(value, handler):
    try:
        return handler(value)
    except ValidationError:
        # the union's own error lists one failure per member type ("not a valid boolean" for an infinity)
        raise PydanticCustomError(
            "info_value", f"must be a bool, an integer, a finite number or a string of at most {MAX_TEXT_CHARS} chars"
        ) from None


Name = Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]{0,31}$")]
Text = Annotated[str, StringConstraints(max_length=MAX_TEXT_CHARS)]
ImageSide = Annotated[int, Field(ge=1, le=MAX_IMAGE_SIDE)]
CameraNames = Annotated[tuple[Name, ...], Field(max_length=MAX_CAMERAS), AfterValidator(_distinct)]
InfoValue = Annotated[
    bool | Annotated[int, Field(ge=-MAX_SEED, lt=MAX_SEED)] | float | Text, WrapValidator(_info_value)
]
Info = Annotated[dict[Name, InfoValue], Field(max_length=MAX_INFO_ENTRIES)]
INFO = TypeAdapter(Info, config=ConfigDict(strict=True, allow_inf_nan=False))


class Message(BaseModel):
    """Base of every message: unknown fields, non-finite numbers and loose types (``"0.1"``, ``true`` for a
    number) are errors, and a parsed message cannot be changed.

    Examples:
        >>> Stop().model_dump_json()
        '{"type":"stop"}'
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)


# --- requests ----------------------------------------------------------------------------------------------------
class Hello(Message):
    """Opens a session, taking the robot for this client, if the protocol versions agree.

    Examples:
        >>> encode(Hello())
        b'{"type":"hello","protocol":2}'
    """

    type: Literal["hello"] = "hello"
    protocol: Annotated[int, Field(ge=0, lt=2**31)] = PROTOCOL_VERSION


class Reset(Message):
    """Start pose (and, where the backend can, a fresh scene); replies with the state and the named cameras.

    Examples:
        >>> encode(Reset(seed=3, cameras=("image",)))
        b'{"type":"reset","seed":3,"cameras":["image"]}'
    """

    type: Literal["reset"] = "reset"
    seed: Annotated[int, Field(ge=0, lt=MAX_SEED)] | None = None
    cameras: CameraNames = ()


class Step(Message):
    """One control step: ``delta`` (metres x, y, z, then radians roll, pitch, yaw) and the tool command.

    Parsed with a server's ``MotionLimits`` (``parse_request``), a ``delta`` beyond them on any axis is refused.

    Examples:
        >>> Step(delta=(0.01, 0, 0, 0, 0, 0), tool=1.0).delta
        (0.01, 0.0, 0.0, 0.0, 0.0, 0.0)
    """

    type: Literal["step"] = "step"
    delta: tuple[float, float, float, float, float, float]
    tool: Annotated[float, Field(ge=-1.0, le=1.0)]
    cameras: CameraNames = ()

    @field_validator("delta")
    @classmethod
    def _within_limits(cls, delta: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        limits = (info.context or {}).get("limits")
        for axis, value in enumerate(delta if limits is not None else ()):
            limit, unit = (limits.max_translation, "m") if axis < 3 else (limits.max_rotation, "rad")
            if abs(value) > limit:
                raise PydanticCustomError(
                    "motion_limit",
                    f"axis {axis} is {value} {unit}, beyond the server's limit of {limit} {unit} per step",
                )
        return delta


class ReadState(Message):
    """Reads the state and the named cameras back without moving.

    Examples:
        >>> encode(ReadState(cameras=("wrist_image",)))
        b'{"type":"state","cameras":["wrist_image"]}'
    """

    type: Literal["state"] = "state"
    cameras: CameraNames = ()


class Stop(Message):
    """Halts all motion now; answered even while another command runs.

    Examples:
        >>> encode(Stop())
        b'{"type":"stop"}'
    """

    type: Literal["stop"] = "stop"


class Close(Message):
    """Stops and gives the robot up.

    Examples:
        >>> encode(Close())
        b'{"type":"close"}'
    """

    type: Literal["close"] = "close"


Request = Annotated[Hello | Reset | Step | ReadState | Stop | Close, Field(discriminator="type")]
REQUEST = TypeAdapter(Request)


# --- replies -----------------------------------------------------------------------------------------------------
class ServerInfo(Message):
    """The reply to ``hello``: what the server's robot is and gives.

    Args:
        protocol: the server's protocol version.
        can_reset: whether the backend resets the scene itself (a simulator) or a human must (a real robot).
        tool: the robot's tool, as ``kf_lab`` tasks name it (``"gripper"``, ``"pipette"``...), or ``None``.
        cameras: camera name to (height, width).
        limits: the largest ``step.delta`` the server accepts.

    Examples:
        >>> info = ServerInfo(can_reset=True, tool="gripper", cameras={"image": (48, 64)}, limits=MotionLimits())
        >>> parse_reply([encode(info)], HELLO_REPLY) == info
        True
    """

    type: Literal["ok"] = "ok"
    protocol: Annotated[int, Field(ge=0, lt=2**31)] = PROTOCOL_VERSION
    can_reset: bool
    tool: Name | None
    cameras: Annotated[dict[Name, tuple[ImageSide, ImageSide]], Field(max_length=MAX_CAMERAS)]
    limits: MotionLimits


class ImageHeader(Message):
    """One image of a state reply: its camera and size; its bytes are the matching frame after the header.

    Examples:
        >>> ImageHeader(name="image", height=2, width=3).width
        3
    """

    name: Name
    height: ImageSide
    width: ImageSide


class StateHeader(Message):
    """The JSON frame of the reply to ``reset``, ``step`` and ``state`` (see ``StateReply``).

    Examples:
        >>> StateHeader(proprio=(0,) * 7).images
        ()
    """

    type: Literal["ok"] = "ok"
    proprio: tuple[float, float, float, float, float, float, float]
    info: Info = {}
    images: Annotated[tuple[ImageHeader, ...], Field(max_length=MAX_CAMERAS)] = ()
    frame_ages: dict[Name, Annotated[float, Field(ge=0.0)]] = {}

    @model_validator(mode="after")
    def _one_age_per_image(self) -> StateHeader:
        names = [image.name for image in self.images]
        if len(set(names)) != len(names):
            raise PydanticCustomError("distinct", "images names a camera twice")
        if set(self.frame_ages) != set(names):
            raise PydanticCustomError("frame_ages", "frame_ages must give one age per image")
        return self


class Ok(Message):
    """The reply to ``stop`` and ``close``.

    Examples:
        >>> encode(Ok())
        b'{"type":"ok"}'
    """

    type: Literal["ok"] = "ok"


class ErrorReply(Message):
    """A refusal: ``code`` says which rule (``ERROR_CODES``), ``message`` what was wrong.

    Examples:
        >>> encode(ErrorReply(code="busy", message="a command is still running"))
        b'{"type":"error","code":"busy","message":"a command is still running"}'
    """

    type: Literal["error"] = "error"
    code: Literal[ERROR_CODES]
    message: Annotated[str, StringConstraints(max_length=4 * MAX_TEXT_CHARS)]

    @classmethod
    def of(cls, code: str, message: str) -> ErrorReply:
        """An error reply whose message is cut to the length the schema allows."""
        return cls(code=code, message=message[: 4 * MAX_TEXT_CHARS])


HELLO_REPLY = TypeAdapter(Annotated[ServerInfo | ErrorReply, Field(discriminator="type")])
STATE_REPLY = TypeAdapter(Annotated[StateHeader | ErrorReply, Field(discriminator="type")])
OK_REPLY = TypeAdapter(Annotated[Ok | ErrorReply, Field(discriminator="type")])


# --- parsing -----------------------------------------------------------------------------------------------------
def _describe(error: ValidationError, prefix: str = "") -> str:
    """The first problems of a validation error, each as ``where: what`` (``step.delta[5]: ...``)."""
    parts = []
    for item in error.errors(include_url=False)[:3]:
        where = prefix + "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in item["loc"])
        where = where.lstrip(".")
        parts.append(f"{where}: {item['msg']}" if where else item["msg"])
    more = error.error_count() - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def _unique_keys(pairs: list) -> dict:
    keys = [key for key, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ProtocolError(f"duplicate keys in {sorted(keys)}")
    return dict(pairs)


def _validate(adapter: TypeAdapter, data: bytes, context: dict | None = None):
    """Validates one JSON frame against a schema, then refuses duplicate keys."""
    try:
        message = adapter.validate_json(data, context=context)
    except ValidationError as error:
        raise ProtocolError(_describe(error)) from None
    # pydantic's JSON parser keeps the last of repeated keys; a message that two parsers could read differently is
    # refused. The message has passed its schema, so its nesting is shallow and the standard parser is safe on it.
    json.loads(data, object_pairs_hook=_unique_keys)
    return message


def parse_request(data: bytes, limits: MotionLimits) -> Hello | Reset | Step | ReadState | Stop | Close:
    """Validates a request frame in full and returns the typed request.

    Args:
        data: the request's JSON frame.
        limits: the server's motion limits; a larger ``step.delta`` is refused.

    Raises:
        ProtocolError: naming the first fields that are wrong.
    """
    return _validate(REQUEST, data, {"limits": limits})


def parse_reply(frames: list[bytes], adapter: TypeAdapter):
    """Validates a reply: its JSON frame against ``adapter`` (``HELLO_REPLY``, ``STATE_REPLY``, ``OK_REPLY``).

    Only a state reply may carry frames after the header (its images; ``parse_state_reply`` checks them).
    """
    if not frames:
        raise ProtocolError("a reply has at least its JSON frame")
    reply = _validate(adapter, bytes(frames[0]))
    if len(frames) > 1 and not isinstance(reply, StateHeader):
        raise ProtocolError(f"a {type(reply).__name__} reply carries no frames after its header")
    return reply


def encode(message: Message) -> bytes:
    """The JSON frame of a message."""
    return message.model_dump_json().encode()


def check_info(info: dict) -> dict:
    """Validates task facts for ``info``: at most 64 names to bools, integers, finite numbers or short strings."""
    plain = {key: value.item() if isinstance(value, np.generic) else value for key, value in dict(info).items()}
    try:
        return INFO.validate_python(plain)
    except ValidationError as error:
        raise ProtocolError(_describe(error, "info")) from None


# --- state replies -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StateReply:
    """The reply to ``reset``, ``step`` and ``state``: the robot's read-back and the requested camera frames.

    Args:
        proprio: ``float32`` of length 7 (``conventions``: position, roll-pitch-yaw, tool state).
        info: what the server knows of the task (``stage``, ``is_success``... in simulation; empty on hardware).
        images: camera name to RGB ``uint8`` of shape ``(height, width, 3)``.
        frame_ages: camera name to seconds since the frame was captured.

    Examples:
        >>> import numpy as np
        >>> reply = StateReply(np.zeros(7, np.float32), {"stage": 1}, {"image": np.zeros((2, 3, 3), np.uint8)},
        ...                    {"image": 0.02})
        >>> frames = [bytes(frame) for frame in state_reply_frames(reply)]
        >>> again = parse_state_reply(parse_reply(frames, STATE_REPLY), frames[1:])
        >>> again.images["image"].shape, again.info, again.frame_ages
        ((2, 3, 3), {'stage': 1}, {'image': 0.02})
    """

    proprio: np.ndarray
    info: dict = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)
    frame_ages: dict[str, float] = field(default_factory=dict)


def state_reply_frames(reply: StateReply) -> list:
    """The frames of a state reply (its JSON, then each image's bytes), after checking every field: a backend bug
    never goes out as a malformed message."""
    proprio = np.asarray(reply.proprio, dtype=np.float64)
    if proprio.shape != (PROPRIO_DIM,):
        raise ProtocolError(f"proprio must be {PROPRIO_DIM} numbers, got shape {proprio.shape}")
    frames = []
    for name, image in reply.images.items():
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ProtocolError(
                f"camera {name!r} must give RGB uint8 (height, width, 3), got {image.dtype} {image.shape}"
            )
        frames.append(np.ascontiguousarray(image))
    try:
        images = tuple(
            ImageHeader(name=name, height=f.shape[0], width=f.shape[1]) for name, f in zip(reply.images, frames)
        )
        ages = {name: float(reply.frame_ages.get(name, 0.0)) for name in reply.images}
        header = StateHeader(
            proprio=tuple(proprio.tolist()), info=check_info(reply.info), images=images, frame_ages=ages
        )
    except ValidationError as error:
        raise ProtocolError(f"state reply: {_describe(error)}") from None
    return [encode(header), *frames]


def parse_state_reply(header: StateHeader, images: list[bytes]) -> StateReply:
    """The ``StateReply`` of a validated header and the image frames that came after it (copied: writable)."""
    if len(images) != len(header.images):
        raise ProtocolError(f"the reply declares {len(header.images)} images but carries {len(images)} frames")
    arrays = {}
    for declared, data in zip(header.images, images):
        shape = (declared.height, declared.width, 3)
        if len(data) != shape[0] * shape[1] * 3:
            raise ProtocolError(f"image {declared.name!r} has {len(data)} bytes, not the {shape} it declares")
        # a copy: torch.as_tensor warns on the read-only arrays a frame's buffer gives
        arrays[declared.name] = np.frombuffer(data, dtype=np.uint8).reshape(shape).copy()
    return StateReply(np.asarray(header.proprio, dtype=np.float32), dict(header.info), arrays, dict(header.frame_ages))
