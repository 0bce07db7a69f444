"""``RobotClient``: one session with a ``RobotServer`` over ZeroMQ, with a deadline on every reply."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from .keys import ClientKeys
from .protocol import (
    DEFAULT_PORT,
    HELLO_REPLY,
    MAX_REPLY_BYTES,
    OK_REPLY,
    STATE_REPLY,
    Close,
    ErrorReply,
    Hello,
    Message,
    ProtocolError,
    ReadState,
    Reset,
    RobotCommandError,
    RobotConnectionError,
    RobotTimeoutError,
    ServerInfo,
    StateHeader,
    StateReply,
    Step,
    Stop,
    encode,
    parse_reply,
    parse_state_reply,
)
from .server import tcp_endpoint

BUSY_RETRY_S = 0.01
_MONITORED = (
    zmq.EVENT_HANDSHAKE_SUCCEEDED
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_DISCONNECTED
    | zmq.EVENT_CLOSED
    | zmq.EVENT_CONNECT_RETRIED
)
_MISMATCH = (
    "the robot server at {} failed the handshake: one side has CURVE keys and the other none, or this client's "
    "server.key is not that server's"
)
_REFUSALS = {
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "the robot server at {} refused this client's key (copy the client's .key "
    "into the server's clients/ folder and restart the server)",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: _MISMATCH,
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: _MISMATCH,
    zmq.EVENT_CONNECT_RETRIED: "cannot connect to the robot server at {}: nothing listens there",
    zmq.EVENT_CLOSED: "cannot connect to the robot server at {}",
    zmq.EVENT_DISCONNECTED: "the robot server at {} closed the connection during the handshake",
}


class RobotClient:
    """A session with a robot server: ``hello`` on connection, then one command at a time, each with a deadline.

    The socket is a ZeroMQ ``REQ`` with ``ZMQ_REQ_CORRELATE`` and ``ZMQ_REQ_RELAXED``: when a reply does not arrive
    in time the client sends ``stop`` at once, and libzmq drops the late reply when it comes. The client waits up
    to ``stop_timeout`` for the stop to be confirmed (closing the connection if it is not, which makes the server
    stop too) and raises ``RobotTimeoutError``. A lost connection (closed, or silent past ``lease_s`` despite
    ZeroMQ's heartbeats) raises ``RobotConnectionError``, and so does a server that refuses this client (its key,
    or another client holds the robot); a refused command raises ``RobotCommandError``.

    Args:
        host: the server's address.
        port: the server's port.
        keys: this client's key folder made by ``python -m kf_robot.keys DIR`` (``DIR/<client name>``), needed
            when the server has keys.
        connect_timeout: seconds allowed to connect, complete the handshake and ``hello``.
        stop_timeout: seconds allowed for the confirmation of a watchdog ``stop``.
        max_reply_bytes: largest reply frame accepted (one image); a larger one closes the connection.
        lease_s: seconds the connection may carry nothing (heartbeats included) before it counts as lost.

    Attributes:
        server: the ``ServerInfo`` from ``hello`` (cameras, tool, limits, whether the backend resets the scene).

    Examples:
        >>> from kf_robot import RobotServer, ServerConfig, SimulatedRobotBackend
        >>> backend = SimulatedRobotBackend("tip_attachment", image_size=16, wrist_image_size=16)
        >>> server = RobotServer(backend, ServerConfig(port=0)).start()
        >>> client = RobotClient(port=server.port)
        >>> client.server.tool, client.reset(seed=0, cameras=("wrist_image",)).images["wrist_image"].shape
        ('pipette', (16, 16, 3))
        >>> client.stop()
        >>> client.close(); server.close(); backend.close()
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        keys: str | Path | None = None,
        connect_timeout: float = 5.0,
        stop_timeout: float = 1.0,
        max_reply_bytes: int = MAX_REPLY_BYTES,
        lease_s: float = 0.5,
    ):
        self.address, self.stop_timeout = f"{host}:{port}", stop_timeout
        credentials = None if keys is None else ClientKeys.load(keys)
        self._context = zmq.Context()
        self._sock = self._context.socket(zmq.REQ)
        self._lost: str | None = None
        options = {
            zmq.REQ_CORRELATE: 1,  # libzmq matches replies to requests and drops stale ones
            zmq.REQ_RELAXED: 1,  # so that stop can go out while a reply is overdue
            zmq.LINGER: 0,
            zmq.MAXMSGSIZE: max_reply_bytes,
            zmq.HEARTBEAT_IVL: max(1, int(lease_s * 200)),  # a ping every lease / 5 (ms) ...
            zmq.HEARTBEAT_TIMEOUT: max(1, int(lease_s * 800)),  # ... and a lost server within the lease
            zmq.IPV6: int(":" in host),
        }
        for option, value in options.items():
            self._sock.setsockopt(option, value)
        if credentials is not None:
            self._sock.curve_secretkey, self._sock.curve_publickey = credentials.secret, credentials.public
            self._sock.curve_serverkey = credentials.server  # the server must prove it holds the matching secret
        self._monitor = self._sock.get_monitor_socket(_MONITORED)
        self._poller = zmq.Poller()
        self._poller.register(self._sock, zmq.POLLIN)
        self._poller.register(self._monitor, zmq.POLLIN)
        try:
            self._sock.connect(tcp_endpoint(host, port))
            self._await_handshake(time.monotonic() + connect_timeout)
            self.server: ServerInfo = self._request(Hello(), connect_timeout, HELLO_REPLY)
        except BaseException:
            self._drop()  # refused (key, version, busy): nothing is held on the server
            raise

    @property
    def connected(self) -> bool:
        return self._sock is not None

    # --- commands ---------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, cameras: tuple[str, ...] = (), timeout: float = 30.0) -> StateReply:
        """Start pose (and a fresh scene where the backend can); the state and the named cameras' frames."""
        return self._request(Reset(seed=seed, cameras=tuple(cameras)), timeout, STATE_REPLY)

    def step(self, delta: np.ndarray, tool: float, cameras: tuple[str, ...] = (), timeout: float = 0.5) -> StateReply:
        """Sends one increment (metres, radians; see ``Step``) and the tool command; the state read back after."""
        request = Step(delta=tuple(float(value) for value in delta), tool=float(tool), cameras=tuple(cameras))
        return self._request(request, timeout, STATE_REPLY)

    def read_state(self, cameras: tuple[str, ...] = (), timeout: float = 0.5) -> StateReply:
        """The state and the named cameras' frames, without moving."""
        return self._request(ReadState(cameras=tuple(cameras)), timeout, STATE_REPLY)

    def stop(self, timeout: float | None = None) -> None:
        """Halts the robot; returns once the server confirmed."""
        self._request(Stop(), self.stop_timeout if timeout is None else timeout, OK_REPLY)

    def close(self) -> None:
        """Gives the robot up (the server stops it) and closes the connection; safe to call twice."""
        if self._sock is None:
            return
        try:
            self._request(Close(), self.stop_timeout, OK_REPLY)
        except (RobotConnectionError, RobotTimeoutError, RobotCommandError):
            pass  # closing our end is what matters: the server stops the robot when the connection drops
        self._drop()

    # --- plumbing -------------------------------------------------------------------------------------------------
    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.disable_monitor()
            self._monitor.close(linger=0)
            self._sock.close(linger=0)
            self._context.term()
            self._sock = None

    def _await_handshake(self, deadline: float) -> None:
        """Waits for ZeroMQ's handshake (CURVE's, with keys); a refusal or an unreachable server raises at once."""
        while (remaining := deadline - time.monotonic()) > 0:
            if not self._monitor.poll(max(1, int(remaining * 1000))):
                break
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                return
            if event in _REFUSALS:
                raise RobotConnectionError(_REFUSALS[event].format(self.address))
        raise RobotConnectionError(f"cannot connect to the robot server at {self.address}: no handshake in time")

    def _read_monitor(self) -> None:
        while self._monitor.poll(0):
            if recv_monitor_message(self._monitor)["event"] in (zmq.EVENT_DISCONNECTED, zmq.EVENT_CLOSED):
                self._lost = "closed the connection"  # or fell silent past the lease: libzmq closed it

    def _lost_error(self, during: str, reason: str | None = None) -> RobotConnectionError:
        reason = reason or self._lost or "is not connected"
        self._drop()
        return RobotConnectionError(f"the robot server at {self.address} {reason} during {during}")

    def _send(self, request: Message) -> None:
        if self._sock is None:
            raise RobotConnectionError(f"not connected to the robot server at {self.address}")
        self._read_monitor()
        if self._lost:
            raise self._lost_error(request.type)
        try:
            self._sock.send(encode(request), zmq.NOBLOCK)  # a connected REQ queues it at once
        except zmq.ZMQError as error:
            raise self._lost_error(request.type, f"failed ({error})") from None

    def _receive(self, deadline: float, during: str) -> list[bytes]:
        """The next reply's frames; ``TimeoutError`` at the deadline, ``RobotConnectionError`` if the link drops."""
        while (remaining := deadline - time.monotonic()) > 0:
            ready = dict(self._poller.poll(max(1, int(remaining * 1000))))
            if self._monitor in ready:
                self._read_monitor()
            if self._sock in ready:
                return self._sock.recv_multipart()
            if self._lost:
                raise self._lost_error(during)
        raise TimeoutError(during)

    def _request(self, request: Message, timeout: float, schema):
        deadline = time.monotonic() + timeout
        self._send(request)
        while True:
            try:
                frames = self._receive(deadline, request.type)
            except TimeoutError:
                raise self._timeout(request, timeout) from None
            try:
                reply = parse_reply(frames, schema)
                if isinstance(reply, StateHeader):
                    return parse_state_reply(reply, frames[1:])
            except ProtocolError as error:
                raise self._lost_error(request.type, f"sent a malformed reply ({error})") from None
            if not isinstance(reply, ErrorReply):
                return reply if isinstance(reply, ServerInfo) else None
            if isinstance(request, Hello) and reply.code == "busy":
                message = f"the robot server at {self.address} refused the connection: busy: {reply.message}"
                raise RobotConnectionError(message)
            if reply.code == "hello_first":  # the server lost this session (it restarted, or dropped the client)
                raise self._lost_error(request.type, "no longer holds this client's session")
            if reply.code == "busy" and time.monotonic() + BUSY_RETRY_S < deadline:
                # the server is finishing a command whose reply came too late for us: the refused one never ran
                time.sleep(BUSY_RETRY_S)
                self._send(request)
                continue
            raise RobotCommandError(reply.code, reply.message)

    def _timeout(self, request: Message, timeout: float) -> RobotTimeoutError:
        """Sends ``stop`` after a missed deadline; the error to raise says whether the stop was confirmed."""
        what = f"no reply to {request.type} within {timeout:.3f} s"
        if isinstance(request, Stop) or self._sock is None:
            self._drop()
            return RobotTimeoutError(f"{what}; connection closed, so the server stops the robot")
        try:
            self._send(Stop())
            frames = self._receive(time.monotonic() + self.stop_timeout, "stop")
            if isinstance(parse_reply(frames, OK_REPLY), ErrorReply):
                raise ProtocolError("stop refused")
        except (TimeoutError, RobotConnectionError, ProtocolError):
            self._drop()
            return RobotTimeoutError(
                f"{what}; stop sent but not confirmed: connection closed, so the server stops the robot"
            )
        return RobotTimeoutError(f"{what}; the robot was stopped")
