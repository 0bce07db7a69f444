"""Calibrates the lab tasks' difficulty: scripted-demonstrator success per noise level, and plain state-based BC.

A task that behaviour cloning already solves from 20 imperfect demos cannot tell methods apart. For every task this
recipe measures (state-only, so it runs in minutes on a CPU):

1. the scripted expert's success at each demonstrator noise level (the non-expert pauses and detours included
   for every level above zero);
2. the success of plain BC, an MLP from (proprio, object_state) to action trained with MSE on ``demos``
   non-expert demonstrations, evaluated on held-out seeds.

Run: ``.venv/bin/python recipes/calibrate_difficulty.py [--demos 20] [--eval-episodes 50]``
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from kf_recipes.commands import recipe_cli
from kf_torchrl._validation import positive_int
from kf_torchrl.record import markdown_table, save_results


@dataclass
class Config:
    """Difficulty calibration of the lab tasks."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    """tasks to calibrate (the paper's four by default)"""
    noise_levels: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2)
    """demonstrator jitter levels (fraction of the action range); 0.15 is the default non-expert"""
    expert_episodes: int = 50
    """episodes per noise level"""
    demos: int = 20
    """non-expert demonstrations BC learns from"""
    bc_steps: int = 3000
    """BC gradient steps"""
    eval_episodes: int = 50
    """held-out episodes BC is evaluated on"""
    seed: int = 0
    """seed of the evaluation episodes (demos use seed + 10000 onwards) and of BC's initialisation"""
    output_dir: Path = field(default_factory=lambda: Path("outputs/calibration"))
    """where the table goes"""

    def __post_init__(self):
        if not set(self.tasks) <= set(kf_lab.TASK_NAMES):
            raise ValueError(f"unknown tasks {sorted(set(self.tasks) - set(kf_lab.TASK_NAMES))}")
        for name in ("expert_episodes", "demos", "bc_steps", "eval_episodes"):
            positive_int(name, getattr(self, name))


def demonstrator(noise: float) -> kf_lab.ExpertConfig:
    """The non-expert's pauses and detours with the given jitter; zero noise is the clean expert."""
    return kf_lab.EXPERT if noise == 0 else dataclasses.replace(kf_lab.NON_EXPERT, noise=noise)


def flat_observation(obs: dict) -> np.ndarray:
    return np.concatenate([obs["proprio"], obs["object_state"]])


def expert_success(env, noise: float, episodes: int, seed: int) -> float:
    expert = kf_lab.ScriptedExpert(env, demonstrator(noise))
    return float(np.mean([kf_lab.run_expert_episode(env, expert, seed + i).success for i in range(episodes)]))


def collect_demos(env, count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation-action pairs of ``count`` non-expert episodes (failed ones included, as a human's would be)."""
    expert = kf_lab.ScriptedExpert(env, "non_expert")
    observations, actions = [], []
    for i in range(count):
        episode = kf_lab.run_expert_episode(env, expert, seed + i)
        observations += [flat_observation(obs) for obs in episode.observations[:-1]]
        actions += episode.actions
    return torch.as_tensor(np.stack(observations)), torch.as_tensor(np.stack(actions))


def train_bc(observations: torch.Tensor, actions: torch.Tensor, steps: int, seed: int) -> nn.Module:
    """An MLP policy with observation normalisation built in, fitted by MSE."""
    torch.manual_seed(seed)
    mean, std = observations.mean(0), observations.std(0) + 1e-6
    normalise = nn.Linear(observations.shape[1], observations.shape[1])
    with torch.no_grad():
        normalise.weight.copy_(torch.diag(1 / std))
        normalise.bias.copy_(-mean / std)
    normalise.requires_grad_(False)
    mlp = nn.Sequential(
        nn.Linear(observations.shape[1], 256),
        nn.ReLU(),
        nn.Linear(256, 256),
        nn.ReLU(),
        nn.Linear(256, actions.shape[1]),
        nn.Tanh(),
    )
    optimiser = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    policy = nn.Sequential(normalise, mlp)
    for _ in range(steps):
        batch = torch.randint(0, len(actions), (256,))
        loss = (policy(observations[batch]) - actions[batch]).pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return policy.eval()


@torch.no_grad()
def bc_success(env, policy: nn.Module, episodes: int, seed: int) -> float:
    successes = []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        for _ in range(env.unwrapped.task.max_episode_steps):
            action = policy(torch.as_tensor(flat_observation(obs))).numpy()
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        successes.append(bool(info["is_success"]))
    return float(np.mean(successes))


def main(cfg: Config) -> dict:
    results = {}
    for task in tqdm(cfg.tasks, desc="tasks"):
        env = gym.make(kf_lab.ENV_IDS[task], obs_mode="state")
        row = {
            f"expert@{noise:g}": expert_success(env, noise, cfg.expert_episodes, cfg.seed) for noise in cfg.noise_levels
        }
        observations, actions = collect_demos(env, cfg.demos, cfg.seed + 10_000)
        policy = train_bc(observations, actions, cfg.bc_steps, cfg.seed)
        row[f"BC ({cfg.demos} demos)"] = bc_success(env, policy, cfg.eval_episodes, cfg.seed)
        results[task] = row
        env.close()

    columns = list(next(iter(results.values())))
    table = markdown_table(["task", *columns], [[task, *(row[c] for c in columns)] for task, row in results.items()])
    save_results(cfg.output_dir, "calibration", table, results)
    print(
        f"\nSuccess rates (expert: {cfg.expert_episodes} episodes per noise level; BC: {cfg.eval_episodes} "
        f"held-out episodes):\n{table}"
    )
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
