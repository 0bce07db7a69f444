"""Env steps per second for every kf_lab task, state-only and with both cameras, against the raw bound.

The bound is measured in the same run on the same scene and the same trajectory: the wrapper is stepped with random
actions while the mocap targets and actuator controls it writes are recorded; the state is then reset to the same
seed and the bare loop replays them (write mocap and ctrl, ``mj_step`` for one control period, and, with cameras,
``update_scene`` + ``render`` for both cameras). Overhead = wrapper time / bound time - 1.

Run: ``.venv/bin/python benchmarks/env_speed.py [--steps 300] [--tasks ...]``
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import kf_lab
from kf_lab.scene import SUBSTEPS

import mujoco
import numpy as np
import tyro


@dataclass
class Config:
    """Env speed benchmark."""

    tasks: tuple[str, ...] = kf_lab.TASK_NAMES
    """tasks to measure"""
    steps: int = 300
    """control steps per measurement"""
    repeats: int = 3
    """measurements per setting; the best (least disturbed) is reported"""
    image_size: int = 256
    """front camera side"""
    wrist_image_size: int = 128
    """wrist camera side"""
    seed: int = 0
    """seed of the scene and of the random actions"""


def wrapper_run(env: kf_lab.LabEnv, actions: np.ndarray, seed: int):
    """Steps the env through ``actions`` (resetting on termination); returns seconds and the recorded controls."""
    env.reset(seed=seed)
    controls, resets = [], []
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, _, _ = env.step(action)
        controls.append((env.data.mocap_pos.copy(), env.data.mocap_quat.copy(), env.data.ctrl.copy()))
        resets.append(terminated)
        if terminated:
            env.reset(seed=seed)
    seconds = time.perf_counter() - start
    return seconds, controls, resets


def bound_run(env: kf_lab.LabEnv, controls, resets, seed: int, renderers) -> float:
    """The bare loop over the same controls: mocap and ctrl writes, ``mj_step``, and the renders if any."""
    model, data = env.model, env.data
    env.reset(seed=seed)
    start = time.perf_counter()
    for (mocap_pos, mocap_quat, ctrl), terminated in zip(controls, resets):
        data.mocap_pos[:] = mocap_pos
        data.mocap_quat[:] = mocap_quat
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data, nstep=SUBSTEPS)
        for camera, renderer in renderers:
            renderer.update_scene(data, camera=camera)
            renderer.render()
        if terminated:
            env.reset(seed=seed)  # same work as the wrapper's reset, so it cancels out
    return time.perf_counter() - start


def measure(task: str, obs_mode: str, cfg: Config) -> tuple[float, float]:
    env = kf_lab.LabEnv(task, obs_mode=obs_mode, image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size)
    actions = np.random.default_rng(cfg.seed).uniform(-1, 1, size=(cfg.steps, 7)).astype(np.float32)
    renderers = []
    if obs_mode == "pixels":
        renderers = [
            (camera, mujoco.Renderer(env.model, *size))
            for camera, size in (("front", env.image_size), ("wrist", env.wrist_image_size))
        ]
    wrapper, bound = [], []
    for _ in range(cfg.repeats):
        seconds, controls, resets = wrapper_run(env, actions, cfg.seed)
        wrapper.append(seconds)
        bound.append(bound_run(env, controls, resets, cfg.seed, renderers))
    for _, renderer in renderers:
        renderer.close()
    env.close()
    return cfg.steps / min(wrapper), cfg.steps / min(bound)


def main(cfg: Config) -> None:
    print(
        f"steps per second, best of {cfg.repeats} x {cfg.steps} steps, random actions; cameras "
        f"{cfg.image_size}px front + {cfg.wrist_image_size}px wrist"
    )
    print("| task | mode | env steps/s | bound steps/s | overhead |")
    print("|---|---|---|---|---|")
    for task in cfg.tasks:
        for mode in ("state", "pixels"):
            env_rate, bound_rate = measure(task, mode, cfg)
            print(f"| {task} | {mode} | {env_rate:.0f} | {bound_rate:.0f} | {bound_rate / env_rate - 1:+.1%} |")


if __name__ == "__main__":
    main(tyro.cli(Config))
