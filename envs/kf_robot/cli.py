"""The command line of a simulated robot: ``python -m kf_robot.server --task petri_dish_delidding --port 0``."""

from __future__ import annotations

import argparse
import os

from kf_lab import TASK_NAMES

from .protocol import DEFAULT_PORT
from .server import RobotServer, ServerConfig
from .simulated import SimulatedRobotBackend


def main(argv: list[str] | None = None) -> None:
    """Serves a simulated lab task: ``python -m kf_robot.server --task petri_dish_delidding --port 0``."""
    parser = argparse.ArgumentParser(prog="python -m kf_robot.server", description=main.__doc__)
    parser.add_argument("--task", default="petri_dish_delidding", choices=TASK_NAMES)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind; not loopback needs a secret")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="0 picks a free port (printed)")
    parser.add_argument("--image-size", type=int, default=256, help="front camera side in pixels")
    parser.add_argument("--wrist-image-size", type=int, default=128, help="wrist camera side in pixels")
    parser.add_argument("--seed", type=int, default=None, help="seed of the first episode")
    parser.add_argument(
        "--secret-env",
        default="KF_ROBOT_SECRET",
        help="environment variable holding the shared secret (never on the command line, where "
        "other users can read it)",
    )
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
