"""Records teleoperated demonstrations, from a lab env or a robot (``kf_robot.RobotEnv``), into the on-disk demo
format (``kf_torchrl.data``) that ``collect_demos.py`` writes and the other recipes read.

Each episode: the env resets (on a robot that cannot reset its scene, you are asked to reset it), then you take
over with the device (keyboard: space; gamepad or SpaceMouse: hold button 0); the demo starts at the first takeover.
Drive with the device (keyboard: w/s a/d r/f q/e, g toggles the tool; see ``kf_torchrl.hil.devices``). The demo ends
when you press the end control (keyboard: Enter; gamepad: button 2), when the env terminates (success in
simulation) or after the task's ``max_episode_steps``. Whether it succeeded comes from the env's ``info`` where it
has one (simulation), otherwise you are asked. Only successful demos are kept unless ``--keep-failures``.

Run:
    ``.venv/bin/python recipes/record_demos.py --task petri_dish_delidding --device keyboard --demos 10``
    ``.venv/bin/python recipes/record_demos.py --env robot --host 192.168.1.20 --keys robot_keys/client \
    --device spacemouse``
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import kf_lab
import kf_robot

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.data import DemoWriter, make_episode
from kf_torchrl.hil import (
    EventSource,
    GamepadIntervener,
    KeyboardIntervener,
    PygameJoystickSource,
    PynputKeyboardSource,
    SpaceMouseSource,
)

DEVICES = ("keyboard", "gamepad", "spacemouse")
# the event that ends a demo, per device; a SpaceMouse's two buttons are taken (takeover, tool): its demos end on
# success or at the step limit
END_EVENTS = {"keyboard": ("enter", True), "gamepad": ("button", 2, True), "spacemouse": None}
SUCCESS_QUESTION = "was the demo successful? [y/N] "


@dataclass
class Config:
    """Teleoperated demonstration recording."""

    task: str = "petri_dish_delidding"
    """lab task to demonstrate (on a robot: the task being done, for its tool, stages and instruction)"""
    env: str = "lab"
    """lab (the simulated task) or robot (a kf_robot server)"""
    device: str = "keyboard"
    """keyboard, gamepad or spacemouse"""
    demos: int = 10
    """demonstrations to store"""
    max_attempts: int = 0
    """give up after this many episodes (0: three times the number of demos)"""
    image_size: int | None = None
    """front camera side in pixels (default: 256 in the lab env; on a robot, the camera's size)"""
    wrist_image_size: int | None = None
    """wrist camera side in pixels (default: 128 in the lab env; on a robot, the camera's size)"""
    host: str = "127.0.0.1"
    """robot server address (env robot)"""
    port: int = kf_robot.DEFAULT_PORT
    """robot server port (env robot)"""
    keys: Path | None = None
    """this client's CURVE key folder (python -m kf_robot.keys DIR makes DIR/client), if the robot server has keys"""
    seed: int = 0
    """seed of the first episode; later episodes use the following seeds"""
    keep_failures: bool = False
    """also store demos that did not succeed"""
    realtime: bool = True
    """pace the lab env at the control rate so a human can follow (a robot paces itself)"""
    output: Path | None = None
    """demo set directory (default outputs/demos/<task>_teleop)"""
    overwrite: bool = False
    """replace an existing demo set at the output path once the new one is complete"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if self.env not in ("lab", "robot"):
            raise ValueError(f"env must be 'lab' or 'robot', got {self.env!r}")
        if self.device not in DEVICES:
            raise ValueError(f"unknown device {self.device!r}; expected one of {DEVICES}")
        positive_int("demos", self.demos)
        self.max_attempts = self.max_attempts or 3 * self.demos
        self.output = self.output or Path("outputs/demos") / f"{self.task}_teleop"


class EpisodeControls:
    """Passes a device's events on to its intervener and notes the one that ends a demo.

    Args:
        source: the device's event source.
        end_event: the event that ends a demo, or ``None`` for none.

    Examples:
        >>> from kf_torchrl.hil import EventQueue
        >>> keys = EventQueue()
        >>> controls = EpisodeControls(keys, ("enter", True))
        >>> keys.push(("w", True)); keys.push(("enter", True))
        >>> controls.poll(), controls.ended
        ([('w', True), ('enter', True)], True)
    """

    def __init__(self, source: EventSource, end_event: tuple | None):
        self.source, self.end_event = source, end_event
        self.ended = False

    def poll(self) -> list:
        events = self.source.poll()
        if self.end_event is not None and any(tuple(event) == self.end_event for event in events):
            self.ended = True
        return events


def make_intervener(
    device: str, source: EventSource | None = None
) -> tuple[KeyboardIntervener | GamepadIntervener, EpisodeControls]:
    """The device's intervener, reading from ``source`` (default: the device itself) through ``EpisodeControls``."""
    if source is None:
        source = {"keyboard": PynputKeyboardSource, "gamepad": PygameJoystickSource, "spacemouse": SpaceMouseSource}[
            device
        ]()
    controls = EpisodeControls(source, END_EVENTS[device])
    intervener = KeyboardIntervener(controls) if device == "keyboard" else GamepadIntervener(controls)
    return intervener, controls


def make_env(cfg: Config, ask: Callable[[str], str]) -> gym.Env:
    if cfg.env == "lab":
        return gym.make(
            kf_lab.ENV_IDS[cfg.task], image_size=cfg.image_size or 256, wrist_image_size=cfg.wrist_image_size or 128
        )
    return gym.make(
        kf_robot.ROBOT_ENV_ID,
        host=cfg.host,
        port=cfg.port,
        keys=cfg.keys,
        task=cfg.task,
        image_size=cfg.image_size,
        wrist_image_size=cfg.wrist_image_size,
        reset_prompt=ask,
    )


def record_episode(
    env: gym.Env, intervener, controls: EpisodeControls, tool: str, seed: int, realtime: bool, ask: Callable[[str], str]
) -> tuple[dict, bool]:
    """One demo: reset, wait for the first takeover, record until the end control, termination or truncation.

    Returns the ``make_episode`` arguments and whether the demo succeeded.
    """
    period = 1.0 / kf_lab.conventions.CONTROL_HZ
    observation, info = env.reset(seed=seed)
    intervener.reset()
    controls.ended = False
    # While the human is not in control the arm holds still: no motion, and the gripper keeps its last command
    # (a pipette's command is a plunger velocity, so holding it is 0).
    hold = np.zeros(kf_lab.conventions.ACTION_DIM, dtype=np.float32)
    hold[6] = -1.0 if tool == "gripper" else 0.0
    while (human := intervener(TensorDict(action=torch.from_numpy(hold)))) is None:
        time.sleep(period if realtime else 0.0)
    observations, actions, rewards = [observation], [], []
    stages = [int(info.get("stage", -1))]
    terminated = truncated = False
    while True:
        started = time.monotonic()
        action = hold.copy() if human is None else human.numpy().astype(np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(reward)
        stages.append(int(info.get("stage", -1)))
        if tool == "gripper":
            hold[6] = action[6]
        if controls.ended or terminated or truncated:
            break
        if realtime:
            time.sleep(max(0.0, period - (time.monotonic() - started)))
        human = intervener(TensorDict(action=torch.from_numpy(hold)))
    if "is_success" in info:
        success = bool(info["is_success"])
    else:  # a real robot does not know: the demonstrator does
        success = ask(SUCCESS_QUESTION).strip().lower().startswith("y")
    episode = dict(
        observations=observations,
        actions=np.stack(actions),
        rewards=np.asarray(rewards, np.float32),
        terminated=bool(terminated or controls.ended),
        stages=stages,
    )
    return episode, success


def main(cfg: Config, source: EventSource | None = None, ask: Callable[[str], str] = input) -> Path:
    """Records ``cfg.demos`` demos; ``source`` replaces the device's event source and ``ask`` the terminal prompt
    (both for tests and other front ends)."""
    env = make_env(cfg, ask)
    try:
        intervener, controls = make_intervener(cfg.device, source)
        task = kf_lab.TASKS[cfg.task]
        spaces = env.observation_space
        image, wrist = spaces["image"].shape[:2], spaces["wrist_image"].shape[:2]
        metadata = {
            "task": cfg.task,
            "env_id": kf_lab.ENV_IDS[cfg.task] if cfg.env == "lab" else kf_robot.ROBOT_ENV_ID,
            "instruction": task.instruction,
            "stages": list(task.stages),
            "core_stages": list(task.core_stages),
            "failure_modes": list(task.failure_modes),
            "control_hz": kf_lab.conventions.CONTROL_HZ,
            # an int for a square camera, as collect_demos.py writes, else [height, width]; LabEnv takes both
            "image_size": image[0] if image[0] == image[1] else list(image),
            "wrist_image_size": wrist[0] if wrist[0] == wrist[1] else list(wrist),
            "demonstrator": f"teleop:{cfg.device}",
            "source": cfg.env,
        }
        seeds, successes = [], []
        with DemoWriter(cfg.output, metadata, overwrite=cfg.overwrite) as writer:
            for seed in range(cfg.seed, cfg.seed + cfg.max_attempts):
                print(f"demo {len(seeds) + 1} of {cfg.demos} (seed {seed}): take over to start", flush=True)
                episode, success = record_episode(env, intervener, controls, task.tool, seed, cfg.realtime, ask)
                if success or cfg.keep_failures:
                    writer.add_episode(make_episode(**episode))
                    seeds.append(seed)
                    successes.append(success)
                print(
                    f"  {len(episode['actions'])} steps, {'success' if success else 'failure'}, "
                    f"{'stored' if success or cfg.keep_failures else 'dropped'}",
                    flush=True,
                )
                if len(seeds) == cfg.demos:
                    break
            else:
                raise RuntimeError(
                    f"only {len(seeds)} of {cfg.demos} demos were kept in {cfg.max_attempts} "
                    f"attempts; nothing was written"
                )
            writer.metadata.update(seeds=seeds, successes=successes)
    finally:
        env.close()
    print(f"{len(seeds)} demos of {cfg.task} in {cfg.output} ({sum(successes)} successful)")
    return cfg.output


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
