"""The robot side of the transport: ``RobotServer`` serves a ``RobotBackend`` (``kf_robot.backend``) over the
protocol of ``kf_robot.protocol``; ``ServerConfig`` says where it listens and how strict it is.

Run a simulated robot (``kf_robot.simulated``) from a shell; it prints the address it listens on (``kf_robot.cli``)::

    python -m kf_robot.server --task petri_dish_delidding --port 0

Threads: the server reads requests on one thread and runs ``reset``, ``step`` and ``state`` on a second, so that
``stop`` (and a client that disconnects) reaches ``RobotBackend.stop`` at once, even while ``apply`` is running.
Every backend method except ``stop`` is called from that one worker thread.
"""

from __future__ import annotations

import hmac
import ipaddress
import queue
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .backend import RobotBackend, RobotState
from .protocol import (
    DEFAULT_PORT,
    MAX_REQUEST_BYTES,
    MAX_TEXT_CHARS,
    MIN_SECRET_CHARS,
    PROTOCOL_VERSION,
    Close,
    Hello,
    MotionLimits,
    ProtocolError,
    ReadState,
    Reset,
    ServerInfo,
    StateReply,
    Step,
    Stop,
    error_header,
    hello_reply_header,
    ok_header,
    parse_request,
    recv_message,
    request_id_of,
    send_message,
    state_reply_message,
)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (or ``localhost``), reachable only from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ServerConfig:
    """Where a ``RobotServer`` listens and how strict it is.

    Args:
        host: address to bind. Loopback by default; any other address (a LAN interface, ``"0.0.0.0"``) requires a
            ``secret``, since anyone who can connect can move the arm.
        port: TCP port; 0 picks a free one (read it from ``RobotServer.port``).
        secret: shared secret every client must present in ``hello`` (at least ``MIN_SECRET_CHARS`` characters;
            ``python -c "import secrets; print(secrets.token_hex(16))"`` makes one). The protocol is not
            encrypted: on an untrusted network, tunnel it (``ssh -L``).
        limits: the largest per-step increment accepted; larger ones are refused with an error, never clipped.
        idle_stop_s: after a ``step``, stop the robot if no command comes within this many seconds (a client that
            hung or lost its network without closing the connection).
        hello_timeout_s: a new connection that has not said ``hello`` within this time is closed.
        read_timeout_s: a message whose first bytes arrived must be complete within this time.

    Examples:
        >>> ServerConfig(port=0).host
        '127.0.0.1'
        >>> ServerConfig(host="0.0.0.0")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: binding 0.0.0.0 (not loopback) lets other machines move the robot: pass a secret of at least ...
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    secret: str | None = None
    limits: MotionLimits = field(default_factory=MotionLimits)
    idle_stop_s: float = 1.0
    hello_timeout_s: float = 5.0
    read_timeout_s: float = 5.0

    def __post_init__(self):
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"ServerConfig.port must be in [0, 65535], got {self.port!r}")
        if self.secret is not None and not (
            isinstance(self.secret, str) and MIN_SECRET_CHARS <= len(self.secret) <= MAX_TEXT_CHARS
        ):
            raise ValueError(
                f"ServerConfig.secret must be a string of {MIN_SECRET_CHARS} to {MAX_TEXT_CHARS} characters"
            )
        if self.secret is None and not is_loopback(self.host):
            raise ValueError(
                f"binding {self.host or 'every interface'} (not loopback) lets other machines move the "
                f"robot: pass a secret of at least {MIN_SECRET_CHARS} characters"
            )
        if not isinstance(self.limits, MotionLimits):
            raise ValueError(f"ServerConfig.limits must be a MotionLimits, got {type(self.limits).__name__}")
        for name in ("idle_stop_s", "hello_timeout_s", "read_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value < float("inf")):
                raise ValueError(f"ServerConfig.{name} must be a positive number of seconds, got {value!r}")


class _Worker:
    """One thread that runs the backend's commands, one at a time; ``try_submit`` refuses while one runs."""

    def __init__(self):
        self._jobs: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self.finished_at = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="kf_robot-worker", daemon=True)
        self._thread.start()

    def try_submit(self, job: Callable[[], tuple], send: Callable[[tuple], None]) -> bool:
        with self._lock:
            if not self._idle.is_set():
                return False
            self._idle.clear()
        self._jobs.put((job, send))
        return True

    @property
    def busy(self) -> bool:
        return not self._idle.is_set()

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self._idle.wait(timeout)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            job, send = item
            try:
                reply = job()
            finally:
                # idle before the reply goes out: the client may send its next command the instant it arrives
                self.finished_at = time.monotonic()
                self._idle.set()
            send(reply)

    def close(self, timeout: float) -> None:
        self._jobs.put(None)
        self._thread.join(timeout)


class RobotServer:
    """Serves one ``RobotBackend`` to one client at a time over the ``kf_robot.protocol``.

    The socket is bound when the server is made (so ``port`` is known at once); ``start`` serves in a background
    thread, ``serve_forever`` in the calling one. A second client while one is connected gets a ``busy`` error.
    The robot is stopped when the client sends ``stop`` or ``close``, disconnects, falls silent after a ``step``
    (``idle_stop_s``), when a backend call raises, and when the server closes.

    Args:
        backend: the robot.
        config: address, secret and limits.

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
        sizes = backend.camera_sizes()
        self.info = ServerInfo(
            PROTOCOL_VERSION,
            bool(backend.can_reset),
            backend.tool,
            {name: tuple(int(side) for side in size) for name, size in sizes.items()},
            self.config.limits,
        )
        family = socket.AF_INET6 if ":" in self.config.host else socket.AF_INET
        self._listener = socket.create_server((self.config.host, self.config.port), family=family, backlog=4)
        self.host, self.port = self._listener.getsockname()[:2]
        self._wake_reader, self._wake_writer = socket.socketpair()  # close() wakes the serving thread's select
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._worker: _Worker | None = None

    # --- life cycle -----------------------------------------------------------------------------------------------
    def start(self) -> RobotServer:
        """Serves in a daemon thread; returns the server."""
        self._thread = threading.Thread(target=self.serve_forever, name="kf_robot-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Accepts and serves clients, one at a time, until ``close``."""
        self._worker = _Worker()
        try:
            while not self._closing.is_set():
                readable, _, _ = select.select([self._listener, self._wake_reader], [], [])
                if self._wake_reader in readable:
                    break
                connection, _ = self._listener.accept()
                self._serve_connection(connection)
        finally:
            self._worker.close(timeout=1.0)

    def close(self) -> None:
        """Stops the robot, ends the session of any connected client and stops listening."""
        if self._closing.is_set():
            return
        self._closing.set()
        self._wake_writer.send(b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._safe_stop()
        for sock in (self._listener, self._wake_reader, self._wake_writer):
            sock.close()

    def __enter__(self) -> RobotServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- one client -------------------------------------------------------------------------------------------------
    def _serve_connection(self, connection: socket.socket) -> None:
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small messages at 10 Hz: no batching
        session = _Session(connection, self)
        try:
            session.run()
        finally:
            if session.authenticated:
                self._safe_stop()
            # the next client must not interleave with a command still running for this one
            self._worker.wait_idle(timeout=10.0)
            connection.close()

    def _safe_stop(self) -> None:
        try:
            self.backend.stop()
        except Exception as error:  # the stop that failed is reported; nothing else can be done from here
            print(f"kf_robot server: backend.stop() raised {type(error).__name__}: {error}", file=sys.stderr)

    def _execute(self, request_id: int, request: Reset | Step | ReadState) -> tuple:
        """Runs one command on the worker thread; returns the reply's header and payloads."""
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
            return state_reply_message(request_id, StateReply(state.proprio, state.info, images, ages))
        except Exception as error:  # any backend fault: halt, then tell the client what happened
            if not isinstance(request, ReadState):
                self._safe_stop()
            return error_header(request_id, "backend_error", f"{type(error).__name__}: {error}"), []


class _Session:
    """The state of one client's connection: authenticated or not, whether the robot may be moving."""

    def __init__(self, connection: socket.socket, server: RobotServer):
        self.connection, self.server = connection, server
        self.authenticated = False
        self.moving = False
        self.opened_at = time.monotonic()
        self._send_lock = threading.Lock()  # the reader and the worker both send on this socket

    def send(self, message: tuple) -> None:
        header, payloads = message
        try:
            with self._send_lock:
                send_message(self.connection, header, payloads)
        except OSError:
            # the client is gone or stopped reading, and part of a reply may be on the stream: end the session (the
            # reader then sees the connection close and stops the robot)
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def run(self) -> None:
        server, config = self.server, self.server.config
        while True:
            readable, _, _ = select.select(
                [self.connection, server._listener, server._wake_reader], [], [], self._wait_time()
            )
            if server._wake_reader in readable:
                return
            if server._listener in readable:
                self._refuse_second_client()
            if self.connection in readable:
                try:
                    header, payload = recv_message(
                        self.connection, MAX_REQUEST_BYTES, time.monotonic() + config.read_timeout_s
                    )
                except (EOFError, TimeoutError, OSError):
                    return
                except ProtocolError as error:
                    self.send((error_header(None, error.code, str(error)), []))
                    if error.code == "bad_framing" or not self.authenticated:
                        return
                    continue
                if not self._handle(header, len(payload)):
                    return
            elif not readable:
                now = time.monotonic()
                if not self.authenticated and now - self.opened_at >= config.hello_timeout_s:
                    return
                if self.moving and not server._worker.busy and now - server._worker.finished_at >= config.idle_stop_s:
                    server._safe_stop()  # the client fell silent after a step
                    self.moving = False

    def _wait_time(self) -> float | None:
        config, now = self.server.config, time.monotonic()
        if not self.authenticated:
            return max(self.opened_at + config.hello_timeout_s - now, 0.0)
        if self.moving:
            worker = self.server._worker
            return config.idle_stop_s if worker.busy else max(worker.finished_at + config.idle_stop_s - now, 0.0)
        return None

    def _refuse_second_client(self) -> None:
        other, _ = self.server._listener.accept()
        try:
            send_message(other, error_header(None, "busy", "another client is connected to this robot"))
        except OSError:
            pass
        other.close()

    def _handle(self, header: dict, payload_size: int) -> bool:
        """Acts on one request; returns whether the connection stays open."""
        server = self.server
        try:
            request_id, request = parse_request(header, payload_size, server.config.limits)
        except ProtocolError as error:
            self.send((error_header(request_id_of(header), error.code, str(error)), []))
            return self.authenticated
        if not self.authenticated:
            return self._hello(request_id, request)
        if isinstance(request, Hello):
            self.send((error_header(request_id, "bad_message", "hello was already accepted"), []))
        elif isinstance(request, Stop):
            server._safe_stop()
            self.moving = False
            self.send((ok_header(request_id), []))
        elif isinstance(request, Close):
            server._safe_stop()
            self.send((ok_header(request_id), []))
            return False
        elif unknown := [name for name in request.cameras if name not in server.info.cameras]:
            self.send(
                (
                    error_header(
                        request_id,
                        "unknown_camera",
                        f"no camera {unknown}; this robot has {sorted(server.info.cameras)}",
                    ),
                    [],
                )
            )
        elif server._worker.try_submit(lambda: server._execute(request_id, request), self.send):
            if isinstance(request, (Step, Reset)):
                self.moving = isinstance(request, Step)  # a reset ends at rest; a state read changes nothing
        else:
            self.send(
                (
                    error_header(
                        request_id,
                        "busy",
                        f"{request.command} refused: a command is still "
                        f"running (send one at a time; stop is always accepted)",
                    ),
                    [],
                )
            )
        return True

    def _hello(self, request_id: int, request) -> bool:
        secret = self.server.config.secret
        if not isinstance(request, Hello):
            self.send((error_header(request_id, "hello_first", "send hello before any other command"), []))
            return False
        if request.protocol != PROTOCOL_VERSION:
            self.send(
                (
                    error_header(
                        request_id,
                        "version",
                        f"this server speaks protocol {PROTOCOL_VERSION}, the client {request.protocol}",
                    ),
                    [],
                )
            )
            return False
        if secret is not None and not hmac.compare_digest((request.secret or "").encode(), secret.encode()):
            self.send((error_header(request_id, "unauthorised", "wrong or missing secret"), []))
            return False
        self.authenticated = True
        self.send((hello_reply_header(request_id, self.server.info), []))
        return True


if __name__ == "__main__":
    from kf_robot.cli import main

    main()
