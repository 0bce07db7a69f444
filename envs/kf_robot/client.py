"""``RobotClient``: one connection to a ``RobotServer``, with a deadline on every reply."""

from __future__ import annotations

import socket
import time

import numpy as np

from .protocol import (
    DEFAULT_PORT,
    MAX_REPLY_BYTES,
    Close,
    Hello,
    PartialMessageTimeout,
    ProtocolError,
    ReadState,
    Request,
    Reset,
    RobotCommandError,
    RobotConnectionError,
    RobotTimeoutError,
    ServerInfo,
    StateReply,
    Step,
    Stop,
    parse_hello_reply,
    parse_reply_kind,
    parse_state_reply,
    recv_message,
    request_header,
    send_message,
)

BUSY_RETRY_S = 0.01


class RobotClient:
    """A session with a robot server: ``hello`` on connection, then one command at a time, each with a deadline.

    When a reply does not arrive in time the client sends ``stop`` at once, waits up to ``stop_timeout`` for it to
    be confirmed (closing the connection if it is not, which makes the server stop too) and raises
    ``RobotTimeoutError``. A reply that comes after its deadline is recognised by its id and dropped. A lost or
    broken connection raises ``RobotConnectionError``; a refused command ``RobotCommandError``.

    Args:
        host: the server's address.
        port: the server's port.
        secret: the shared secret, if the server has one.
        connect_timeout: seconds allowed to connect and complete ``hello``.
        stop_timeout: seconds allowed for the confirmation of a watchdog ``stop``.
        max_reply_bytes: largest reply accepted (images included).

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
        secret: str | None = None,
        connect_timeout: float = 5.0,
        stop_timeout: float = 1.0,
        max_reply_bytes: int = MAX_REPLY_BYTES,
    ):
        self.address, self.stop_timeout, self.max_reply_bytes = (host, port), stop_timeout, max_reply_bytes
        try:
            self._sock: socket.socket | None = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as error:
            raise RobotConnectionError(f"cannot connect to the robot server at {host}:{port}: {error}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._next_id = 0
        try:
            self.server: ServerInfo = self._request(
                Hello(secret), connect_timeout, lambda header, payload: parse_hello_reply(header)
            )
        except RobotCommandError:
            self._drop()  # refused (secret, version): the server closes its end too
            raise

    @property
    def connected(self) -> bool:
        return self._sock is not None

    # --- commands ---------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, cameras: tuple[str, ...] = (), timeout: float = 30.0) -> StateReply:
        """Start pose (and a fresh scene where the backend can); the state and the named cameras' frames."""
        return self._request(Reset(seed, tuple(cameras)), timeout, parse_state_reply)

    def step(self, delta: np.ndarray, tool: float, cameras: tuple[str, ...] = (), timeout: float = 0.5) -> StateReply:
        """Sends one increment (metres, radians; see ``Step``) and the tool command; the state read back after."""
        request = Step(tuple(float(value) for value in delta), float(tool), tuple(cameras))
        return self._request(request, timeout, parse_state_reply)

    def read_state(self, cameras: tuple[str, ...] = (), timeout: float = 0.5) -> StateReply:
        """The state and the named cameras' frames, without moving."""
        return self._request(ReadState(tuple(cameras)), timeout, parse_state_reply)

    def stop(self, timeout: float | None = None) -> None:
        """Halts the robot; returns once the server confirmed."""
        self._request(Stop(), self.stop_timeout if timeout is None else timeout, lambda header, payload: None)

    def close(self) -> None:
        """Ends the session (the server stops the robot) and closes the connection; safe to call twice."""
        if self._sock is None:
            return
        try:
            self._request(Close(), self.stop_timeout, lambda header, payload: None)
        except (RobotConnectionError, RobotTimeoutError, RobotCommandError):
            pass  # closing our end is what matters: the server stops the robot when the connection drops
        self._drop()

    # --- plumbing -------------------------------------------------------------------------------------------------
    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _lost(self, during: str, error: BaseException) -> RobotConnectionError:
        self._drop()
        closed = isinstance(error, (EOFError, ConnectionResetError, BrokenPipeError))
        reason = "closed the connection" if closed else f"failed ({error})"
        return RobotConnectionError(f"the robot server at {self.address[0]}:{self.address[1]} {reason} during {during}")

    def _send(self, request: Request, request_id: int) -> None:
        if self._sock is None:
            raise RobotConnectionError(f"not connected to the robot server at {self.address[0]}:{self.address[1]}")
        try:
            # a request is a few hundred bytes, sent at once unless the server stopped reading; the timeout the last
            # receive left on the socket may be nearly spent, so set one of our own
            self._sock.settimeout(self.stop_timeout)
            send_message(self._sock, request_header(request, request_id))
        except OSError as error:
            raise self._lost(request.command, error) from None

    def _await(self, request_id: int, deadline: float, during: str) -> tuple[dict, bytearray]:
        """The reply to ``request_id``, dropping stale replies; raises ``TimeoutError`` at the deadline."""
        while True:
            try:
                header, payload = recv_message(self._sock, self.max_reply_bytes, deadline)
                kind, reply_id = parse_reply_kind(header)
            except TimeoutError:
                raise
            except (EOFError, OSError, ProtocolError) as error:
                raise self._lost(during, error) from None
            if kind == "error" and reply_id is None:  # a refusal of the connection itself (busy, bad framing)
                self._drop()
                raise RobotConnectionError(
                    f"the robot server refused the connection: {header['code']}: {header['message']}"
                )
            if reply_id == request_id:
                return header, payload

    def _request(self, request: Request, timeout: float, parse):
        request_id, self._next_id = self._next_id, self._next_id + 1
        deadline = time.monotonic() + timeout
        self._send(request, request_id)
        while True:
            try:
                header, payload = self._await(request_id, deadline, request.command)
            except TimeoutError as error:
                raise self._timeout(request, timeout, isinstance(error, PartialMessageTimeout)) from None
            if header["type"] == "ok":
                try:
                    return parse(header, payload)
                except ProtocolError as error:
                    raise self._lost(request.command, error) from None
            if header["code"] == "busy" and time.monotonic() + BUSY_RETRY_S < deadline:
                # the server is finishing a command whose reply came too late for us: the refused one never ran
                time.sleep(BUSY_RETRY_S)
                self._send(request, request_id)
                continue
            if header["code"] in ("unauthorised", "version", "hello_first", "bad_framing"):
                self._drop()  # the server closes the connection after these
            raise RobotCommandError(header["code"], header["message"])

    def _timeout(self, request: Request, timeout: float, stream_broken: bool) -> RobotTimeoutError:
        """Sends ``stop`` after a missed deadline; the error to raise says whether the stop was confirmed."""
        what = f"no reply to {request.command} within {timeout:.3f} s"
        if isinstance(request, Stop) or stream_broken or self._sock is None:
            self._drop()
            return RobotTimeoutError(f"{what}; connection closed, so the server stops the robot")
        stop_id, self._next_id = self._next_id, self._next_id + 1
        try:
            self._send(Stop(), stop_id)
            self._await(stop_id, time.monotonic() + self.stop_timeout, "stop")
        except (TimeoutError, RobotConnectionError):
            self._drop()
            return RobotTimeoutError(
                f"{what}; stop sent but not confirmed: connection closed, so the server stops the robot"
            )
        return RobotTimeoutError(f"{what}; the robot was stopped")
