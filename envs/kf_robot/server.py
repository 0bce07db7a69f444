"""The robot side: ``RobotBackend`` (what a user implements for an arm), ``RobotServer`` (serves it over the
protocol of ``kf_robot.protocol``) and ``SimulatedRobotBackend`` (a ``kf_lab`` task, so the whole hardware path
runs without a robot).

Run a simulated robot from a shell; it prints the address it listens on::

    python -m kf_robot.server --task petri_dish_delidding --port 0

Threads: the server reads requests on one thread and runs ``reset``, ``step`` and ``state`` on a second, so that
``stop`` (and a client that disconnects) reaches ``RobotBackend.stop`` at once, even while ``apply`` is running.
Every backend method except ``stop`` is called from that one worker thread.
"""

from __future__ import annotations

import abc
import argparse
import hmac
import ipaddress
import os
import queue
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from kf_lab import TASK_NAMES, ActionScale, LabEnv, Workspace
from kf_lab.conventions import IMAGE_KEY, WRIST_IMAGE_KEY
from kf_lab.robot import rpy_to_quat

from .protocol import (
    DEFAULT_PORT, MAX_REQUEST_BYTES, MAX_TEXT_CHARS, MIN_SECRET_CHARS, PROPRIO_DIM, PROTOCOL_VERSION, Close, Hello,
    MotionLimits, ProtocolError, ReadState, Reset, ServerInfo, StateReply, Step, Stop, check_info, error_header,
    hello_reply_header, ok_header, parse_request, recv_message, request_id_of, send_message, state_reply_message,
)


@dataclass(frozen=True)
class RobotState:
    """What a backend reads back after a command: proprioception and, where it knows them, task facts.

    Args:
        proprio: 7 numbers as ``kf_lab.conventions`` defines them: TCP position (x, y, z) in metres in the task
            frame, roll-pitch-yaw in radians relative to the tool-down home orientation, tool state in ``[0, 1]``.
        info: task facts for the client's ``info`` (``stage``, ``is_success``...); a real robot gives none.

    Examples:
        >>> import numpy as np
        >>> RobotState(np.zeros(7), {"stage": np.int64(2)}).info
        {'stage': 2}
        >>> RobotState(np.full(7, np.nan))
        Traceback (most recent call last):
        ...
        ValueError: RobotState.proprio must be 7 finite numbers, got [nan, nan, nan, nan, nan, nan, nan]
    """

    proprio: np.ndarray
    info: Mapping = field(default_factory=dict)

    def __post_init__(self):
        proprio = np.asarray(self.proprio, dtype=np.float32)
        if proprio.shape != (PROPRIO_DIM,) or not np.all(np.isfinite(proprio)):
            raise ValueError(f"RobotState.proprio must be {PROPRIO_DIM} finite numbers, got {proprio.tolist()}")
        object.__setattr__(self, "proprio", proprio)
        try:
            object.__setattr__(self, "info", check_info(dict(self.info)))
        except ProtocolError as error:
            raise ValueError(f"RobotState.info: {error}") from None


class RobotBackend(abc.ABC):
    """The arm behind a ``RobotServer``: fill these methods in with your robot SDK's calls.

    The server validates every command before calling a method: ``apply`` only ever sees finite increments within
    the server's ``MotionLimits``. ``stop`` is called from another thread than the other methods, possibly while
    ``apply`` runs, and must be safe there (typically: set the SDK's halt flag or call its stop). The
    template in ``docs/robot_protocol.md`` shows a skeleton.

    Attributes:
        can_reset: whether ``reset`` also resets the scene (a simulator); if not, the client asks a human.
        tool: the tool, as ``kf_lab`` tasks name it (``"gripper"``, ``"pipette"``, ``"pipette_with_tip"``); the
            client checks it against its task, since the tool command means different things per tool.

    Examples:
        >>> import numpy as np
        >>> class StillArm(RobotBackend):  # a robot that never moves, with one 2 x 2 camera
        ...     tool = "gripper"
        ...     def camera_sizes(self): return {"image": (2, 2)}
        ...     def reset(self, seed=None): return self.read_state()
        ...     def apply(self, delta, tool): return self.read_state()
        ...     def read_state(self): return RobotState(np.zeros(7))
        ...     def stop(self): pass
        ...     def cameras(self): return {"image": np.zeros((2, 2, 3), np.uint8)}
        >>> StillArm().apply(np.zeros(6), 0.0).proprio.dtype
        dtype('float32')
    """

    can_reset: bool = False
    tool: str | None = None

    @abc.abstractmethod
    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Camera name (``"image"``, ``"wrist_image"``) to the (height, width) that ``cameras`` returns."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> RobotState:
        """Moves to the start pose (and, if ``can_reset``, resets the scene with ``seed``); returns the state."""

    @abc.abstractmethod
    def apply(self, delta: np.ndarray, tool: float) -> RobotState:
        """Adds ``delta`` (x, y, z in metres, roll, pitch, yaw in radians, world axes) to the commanded TCP pose,
        sets the tool command (normalised, ``[-1, 1]``), waits for the control period and returns the state."""

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """The current state, without moving."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halts all motion now and holds the current pose; the tool keeps its command."""

    @abc.abstractmethod
    def cameras(self) -> dict[str, np.ndarray]:
        """The newest frame of every camera: RGB ``uint8`` of shape ``(height, width, 3)`` per ``camera_sizes``."""

    def frame_ages(self) -> dict[str, float]:
        """Seconds since each frame of the last ``cameras()`` call was captured; empty means just captured."""
        return {}

    def close(self) -> None:
        """Releases the robot and cameras (the server never calls it: whoever made the backend does)."""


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
        if self.secret is not None and not (isinstance(self.secret, str)
                                            and MIN_SECRET_CHARS <= len(self.secret) <= MAX_TEXT_CHARS):
            raise ValueError(f"ServerConfig.secret must be a string of {MIN_SECRET_CHARS} to {MAX_TEXT_CHARS} "
                             f"characters")
        if self.secret is None and not is_loopback(self.host):
            raise ValueError(f"binding {self.host or 'every interface'} (not loopback) lets other machines move the "
                             f"robot: pass a secret of at least {MIN_SECRET_CHARS} characters")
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
        self.info = ServerInfo(PROTOCOL_VERSION, bool(backend.can_reset), backend.tool,
                               {name: tuple(int(side) for side in size) for name, size in sizes.items()},
                               self.config.limits)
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
                        raise ValueError(f"camera {name!r} gave shape {image.shape}, not the declared "
                                         f"{(*self.info.cameras[name], 3)}")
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
            readable, _, _ = select.select([self.connection, server._listener, server._wake_reader], [], [],
                                           self._wait_time())
            if server._wake_reader in readable:
                return
            if server._listener in readable:
                self._refuse_second_client()
            if self.connection in readable:
                try:
                    header, payload = recv_message(self.connection, MAX_REQUEST_BYTES,
                                                   time.monotonic() + config.read_timeout_s)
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
                if (self.moving and not server._worker.busy
                        and now - server._worker.finished_at >= config.idle_stop_s):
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
            self.send((error_header(request_id, "unknown_camera", f"no camera {unknown}; this robot has "
                                    f"{sorted(server.info.cameras)}"), []))
        elif server._worker.try_submit(lambda: server._execute(request_id, request), self.send):
            if isinstance(request, (Step, Reset)):
                self.moving = isinstance(request, Step)  # a reset ends at rest; a state read changes nothing
        else:
            self.send((error_header(request_id, "busy", f"{request.command} refused: a command is still "
                                    f"running (send one at a time; stop is always accepted)"), []))
        return True

    def _hello(self, request_id: int, request) -> bool:
        secret = self.server.config.secret
        if not isinstance(request, Hello):
            self.send((error_header(request_id, "hello_first", "send hello before any other command"), []))
            return False
        if request.protocol != PROTOCOL_VERSION:
            self.send((error_header(request_id, "version", f"this server speaks protocol {PROTOCOL_VERSION}, "
                                    f"the client {request.protocol}"), []))
            return False
        if secret is not None and not hmac.compare_digest((request.secret or "").encode(), secret.encode()):
            self.send((error_header(request_id, "unauthorised", "wrong or missing secret"), []))
            return False
        self.authenticated = True
        self.send((hello_reply_header(request_id, self.server.info), []))
        return True


class SimulatedRobotBackend(RobotBackend):
    """A ``kf_lab`` task behind the robot protocol: the hardware path, end to end, with no robot.

    The lab env's action scale is set to the server's motion limits, so every increment the server accepts maps
    into ``[-1, 1]`` without clipping and the simulated arm moves by exactly the commanded ``delta``. MuJoCo's
    renderer is bound to the thread that made it, so the env lives on one thread of its own.

    Args:
        task: a ``kf_lab`` task name.
        image_size: front camera size, an int or (height, width).
        wrist_image_size: wrist camera size.
        limits: the server's motion limits (must match the ``ServerConfig``'s).
        plunger: fraction of the plunger stroke per step at a tool command of 1 (pipette tasks).
        workspace: bounds of the simulated arm's commanded pose.
        difficulty: the task's ``Difficulty``.
        seed: seed of the first episode.

    Examples:
        >>> import numpy as np
        >>> backend = SimulatedRobotBackend("petri_dish_delidding", image_size=16, wrist_image_size=16, seed=0)
        >>> before = backend.read_state().proprio
        >>> after = backend.apply(np.array([0.01, 0, 0, 0, 0, 0]), tool=-1.0).proprio
        >>> round(float(after[0] - before[0]), 3), backend.tool, backend.cameras()["image"].shape
        (0.01, 'gripper', (16, 16, 3))
        >>> backend.close()
    """

    can_reset = True

    def __init__(self, task: str = "petri_dish_delidding", image_size=256, wrist_image_size=128,
                 limits: MotionLimits | None = None, plunger: float = ActionScale().plunger,
                 workspace: Workspace | None = None, difficulty=None, seed: int | None = None):
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r}; expected one of {TASK_NAMES}")
        self.limits = limits or MotionLimits()
        scale = ActionScale(translation=self.limits.max_translation, rotation=self.limits.max_rotation,
                            plunger=plunger)
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kf_robot-sim")
        self.env = self._call(lambda: LabEnv(task, obs_mode="pixels", image_size=image_size,
                                             wrist_image_size=wrist_image_size, difficulty=difficulty,
                                             action_scale=scale, workspace=workspace, terminate_on_success=False))
        self.tool = self.env.task.tool
        self._observation: dict = {}
        self._info: dict = {}
        self.reset(seed)  # so that read_state and cameras have a scene before the client's first reset

    def _call(self, function):
        return self._thread.submit(function).result()

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        return {IMAGE_KEY: self.env.image_size, WRIST_IMAGE_KEY: self.env.wrist_image_size}

    def reset(self, seed: int | None = None) -> RobotState:
        self._observation, self._info = self._call(lambda: self.env.reset(seed=seed))
        return self.read_state()

    def apply(self, delta: np.ndarray, tool: float) -> RobotState:
        action = np.empty(7)
        action[:3] = np.asarray(delta[:3]) / self.limits.max_translation
        action[3:6] = np.asarray(delta[3:6]) / self.limits.max_rotation
        action[6] = tool
        if np.any(np.abs(action[:6]) > 1 + 1e-9):  # the lab env would clip it silently: a configuration mismatch
            raise ValueError(f"delta {np.asarray(delta).tolist()} exceeds this backend's {self.limits}: give the "
                             f"SimulatedRobotBackend the server's MotionLimits")
        self._observation, _, _, _, self._info = self._call(lambda: self.env.step(action))
        return self.read_state()

    def read_state(self) -> RobotState:
        return RobotState(self._observation["proprio"], self._info)

    def stop(self) -> None:
        self._call(self._hold_pose)

    def _hold_pose(self) -> None:
        """The simulated arm moves only inside ``step``; stopping makes its commanded pose the measured one, as a
        real arm's stop does, so that no motion left over from the last command runs on the next step."""
        robot, proprio = self.env.robot, self.env.robot.proprioception().astype(np.float64)
        robot.target_pos = np.clip(proprio[:3], robot.low, robot.high)
        robot.target_rpy = proprio[3:6]
        self.env.data.mocap_pos[0] = robot.target_pos
        self.env.data.mocap_quat[0] = rpy_to_quat(robot.target_rpy)

    def cameras(self) -> dict[str, np.ndarray]:
        return {IMAGE_KEY: self._observation[IMAGE_KEY], WRIST_IMAGE_KEY: self._observation[WRIST_IMAGE_KEY]}

    def close(self) -> None:
        self._call(self.env.close)
        self._thread.shutdown()


def main(argv: list[str] | None = None) -> None:
    """Serves a simulated lab task: ``python -m kf_robot.server --task petri_dish_delidding --port 0``."""
    parser = argparse.ArgumentParser(prog="python -m kf_robot.server", description=main.__doc__)
    parser.add_argument("--task", default="petri_dish_delidding", choices=TASK_NAMES)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind; not loopback needs a secret")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="0 picks a free port (printed)")
    parser.add_argument("--image-size", type=int, default=256, help="front camera side in pixels")
    parser.add_argument("--wrist-image-size", type=int, default=128, help="wrist camera side in pixels")
    parser.add_argument("--seed", type=int, default=None, help="seed of the first episode")
    parser.add_argument("--secret-env", default="KF_ROBOT_SECRET",
                        help="environment variable holding the shared secret (never on the command line, where "
                             "other users can read it)")
    args = parser.parse_args(argv)
    try:
        config = ServerConfig(host=args.host, port=args.port, secret=os.environ.get(args.secret_env) or None)
    except ValueError as error:
        parser.error(f"{error} (in the environment variable {args.secret_env})")
    backend = SimulatedRobotBackend(args.task, args.image_size, args.wrist_image_size, config.limits, seed=args.seed)
    server = RobotServer(backend, config)
    print(f"kf_robot server ({args.task}, simulated) listening on {server.host}:{server.port}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        backend.close()


if __name__ == "__main__":
    main()
