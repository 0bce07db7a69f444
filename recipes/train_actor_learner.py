"""HIL-ConRFT online training split as a real robot runs it: the learner in a Ray actor, the robot loop here.

The learner process (a GPU box on a real setup) holds what ``train_online`` builds for learning: the loss and its
networks, the optimiser, the demo/online replay filled with the relabelled demos; it pre-trains on the demos, then
updates continuously and publishes the actor's weights. This process plays the robot's computer: the lab env with
the frozen encoder and the reward, the consistency actor behind the scripted intervener, a TorchRL ``Collector``;
every batch goes to the learner as a non-blocking Ray call and new weights are polled every few batches
(``kf_torchrl.distributed``). The robot keeps acting on its last weights if the learner is slow or dies, and
saves whatever it could not deliver.

Differences from ``train_online``: the offline stage is plain learner updates on demo batches (the full loss,
not its BC-only warm-up), there is no Q-weight ramp, and the final evaluation uses the robot's latest weights
(not the EMA actor's). Both processes run on this machine unless ``--ray-address`` names a cluster (every node
then needs this repository and its environment at the same path).

Run: ``kf-train-actor-learner --online.task petri_dish_delidding --frames 2000``
(demos, encoder and generator default to those ``kf-pipeline`` makes).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import kf_lab

import torch
from torchrl.objectives import SoftUpdate

from kf_recipes import factories
from kf_recipes.commands import recipe_cli
from kf_recipes.factories import OnlineConfig
from kf_torchrl._validation import positive_int
from kf_torchrl.data import DemoOnlineReplay
from kf_torchrl.distributed import ActorConfig, ActorLoop, LearnerComponents, launch_learner
from kf_torchrl.distributed.ray_learner import require_ray
from kf_torchrl.hil import InterventionPolicy
from kf_torchrl.record import EpisodeLog, Loggers, markdown_table, save_results


@dataclass
class Config:
    """HIL-ConRFT with the learner in its own (Ray) process."""

    online: OnlineConfig = field(
        default_factory=lambda: OnlineConfig(offline_updates=1000, final_eval_episodes=10, wandb=False)
    )
    """task, paths, networks, loss, replay, reward and evaluation, as train_online reads them"""
    frames: int = 2000
    """robot env steps"""
    actor: ActorConfig = field(
        default_factory=lambda: ActorConfig(frames_per_batch=50, poll_every=100, poll_timeout_s=0.05)
    )
    """batches, weight polls, in-flight cap, the robot's backlog bound, retries"""
    updates_per_publish: int = 50
    """learner updates between two weight publications"""
    keep_update_ratio: bool = True
    """hold the learner to train_online's updates_per_frame per robot step received (false: as fast as it can)"""
    min_transitions: int = 0
    """online transitions the learner waits for before its online updates (it pre-trains on demos first)"""
    learner_cpus: float = 1
    learner_gpus: float = 0
    """GPUs for the learner (its factory then puts the networks on cuda)"""
    ray_address: str | None = None
    """a Ray cluster to join (default: a local one of 2 CPUs started for this run)"""
    output_dir: Path | None = None
    """default outputs/actor_learner/<task>/<reward>_seed<seed>"""

    def __post_init__(self):
        positive_int("frames", self.frames)
        positive_int("updates_per_publish", self.updates_per_publish)
        positive_int("min_transitions", self.min_transitions, minimum=0)
        if self.online.crm:  # the Ray learner samples its batches itself (kf_torchrl.distributed.Learner)
            raise ValueError("crm is not supported by the actor/learner split yet: use train_online")
        self.output_dir = self.output_dir or (
            Path("outputs/actor_learner") / self.online.task / f"{self.online.reward}_seed{self.online.seed}"
        )
        # Absolute: the learner's process reads the inputs and writes its checkpoint, maybe from another folder.
        self.online = replace(
            self.online, output_dir=self.output_dir.absolute(), run_dir=self.online.run_dir.absolute()
        )


def make_learner_components(cfg: OnlineConfig, device: str) -> LearnerComponents:
    """Runs in the learner's process: train_online's networks, loss, optimiser and replay, with the demos."""
    torch.manual_seed(cfg.seed)
    encoder, generator, extra, demos, task_vector = factories.load_inputs(cfg)
    actor, loss = factories.make_learner(cfg, encoder, task_vector, generator.config.horizon)
    loss = loss.to(device)
    replay_rows = factories.demo_buffer_rows(
        demos, encoder, factories.make_reward(cfg, generator, extra, seed=cfg.seed), cfg
    )
    replay = DemoOnlineReplay(
        demo_capacity=len(replay_rows) + cfg.online_capacity,
        online_capacity=cfg.online_capacity,
        demo_fraction=cfg.demo_fraction,
        batch_size=cfg.batch_size,
    )
    replay.add_demos(replay_rows.exclude("mc_return"))
    return LearnerComponents(
        loss, torch.optim.Adam(loss.parameters(), lr=cfg.lr), replay, actor, SoftUpdate(loss, tau=cfg.tau)
    )


def make_robot(cfg: OnlineConfig):
    """This process's side: the env (encoder and reward transforms run on the robot), the actor, the policy the
    env runs (the actor behind the scripted intervener), the intervener and an evaluation env."""
    encoder, generator, extra, demos, task_vector = factories.load_inputs(cfg)
    sizes = demos.camera_sizes
    env = factories.make_env(cfg, encoder, factories.make_reward(cfg, generator, extra, seed=cfg.seed), sizes)
    env.set_seed(10_000 + 1000 * cfg.seed)
    actor, _ = factories.make_learner(cfg, encoder, task_vector, generator.config.horizon)  # weights: the learner's
    intervener = factories.make_intervener(cfg, env)
    bound = torch.ones(kf_lab.conventions.ACTION_DIM)
    policy = InterventionPolicy(actor, intervener, low=-bound, high=bound)
    eval_env = factories.make_evaluation_env(cfg, encoder, generator, extra, sizes)
    return env, actor, policy, intervener, eval_env


def start_learner(cfg: Config, ray):
    """The learner, built in its own process and pre-trained on the demos, then updating for as long as the robot
    acts; returns it and its running ``run`` call."""
    online = cfg.online
    device = "cuda" if cfg.learner_gpus else "cpu"
    learner = launch_learner(
        partial(make_learner_components, online, device),
        num_cpus=cfg.learner_cpus,
        num_gpus=cfg.learner_gpus,
        min_transitions=cfg.min_transitions,
    )
    started = time.perf_counter()
    offline_updates = ray.get(learner.update.remote(online.offline_updates))
    print(f"learner: {offline_updates} offline updates on demos in {time.perf_counter() - started:.0f} s")
    training = learner.run.remote(
        updates_per_publish=cfg.updates_per_publish,
        max_updates_per_transition=(online.updates_per_frame if cfg.keep_update_ratio else None),
    )
    return learner, training


def act(cfg: Config, learner, env, policy, episodes: EpisodeLog):
    """The robot's loop: act, send each batch to the learner, poll its weights; logs per batch. Returns the loop's
    final report and the minutes it took; transitions it could not deliver are kept under ``undelivered``."""
    online = cfg.online
    name = f"{online.task}__{online.reward}__actor_learner__{online.seed}"
    loggers = Loggers(online.output_dir, name, factories.settings(online) if online.wandb else None)
    started = time.perf_counter()
    actor_config = replace(cfg.actor, weights_submodule="policy")
    with ActorLoop(env, policy, learner, actor_config, send_keys=factories.stored_keys(online)) as loop:
        while loop.report.steps < cfg.frames:
            batch = loop.step().reshape(-1)
            report = loop.report
            episodes.add(batch, report.steps - batch.numel(), time.perf_counter() - started)
            row = {
                "train/intervention_rate": batch["intervened"].float().mean().item(),
                "robot/weights_version": report.weights_version,
                "robot/kept": report.kept,
                "robot/dropped": report.dropped,
                "time/seconds": time.perf_counter() - started,
            }
            loggers.log(row, report.steps)
        report = loop.finish(timeout_s=60)
        kept = loop.kept_transitions()
        if kept is not None:  # nowhere else: keep them for a learner that comes back
            kept.memmap(cfg.output_dir / "undelivered")
    print(
        f"robot: {report.steps} steps, {report.delivered} delivered, {report.kept} kept, {report.dropped} "
        f"dropped, acting on weights version {report.weights_version} ({report.weight_loads} loads)"
    )
    return report, (time.perf_counter() - started) / 60


def stop_learner(online: OnlineConfig, ray, learner, training, report) -> dict:
    """Stops the learner and checkpoints it, where it can still be reached; returns its stats."""
    if not report.learner_reachable:
        return {}
    ray.get(learner.stop.remote())
    ray.get(training)
    ray.get(learner.save.remote(online.output_dir / "learner_checkpoint"))
    return ray.get(learner.stats.remote())


def main(cfg: Config) -> dict:
    ray = require_ray()  # the sweep extra: pip install -e ".[sweep]"
    online = cfg.online
    torch.set_num_threads(online.threads)
    torch.manual_seed(online.seed)
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    environment = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    ray.init(
        address=cfg.ray_address or "local",
        num_cpus=None if cfg.ray_address else 2,
        log_to_driver=False,
        include_dashboard=False,
        runtime_env={"env_vars": environment},
    )
    episodes = EpisodeLog()
    try:
        learner, training = start_learner(cfg, ray)
        env, actor, policy, intervener, eval_env = make_robot(online)
        report, robot_minutes = act(cfg, learner, env, policy, episodes)
        stats = stop_learner(online, ray, learner, training, report)
        result = factories.final_evaluation(online, eval_env, actor)  # the robot's last weights
        eval_env.close()
    finally:
        ray.shutdown()

    summary = {
        "task": online.task,
        "reward": online.reward,
        "seed": online.seed,
        "frames": report.steps,
        "delivered": report.delivered,
        "kept": report.kept,
        "dropped": report.dropped,
        "weights_version": report.weights_version,
        "learner_updates": stats.get("updates_done"),
        "final_success_rate": result["success_rate"],
        "final_episode_length": result["episode_length"],
        "final_eval_episodes": online.final_eval_episodes,
        "final_failed_episodes": result["failed_episodes"],
        "intervention_reasons": dict(intervener.reasons),
        "robot_minutes": robot_minutes,
    }
    table = markdown_table(
        ["task", "env steps", "learner updates", f"success ({online.final_eval_episodes} eval)", "episode length"],
        [[online.task, report.steps, stats.get("updates_done", "?"), result["success_rate"], result["episode_length"]]],
    )
    save_results(cfg.output_dir, "summary", table, summary)
    (cfg.output_dir / "episodes.json").write_text(json.dumps(episodes.rows))
    print(f"\n{table}\n\nlogs and learner checkpoint in {cfg.output_dir}")
    return summary


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
