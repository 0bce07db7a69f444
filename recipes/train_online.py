"""HIL-ConRFT online training on a lab task: the paper's Algorithm 1, end to end.

Loads the demos, the frozen encoder and the keyframe generator; builds the lab env with ``LatentEncoding`` and the
reward (``KeyframeProgressReward`` with generated targets, or ``SparseSuccessReward``); fills the demo buffer with
the demos (rewards relabelled by the same transform); optionally pre-trains on demos alone (BC term and a critic
warm-up); then collects with a TorchRL ``Collector`` through an ``InterventionPolicy`` (the scripted expert takes
over when the policy stalls or heads for a failure), routes interventions to the demo buffer, and updates actor and
critic on 50/50 demo/online batches. Evaluates in deterministic mode on held-out seeds, logs success rate,
intervention rate and episode length against env steps and wall-clock time (CSV, plus wandb offline), checkpoints
(networks, optimiser, both buffers, counters) and resumes with ``--resume``.

``main`` reads in four stages: start or resume, the offline stage, the online stage, finish. The settings and
factories live in ``factories.py`` beside this script (the other online recipes assemble the same pieces).

Run: ``kf-train-online --task petri_dish_delidding [--reward sparse] [--frames 24000]`` (or
``.venv/bin/python recipes/train_online.py ...``; demos, encoder and generator default to those ``kf-pipeline``
makes). ``--config <run>/settings.json`` repeats a recorded run's settings.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import kf_lab

import torch
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint, GlobalRNGState
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.objectives import SoftUpdate
from tqdm import tqdm

from kf_recipes import factories
from kf_recipes.commands import recipe_cli
from kf_recipes.factories import OnlineConfig
from kf_torchrl.data import DemoOnlineReplay
from kf_torchrl.evaluation import evaluate
from kf_torchrl.hil import InterventionPolicy
from kf_torchrl.record import EpisodeLog, Loggers, markdown_table, plot_curves, save_results
from kf_torchrl.runs import sigterm_raises


@dataclass
class Run:
    """What a run holds between its stages."""

    cfg: OnlineConfig
    actor: torch.nn.Module
    loss: torch.nn.Module
    optimiser: torch.optim.Optimizer
    updater: SoftUpdate
    replay: DemoOnlineReplay
    demo_rows: TensorDict
    checkpoint: Checkpoint
    env: TransformedEnv
    eval_env: TransformedEnv
    eval_weights: object
    loggers: Loggers
    episodes: EpisodeLog
    started: float
    progress: dict = field(
        default_factory=lambda: {
            "frames": 0,
            "updates": 0,
            "episodes": 0,
            "takeovers": 0,
            "seconds": 0.0,
            "offline_done": False,
        }
    )

    def save(self) -> None:
        """The checkpoint, then the logs, then ``progress.json`` last: it marks the save complete."""
        out = self.cfg.output_dir
        self.checkpoint.save(out / "checkpoint")
        (out / "history.json").write_text(json.dumps(self.loggers.history))
        (out / "episodes.json").write_text(json.dumps(self.episodes.rows))
        (out / "progress.json").write_text(json.dumps(self.progress))

    def relabel(self, batch: TensorDict) -> TensorDict:
        """With ``crm``, the batch's rows relabelled under machine states drawn uniformly (the reward transform's
        ``relabel_machine_state``); else the batch as sampled."""
        return self.env.transform[-1].relabel_machine_state(batch) if self.cfg.crm else batch

    def update(self, batch: TensorDict) -> TensorDict:
        """One gradient step on every ``loss_*`` of the loss (on the batch ``relabel`` gives), and the target
        networks' soft update."""
        out = self.loss(self.relabel(batch))
        self.step(sum(value for key, value in out.items() if key.startswith("loss_")))
        return out

    def step(self, total: torch.Tensor) -> None:
        self.optimiser.zero_grad(set_to_none=True)
        total.backward()
        self.optimiser.step()
        self.updater.step()
        self.progress["updates"] += 1

    def evaluate(self) -> dict:
        """The periodic evaluation: ``eval_episodes`` on the run's first held-out seeds."""
        return evaluate(
            self.eval_env,
            self.actor,
            self.cfg.eval_episodes,
            factories.evaluation_seeds(self.cfg.seed)[0],
            kf_lab.TASKS[self.cfg.task].max_episode_steps,
            self.eval_weights,
        )


def start_or_resume(cfg: OnlineConfig) -> Run:
    """Checks or records the settings, builds the learner, the replay (demos added) and the envs, and loads the
    checkpoint and logs of a run being resumed."""
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path, settings_path = cfg.output_dir / "checkpoint", cfg.output_dir / "settings.json"
    resuming = cfg.resume and checkpoint_path.exists()
    if resuming and not settings_path.exists():
        raise ValueError(
            f"{cfg.output_dir} holds a checkpoint but no settings.json, so nothing shows it was made "
            "with these settings: delete it to start afresh or pick another --output-dir"
        )
    recorded = factories.settings(cfg)  # hashes the inputs once: the check, settings.json and wandb read it
    if resuming:
        factories.check_resumable(cfg, json.loads(settings_path.read_text()), current=recorded)
    else:
        settings_path.write_text(json.dumps(recorded, indent=1))
    encoder, generator, extra, demos, task_vector = factories.load_inputs(cfg)
    actor, loss = factories.make_learner(cfg, encoder, task_vector, generator.config.horizon)
    optimiser = torch.optim.Adam(loss.parameters(), lr=cfg.lr, fused=True)
    reward = factories.make_reward(cfg, generator, extra, seed=cfg.seed)
    demo_rows = factories.demo_buffer_rows(demos, encoder, reward, cfg)
    # Capacities fixed by the config, not by --frames, so a run resumed with a larger budget loads its buffers.
    replay = DemoOnlineReplay(
        demo_capacity=len(demo_rows) + cfg.online_capacity,
        online_capacity=cfg.online_capacity,
        demo_fraction=cfg.demo_fraction,
        batch_size=cfg.batch_size,
    )
    env = factories.make_env(cfg, encoder, reward, demos.camera_sizes)
    # One robot serves one client: its evaluations run on the training env, between collector batches.
    eval_env = (
        env
        if cfg.robot_port is not None
        else factories.make_evaluation_env(cfg, encoder, generator, extra, demos.camera_sizes)
    )
    name = f"{cfg.task}__{cfg.reward}__{cfg.targets}__{cfg.loss}__{cfg.seed}"
    run = Run(
        cfg,
        actor,
        loss,
        optimiser,
        SoftUpdate(loss, tau=cfg.tau),
        replay,
        demo_rows,
        Checkpoint(loss=loss, optimiser=optimiser, replay=replay, rng=GlobalRNGState()),
        env,
        eval_env,
        factories.evaluation_weights(cfg, loss),
        Loggers(cfg.output_dir, name, recorded if cfg.wandb else None),
        EpisodeLog(),
        0.0,
    )
    if resuming:
        run.checkpoint.load(checkpoint_path)
        run.progress.update(json.loads((cfg.output_dir / "progress.json").read_text()))
        print(
            f"resumed from {checkpoint_path} at {run.progress['frames']} env steps, {run.progress['updates']} updates"
        )
    else:
        replay.add_demos(demo_rows.exclude("mc_return"))
    if run.progress["frames"] or run.progress["offline_done"]:  # resumed: the figure covers the whole run
        run.loggers.history = json.loads((cfg.output_dir / "history.json").read_text())
        run.episodes.rows = json.loads((cfg.output_dir / "episodes.json").read_text())
    run.started = time.perf_counter() - run.progress["seconds"]
    return run


def offline_stage(run: Run) -> None:
    """Imitation and a critic warm-up (Cal-QL with ``calql_weight``) on demo rows only, then an evaluation; none
    for SAC (HIL-SERL starts from scratch), and none again once done."""
    cfg, loss = run.cfg, run.loss
    if run.progress["offline_done"] or not cfg.offline_updates or cfg.loss == "sac":
        return
    rows = run.demo_rows.set("from_demo", torch.ones(len(run.demo_rows), dtype=torch.bool))
    for _ in tqdm(range(cfg.offline_updates), desc="offline (demos)"):  # with mc_return, which Cal-QL reads
        batch = run.relabel(rows[torch.randint(len(rows), (cfg.batch_size,))])
        actor_loss, metrics = loss.actor_loss(batch, q_weight=0.0)  # the BC term alone
        if loss.has_critic:
            qvalue_loss, critic_metrics = loss.qvalue_loss(batch, calql_weight=cfg.calql_weight)
            actor_loss, metrics = actor_loss + qvalue_loss, metrics | critic_metrics
        run.step(actor_loss)
    result = run.evaluate()
    run.loggers.log(
        {
            "eval/success_rate": result["success_rate"],
            "eval/episode_length": result["episode_length"],
            "train/bc_loss": float(metrics["bc_loss"]),
            "time/seconds": time.perf_counter() - run.started,
            **({"train/calql_loss": float(metrics["calql_loss"])} if "calql_loss" in metrics else {}),
        },
        0,
    )
    print(f"after {cfg.offline_updates} offline updates: eval success {result['success_rate']:.2f}")
    run.progress["offline_done"] = True
    run.progress["seconds"] = time.perf_counter() - run.started  # a resumed run's clock includes the offline stage
    run.save()


def log_batch(run: Run, batch: TensorDict, intervener, takeovers_before: int) -> dict:
    """Counts a collector batch (frames, episodes, takeovers) and gives its training row; the intervener counts
    its takeovers from zero in each invocation, a resumed run's from ``takeovers_before``."""
    run.progress["frames"] += batch.numel()
    run.episodes.add(batch, run.progress["frames"] - batch.numel(), time.perf_counter() - run.started)
    done = batch["next", "done"].squeeze(-1)
    row = {
        "train/intervention_rate": batch["intervened"].float().mean().item(),
        "time/seconds": time.perf_counter() - run.started,
    }
    if done.any():
        row["train/episode_length"] = batch["next", "step_count"][done].float().mean().item()
        row["train/success"] = batch["next", "is_success"][done].float().mean().item()
        run.progress["episodes"] += int(done.sum())
    run.progress["takeovers"] = takeovers_before + sum(getattr(intervener, "reasons", {}).values())
    row["train/takeovers"] = run.progress["takeovers"]
    return row


def online_stage(run: Run) -> dict:
    """Collects through the intervention policy, updates on demo/online batches, evaluates and checkpoints on
    schedule; any exit (Ctrl-C, SIGTERM, a robot that stops answering) saves first. Returns the intervener's
    takeover reasons."""
    cfg, progress = run.cfg, run.progress
    intervener = factories.make_intervener(cfg, run.env)
    bound = torch.ones(kf_lab.conventions.ACTION_DIM)
    policy = InterventionPolicy(run.actor, intervener, low=-bound, high=bound)
    run.env.set_seed(10_000 + 1000 * cfg.seed + progress["frames"])
    remaining = cfg.frames - progress["frames"]
    collector = Collector(
        run.env, policy, frames_per_batch=cfg.frames_per_batch, total_frames=max(remaining, cfg.frames_per_batch)
    )
    next_eval = (progress["frames"] // cfg.eval_every + 1) * cfg.eval_every
    next_checkpoint = (progress["frames"] // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    bar = tqdm(total=cfg.frames, initial=progress["frames"], desc=f"online ({cfg.reward} reward)")
    takeovers_before = progress["takeovers"]
    with sigterm_raises():  # a stopped run saves too
        try:
            for batch in collector if remaining > 0 else []:
                batch = batch.reshape(-1)
                run.replay.extend(batch.select(*factories.stored_keys(cfg)))
                bar.update(batch.numel())
                row = log_batch(run, batch, intervener, takeovers_before)
                if cfg.loss == "conrft":  # the Q weight's warm-up schedule
                    run.loss.q_weight = factories.q_weight_at(progress["frames"], cfg)
                for _ in range(int(round(cfg.updates_per_frame * batch.numel()))):
                    out = run.update(run.replay.sample())
                row.update(
                    {f"train/{key}": out[key].item() for key in ("loss_qvalue", "bc_loss", "q_policy") if key in out}
                )
                row["train/updates"] = progress["updates"]
                if progress["frames"] >= next_eval:
                    result = run.evaluate()
                    if run.eval_env is run.env:  # the evaluation moved the robot: the collector starts a new episode
                        collector.reset()
                    row.update(
                        {"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"]}
                    )
                    bar.set_postfix(success=result["success_rate"], interventions=row["train/intervention_rate"])
                    next_eval += cfg.eval_every
                run.loggers.log(row, progress["frames"])
                progress["seconds"] = time.perf_counter() - run.started
                if progress["frames"] >= next_checkpoint:
                    run.save()
                    next_checkpoint += cfg.checkpoint_every
                if progress["frames"] >= cfg.frames:
                    break
        except BaseException:  # keep every transition the buffers hold
            run.save()
            raise
        finally:
            collector.shutdown()
    bar.close()
    run.save()
    return dict(getattr(intervener, "reasons", {}))


def finish(run: Run, intervention_reasons: dict) -> dict:
    """The final evaluation (and its video), the summary table, the logs and the learning-curve figure."""
    cfg, progress = run.cfg, run.progress
    video = cfg.output_dir / "eval_episode.gif" if cfg.video else None
    result = factories.final_evaluation(cfg, run.eval_env, run.actor, run.eval_weights, video)
    minutes = (time.perf_counter() - run.started) / 60
    run.loggers.log(
        {"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"]},
        progress["frames"],
    )
    run.eval_env.close()
    if run.env is not run.eval_env:
        run.env.close()
    summary = {
        "task": cfg.task,
        "reward": cfg.reward,
        "targets": cfg.targets,
        "loss": cfg.loss,
        "bc_loss": cfg.bc_loss,
        "calql_weight": cfg.calql_weight,
        "q_weight": cfg.q_weight,
        "seed": cfg.seed,
        "frames": progress["frames"],
        "updates": progress["updates"],
        "minutes": minutes,
        "final_success_rate": result["success_rate"],
        "final_episode_length": result["episode_length"],
        "final_eval_episodes": cfg.final_eval_episodes,
        "final_failed_episodes": result["failed_episodes"],
        "intervention_reasons": intervention_reasons,
    }
    table = markdown_table(
        ["task", "reward", "env steps", "minutes", f"success ({cfg.final_eval_episodes} eval)", "episode length"],
        [[cfg.task, cfg.reward, progress["frames"], minutes, result["success_rate"], result["episode_length"]]],
    )
    save_results(cfg.output_dir, "summary", table, summary)
    (cfg.output_dir / "history.json").write_text(json.dumps(run.loggers.history))
    (cfg.output_dir / "episodes.json").write_text(json.dumps(run.episodes.rows))
    curves = plot_curves(run.loggers.history, cfg.output_dir / "curves.png", f"{cfg.task}, {cfg.reward} reward")
    print(
        f"\n{table}\n\nfigure {curves}{f', evaluation video {video}' if video else ''}; logs and checkpoint in "
        f"{cfg.output_dir}"
    )
    return summary


def main(cfg: OnlineConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run = start_or_resume(cfg)
    offline_stage(run)
    reasons = online_stage(run)
    return finish(run, reasons)


def cli() -> None:
    recipe_cli(main, OnlineConfig)


if __name__ == "__main__":
    cli()
