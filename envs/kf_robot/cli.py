"""The command lines of kf_robot: a simulated robot server (``python -m kf_robot.server --task ... --port 0``) and
the CURVE keys of the link (``python -m kf_robot.keys DIR``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from kf_lab import TASK_NAMES

from .keys import SERVER, create_keys
from .protocol import DEFAULT_PORT
from .server import RobotServer, ServerConfig
from .simulated import SimulatedRobotBackend


def main(argv: list[str] | None = None) -> None:
    """Serves a simulated lab task: ``python -m kf_robot.server --task petri_dish_delidding --port 0``."""
    parser = argparse.ArgumentParser(prog="python -m kf_robot.server", description=main.__doc__)
    parser.add_argument("--task", default="petri_dish_delidding", choices=TASK_NAMES)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind; not loopback needs --keys")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="0 picks a free port (printed)")
    parser.add_argument(
        "--keys",
        type=Path,
        default=None,
        help="the server's CURVE key folder (DIR/server of python -m kf_robot.keys DIR): encrypts the link and "
        "admits only the clients whose public keys are in its clients/ folder",
    )
    parser.add_argument("--image-size", type=int, default=256, help="front camera side in pixels")
    parser.add_argument("--wrist-image-size", type=int, default=128, help="wrist camera side in pixels")
    parser.add_argument("--seed", type=int, default=None, help="seed of the first episode")
    args = parser.parse_args(argv)
    try:
        config = ServerConfig(host=args.host, port=args.port, keys=args.keys)
        backend = SimulatedRobotBackend(
            args.task, args.image_size, args.wrist_image_size, config.limits, seed=args.seed
        )
    except ValueError as error:
        parser.error(str(error))
    try:
        server = RobotServer(backend, config)
    except (OSError, ValueError) as error:  # missing or unreadable keys
        backend.close()
        parser.error(str(error))
    encrypted = "CURVE keys" if config.keys is not None else "no keys: loopback only"
    print(f"kf_robot server ({args.task}, simulated, {encrypted}) listening on {server.host}:{server.port}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        backend.close()


def keys_main(argv: list[str] | None = None) -> None:
    """Makes the CURVE keys of the robot link: ``python -m kf_robot.keys DIR [--clients NAME ...]``."""
    parser = argparse.ArgumentParser(prog="python -m kf_robot.keys", description=keys_main.__doc__)
    parser.add_argument("directory", type=Path, help="where to write; an existing server key there is kept")
    parser.add_argument("--clients", nargs="+", default=["client"], help="one key pair per client name")
    args = parser.parse_args(argv)
    try:
        folders = create_keys(args.directory, tuple(args.clients))
    except ValueError as error:
        parser.error(str(error))
    server = folders.pop(SERVER)
    print(f"server keys: {server} (copy it to the robot's machine; run the server with --keys {server})")
    for name, folder in folders.items():
        print(f"client {name}: {folder} (copy it to that client's machine; pass keys={str(folder)!r} to RobotEnv)")
    print(f"restart a running server to admit new clients: it reads {server / 'clients'} when it starts")
