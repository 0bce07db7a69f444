"""kf_robot: run a policy, encoder and reward trained on the ``kf_lab`` tasks on a real arm, unchanged.

The pieces (the messages are documented in ``kf_robot.protocol`` and ``docs/robot_protocol.md``)::

    RobotEnv (Gymnasium, kf_lab's spaces)  --ZeroMQ, CURVE-->  RobotServer  -->  RobotBackend (your arm's SDK,
      client-side safety and watchdog                                            or SimulatedRobotBackend)

Importing the package registers ``kf_robot/Robot-v0``, so TorchRL builds the env with its keyword arguments::

    from torchrl.envs import GymEnv
    env = GymEnv("kf_robot/Robot-v0", host="192.168.1.20", port=50007, keys="robot_keys/client",
                 task="petri_dish_delidding")
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # the simulated backend renders offscreen; must precede mujoco

import gymnasium as gym

from .backend import RobotBackend, RobotState
from .cameras import OpenCVCamera
from .client import RobotClient
from .env import RESET_PROMPT, RobotEnv, SafetyConfig
from .keys import ClientKeys, ServerKeys, create_keys
from .protocol import (
    DEFAULT_PORT,
    PROTOCOL_VERSION,
    MotionLimits,
    ProtocolError,
    RobotCommandError,
    RobotConnectionError,
    RobotError,
    RobotTimeoutError,
)
from .server import RobotServer, ServerConfig
from .simulated import SimulatedRobotBackend

ROBOT_ENV_ID = "kf_robot/Robot-v0"

if ROBOT_ENV_ID not in gym.registry:
    # no max_episode_steps here: it depends on the task, a keyword argument; RobotEnv truncates by itself
    gym.register(id=ROBOT_ENV_ID, entry_point="kf_robot.env:RobotEnv")

__all__ = [
    "ROBOT_ENV_ID",
    "DEFAULT_PORT",
    "PROTOCOL_VERSION",
    "RESET_PROMPT",
    "RobotEnv",
    "SafetyConfig",
    "RobotClient",
    "RobotServer",
    "ServerConfig",
    "RobotBackend",
    "RobotState",
    "SimulatedRobotBackend",
    "OpenCVCamera",
    "ClientKeys",
    "ServerKeys",
    "create_keys",
    "MotionLimits",
    "ProtocolError",
    "RobotError",
    "RobotTimeoutError",
    "RobotConnectionError",
    "RobotCommandError",
]
