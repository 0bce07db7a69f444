"""The robot side of the link: ``RobotServer`` serves a ``RobotBackend`` (``kf_robot.backend``) over ZeroMQ with the
messages of ``kf_robot.protocol``; ``ServerConfig`` says where it listens, with which keys and how strict it is.

Run a simulated robot (``kf_robot.simulated``) from a shell; it prints the address it listens on (``kf_robot.cli``)::

    python -m kf_robot.server --task petri_dish_delidding --port 0

Threads: one thread reads every request, ZeroMQ's monitor events and the worker's replies, and is the only one that
touches the ``ROUTER`` socket; a second thread, the worker, runs ``reset``, ``step`` and ``state``, so that ``stop``
(and a client that vanishes) reaches ``RobotBackend.stop`` at once, even while ``apply`` is running. Every backend
method except ``stop`` is called from the worker.
"""

from __future__ import annotations

import ipaddress
import itertools
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zmq
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import recv_monitor_message

from .backend import RobotBackend, RobotState
from .keys import ServerKeys
from .protocol import (
    DEFAULT_PORT,
    MAX_REQUEST_BYTES,
    PROTOCOL_VERSION,
    Close,
    ErrorReply,
    Hello,
    Message,
    MotionLimits,
    Ok,
    ProtocolError,
    ReadState,
    Reset,
    ServerInfo,
    StateReply,
    Step,
    Stop,
    encode,
    parse_request,
    state_reply_frames,
)

MAX_REQUEST_FRAMES = 4  # routing id, REQ's correlation id, empty delimiter, the JSON: anything longer is refused
_instances = itertools.count()
# the longest the serving loop sleeps: Ctrl-C may land on another thread than a main-thread serve_forever, whose poll
# then sleeps on until it wakes and Python runs the signal's handler
WAKE_MS = 200
ZAP_DOMAIN = "kf_robot"  # the authentication domain of the server's socket


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (or ``localhost``), reachable only from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def tcp_endpoint(host: str, port: int | str) -> str:
    """The ZeroMQ endpoint of a host and port: ``""`` is every interface, IPv6 addresses go in brackets."""
    host = "*" if host == "" else f"[{host}]" if ":" in host else host
    return f"tcp://{host}:{port}"


@dataclass(frozen=True)
class ServerConfig:
    """Where a ``RobotServer`` listens, with which keys, and how strict it is.

    Args:
        host: address to bind. Loopback by default; any other address (a LAN interface, ``"0.0.0.0"``) requires
            ``keys``, since anyone who can connect can move the arm.
        port: TCP port; 0 picks a free one (read it from ``RobotServer.port``).
        keys: the server's key folder made by ``python -m kf_robot.keys DIR`` (``DIR/server``): the link is then
            encrypted with CURVE and only clients whose public key is in its ``clients/`` may connect.
        limits: the largest per-step increment accepted; larger ones are refused with an error, never clipped.
        idle_stop_s: after a ``step``, stop the robot if no command comes within this many seconds (a client that
            hung without losing its connection).
        lease_s: a client whose connection carries nothing for this long (not even ZeroMQ's heartbeats, sent every
            ``lease_s / 5``) is dropped, the robot stopped and given to the next client that says ``hello``.
        handshake_timeout_s: a connection that has not completed ZeroMQ's (and CURVE's) handshake in this time is
            closed.

    Examples:
        >>> ServerConfig(port=0).host
        '127.0.0.1'
        >>> ServerConfig(host="0.0.0.0")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: binding 0.0.0.0 (not loopback) lets other machines move the robot: make keys with ...
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    keys: str | Path | None = None
    limits: MotionLimits = field(default_factory=MotionLimits)
    idle_stop_s: float = 1.0
    lease_s: float = 0.5
    handshake_timeout_s: float = 2.0

    def __post_init__(self):
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"ServerConfig.port must be in [0, 65535], got {self.port!r}")
        if self.keys is None and not is_loopback(self.host):
            raise ValueError(
                f"binding {self.host or 'every interface'} (not loopback) lets other machines move the robot: make "
                f"keys with python -m kf_robot.keys DIR and pass keys=DIR/server"
            )
        if not isinstance(self.limits, MotionLimits):
            raise ValueError(f"ServerConfig.limits must be a MotionLimits, got {type(self.limits).__name__}")
        for name in ("idle_stop_s", "lease_s", "handshake_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.01 <= value < float("inf")):
                raise ValueError(f"ServerConfig.{name} must be a number of seconds, at least 0.01, got {value!r}")


class _Worker:
    """One thread that runs the backend's commands, one at a time; ``try_submit`` refuses while one runs.

    Replies go back to the serving thread over an inproc socket (a ZeroMQ socket is used by one thread only).
    """

    def __init__(self, context: zmq.Context, inbox: str):
        self._context, self._inbox = context, inbox
        self._jobs: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self.finished_at = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="kf_robot-worker", daemon=True)
        self._thread.start()

    def try_submit(self, envelope: list, job: Callable[[], list]) -> bool:
        with self._lock:
            if not self._idle.is_set():
                return False
            self._idle.clear()
        self._jobs.put((envelope, job))
        return True

    @property
    def busy(self) -> bool:
        return not self._idle.is_set()

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            envelope, job = item
            try:
                frames = job()
            finally:
                # idle before the reply goes out: the client may send its next command the instant it arrives
                self.finished_at = time.monotonic()
                self._idle.set()
            self._send([b"reply", *envelope, *frames])

    def _send(self, frames: list) -> None:
        # a socket per reply, so that none is left open to hold up the server's close during a stalled command
        try:
            outbox = self._context.socket(zmq.PUSH)
        except zmq.ZMQError:
            return  # the server closed while the command ran: nobody is left to answer
        try:
            outbox.connect(self._inbox)
            outbox.send_multipart(frames, copy=False)
        finally:
            outbox.close(linger=100)

    def close(self, timeout: float) -> None:
        self._jobs.put(None)
        self._thread.join(timeout)


@dataclass
class _Session:
    """The client that holds the robot: its routing id, the descriptor of its connection, whether it may move."""

    peer: bytes
    fd: int
    moving: bool = False


def _connection_of(frame: zmq.Frame) -> int:
    """The descriptor of the connection a message came on (``ZMQ_SRCFD``, what the monitor's events name), or -1."""
    try:
        return frame.get(zmq.SRCFD)
    except zmq.ZMQError:
        return -1


class RobotServer:
    """Serves one ``RobotBackend`` to one client at a time over ZeroMQ, with CURVE keys where configured.

    The socket is bound when the server is made (so ``port`` is known at once); ``start`` serves in a background
    thread, ``serve_forever`` in the calling one. The client that says ``hello`` first holds the robot until it
    sends ``close`` or its connection is lost (closed, or silent past ``lease_s``); any other client gets ``busy``
    meanwhile. The robot is stopped when the client sends ``stop`` or ``close``, is lost, falls silent after a
    ``step`` (``idle_stop_s``), when a backend call raises, and when the server closes.

    Args:
        backend: the robot.
        config: address, keys and limits.

    Examples:
        >>> import numpy as np
        >>> from kf_robot import RobotClient, SimulatedRobotBackend
        >>> backend = SimulatedRobotBackend("petri_dish_delidding", image_size=(24, 32), wrist_image_size=16)
        >>> server = RobotServer(backend, ServerConfig(port=0)).start()
        >>> client = RobotClient("127.0.0.1", server.port)
        >>> client.server.cameras, client.server.can_reset
        ({'image': (24, 32), 'wrist_image': (16, 16)}, True)
        >>> reply = client.step(np.array([0.01, 0, 0, 0, 0, 0]), tool=-1.0, cameras=("image",))
        >>> reply.proprio.shape, reply.images["image"].shape, int(reply.info["stage"])
        ((7,), (24, 32, 3), 0)
        >>> client.close(); server.close(); backend.close()
    """

    def __init__(self, backend: RobotBackend, config: ServerConfig | None = None):
        if not isinstance(backend, RobotBackend):
            raise TypeError(f"backend must be a RobotBackend, got {type(backend).__name__}")
        self.backend, self.config = backend, config or ServerConfig()
        keys = None if self.config.keys is None else ServerKeys.load(self.config.keys)
        sizes = backend.camera_sizes()
        self.info = ServerInfo(
            can_reset=bool(backend.can_reset),
            tool=backend.tool,
            cameras={name: tuple(int(side) for side in size) for name, size in sizes.items()},
            limits=self.config.limits,
        )
        self._context = zmq.Context()  # its own, so that its authenticator governs this server's socket only
        self._authenticator = None
        if keys is not None:
            self._authenticator = ThreadAuthenticator(self._context, log=logging.getLogger("kf_robot.server"))
            self._authenticator.start()
            self._authenticator.configure_curve(domain=ZAP_DOMAIN, location=str(keys.clients))
        try:
            self._router = self._bind(keys)
        except zmq.ZMQError:  # the port is taken, or the address is not this machine's
            if self._authenticator is not None:
                self._authenticator.stop()
            self._context.destroy(linger=0)
            raise
        self.host = self.config.host
        self.port = int(self._router.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
        self._monitor = self._router.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        self._inbox_address = f"inproc://kf_robot-server-{next(_instances)}"
        self._inbox = self._context.socket(zmq.PULL)  # the worker's replies and close()'s wake-up
        self._inbox.bind(self._inbox_address)
        self._session: _Session | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._worker: _Worker | None = None

    def _bind(self, keys: ServerKeys | None) -> zmq.Socket:
        router, lease_ms = self._context.socket(zmq.ROUTER), int(self.config.lease_s * 1000)
        router.setsockopt(zmq.LINGER, 0)
        router.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)  # a larger frame closes its connection unread
        router.setsockopt(zmq.RCVHWM, 64)  # a client that floods requests queues at most this many
        router.setsockopt(zmq.HANDSHAKE_IVL, int(self.config.handshake_timeout_s * 1000))
        # a ping every lease / 5; a connection silent for the rest of the lease after a ping is closed
        router.setsockopt(zmq.HEARTBEAT_IVL, max(1, lease_ms // 5))
        router.setsockopt(zmq.HEARTBEAT_TIMEOUT, max(1, lease_ms - lease_ms // 5))
        router.setsockopt(zmq.HEARTBEAT_TTL, lease_ms)
        # with a ZAP domain libzmq refuses ZMTP 1.0 and 2.0 peers, which have no handshake timeout, no heartbeats and
        # no metadata to tell their connection by
        router.setsockopt(zmq.ZAP_DOMAIN, ZAP_DOMAIN.encode())
        if keys is not None:
            router.curve_secretkey, router.curve_publickey, router.curve_server = keys.secret, keys.public, True
        if ":" in self.config.host:
            router.setsockopt(zmq.IPV6, 1)
        router.bind(tcp_endpoint(self.config.host, self.config.port))
        return router

    # --- life cycle -----------------------------------------------------------------------------------------------
    def start(self) -> RobotServer:
        """Serves in a daemon thread; returns the server."""
        self._thread = threading.Thread(target=self.serve_forever, name="kf_robot-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serves clients, one at a time, until ``close``."""
        self._worker = _Worker(self._context, self._inbox_address)
        poller = zmq.Poller()
        for sock in (self._monitor, self._inbox, self._router):
            poller.register(sock, zmq.POLLIN)
        try:
            while not self._closing.is_set():
                ready = dict(poller.poll(self._poll_timeout_ms()))
                if self._monitor in ready:  # first: a lost client's session ends before its successor's hello
                    self._read_monitor()
                if self._inbox in ready and not self._read_inbox():
                    break
                if self._router in ready:
                    self._read_request()
                self._check_idle()
        finally:
            self._end_session()
            self._worker.close(timeout=1.0)

    def close(self) -> None:
        """Stops the robot, ends the session of any connected client and stops listening."""
        if self._closing.is_set():
            return
        self._closing.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            wake = self._context.socket(zmq.PUSH)
            wake.connect(self._inbox_address)
            wake.send(b"close")
            wake.close(linger=1000)
            self._thread.join(timeout=5.0)
        self._safe_stop()
        self._router.disable_monitor()
        for sock in (self._monitor, self._inbox, self._router):
            sock.close(linger=0)
        if self._authenticator is not None:
            self._authenticator.stop()
        self._context.term()

    def __enter__(self) -> RobotServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- events ---------------------------------------------------------------------------------------------------
    def _poll_timeout_ms(self) -> int:
        """Until the idle stop is due, if the robot may be moving, and at most ``WAKE_MS``."""
        session, worker = self._session, self._worker
        if session is None or not session.moving or worker.busy:
            return WAKE_MS
        return min(max(int((worker.finished_at + self.config.idle_stop_s - time.monotonic()) * 1000), 0), WAKE_MS)

    def _check_idle(self) -> None:
        session, worker = self._session, self._worker
        if session is not None and session.moving and not worker.busy:
            if time.monotonic() - worker.finished_at >= self.config.idle_stop_s:
                self._safe_stop()  # the client fell silent after a step
                session.moving = False

    def _read_monitor(self) -> None:
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)
            session = self._session
            # closed, or silent past the lease: the client is gone
            if event["event"] == zmq.EVENT_DISCONNECTED and session is not None and event["value"] == session.fd:
                self._end_session()

    def _read_inbox(self) -> bool:
        """Sends a reply the worker finished; ``False`` once ``close`` asks the loop to end."""
        frames = self._inbox.recv_multipart(copy=False)
        if frames[0].bytes != b"reply":
            return False
        self._router.send_multipart(frames[1:], copy=False)
        return True

    def _end_session(self) -> None:
        if self._session is not None:
            self._session = None
            self._safe_stop()

    def _safe_stop(self) -> None:
        try:
            self.backend.stop()
        except Exception as error:  # the stop that failed is reported; nothing else can be done from here
            print(f"kf_robot server: backend.stop() raised {type(error).__name__}: {error}", file=sys.stderr)

    # --- requests -------------------------------------------------------------------------------------------------
    def _reply(self, envelope: list, message: Message) -> None:
        self._router.send_multipart([*envelope, encode(message)])

    def _read_request(self) -> None:
        frames = self._router.recv_multipart(copy=False)
        peer, fd = frames[0].bytes, _connection_of(frames[-1])
        # the envelope is everything up to the empty delimiter (REQ: its correlation id); a DEALER may send none
        delimiter = next((index for index, frame in enumerate(frames[1:], 1) if not len(frame)), 0)
        envelope, body = [frame.bytes for frame in frames[: delimiter + 1]], frames[delimiter + 1 :]
        if len(frames) > MAX_REQUEST_FRAMES or len(body) != 1:
            message = f"a request is one frame of JSON after the envelope, got {len(body)} of {len(frames)} frames"
            self._reply([peer, b""], ErrorReply.of("bad_message", message))
            return
        try:
            request = parse_request(body[0].bytes, self.config.limits)
        except ProtocolError as error:
            self._reply(envelope, ErrorReply.of(error.code, str(error)))
            return
        self._dispatch(envelope, peer, fd, request)

    def _dispatch(self, envelope: list, peer: bytes, fd: int, request) -> None:
        """Acts on one valid request: sessions, ``stop`` at once, the other commands on the worker."""
        session = self._session
        if isinstance(request, Hello):
            self._hello(envelope, peer, fd, request)
        elif session is None:
            self._reply(envelope, ErrorReply.of("hello_first", "send hello before any other command"))
        elif session.peer != peer:
            self._reply(envelope, ErrorReply.of("busy", "another client holds this robot"))
        elif isinstance(request, Stop):
            self._safe_stop()
            session.moving = False
            self._reply(envelope, Ok())
        elif isinstance(request, Close):
            self._end_session()
            self._reply(envelope, Ok())
        elif unknown := [name for name in request.cameras if name not in self.info.cameras]:
            message = f"no camera {unknown}; this robot has {sorted(self.info.cameras)}"
            self._reply(envelope, ErrorReply.of("unknown_camera", message))
        elif self._worker.try_submit(envelope, lambda: self._execute(request)):
            if isinstance(request, (Step, Reset)):
                session.moving = isinstance(request, Step)  # a reset ends at rest; a state read changes nothing
        else:
            message = (
                f"{request.type} refused: a command is still running (send one at a time; stop is always accepted)"
            )
            self._reply(envelope, ErrorReply.of("busy", message))

    def _hello(self, envelope: list, peer: bytes, fd: int, request: Hello) -> None:
        if self._session is not None:
            mine = self._session.peer == peer
            message = "hello was already accepted" if mine else "another client holds this robot"
            self._reply(envelope, ErrorReply.of("bad_message" if mine else "busy", message))
        elif request.protocol != PROTOCOL_VERSION:
            message = f"this server speaks protocol {PROTOCOL_VERSION}, the client {request.protocol}"
            self._reply(envelope, ErrorReply.of("version", message))
        elif fd < 0:
            message = "this connection cannot be watched for loss: connect with ZMTP 3 (libzmq 4.2 or later)"
            self._reply(envelope, ErrorReply.of("version", message))
        else:
            self._session = _Session(peer, fd)
            self._reply(envelope, self.info)

    def _execute(self, request: Reset | Step | ReadState) -> list:
        """Runs one command on the worker thread; returns the reply's frames."""
        backend = self.backend
        try:
            if isinstance(request, Reset):
                state = backend.reset(request.seed)
            elif isinstance(request, Step):
                state = backend.apply(np.asarray(request.delta, dtype=np.float64), request.tool)
            else:
                state = backend.read_state()
            if not isinstance(state, RobotState):
                raise TypeError(f"backend returned {type(state).__name__}, not a RobotState")
            images, ages = {}, {}
            if request.cameras:
                frames, frame_ages = backend.cameras(), backend.frame_ages()
                for name in request.cameras:
                    image = np.asarray(frames[name])
                    if image.shape != (*self.info.cameras[name], 3):
                        raise ValueError(
                            f"camera {name!r} gave shape {image.shape}, not the declared "
                            f"{(*self.info.cameras[name], 3)}"
                        )
                    images[name], ages[name] = image, frame_ages.get(name, 0.0)
            return state_reply_frames(StateReply(state.proprio, state.info, images, ages))
        except Exception as error:  # any backend fault: halt, then tell the client what happened
            if not isinstance(request, ReadState):
                self._safe_stop()
            return [encode(ErrorReply.of("backend_error", f"{type(error).__name__}: {error}"))]


if __name__ == "__main__":
    from kf_robot.cli import main

    main()
