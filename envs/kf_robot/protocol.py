"""The kf_robot wire protocol: how a ``RobotEnv`` (the client) drives a ``RobotServer`` next to the arm, over TCP.

The protocol carries exactly what ``kf_lab.conventions`` defines, in physical units, so that a policy trained in
simulation runs on hardware unchanged. It is a strict request/reply protocol: the client sends one request and
waits for its reply before it sends the next, except ``stop``, which may be sent at any time and is acted on at
once. Nothing is ever unpickled: headers are JSON, images are raw bytes whose shape the header declares.

Framing
    Every message is a 12-byte prefix, a JSON header and an optional binary payload::

        magic           4 bytes   b"KFRB"
        header_bytes    uint32, big-endian
        payload_bytes   uint32, big-endian
        header          header_bytes of UTF-8 JSON: one object
        payload         payload_bytes of raw data: the images, concatenated in the order the header lists them

    The receiver checks the magic and both lengths against its limits (``MAX_HEADER_BYTES``, and
    ``MAX_REQUEST_BYTES`` for a request, the client's ``max_reply_bytes`` for a reply) before it reads anything
    past the prefix. JSON's non-standard ``NaN`` and ``Infinity``, numbers that overflow to infinity and
    duplicate keys are rejected.

Requests (client to server): ``{"type": COMMAND, "id": INT, ...}``; unknown or missing fields are errors
    ``hello``  ``protocol`` (int, ``PROTOCOL_VERSION``), ``secret`` (string or null). Must come first.
    ``reset``  ``seed`` (int in ``[0, 2**63)`` or null), ``cameras`` (list of camera names to send back).
               The robot goes to its start pose; a backend with ``can_reset`` also resets the scene.
    ``step``   ``delta`` (6 numbers: end-effector translation increment x, y, z in metres and rotation
               increment roll, pitch, yaw in radians, about the world axes), ``tool`` (the normalised tool command
               of ``conventions``, in ``[-1, 1]``), ``cameras``.
    ``state``  ``cameras``: read back the state without moving.
    ``stop``   halt all motion now (the tool keeps its command, so a held object is not dropped).
    ``close``  stop, then end the session; the server waits for the next client.

Replies (server to client): ``{"type": "ok" | "error", "id": INT or null, ...}``, ``id`` echoing the request's
    to ``hello``: ``protocol``, ``can_reset`` (bool), ``tool`` (string or null), ``cameras`` (name to
        ``[height, width]``), ``limits`` (``max_translation``, ``max_rotation``: the largest ``delta`` per axis);
    to ``reset``, ``step``, ``state``: ``proprio`` (7 numbers, as ``conventions`` defines them), ``info`` (name
        to bool, int, number or string: the lab env's ``stage``, ``is_success``... where the server knows them,
        nothing on a real robot), ``images`` (list of ``{"name", "height", "width"}``, each
        ``height * width * 3`` bytes of RGB ``uint8`` in the payload, row-major), ``frame_ages`` (name to
        seconds since that frame was captured, on the server's clock);
    to ``stop`` and ``close``: nothing more;
    an error: ``code`` (one of ``ERROR_CODES``) and ``message`` (text for a human).

Safety rules
    A request is validated in full (types, lengths, finite numbers, ranges, sizes) before anything moves; a bad
    one gets an error reply and no motion. A ``delta`` larger than the server's ``MotionLimits`` on any axis is
    refused, not clipped: the client clips, the server checks. Before a successful ``hello`` only ``hello`` is
    accepted; a wrong secret or protocol version ends the connection. A framing error (bad magic, oversize,
    truncated message) ends the connection, since the stream cannot be resynchronised.

Examples:
    >>> import socket
    >>> client_end, server_end = socket.socketpair()
    >>> send_message(client_end, request_header(Step(delta=(0.01, 0, 0, 0, 0, 0), tool=-1.0), request_id=7))
    >>> header, payload = recv_message(server_end, MAX_REQUEST_BYTES)
    >>> request_id, request = parse_request(header, len(payload), MotionLimits())
    >>> request_id, request.delta[0], request.tool
    (7, 0.01, -1.0)
    >>> parse_request({"type": "step", "id": 8, "delta": [1.0, 0, 0, 0, 0, 0], "tool": 0.0, "cameras": []}, 0,
    ...               MotionLimits())
    Traceback (most recent call last):
    ...
    kf_robot.protocol.ProtocolError: step.delta[0] is 1.0 m, beyond the server's limit of 0.02 m per step
    >>> client_end.close(); server_end.close()
"""

from __future__ import annotations

import json
import math
import re
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

PROTOCOL_VERSION = 1
DEFAULT_PORT = 50007
MAGIC = b"KFRB"
PREFIX = struct.Struct("!4sII")  # magic, header bytes, payload bytes

MAX_HEADER_BYTES = 64 * 1024
MAX_REQUEST_BYTES = 16 * 1024  # requests never carry a payload: a small limit bounds what a stranger can make us read
MAX_REPLY_BYTES = 64 * 1024 * 1024
MAX_IMAGE_SIDE = 2048
MAX_CAMERAS = 8
MAX_INFO_ENTRIES = 64
MAX_TEXT_CHARS = 256
MIN_SECRET_CHARS = 16
MAX_SEED = 2**63
PROPRIO_DIM = 7
DELTA_DIM = 6

COMMANDS = ("hello", "reset", "step", "state", "stop", "close")
ERROR_CODES = (
    "bad_message",
    "bad_framing",
    "hello_first",
    "unauthorised",
    "version",
    "busy",
    "unknown_camera",
    "backend_error",
)
NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,31}")


# --- errors ------------------------------------------------------------------------------------------------------
class ProtocolError(ValueError):
    """A message that breaks the protocol; ``code`` (one of ``ERROR_CODES``) is sent back in the error reply.

    Args:
        message: what is wrong, for a human.
        code: which rule was broken; ``"bad_framing"`` means the connection cannot continue.

    Examples:
        >>> error = ProtocolError("step.tool is missing")
        >>> error.code, isinstance(error, ValueError)
        ('bad_message', True)
    """

    def __init__(self, message: str, code: str = "bad_message"):
        super().__init__(message)
        self.code = code


class PartialMessageTimeout(TimeoutError):
    """The deadline passed with a message half read: the stream is out of step and the connection must go.

    Examples:
        >>> issubclass(PartialMessageTimeout, TimeoutError)
        True
    """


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
    """The server cannot be reached, closed the connection, or sent something that is not the protocol.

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
        >>> error = RobotCommandError("unauthorised", "wrong secret")
        >>> error.code, str(error)
        ('unauthorised', 'unauthorised: wrong secret')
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


# --- framing -----------------------------------------------------------------------------------------------------
def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def _unique_keys(pairs: list) -> dict:
    keys = [key for key, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"duplicate keys in {keys}")
    return dict(pairs)


def encode_message(header: dict, payloads=()) -> bytes:
    """Frames a header and its payload buffers (bytes or contiguous arrays) into one message."""
    header_bytes = json.dumps(header, allow_nan=False, separators=(",", ":")).encode()
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise ProtocolError(f"header of {len(header_bytes)} bytes exceeds {MAX_HEADER_BYTES}")
    buffers = [
        memoryview(np.ascontiguousarray(p)).cast("B") if isinstance(p, np.ndarray) else memoryview(p) for p in payloads
    ]
    payload_bytes = sum(buffer.nbytes for buffer in buffers)
    return b"".join([PREFIX.pack(MAGIC, len(header_bytes), payload_bytes), header_bytes, *buffers])


def send_message(sock: socket.socket, header: dict, payloads=()) -> None:
    """Sends one framed message (see ``encode_message``)."""
    sock.sendall(encode_message(header, payloads))


def _recv_exactly(sock: socket.socket, size: int, deadline: float | None, started: bool) -> bytearray:
    buffer = bytearray(size)
    view, received = memoryview(buffer), 0
    while received < size:
        try:
            sock.settimeout(None if deadline is None else max(deadline - time.monotonic(), 1e-6))
            count = sock.recv_into(view[received:], size - received)
        except TimeoutError:
            if started or received:
                raise PartialMessageTimeout("deadline passed in the middle of a message") from None
            raise TimeoutError("deadline passed while waiting for a message") from None
        if count == 0:
            raise EOFError(
                "the peer closed the connection mid-message"
                if started or received
                else "the peer closed the connection"
            )
        received += count
    return buffer


def recv_message(sock: socket.socket, max_message_bytes: int, deadline: float | None = None) -> tuple[dict, bytearray]:
    """Receives one message: its header (a dict) and its payload (a writable ``bytearray``, possibly empty).

    Args:
        sock: a connected stream socket.
        max_message_bytes: the largest header plus payload accepted; checked before the body is read.
        deadline: ``time.monotonic()`` by which the whole message must have arrived; ``None`` waits forever.

    Raises:
        EOFError: the peer closed the connection.
        TimeoutError: the deadline passed before the message began (the stream is still usable), or
            ``PartialMessageTimeout`` if it passed in the middle of one (the stream is not).
        ProtocolError: a framing error (code ``"bad_framing"``: the connection cannot continue) or a header
            that is not a JSON object with a string ``type`` (code ``"bad_message"``).
    """
    magic, header_size, payload_size = PREFIX.unpack(_recv_exactly(sock, PREFIX.size, deadline, started=False))
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {bytes(magic)!r}: the peer does not speak the kf_robot protocol", "bad_framing")
    if header_size == 0 or header_size > MAX_HEADER_BYTES or header_size + payload_size > max_message_bytes:
        raise ProtocolError(
            f"message of {header_size} header bytes and {payload_size} payload bytes exceeds the "
            f"limit of {max_message_bytes} bytes (header at most {MAX_HEADER_BYTES})",
            "bad_framing",
        )
    header_bytes = _recv_exactly(sock, header_size, deadline, started=True)
    payload = _recv_exactly(sock, payload_size, deadline, started=True) if payload_size else bytearray()
    return decode_header(bytes(header_bytes)), payload


def decode_header(data: bytes) -> dict:
    """Parses a header: strict JSON (no NaN or Infinity, no duplicate keys), one object with a string ``type``."""
    try:
        header = json.loads(data.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
    except (UnicodeDecodeError, ValueError, RecursionError) as error:
        raise ProtocolError(f"header is not valid JSON: {error}") from None
    if not isinstance(header, dict) or not isinstance(header.get("type"), str):
        raise ProtocolError("header must be a JSON object with a string 'type'")
    return header


# --- field checks ------------------------------------------------------------------------------------------------
def _check_fields(header: dict, what: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    missing = [key for key in required if key not in header]
    unknown = sorted(set(header) - set(required) - set(optional) - {"type", "id"})
    if missing:
        raise ProtocolError(f"{what} is missing {missing}")
    if unknown:
        raise ProtocolError(f"{what} has unknown fields {unknown}")


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{what} must be a number, got {type(value).__name__}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise ProtocolError(f"{what} must be finite, got {value!r}")
    return number


def _integer(value, what: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value < high:
        raise ProtocolError(f"{what} must be an integer in [{low}, {high}), got {value!r}")
    return value


def _text(value, what: str, max_chars: int = MAX_TEXT_CHARS) -> str:
    if not isinstance(value, str) or len(value) > max_chars:
        raise ProtocolError(f"{what} must be a string of at most {max_chars} characters")
    return value


def _numbers(value, what: str, length: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != length:
        raise ProtocolError(f"{what} must be a list of {length} numbers")
    return tuple(_number(item, f"{what}[{i}]") for i, item in enumerate(value))


def _name(value, what: str) -> str:
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        raise ProtocolError(f"{what} must match {NAME_PATTERN.pattern}, got {value!r}")
    return value


def _camera_names(value, what: str) -> tuple[str, ...]:
    if not isinstance(value, list) or len(value) > MAX_CAMERAS:
        raise ProtocolError(f"{what} must be a list of at most {MAX_CAMERAS} camera names")
    names = tuple(_name(item, f"{what}[{i}]") for i, item in enumerate(value))
    if len(set(names)) != len(names):
        raise ProtocolError(f"{what} names a camera twice: {list(names)}")
    return names


def _image_side(value, what: str) -> int:
    return _integer(value, what, 1, MAX_IMAGE_SIDE + 1)


def check_info(info) -> dict:
    """Checks an ``info`` mapping (at most ``MAX_INFO_ENTRIES`` names to bool, int, finite number or short string)
    and returns it with numpy scalars turned into Python ones, ready for JSON."""
    if not isinstance(info, dict) or len(info) > MAX_INFO_ENTRIES:
        raise ProtocolError(f"info must be a mapping of at most {MAX_INFO_ENTRIES} entries")
    checked = {}
    for key, value in info.items():
        key = _name(key, "info key")
        if isinstance(value, (bool, np.bool_)):
            checked[key] = bool(value)
        elif isinstance(value, (int, np.integer)):
            checked[key] = _integer(int(value), f"info[{key!r}]", -MAX_SEED, MAX_SEED)
        elif isinstance(value, (float, np.floating)):
            checked[key] = _number(float(value), f"info[{key!r}]")
        elif isinstance(value, str):
            checked[key] = _text(value, f"info[{key!r}]")
        else:
            raise ProtocolError(f"info[{key!r}] must be a bool, int, number or string, got {type(value).__name__}")
    return checked


# --- requests ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hello:
    """Opens a session: the protocol version and the shared secret (``None`` where the server has none).

    Examples:
        >>> request_header(Hello(secret="0123456789abcdef"), request_id=0)["type"]
        'hello'
    """

    secret: str | None = None
    protocol: int = PROTOCOL_VERSION
    command: ClassVar[str] = "hello"


@dataclass(frozen=True)
class Reset:
    """Start pose (and, where the backend can, a fresh scene); replies with the state and the named cameras.

    Examples:
        >>> request_header(Reset(seed=3, cameras=("image",)), request_id=1)
        {'type': 'reset', 'id': 1, 'seed': 3, 'cameras': ['image']}
    """

    seed: int | None = None
    cameras: tuple[str, ...] = ()
    command: ClassVar[str] = "reset"


@dataclass(frozen=True)
class Step:
    """One control step: ``delta`` (metres x, y, z, then radians roll, pitch, yaw) and the tool command.

    Examples:
        >>> request_header(Step(delta=(0.01, 0.0, 0.0, 0.0, 0.0, 0.0), tool=1.0), request_id=2)["delta"]
        [0.01, 0.0, 0.0, 0.0, 0.0, 0.0]
    """

    delta: tuple[float, ...]
    tool: float
    cameras: tuple[str, ...] = ()
    command: ClassVar[str] = "step"


@dataclass(frozen=True)
class ReadState:
    """Reads the state and the named cameras back without moving.

    Examples:
        >>> request_header(ReadState(cameras=("wrist_image",)), request_id=3)["type"]
        'state'
    """

    cameras: tuple[str, ...] = ()
    command: ClassVar[str] = "state"


@dataclass(frozen=True)
class Stop:
    """Halts all motion now; answered even while another command runs.

    Examples:
        >>> request_header(Stop(), request_id=4)
        {'type': 'stop', 'id': 4}
    """

    command: ClassVar[str] = "stop"


@dataclass(frozen=True)
class Close:
    """Stops and ends the session.

    Examples:
        >>> request_header(Close(), request_id=5)
        {'type': 'close', 'id': 5}
    """

    command: ClassVar[str] = "close"


Request = Hello | Reset | Step | ReadState | Stop | Close


def request_header(request: Request, request_id: int) -> dict:
    """The JSON header of a request (requests carry no payload)."""
    header = {"type": request.command, "id": request_id}
    if isinstance(request, Hello):
        header.update(protocol=request.protocol, secret=request.secret)
    elif isinstance(request, Reset):
        header.update(seed=request.seed, cameras=list(request.cameras))
    elif isinstance(request, Step):
        header.update(delta=[float(v) for v in request.delta], tool=float(request.tool), cameras=list(request.cameras))
    elif isinstance(request, ReadState):
        header.update(cameras=list(request.cameras))
    return header


def request_id_of(header: dict) -> int | None:
    """The ``id`` of a header if it is a valid one, for the error reply to a request that fails to parse."""
    value = header.get("id")
    return value if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < MAX_SEED else None


def parse_request(header: dict, payload_size: int, limits: MotionLimits) -> tuple[int, Request]:
    """Validates a request header in full and returns its id and the typed request.

    Args:
        header: the decoded header.
        payload_size: bytes of payload that came with it (requests must have none).
        limits: the server's motion limits; a larger ``step.delta`` is refused.

    Raises:
        ProtocolError: naming the first field that is wrong.
    """
    command = header["type"]
    if command not in COMMANDS:
        raise ProtocolError(f"unknown command {command!r}; expected one of {COMMANDS}")
    if payload_size:
        raise ProtocolError(f"{command} must not carry a payload, got {payload_size} bytes")
    request_id = _integer(header.get("id"), f"{command}.id", 0, MAX_SEED)
    if command == "hello":
        _check_fields(header, "hello", ("protocol", "secret"))
        protocol = _integer(header["protocol"], "hello.protocol", 0, 2**31)
        secret = header["secret"]
        return request_id, Hello(None if secret is None else _text(secret, "hello.secret"), protocol)
    if command in ("stop", "close"):
        _check_fields(header, command, ())
        return request_id, Stop() if command == "stop" else Close()
    if command == "state":
        _check_fields(header, "state", ("cameras",))
        return request_id, ReadState(_camera_names(header["cameras"], "state.cameras"))
    if command == "reset":
        _check_fields(header, "reset", ("seed", "cameras"))
        seed = None if header["seed"] is None else _integer(header["seed"], "reset.seed", 0, MAX_SEED)
        return request_id, Reset(seed, _camera_names(header["cameras"], "reset.cameras"))
    _check_fields(header, "step", ("delta", "tool", "cameras"))
    delta = _numbers(header["delta"], "step.delta", DELTA_DIM)
    for axis, value in enumerate(delta):
        limit, unit = (limits.max_translation, "m") if axis < 3 else (limits.max_rotation, "rad")
        if abs(value) > limit:
            raise ProtocolError(
                f"step.delta[{axis}] is {value} {unit}, beyond the server's limit of {limit} {unit} per step"
            )
    tool = _number(header["tool"], "step.tool")
    if not -1.0 <= tool <= 1.0:
        raise ProtocolError(f"step.tool must be in [-1, 1], got {tool}")
    return request_id, Step(delta, tool, _camera_names(header["cameras"], "step.cameras"))


# --- replies -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ServerInfo:
    """The reply to ``hello``: what the server's robot is and gives.

    Args:
        protocol: the server's protocol version.
        can_reset: whether the backend resets the scene itself (a simulator) or a human must (a real robot).
        tool: the robot's tool, as ``kf_lab`` tasks name it (``"gripper"``, ``"pipette"``...), or ``None``.
        cameras: camera name to (height, width).
        limits: the largest ``step.delta`` the server accepts.

    Examples:
        >>> info = ServerInfo(PROTOCOL_VERSION, True, "gripper", {"image": (48, 64)}, MotionLimits())
        >>> parse_hello_reply(hello_reply_header(0, info)) == info
        True
    """

    protocol: int
    can_reset: bool
    tool: str | None
    cameras: dict[str, tuple[int, int]]
    limits: MotionLimits


def hello_reply_header(request_id: int, info: ServerInfo) -> dict:
    return {
        "type": "ok",
        "id": request_id,
        "protocol": info.protocol,
        "can_reset": info.can_reset,
        "tool": info.tool,
        "cameras": {name: list(size) for name, size in info.cameras.items()},
        "limits": {"max_translation": info.limits.max_translation, "max_rotation": info.limits.max_rotation},
    }


def parse_hello_reply(header: dict) -> ServerInfo:
    _check_fields(header, "hello reply", ("protocol", "can_reset", "tool", "cameras", "limits"))
    protocol = _integer(header["protocol"], "hello reply protocol", 0, 2**31)
    if not isinstance(header["can_reset"], bool):
        raise ProtocolError("hello reply can_reset must be a bool")
    tool = None if header["tool"] is None else _name(header["tool"], "hello reply tool")
    cameras = header["cameras"]
    if not isinstance(cameras, dict) or len(cameras) > MAX_CAMERAS:
        raise ProtocolError(f"hello reply cameras must map at most {MAX_CAMERAS} names to [height, width]")
    sizes = {}
    for name, size in cameras.items():
        if not isinstance(size, list) or len(size) != 2:
            raise ProtocolError(f"hello reply cameras[{name!r}] must be [height, width]")
        sizes[_name(name, "hello reply camera")] = (
            _image_side(size[0], "camera height"),
            _image_side(size[1], "camera width"),
        )
    limits = header["limits"]
    if not isinstance(limits, dict):
        raise ProtocolError("hello reply limits must be an object")
    _check_fields(limits, "hello reply limits", ("max_translation", "max_rotation"))
    try:
        motion = MotionLimits(
            _number(limits["max_translation"], "max_translation"), _number(limits["max_rotation"], "max_rotation")
        )
    except ValueError as error:
        raise ProtocolError(str(error)) from None
    return ServerInfo(protocol, header["can_reset"], tool, sizes, motion)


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
        >>> header, payloads = state_reply_message(5, reply)
        >>> again = parse_state_reply(header, bytearray(b"".join(bytes(p) for p in payloads)))
        >>> again.images["image"].shape, again.info, again.frame_ages
        ((2, 3, 3), {'stage': 1}, {'image': 0.02})
    """

    proprio: np.ndarray
    info: dict = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)
    frame_ages: dict[str, float] = field(default_factory=dict)


def state_reply_message(request_id: int, reply: StateReply) -> tuple[dict, list[np.ndarray]]:
    """The header and payload buffers of a state reply, after checking every field (a backend bug never goes out
    as a malformed message)."""
    proprio = np.asarray(reply.proprio, dtype=np.float64)
    if proprio.shape != (PROPRIO_DIM,) or not np.all(np.isfinite(proprio)):
        raise ProtocolError(f"proprio must be {PROPRIO_DIM} finite numbers, got {reply.proprio!r}")
    images, payloads = [], []
    for name, image in reply.images.items():
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ProtocolError(
                f"camera {name!r} must give RGB uint8 (height, width, 3), got {image.dtype} {image.shape}"
            )
        images.append(
            {
                "name": _name(name, "camera"),
                "height": _image_side(image.shape[0], "height"),
                "width": _image_side(image.shape[1], "width"),
            }
        )
        payloads.append(image)
    ages = {name: _number(float(reply.frame_ages.get(name, 0.0)), f"frame_ages[{name!r}]") for name in reply.images}
    header = {
        "type": "ok",
        "id": request_id,
        "proprio": proprio.tolist(),
        "info": check_info(dict(reply.info)),
        "images": images,
        "frame_ages": ages,
    }
    return header, payloads


def parse_state_reply(header: dict, payload: bytearray) -> StateReply:
    """Validates a state reply and slices its images out of the payload (no copy)."""
    _check_fields(header, "state reply", ("proprio", "info", "images", "frame_ages"))
    proprio = np.asarray(_numbers(header["proprio"], "proprio", PROPRIO_DIM), dtype=np.float32)
    info = check_info(header["info"])
    declared = header["images"]
    if not isinstance(declared, list) or len(declared) > MAX_CAMERAS:
        raise ProtocolError(f"images must be a list of at most {MAX_CAMERAS} entries")
    images, offset = {}, 0
    for index, entry in enumerate(declared):
        if not isinstance(entry, dict):
            raise ProtocolError(f"images[{index}] must be an object")
        _check_fields(entry, f"images[{index}]", ("name", "height", "width"))
        name = _name(entry["name"], f"images[{index}].name")
        if name in images:
            raise ProtocolError(f"images names {name!r} twice")
        height, width = _image_side(entry["height"], "height"), _image_side(entry["width"], "width")
        size = height * width * 3
        if offset + size > len(payload):
            raise ProtocolError(f"the payload of {len(payload)} bytes is too short for the declared images")
        images[name] = np.frombuffer(payload, dtype=np.uint8, count=size, offset=offset).reshape(height, width, 3)
        offset += size
    if offset != len(payload):
        raise ProtocolError(f"the payload has {len(payload) - offset} bytes beyond the declared images")
    ages = header["frame_ages"]
    if not isinstance(ages, dict) or set(ages) != set(images):
        raise ProtocolError("frame_ages must give one age per image")
    frame_ages = {}
    for name, age in ages.items():
        frame_ages[name] = _number(age, f"frame_ages[{name!r}]")
        if frame_ages[name] < 0:
            raise ProtocolError(f"frame_ages[{name!r}] must be >= 0, got {age}")
    return StateReply(proprio, info, images, frame_ages)


def ok_header(request_id: int) -> dict:
    return {"type": "ok", "id": request_id}


def error_header(request_id: int | None, code: str, message: str) -> dict:
    assert code in ERROR_CODES, code
    return {"type": "error", "id": request_id, "code": code, "message": message[: MAX_TEXT_CHARS * 4]}


def parse_reply_kind(header: dict) -> tuple[str, int | None]:
    """Checks a reply's ``type`` and ``id``; for an error reply, also its ``code`` and ``message``."""
    kind = header["type"]
    if kind not in ("ok", "error"):
        raise ProtocolError(f"reply type must be 'ok' or 'error', got {kind!r}")
    request_id = header.get("id")
    if request_id is not None:
        request_id = _integer(request_id, "reply id", 0, MAX_SEED)
    if kind == "error":
        _check_fields(header, "error reply", ("code", "message"))
        if header["code"] not in ERROR_CODES:
            raise ProtocolError(f"unknown error code {header['code']!r}")
        _text(header["message"], "error message", MAX_TEXT_CHARS * 4)
    return kind, request_id
