"""The scene's cylinder tessellation: pixel env step time and image change against MuJoCo's default, per task.

The kf_lab scene renders its cylinders in ``numstacks="4"`` (``envs/kf_lab/scene.py``); MuJoCo's default is 16.
Software rendering (llvmpipe on a CPU) spends most of a pixel env step drawing the scene's cylinders, so the stack
count sets the step time. For each task and each candidate ``<quality>`` setting (MuJoCo's default, the scene's,
and the coarser ones given by ``--candidates``), measured in the same run:

- the pixel env step at the task's cameras: ``reset(seed)``, 5 zero actions, then ``--steps`` steps of
  ``uniform(-0.3, 0.3)`` actions, best of ``--repeats``;
- how much the images move against MuJoCo's default along the same non-expert episode (the physics does not depend
  on rendering): the mean absolute difference per channel at the encoders' side (``--side``, antialiased bilinear,
  as ``kf_torchrl.encoders`` resize), the share of values that move by more than 8 grey levels, and, for scale, the
  mean step-to-step change of the default's frames.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/render_tessellation.py [--tasks ...]``
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

import kf_lab
import kf_lab.env
import kf_lab.scene

import numpy as np
import torch
import torch.nn.functional as F
import tyro

SCENE_STACKS = re.search(r'numstacks="(\d+)"', kf_lab.scene.QUALITY)
if SCENE_STACKS is None:
    raise RuntimeError(f"kf_lab.scene.QUALITY sets no numstacks: nothing to compare ({kf_lab.scene.QUALITY})")
DEFAULT_QUALITY = kf_lab.scene.QUALITY.replace(f" {SCENE_STACKS[0]}", "")  # the scene's, at MuJoCo's default stacks


@dataclass
class Config:
    """Tessellation benchmark."""

    tasks: tuple[str, ...] = (
        "pipetting_protocol_wide_tolerances",
        "sample_run",
        "petri_dish_delidding_tight_grasp",
        "centrifuge_tube_loading",
        "liquid_transfer_wide_tube",
        "tip_attachment",
    )
    """tasks to measure (the protocol-2 benchmark's six by default)"""
    candidates: tuple[str, ...] = ('numslices="12" numstacks="1"',)
    """further ``<quality>`` attributes to measure beside the default and the scene's"""
    steps: int = 200
    """timed pixel env steps per measurement"""
    repeats: int = 2
    """measurements per setting; the best (least disturbed) is reported"""
    side: int = 64
    """side the images are compared at"""
    seed: int = 3
    """seed of the compared episode"""


def with_quality(quality: str):
    """Makes every ``LabEnv`` built from now on render with ``quality`` in place of the scene's ``<quality>``.

    A benchmark-only patch of the module's ``scene_xml`` (the env has no rendering-quality argument, on purpose:
    the benchmark's images are one setting)."""
    scene_xml = kf_lab.scene.scene_xml
    kf_lab.env.scene_xml = lambda *args, **kwargs: scene_xml(*args, **kwargs).replace(kf_lab.scene.QUALITY, quality)


def step_ms(task: str, cfg: Config) -> float:
    env = kf_lab.LabEnv(task)
    best = float("inf")
    for _ in range(cfg.repeats):
        env.reset(seed=0)
        for _ in range(5):
            env.step(np.zeros(7))
        actions = np.random.default_rng(0).uniform(-0.3, 0.3, (cfg.steps, 7))
        start = time.perf_counter()
        for action in actions:
            env.step(action)
        best = min(best, (time.perf_counter() - start) * 1000 / cfg.steps)
    env.close()
    return best


def episode_frames(task: str, cfg: Config) -> list[torch.Tensor]:
    """Front and wrist frames ``[T, 3, side, side]`` (float, rounded to grey levels) of one non-expert episode."""
    env = kf_lab.LabEnv(task, obs_mode="state")
    episode = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, "non_expert"), seed=cfg.seed, record=True)
    env.close()
    views = []
    for camera in (0, 1):
        images = torch.from_numpy(np.stack([frames[camera] for frames in episode.frames])).permute(0, 3, 1, 2)
        small = F.interpolate(images.float(), (cfg.side, cfg.side), mode="bilinear", antialias=True)
        views.append(small.round().clamp(0, 255))
    return views


def main(cfg: Config) -> None:
    settings = {
        "MuJoCo default (16 stacks)": DEFAULT_QUALITY,
        f"scene ({SCENE_STACKS[1]} stacks)": kf_lab.scene.QUALITY,
    }
    settings |= {quality: DEFAULT_QUALITY.replace("/>", f" {quality}/>") for quality in cfg.candidates}
    print(f"pixel env step (best of {cfg.repeats} x {cfg.steps}), image change at {cfg.side} px against the default")
    print("| task | setting | ms/step | speed-up | mean change front / wrist | share > 8 levels | step-to-step |")
    print("|---|---|---|---|---|---|---|")
    for task in cfg.tasks:
        with_quality(DEFAULT_QUALITY)
        reference, default_ms = episode_frames(task, cfg), step_ms(task, cfg)
        motion = " / ".join(f"{(view[1:] - view[:-1]).abs().mean():.3f}" for view in reference)
        for name, quality in settings.items():
            with_quality(quality)
            default = quality == DEFAULT_QUALITY  # measured above, not again
            ms = default_ms if default else step_ms(task, cfg)
            frames = reference if default else episode_frames(task, cfg)
            change = [(a - b).abs() for a, b in zip(reference, frames)]
            mean = " / ".join(f"{view.mean():.3f}" for view in change)
            share = max(float((view > 8).float().mean()) for view in change)
            print(f"| {task} | {name} | {ms:.1f} | {default_ms / ms:.2f} | {mean} | {share:.5f} | {motion} |")
    with_quality(kf_lab.scene.QUALITY)


if __name__ == "__main__":
    main(tyro.cli(Config))
