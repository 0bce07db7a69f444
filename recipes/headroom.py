"""Headroom: the precision a task demands, against the precision the actor's inputs give.

A policy that cannot tell where an object is within the task's tolerance stays near 0 however it is trained. Per
task this recipe measures both sides, and what an actor reaches with more precise inputs:

1. **Demanded**: the scripted expert's success when it misjudges where the objects are by a fixed horizontal
   offset (``ScriptedExpert.target_offset``: every plan target shifted by ``d`` mm, in a random direction per
   episode), on held-out seeds: the largest offset the task forgives.
2. **Available**: how closely the position of the task's first object relative to the TCP (the ``x, y`` of the
   first three entries of the task's ``object_state``: the tip, the tube, the lid, the tube) can be read from the
   actor's inputs. A ridge probe is fitted on the demos' frames and scored on the held-out demos' frames: from
   the frozen encoder's latents of each view and both, at each ``GridPooling`` size (``train_online --pool``),
   beside proprioception alone; and a small CNN fitted on the wrist camera's own pixels at 64 and 128 px, what a
   trainable image encoder at the view's resolution can see (HIL-SERL trains one on 128 px images). The median
   error is given over all frames and over the frames within 1 cm of the object, where the precision is spent.
3. **Offline starts** (``--offline-starts``): the online recipe's actor trained by BC on the demos (its offline
   stage's BC term, ``--loss bc``), evaluated on held-out episodes, with its inputs as they are (0) and with a
   ``PixelEncoder`` of the wrist camera at N px trained with it (``ImageBackbone``; demo images and actions only).

The object's position is the simulator's: a label for the probes only (the demos are replayed in state mode from
their recorded seeds to read it), never an input of a reward or a policy.

Each measurement runs where its settings are not empty. Run: ``.venv/bin/python recipes/headroom.py --tasks
liquid_transfer tip_attachment [--offline-starts 0 64]`` on the artefacts of
``recipes/pipeline.py --task T --prepare-only`` (``--artefacts-dir``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from sklearn.linear_model import RidgeCV
from tqdm import tqdm

from kf_recipes import factories
from kf_recipes.commands import recipe_cli
from kf_recipes.factories import VIEWS, OnlineConfig
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import LatentEncoder, load_checkpoint
from kf_torchrl.modules import GridPooling, PixelEncoder
from kf_torchrl.record import markdown_table, save_results

NEAR = 0.01  # metres: the frames where the object is this close to the TCP horizontally
RIDGE_ALPHAS = np.logspace(-3, 3, 13)  # chosen by RidgeCV's leave-one-out on the training frames only


@dataclass
class Config:
    """The precision each task demands and the precision the actor's inputs give."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    artefacts_dir: Path = field(default_factory=lambda: Path("outputs/pipeline"))
    """per task, the folder recipes/pipeline.py made (demos, holdout_demos, encoder)"""
    offsets_mm: tuple[float, ...] = (0.0, 1.0, 1.5, 2.0, 3.0, 5.0)
    """the expert's misjudged positions, in mm"""
    episodes: int = 30
    """expert episodes per offset (held-out seeds from 50000)"""
    pools: tuple[int, ...] = (1, 2)
    """GridPooling sizes of the latents probed (2 is train_online's default)"""
    cnn_sizes: tuple[int, ...] = (64, 128)
    """wrist-image sides, in pixels, the CNN probe reads (empty: no CNN probe)"""
    cnn_steps: int = 800
    """CNN probe training steps (batch 64)"""
    offline_starts: tuple[int, ...] = ()
    """3. the recipe's actor trained by BC on the demos and evaluated on held-out episodes, for each entry: 0 with
    its inputs as they are, N > 0 with a PixelEncoder of the wrist camera at N px trained with it (empty: none;
    10-15 minutes per task and entry here)"""
    offline_updates: int = 3000
    """BC updates of each offline start (train_online's offline stage)"""
    offline_episodes: int = 50
    """held-out episodes each offline start is evaluated on (train_online's final-evaluation seeds)"""
    seed: int = 0
    threads: int = 2
    """torch CPU threads (1 beside another job on 2 cores: two jobs of 2 threads each slow both many times over)"""
    output_dir: Path = field(default_factory=lambda: Path("outputs/headroom"))

    def __post_init__(self):
        if not set(self.tasks) <= set(kf_lab.TASK_NAMES):
            raise ValueError(f"unknown tasks {sorted(set(self.tasks) - set(kf_lab.TASK_NAMES))}")
        positive_int("episodes", self.episodes)
        positive_int("cnn_steps", self.cnn_steps)
        positive_int("threads", self.threads)
        positive_int("offline_updates", self.offline_updates)
        positive_int("offline_episodes", self.offline_episodes)
        if any(side < 0 or side % 16 for side in self.offline_starts):
            raise ValueError(f"offline_starts must be 0 or multiples of 16, got {self.offline_starts}")
        if any(offset < 0 for offset in self.offsets_mm):
            raise ValueError(f"offsets_mm must be >= 0, got {self.offsets_mm}")
        if not (self.offsets_mm or self.pools or self.cnn_sizes or self.offline_starts):
            raise ValueError("nothing to measure: give offsets_mm, pools, cnn_sizes or offline_starts")
        if any(side < 16 or side % 16 for side in self.cnn_sizes):
            raise ValueError(
                f"cnn_sizes must be multiples of 16 (PixelEncoder halves them four times), got {self.cnn_sizes}"
            )


def demanded(task: str, offsets_mm, episodes: int) -> dict[str, float]:
    """The expert's success per misjudged offset."""
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    expert = kf_lab.ScriptedExpert(env, "expert")
    success = {}
    for offset in offsets_mm:
        wins = 0
        for i in range(episodes):
            angle = np.random.default_rng(i).uniform(0, 2 * np.pi)
            expert.target_offset = offset / 1000 * np.array([np.cos(angle), np.sin(angle), 0.0])
            wins += kf_lab.run_expert_episode(env, expert, 50_000 + i).success
        success[f"{offset:g} mm"] = wins / episodes
    env.close()
    return success


def relative_positions(task: str, demos) -> list[np.ndarray]:
    """Per demo episode, the first object's horizontal position minus the TCP's at every frame, read by replaying
    the demonstrator from the demo's recorded seed in state mode (the replay must reproduce the demo's
    proprioception, or the demos were made otherwise and there is no label)."""
    meta = demos.metadata
    if meta.get("task") != task or "seeds" not in meta or "demonstrator" not in meta:
        raise ValueError(f"{demos.path}: the demos must record their task ({task}), seeds and demonstrator")
    env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
    labels = []
    for seed, recorded in zip(meta["seeds"], demos):
        episode = kf_lab.run_expert_episode(env, kf_lab.ScriptedExpert(env, meta["demonstrator"]), seed)
        proprio = np.stack([obs["proprio"] for obs in episode.observations])
        if proprio.shape != recorded["proprio"].shape or not np.allclose(proprio, recorded["proprio"], atol=1e-4):
            raise ValueError(f"{demos.path}: replaying seed {seed} does not reproduce the demo's proprioception")
        objects = np.stack([obs["object_state"][:2] for obs in episode.observations])
        labels.append(objects - proprio[:, :2])
    env.close()
    return labels


def median_errors(predicted: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """The median error in mm over all frames and over the frames near the object (``None`` where none is)."""
    errors = np.linalg.norm(predicted - labels, axis=-1)
    near = np.linalg.norm(labels, axis=-1) < NEAR
    return {
        "all_mm": 1000 * float(np.median(errors)),
        "near_mm": 1000 * float(np.median(errors[near])) if near.any() else None,
    }


def ridge_probe(train: np.ndarray, y_train: np.ndarray, test: np.ndarray, y_test: np.ndarray) -> dict:
    model = RidgeCV(alphas=RIDGE_ALPHAS).fit(train, y_train)
    return {"dim": train.shape[1], **median_errors(model.predict(test), y_test)}


def cnn_probe(train, y_train, test, y_test, side: int, steps: int, seed: int) -> dict:
    """A ``PixelEncoder`` read-out of the position, fitted by MSE (labels in cm) on the training frames, scored on
    the test frames."""
    torch.manual_seed(seed)
    target = torch.as_tensor(y_train * 100, dtype=torch.float32)
    model = PixelEncoder(side, 2)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in tqdm(range(steps), desc=f"CNN probe {side} px", leave=False):
        batch = torch.randint(len(train), (64,))
        loss = F.mse_loss(model(train[batch]), target[batch])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        predicted = torch.cat([model(chunk) for chunk in test.split(256)]).numpy() / 100
    return {"pixels": side, **median_errors(predicted, y_test)}


def latents(encoder: LatentEncoder, demos) -> list[torch.Tensor]:
    """Per view, every frame's latent (the demo episodes concatenated)."""
    frames = torch.cat(factories.demo_latents(demos, encoder))
    return [frames[view] for view in VIEWS]


def available(cfg: Config, task: str) -> dict:
    """The probes' errors on the held-out demos' frames, by input."""
    run = cfg.artefacts_dir / task
    encoder = LatentEncoder(load_checkpoint(run / "encoder" / "encoder.pt"))
    train, test = load_demos(run / "demos"), load_demos(run / "holdout_demos")
    y_train, y_test = (np.concatenate(relative_positions(task, demos)) for demos in (train, test))
    proprio = [torch.cat([episode["proprio"] for episode in demos]).numpy() for demos in (train, test)]
    probes = {"proprioception": ridge_probe(proprio[0], y_train, proprio[1], y_test)}
    views = [latents(encoder, demos) for demos in (train, test)]
    config = encoder.autoencoder.config
    for pool in cfg.pools:
        pooling = GridPooling(config.code_dim, config.grid_size, pool)
        pooled = [[pooling(view).numpy() for view in split] for split in views]
        for name, picked in (("front", [0]), ("wrist", [1]), ("both views", [0, 1])):
            inputs = [np.concatenate([split[i] for i in picked], -1) for split in pooled]
            probes[f"latents, pool {pool}, {name}"] = ridge_probe(inputs[0], y_train, inputs[1], y_test)
    wrist = [torch.cat([episode["wrist_image"] for episode in demos]) for demos in (train, test)]
    for side in cfg.cnn_sizes:
        probes[f"CNN on wrist pixels, {side} px"] = cnn_probe(
            wrist[0], y_train, wrist[1], y_test, side, cfg.cnn_steps, cfg.seed
        )
    return {"frames": {"train": len(y_train), "test": len(y_test)}, "probes": probes}


def offline_start(cfg: Config, task: str, side: int) -> dict:
    """The success on held-out episodes of the online recipe's actor after BC on the demos (its offline stage's BC
    term, HG-DAgger's learner), its latest weights, with a wrist ``PixelEncoder`` at ``side`` px (0: none)."""
    online = OnlineConfig(
        task=task,
        run_dir=cfg.artefacts_dir / task,
        loss="bc",
        seed=cfg.seed,
        final_eval_episodes=cfg.offline_episodes,
        video=False,
        wandb=False,
    )
    torch.manual_seed(cfg.seed)
    encoder, generator, extra, demos, task_vector = factories.load_inputs(online)
    actor, _ = factories.bc_actor(online, encoder, task_vector, demos, side, cfg.offline_updates)
    env = factories.make_evaluation_env(online, encoder, generator, extra, demos.camera_sizes)
    result = factories.final_evaluation(online, env, actor)
    env.close()
    return {"success_rate": result["success_rate"], "episode_length": result["episode_length"]}


def main(cfg: Config) -> dict:
    """Each measurement whose settings are not empty (``offsets_mm``; ``pools`` or ``cnn_sizes``;
    ``offline_starts``), per task, in one table per measurement."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    results = {}
    for task in tqdm(cfg.tasks, desc="tasks"):
        results[task] = {}
        if cfg.offsets_mm:
            results[task]["demanded"] = demanded(task, cfg.offsets_mm, cfg.episodes)
        if cfg.pools or cfg.cnn_sizes:
            results[task].update(available(cfg, task))
        if cfg.offline_starts:
            results[task]["offline_starts"] = {
                f"wrist pixels {side} px" if side else "latents only": offline_start(cfg, task, side)
                for side in cfg.offline_starts
            }
    tables = []
    if cfg.offsets_mm:
        tables.append(
            f"Expert success when it misjudges every target by a fixed horizontal offset ({cfg.episodes} held-out "
            "episodes per offset):\n\n"
            + markdown_table(
                ["task", *(f"{offset:g} mm" for offset in cfg.offsets_mm)],
                [[task, *result["demanded"].values()] for task, result in results.items()],
            )
        )
    if cfg.pools or cfg.cnn_sizes:
        rows = [
            [task, name, probe.get("dim", "-"), "-" if probe["near_mm"] is None else probe["near_mm"], probe["all_mm"]]
            for task, result in results.items()
            for name, probe in result["probes"].items()
        ]
        tables.append(
            "Median error of the first object's position relative to the TCP read from each input (held-out "
            f"demos' frames; near: within {NEAR * 100:g} cm of the object):\n\n"
            + markdown_table(["task", "input", "dim", "near (mm)", "all frames (mm)"], rows)
        )
    if cfg.offline_starts:
        rows = [
            [task, name, start["success_rate"], start["episode_length"]]
            for task, result in results.items()
            for name, start in result["offline_starts"].items()
        ]
        tables.append(
            f"The recipe's actor after {cfg.offline_updates} BC updates on the demos, on {cfg.offline_episodes} "
            f"held-out episodes (seed {cfg.seed}):\n\n"
            + markdown_table(["task", "inputs", "success", "episode length"], rows)
        )
    table = "\n\n".join(tables)
    save_results(cfg.output_dir, "headroom", table, results)
    print(f"\n{table}")
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
