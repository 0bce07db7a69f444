"""Per-step cost of encoding + keyframe reward, as a fraction of a rendered env step, and offline relabelling speed.

All envs are the same rendered lab task stepped with the same random actions in the same run: the plain TorchRL
``GymEnv``, and the same env with ``LatentEncoding`` (a VQ encoder, both views) and ``KeyframeProgressReward``, once
per encoder and runtime (several encoders, e.g. of other sizes, are measured side by side).
Targets are fixed, so the per-step figure leaves out the reset-time generator call, which is timed on its own.
The overhead is measured twice: as the difference of the envs' best whole-step times, and on the very same steps, as
the time a transformed env spends outside its Gym env's own ``_step`` less what the plain env spends there (median
of the repeats; this one leaves out the host's drift between runs). That one is then taken apart: the encoder on
each step's frames right after the plain env rendered them, and on the same frames again back to back (the render
leaves the core cold for it, so the two differ), the reward's own cost on one transition with warm caches, and
the rest: the transforms' bookkeeping, and what the cold caches add to the reward.
Relabelling throughput is ``KeyframeProgressReward.forward`` on a batch of stored transitions (best of the repeats).

Run: ``.venv/bin/python benchmarks/reward_overhead.py [--encoder-paths outputs/.../encoder.pt ...] [--threads 1]``
"""

from __future__ import annotations

import statistics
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
    encoder_paths: tuple[Path, ...] = ()
    """trained encoder checkpoints, each measured (with each runtime) in a transformed env of its own; none: an
    untrained one of the default architecture, which costs the same as a trained one"""
    image_size: int = 256
    """front camera side"""
    wrist_image_size: int = 128
    """wrist camera side"""
    steps: int = 200
    """env steps per measurement"""
    repeats: int = 5
    """measurements of each env, alternated; the best of each is reported (the median for the same-step figures)"""
    relabel_batch: int = 10_000
    """transitions per relabelling call"""
    threads: int = 1
    """torch CPU threads"""
    runtimes: tuple[str, ...] = ("torch", "onnxruntime")
    """LatentEncoder runtimes, each in a transformed env of its own"""


def seconds_per_step(env, actions: torch.Tensor) -> tuple[float, float]:
    """Per step: the whole ``env.step``, and the part of it spent inside the rendered Gym env's own ``_step``."""
    gym_env = env.base_env if isinstance(env, TransformedEnv) else env
    gym_step, inside = gym_env._step, 0.0  # the time inside the Gym env's _step, summed over the steps

    def timed_gym_step(tensordict):
        nonlocal inside
        start = time.perf_counter()
        out = gym_step(tensordict)
        inside += time.perf_counter() - start
        return out

    # Timed on this instance only, so the transforms' cost is measured on the very steps it is added to: two runs
    # a minute apart differ by more than the changes this benchmark has to judge.
    gym_env._step = timed_gym_step
    try:
        env.set_seed(0)
        td = env.reset()
        start = time.perf_counter()
        for action in actions:
            td = env.step(td.set("action", action))
            td = env.step_mdp(td) if not td["next", "done"].any() else env.reset()
        total = time.perf_counter() - start
    finally:
        del gym_env._step
    return total / len(actions), inside / len(actions)


def seconds_per_encoding(env, encoder: LatentEncoder, actions: torch.Tensor) -> tuple[float, float]:
    """Per call: ``encoder`` on each step's frames right after ``env`` rendered them, and on the last step's frames
    encoded again as many times back to back."""
    env.set_seed(0)
    td, after_step = env.reset(), 0.0
    for action in actions:
        td = env.step(td.set("action", action))
        frames = td["next"].select(*encoder.in_keys)
        start = time.perf_counter()
        encoder(frames)
        after_step += time.perf_counter() - start
        td = env.step_mdp(td) if not td["next", "done"].any() else env.reset()
    start = time.perf_counter()
    for _ in actions:
        encoder(frames)
    return after_step / len(actions), (time.perf_counter() - start) / len(actions)


def main(cfg: Config) -> None:
    torch.set_num_threads(cfg.threads)
    models = [load_checkpoint(path) for path in cfg.encoder_paths] or [VQAutoencoder()]
    # named by their channels: the cost depends on the architecture, not on the weights
    autoencoders = {"-".join(map(str, model.config.hidden_channels)) + " channels": model for model in models}
    dims = {model.latent_dim for model in models}
    if len(autoencoders) != len(models) or len(dims) != 1:
        raise ValueError(
            "give encoders of different channels (the cost does not depend on the weights) and one "
            f"latent size (the reward's targets); got {list(autoencoders)}, sizes {sorted(dims)}"
        )
    dim = dims.pop()
    encoders = {
        f"{name}, {runtime}": LatentEncoder(model, runtime=runtime)
        for name, model in autoencoders.items()
        for runtime in cfg.runtimes
    }
    targets = TensorDict({key: torch.randn(8, dim) for key in KEYS})
    reward = KeyframeProgressReward.from_preset(cfg.task, FixedTargets(targets))

    def make():
        return GymEnv(kf_lab.ENV_IDS[cfg.task], image_size=cfg.image_size, wrist_image_size=cfg.wrist_image_size)

    plain = make()
    transformed = {
        name: TransformedEnv(make(), Compose(LatentEncoding(encoder, latent_dims=(dim, dim)), reward.clone()))
        for name, encoder in encoders.items()
    }
    actions = torch.rand(cfg.steps, 7) * 2 - 1
    # Alternated, best of each: the host's speed drifts, and every env should see the same moments of it.
    base, full = float("inf"), dict.fromkeys(transformed, float("inf"))
    same_steps = {name: [] for name in transformed}  # per repeat: time outside the Gym step, less the plain env's
    after_step, alone = {name: [] for name in encoders}, {name: [] for name in encoders}
    for _ in range(cfg.repeats):
        plain_total, plain_inside = seconds_per_step(plain, actions)
        base = min(base, plain_total)
        for name, env in transformed.items():
            total, inside = seconds_per_step(env, actions)
            full[name] = min(full[name], total)
            same_steps[name].append((total - inside) - (plain_total - plain_inside))
            cold, warm = seconds_per_encoding(plain, encoders[name], actions)
            after_step[name].append(cold)
            alone[name].append(warm)

    generator = KeyframeGenerator(GeneratorConfig(latent_dims=(dim, dim)), TaskEmbedding(["task"]))
    source = GeneratorTargets(generator, "task", seed=0)
    reset = TensorDict({key: torch.randn(1, dim) for key in KEYS}, [1])
    start = time.perf_counter()
    for _ in range(10):
        source(reset.copy())
    sample = (time.perf_counter() - start) / 10

    n = cfg.relabel_batch
    batch = TensorDict(
        {
            "keyframe_targets": TensorDict({key: torch.randn(n, 8, dim) for key in KEYS}, [n]),
            "keyframe_stage": torch.randint(0, 8, (n, 1)),
            "next": TensorDict(
                {
                    **{key: torch.randn(n, dim) for key in KEYS},
                    "reward": torch.zeros(n, 1),
                    "done": torch.zeros(n, 1, dtype=torch.bool),
                    "terminated": torch.zeros(n, 1, dtype=torch.bool),
                },
                [n],
            ),
        },
        [n],
    )
    relabeller, relabel = reward.clone(), 0.0
    for _ in range(cfg.repeats):  # best of the repeats: the first call also pays for allocating the outputs
        start = time.perf_counter()
        relabeller(batch)
        relabel = max(relabel, n / (time.perf_counter() - start))
    # The reward's own cost per env step: the same rule on one transition at a time.
    one, reward_step = batch[:1], float("inf")
    for _ in range(cfg.repeats):
        start = time.perf_counter()
        for _ in actions:
            relabeller(one)
        reward_step = min(reward_step, (time.perf_counter() - start) / len(actions))

    print(
        f"{cfg.task}, front {cfg.image_size}px + wrist {cfg.wrist_image_size}px, latent D = {dim} per view, "
        f"torch threads {torch.get_num_threads()}"
    )
    print("| measure | value |\n|---|---|")
    print(f"| rendered env step (plain GymEnv) | {base * 1e3:.2f} ms |")
    print(f"| reward alone, per step (one transition, caches warm) | {reward_step * 1e3:.2f} ms |")
    for name, seconds in full.items():
        print(f"| with LatentEncoding ({name}) + KeyframeProgressReward | {seconds * 1e3:.2f} ms |")
        print(f"| overhead of encoding ({name}) + reward | {seconds / base - 1:+.1%} of a rendered step |")
        added, cold, warm = (statistics.median(values[name]) for values in (same_steps, after_step, alone))
        print(
            f"| the same, timed on the same steps ({name}; median) | {added * 1e3:.2f} ms, "
            f"{added / base:+.1%} of a rendered step |"
        )
        print(
            f"| of which: encoding ({name}) right after a step / the same frames back to back (median) | "
            f"{cold * 1e3:.2f} / {warm * 1e3:.2f} ms |"
        )
        print(
            f"| of which: the rest, bookkeeping and the reward's cost beyond its warm-cache figure ({name}) | "
            f"{(added - cold - reward_step) * 1e3:.2f} ms |"
        )
    print(f"| generator sampling at reset (8 Euler steps) | {sample * 1e3:.1f} ms |")
    print(f"| offline relabelling | {relabel:,.0f} transitions/s |")
    plain.close()
    for env in transformed.values():
        env.close()


if __name__ == "__main__":
    main(tyro.cli(Config))
