"""CURVE keys of the kf_robot link: who may drive the robot, and how the client knows it talks to the right server.

``python -m kf_robot.keys DIR`` (``create_keys``) makes, with pyzmq's ``zmq.auth.create_certificates``::

    DIR/server/server.key_secret      the server's key pair              -> the robot's machine
    DIR/server/clients/client.key     the public key of each client it lets in
    DIR/client/client.key_secret      the client's key pair              -> the training machine
    DIR/client/server.key             the server's public key

The server then runs with ``keys=DIR/server`` and the client with ``keys=DIR/client``: the link is encrypted, the
client checks that it reached the holder of ``server.key_secret``, and the server refuses every client whose public
key is not in ``clients/`` (during the handshake, before any message). ``--clients laptop lab_pc`` makes one key
pair per client; run it again on the same ``DIR`` to add clients (the server reads ``clients/`` when it starts).
Secret key files are written readable by their owner only.
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import zmq.auth

SERVER = "server"
CLIENTS = "clients"
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def _private(path: str | Path) -> None:
    os.chmod(path, 0o700 if Path(path).is_dir() else 0o600)


def create_keys(directory: str | Path, clients: tuple[str, ...] = ("client",)) -> dict[str, Path]:
    """Makes the server's key folder (once) and one folder per client, as the module docstring lays them out.

    Args:
        directory: where to write; the server's keys already there are kept, so clients can be added later.
        clients: names of the clients to make keys for; none may exist yet.

    Returns:
        ``"server"`` and each client name to its folder.

    Raises:
        ValueError: a client name that is not a plain file name, is ``"server"`` or ``"clients"``, or exists.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as directory:
        ...     folders = create_keys(directory, clients=("laptop",))
        ...     sorted(path.name for path in folders["laptop"].iterdir())
        ['laptop.key', 'laptop.key_secret', 'server.key']
    """
    root = Path(directory)
    for name in clients:
        if not NAME.fullmatch(name) or name in (SERVER, CLIENTS):
            raise ValueError(f"client name {name!r} must be a plain file name other than {SERVER!r} and {CLIENTS!r}")
        if (root / name).exists():
            raise ValueError(f"{root / name} exists already: pick another client name")
    server = root / SERVER
    if not (server / f"{SERVER}.key_secret").exists():
        (server / CLIENTS).mkdir(parents=True, exist_ok=True)
        _private(server)
        _private(zmq.auth.create_certificates(server, SERVER)[1])
    folders = {SERVER: server}
    for name in clients:
        folder = root / name
        folder.mkdir(parents=True)
        _private(folder)
        public, secret = zmq.auth.create_certificates(folder, name)
        _private(secret)
        shutil.copy(public, server / CLIENTS / Path(public).name)
        shutil.copy(server / f"{SERVER}.key", folder / f"{SERVER}.key")
        folders[name] = folder
    return folders


def _secret_pair(path: Path) -> tuple[bytes, bytes]:
    if not path.is_file():
        raise FileNotFoundError(f"no {path.name} in {path.parent}: make keys with python -m kf_robot.keys DIR")
    public, secret = zmq.auth.load_certificate(path)
    if secret is None:
        raise ValueError(f"{path} holds no secret key")
    return public, secret


@dataclass(frozen=True)
class ServerKeys:
    """A server's CURVE key pair and the folder of the client public keys it accepts.

    Args:
        public: the server's public key (Z85).
        secret: the server's secret key (Z85).
        clients: folder of ``*.key`` files, one per authorised client.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as directory:
        ...     keys = ServerKeys.load(create_keys(directory)["server"])
        ...     len(keys.public), sorted(path.name for path in keys.clients.iterdir())
        (40, ['client.key'])
    """

    public: bytes
    secret: bytes
    clients: Path

    @classmethod
    def load(cls, directory: str | Path) -> ServerKeys:
        """Reads ``server.key_secret`` and checks that ``clients/`` holds at least one public key."""
        directory = Path(directory)
        public, secret = _secret_pair(directory / f"{SERVER}.key_secret")
        clients = directory / CLIENTS
        if not clients.is_dir() or not any(clients.glob("*.key")):
            raise FileNotFoundError(f"{clients} holds no client public keys (*.key): no client could connect")
        return cls(public, secret, clients)


@dataclass(frozen=True)
class ClientKeys:
    """A client's CURVE key pair and the public key of the server it may talk to.

    Args:
        public: the client's public key (Z85).
        secret: the client's secret key (Z85).
        server: the server's public key (Z85).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as directory:
        ...     keys = ClientKeys.load(create_keys(directory)["client"])
        >>> len(keys.public), len(keys.server)
        (40, 40)
    """

    public: bytes
    secret: bytes
    server: bytes

    @classmethod
    def load(cls, directory: str | Path) -> ClientKeys:
        """Reads the folder's one ``*.key_secret`` and its ``server.key``."""
        directory = Path(directory)
        secrets = sorted(directory.glob("*.key_secret"))
        if len(secrets) != 1:
            raise FileNotFoundError(
                f"{directory} must hold exactly one client key pair (*.key_secret), found {len(secrets)}: make "
                f"keys with python -m kf_robot.keys DIR and pass DIR/<client name>"
            )
        server_file = directory / f"{SERVER}.key"
        if not server_file.is_file():
            raise FileNotFoundError(f"no {SERVER}.key (the server's public key) in {directory}")
        return cls(*_secret_pair(secrets[0]), zmq.auth.load_certificate(server_file)[0])


if __name__ == "__main__":
    from kf_robot.cli import keys_main

    keys_main()
