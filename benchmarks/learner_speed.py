"""Learner speed: actor + critic updates per second at batch 256, ConRFTLoss next to TorchRL's SACLoss.

Both learners use the default networks of the online recipe (``LatentBackbone`` over the two views' VQ latents,
8 x 8 x 8 grids pooled 2 x 2 to 128-d as the recipe stores them, proprioception and a 64-d task vector; 256-256
heads; two critics) on the same random batches, one fused Adam step over actor and critic per update, and soft
target updates. SAC's actor is the same backbone and head with a TanhNormal output (``make_gaussian_actor``); its
critic is one member of the same width, which ``SACLoss`` turns into an ensemble of two with ``torch.vmap`` (the
recipe's ``--loss sac``). Goal: ConRFT at least 200 updates/s, and no slower than SAC.

Run: ``.venv/bin/python benchmarks/learner_speed.py [--updates 300] [--threads 2]``
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
import tyro
from tensordict import TensorDict
from torchrl.objectives import SACLoss, SoftUpdate

from kf_torchrl.modules import ConsistencyActor, EnsembleCritic, LatentBackbone, make_gaussian_actor
from kf_torchrl.objectives import ConRFTLoss

PROPRIO, TASK, ACTION = 7, 64, 7


@dataclass
class Config:
    updates: int = 300
    """timed updates per learner (after 20 warm-up updates)"""
    batch_size: int = 256
    threads: int = 2
    """torch CPU threads"""
    repeats: int = 3
    """timings per learner; the best is reported"""
    hidden: tuple[int, ...] = (256, 256)
    """actor head and critic widths (the online recipe's default)"""
    pool: int = 2
    """VQ grid cells pooled on a side (the online recipe's default): latents of 8 * (8 / pool)^2 dims"""

    @property
    def latent_dim(self) -> int:
        return 8 * (8 // self.pool) ** 2


def backbone(cfg: Config) -> LatentBackbone:
    return LatentBackbone(latent_dims=(cfg.latent_dim,) * 2, proprio_dim=PROPRIO, task_vector=torch.randn(TASK))


def random_batch(size: int, latent: int) -> TensorDict:
    def observation():
        return {
            "image_latent": torch.randn(size, latent),
            "wrist_image_latent": torch.randn(size, latent),
            "proprio": torch.randn(size, PROPRIO),
        }

    return TensorDict(
        {
            **observation(),
            "action": torch.rand(size, ACTION) * 2 - 1,
            "next": {
                **observation(),
                "reward": torch.randn(size, 1),
                "done": torch.zeros(size, 1, dtype=torch.bool),
                "terminated": torch.zeros(size, 1, dtype=torch.bool),
            },
        },
        [size],
    )


def conrft_learner(cfg: Config):
    loss = ConRFTLoss(
        ConsistencyActor(backbone(cfg), ACTION, hidden=cfg.hidden),
        EnsembleCritic(backbone(cfg), ACTION, num_critics=2, hidden=cfg.hidden),
    )
    return loss, ("loss_actor", "loss_qvalue")


def sac_learner(cfg: Config):
    critic = EnsembleCritic(backbone(cfg), ACTION, num_critics=1, hidden=cfg.hidden)  # SACLoss makes two copies
    loss = SACLoss(
        make_gaussian_actor(backbone(cfg), ACTION, hidden=cfg.hidden),
        critic,
        num_qvalue_nets=2,
        target_entropy=-float(ACTION),
    )
    loss.make_value_estimator(gamma=0.97)
    return loss, ("loss_actor", "loss_qvalue", "loss_alpha")


def updates_per_second(make, cfg: Config) -> float:
    loss, terms = make(cfg)
    updater = SoftUpdate(loss, tau=0.005)
    optimiser = torch.optim.Adam(loss.parameters(), lr=3e-4, fused=True)  # fused: one kernel for all parameters
    batches = [random_batch(cfg.batch_size, cfg.latent_dim) for _ in range(8)]

    def update(i):
        out = loss(batches[i % len(batches)])
        optimiser.zero_grad(set_to_none=True)
        sum(out[t] for t in terms).backward()
        optimiser.step()
        updater.step()

    for i in range(20):
        update(i)
    best = 0.0
    for _ in range(cfg.repeats):
        start = time.perf_counter()
        for i in range(cfg.updates):
            update(i)
        best = max(best, cfg.updates / (time.perf_counter() - start))
    return best


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    results = {"ConRFTLoss": updates_per_second(conrft_learner, cfg), "SACLoss": updates_per_second(sac_learner, cfg)}
    print(
        f"batch {cfg.batch_size}, hidden {cfg.hidden}, pool {cfg.pool}, {cfg.threads} threads, best of "
        f"{cfg.repeats} x {cfg.updates} updates"
    )
    for name, rate in results.items():
        print(f"  {name:11s} {rate:7.1f} updates/s")
    print(f"  ratio ConRFT / SAC: {results['ConRFTLoss'] / results['SACLoss']:.2f}")
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
