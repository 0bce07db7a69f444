"""Per-step cost of encoding + keyframe reward, as a fraction of a rendered env step, and offline relabelling speed.

Both envs are the same rendered lab task stepped with the same random actions in the same run: the plain TorchRL
``GymEnv`` and the same env with ``LatentEncoding`` (the VQ encoder, both views) and ``KeyframeProgressReward``.
Targets are fixed, so the per-step figure leaves out the reset-time generator call, which is timed on its own.
Relabelling throughput is ``KeyframeProgressReward.forward`` on a batch of stored transitions (best of the repeats).

Run: ``.venv/bin/python benchmarks/reward_overhead.py [--encoder-path outputs/.../encoder.pt] [--threads 1]``
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import kf_lab
import torch
import tyro
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, TransformedEnv

from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, load_checkpoint
from kf_torchrl.modules import GeneratorConfig, GeneratorTargets, KeyframeGenerator, TaskEmbedding
from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward, LatentEncoding

KEYS = ("image_latent", "wrist_image_latent")


@dataclass
class Config:
    """Keyframe reward overhead benchmark."""

    task: str = "petri_dish_delidding"
    """lab task"""
    encoder_path: Path | None = None
    """trained encoder checkpoint; an untrained one of the default architecture costs the same"""
    image_size: int = 256
    """front camera side"""
    wrist_image_size: int = 128
    """wrist camera side"""
    steps: int = 200
    """env steps per measurement"""
    repeats: int = 5
    """measurements of each env, alternated; the best of each is reported"""
    relabel_batch: int = 10_000
    """transitions per relabelling call"""
    threads: int = 1
    """torch CPU threads"""
    runtimes: tuple[str, ...] = ("torch", "onnxruntime")
    """LatentEncoder runtimes, each in a transformed env of its own"""


def seconds_per_step(env, actions: torch.Tensor) -> float:
    env.set_seed(0)
    td = env.reset()
    start = time.perf_counter()
    for action in actions:
        td = env.step(td.set("action", action))
        td = env.step_mdp(td) if not td["next", "done"].any() else env.reset()
    return (time.perf_counter() - start) / len(actions)


def main(cfg: Config) -> None:
    torch.set_num_threads(cfg.threads)
    autoencoder = load_checkpoint(cfg.encoder_path) if cfg.encoder_path else VQAutoencoder()
    encoders = {runtime: LatentEncoder(autoencoder, runtime=runtime) for runtime in cfg.runtimes}
    dim = autoencoder.latent_dim
    targets = TensorDict({key: torch.randn(8, dim) for key in KEYS})
    reward = KeyframeProgressReward.from_preset(cfg.task, FixedTargets(targets))
    make = lambda: GymEnv(kf_lab.ENV_IDS[cfg.task], image_size=cfg.image_size,  # noqa: E731
                          wrist_image_size=cfg.wrist_image_size)
    plain = make()
    transformed = {runtime: TransformedEnv(make(), Compose(LatentEncoding(encoder, latent_dims=(dim, dim)),
                                                           reward.clone()))
                   for runtime, encoder in encoders.items()}
    actions = torch.rand(cfg.steps, 7) * 2 - 1
    # Alternated, best of each: the host's speed drifts, and every env should see the same moments of it.
    base, full = float("inf"), dict.fromkeys(transformed, float("inf"))
    for _ in range(cfg.repeats):
        base = min(base, seconds_per_step(plain, actions))
        for runtime, env in transformed.items():
            full[runtime] = min(full[runtime], seconds_per_step(env, actions))

    generator = KeyframeGenerator(GeneratorConfig(latent_dims=(dim, dim)), TaskEmbedding(["task"]))
    source = GeneratorTargets(generator, "task", seed=0)
    reset = TensorDict({key: torch.randn(1, dim) for key in KEYS}, [1])
    start = time.perf_counter()
    for _ in range(10):
        source(reset.copy())
    sample = (time.perf_counter() - start) / 10

    n = cfg.relabel_batch
    batch = TensorDict({
        "keyframe_targets": TensorDict({key: torch.randn(n, 8, dim) for key in KEYS}, [n]),
        "keyframe_stage": torch.randint(0, 8, (n, 1)),
        "next": TensorDict({**{key: torch.randn(n, dim) for key in KEYS}, "reward": torch.zeros(n, 1),
                            "done": torch.zeros(n, 1, dtype=torch.bool),
                            "terminated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])
    relabeller, relabel = reward.clone(), 0.0
    for _ in range(cfg.repeats):  # best of the repeats: the first call also pays for allocating the outputs
        start = time.perf_counter()
        relabeller(batch)
        relabel = max(relabel, n / (time.perf_counter() - start))

    print(f"{cfg.task}, front {cfg.image_size}px + wrist {cfg.wrist_image_size}px, latent D = {dim} per view, "
          f"torch threads {torch.get_num_threads()}")
    print("| measure | value |\n|---|---|")
    print(f"| rendered env step (plain GymEnv) | {base * 1e3:.2f} ms |")
    for runtime, seconds in full.items():
        print(f"| with LatentEncoding ({runtime}) + KeyframeProgressReward | {seconds * 1e3:.2f} ms |")
        print(f"| overhead of encoding ({runtime}) + reward | {seconds / base - 1:+.1%} of a rendered step |")
    print(f"| generator sampling at reset (8 Euler steps) | {sample * 1e3:.1f} ms |")
    print(f"| offline relabelling | {relabel:,.0f} transitions/s |")
    plain.close()
    for env in transformed.values():
        env.close()


if __name__ == "__main__":
    main(tyro.cli(Config))
