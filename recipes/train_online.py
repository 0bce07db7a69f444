"""HIL-ConRFT online training on a lab task: the paper's Algorithm 1, end to end.

Loads the demos, the frozen encoder and the keyframe generator; builds the lab env with ``LatentEncoding`` and the
reward (``KeyframeProgressReward`` with generated targets, or ``SparseSuccessReward``); fills the demo buffer with
the demos (rewards relabelled by the same transform); optionally pre-trains on demos alone (BC term and a critic
warm-up); then collects with a TorchRL ``Collector`` through an ``InterventionPolicy`` (the scripted expert takes
over when the policy stalls or heads for a failure; with ``--condition budgeted`` within a fixed human budget),
routes interventions to the demo buffer, and updates actor and critic on 50/50 demo/online batches. Evaluates in
deterministic mode on held-out seeds, logs success rate, intervention rate and episode length against env steps and
wall-clock time (CSV, plus wandb offline), checkpoints (networks, optimiser, both buffers, counters, logs) and
resumes with ``--resume``. ``settings.json`` records every setting and what the run read, ``machine.json`` the
machine of each start and resume (``kf_torchrl.runs.machine_record``).

Crash safety: every collector batch goes to the run's journal (``kf_torchrl.data.BatchJournal``, ``journal/``) as it
arrives, before the learner trains on it, and the checkpoint folder is replaced atomically
(``kf_torchrl.checkpoints.replace_directory``). A run killed outright resumes from its checkpoint, then takes the
journal's batches since as if they had just been collected (stored, counted, trained on): it loses at most the batch
it was collecting. ``--learner-factory package.module:function`` trains a learner of your own (``LearnerParts``).

``main`` reads in four stages: start or resume, the offline stage, the online stage, finish. The settings and
factories live in ``factories.py`` beside this script (the other online recipes assemble the same pieces).

Run: ``kf-train-online --task petri_dish_delidding [--reward sparse] [--frames 24000]`` (or
``.venv/bin/python recipes/train_online.py ...``; demos, encoder and generator default to those ``kf-pipeline``
makes). ``--config <run>/settings.json`` repeats a recorded run's settings.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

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
from kf_torchrl.checkpoints import recover_directory, replace_directory
from kf_torchrl.data import BatchJournal, DemoOnlineReplay
from kf_torchrl.evaluation import evaluate
from kf_torchrl.hil import InterventionPolicy
from kf_torchrl.record import EpisodeLog, Loggers, markdown_table, plot_curves, save_results
from kf_torchrl.runs import machine_record, sigterm_raises

# What the journal keeps of a batch besides the replay's keys: what the counters and the episode log read.
LOGGED = (("next", "step_count"), ("next", "is_success"), ("next", "keyframe_success"))
# What the checkpoint holds besides the learner, the replay and the RNG (JSON, restored in place): the counters and
# the logs, so that they are replaced with it, never out of step with it.
RECORDS = ("progress", "history", "episodes")


def new_progress() -> dict:
    return {
        "frames": 0,
        "updates": 0,
        "episodes": 0,
        "takeovers": 0,
        "human_steps": 0,
        "seconds": 0.0,
        "offline_done": False,
    }


@dataclass
class Run:
    """What a run holds between its stages."""

    cfg: OnlineConfig
    actor: torch.nn.Module
    loss: torch.nn.Module
    optimiser: torch.optim.Optimizer
    updater: SoftUpdate | None
    replay: DemoOnlineReplay
    demo_rows: TensorDict
    checkpoint: Checkpoint
    env: TransformedEnv
    eval_env: TransformedEnv
    eval_weights: object
    loggers: Loggers
    episodes: EpisodeLog
    journal: BatchJournal
    progress: dict
    started: float = 0.0
    new_episode: bool = True
    """the next collected batch starts with a reset env (a new collector, or one reset after an evaluation)"""
    checkpointed: bool = False
    """the checkpoint on disk is this run's (saved or loaded by this invocation), which its journal continues"""

    def save(self) -> None:
        """The checkpoint with the counters and logs, replacing the previous one atomically; then the journal's
        batches it covers go, and copies of the logs and counters are written beside it for their readers."""
        out = self.cfg.output_dir
        self.progress["open_episode"] = self.episodes.open_episode
        replace_directory(out / "checkpoint", self.checkpoint.save)
        self.checkpointed = True
        self.journal.prune(self.progress["frames"])
        (out / "history.json").write_text(json.dumps(self.loggers.history))
        (out / "episodes.json").write_text(json.dumps(self.episodes.rows))
        (out / "progress.json").write_text(json.dumps(self.progress))

    def load(self, path) -> None:
        """Restores the checkpoint at ``path``; one made before the checkpoint held the counters and logs has them
        in the files beside it."""
        saved = Checkpoint.manifest(path)["components"]
        self.checkpoint.load(path, components=[name for name in self.checkpoint.components if name in saved])
        out = self.cfg.output_dir
        if "progress" not in saved:
            self.progress.update(json.loads((out / "progress.json").read_text()))
            if self.progress["frames"] or self.progress["offline_done"]:
                self.loggers.history[:] = json.loads((out / "history.json").read_text())
                self.episodes.rows[:] = json.loads((out / "episodes.json").read_text())
        # the episode open at the checkpoint: the journal's next batch continues it, unless it starts a new one
        self.episodes = EpisodeLog(self.episodes.rows, self.progress.get("open_episode"))
        if "human_steps" not in self.progress:  # saved before the count: its demo buffer holds every human step
            self.progress["human_steps"] = self.replay.num_demo - len(self.demo_rows)
        self.checkpointed = True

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
        if self.updater is not None:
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
    settings_path = cfg.output_dir / "settings.json"
    checkpoint_path = recover_directory(cfg.output_dir / "checkpoint")  # a kill mid-save left the previous one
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
    # one record per start or resume: a run's numbers, unlike its settings, may depend on the machine
    machines_path = cfg.output_dir / "machine.json"
    machines = json.loads(machines_path.read_text()) if resuming and machines_path.exists() else []
    machines_path.write_text(json.dumps([*machines, machine_record()], indent=1))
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
    learner = cfg.learner_factory.rpartition(":")[2] if cfg.learner_factory else cfg.loss
    name = f"{cfg.task}__{cfg.reward}__{cfg.targets}__{learner}__{cfg.seed}"
    loggers = Loggers(cfg.output_dir, name, recorded if cfg.wandb else None)
    episodes, progress = EpisodeLog(), new_progress()
    records = dict(zip(RECORDS, (progress, loggers.history, episodes.rows)))
    run = Run(
        cfg,
        actor,
        loss,
        optimiser,
        SoftUpdate(loss, tau=cfg.tau) if factories.has_target_networks(loss) else None,
        replay,
        demo_rows,
        Checkpoint(loss=loss, optimiser=optimiser, replay=replay, rng=GlobalRNGState(), **records),
        env,
        eval_env,
        factories.evaluation_weights(cfg, loss),
        loggers,
        episodes,
        BatchJournal(cfg.output_dir / "journal"),
        progress,
    )
    if resuming:  # the figure covers the whole run
        run.load(checkpoint_path)
        print(f"resumed from {checkpoint_path} at {progress['frames']} env steps, {progress['updates']} updates")
    else:
        replay.add_demos(demo_rows.exclude("mc_return"))
        run.journal.clear()  # another run's batches, collected in this folder before
    run.started = time.perf_counter() - progress["seconds"]
    return run


def offline_update(run: Run, batch: TensorDict) -> TensorDict | dict:
    """One update on demo rows; returns its metrics. The built-in learners train the BC term alone (and the
    critic's TD or Cal-QL loss); a learner factory's loss trains all its terms."""
    cfg, loss = run.cfg, run.loss
    if cfg.learner_factory is not None:
        return run.update(batch)
    batch = run.relabel(batch)
    actor_loss, metrics = loss.actor_loss(batch, q_weight=0.0)  # the BC term alone
    if loss.has_critic:
        qvalue_loss, critic_metrics = loss.qvalue_loss(batch, calql_weight=cfg.calql_weight)
        actor_loss, metrics = actor_loss + qvalue_loss, metrics | critic_metrics
    run.step(actor_loss)
    return metrics


def offline_stage(run: Run) -> None:
    """Imitation and a critic warm-up (Cal-QL with ``calql_weight``) on demo rows only, then an evaluation; none
    for SAC (HIL-SERL starts from scratch), and none again once done."""
    cfg = run.cfg
    if run.progress["offline_done"] or not cfg.offline_updates or (cfg.loss == "sac" and not cfg.learner_factory):
        return
    rows = run.demo_rows.set("from_demo", torch.ones(len(run.demo_rows), dtype=torch.bool))
    for _ in tqdm(range(cfg.offline_updates), desc="offline (demos)"):  # with mc_return, which Cal-QL reads
        metrics = offline_update(run, rows[torch.randint(len(rows), (cfg.batch_size,))])
    result = run.evaluate()
    row = {"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"]}
    if "bc_loss" in metrics:
        row["train/bc_loss"] = float(metrics["bc_loss"])
    row["time/seconds"] = time.perf_counter() - run.started
    if "calql_loss" in metrics:
        row["train/calql_loss"] = float(metrics["calql_loss"])
    run.loggers.log(row, 0)
    print(f"after {cfg.offline_updates} offline updates: eval success {result['success_rate']:.2f}")
    run.progress["offline_done"] = True
    run.progress["seconds"] = time.perf_counter() - run.started  # a resumed run's clock includes the offline stage
    run.save()


def log_batch(run: Run, batch: TensorDict, takeovers: int) -> dict:
    """Counts a collector batch (frames, episodes, human steps from its ``intervened`` flags, and the run's
    ``takeovers`` after it) and gives its training row."""
    run.progress["frames"] += batch.numel()
    run.progress["human_steps"] += int(batch["intervened"].sum())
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
    run.progress["takeovers"] = takeovers
    row["train/takeovers"] = run.progress["takeovers"]
    row["train/human_steps"] = run.progress["human_steps"]
    return row


@dataclass
class Schedule:
    """The env steps at which the next evaluation and the next checkpoint fall due."""

    next_eval: int
    next_checkpoint: int

    @classmethod
    def after(cls, frames: int, cfg: OnlineConfig) -> Schedule:
        return cls(*((frames // every + 1) * every for every in (cfg.eval_every, cfg.checkpoint_every)))


def process(run: Run, batch: TensorDict, record: dict, schedule: Schedule, collector=None) -> dict:
    """What the run does with a collector batch, just collected or recovered from the journal (``record``: the
    takeovers after it, whether it starts a new episode): stores and counts it, updates on the replay, evaluates
    and checkpoints when due, logs its row, which it returns."""
    cfg, progress = run.cfg, run.progress
    if record["new_episode"]:  # its env was reset: no episode continues from the batch before
        run.episodes = EpisodeLog(run.episodes.rows)
    run.replay.extend(batch.select(*factories.stored_keys(cfg)))
    row = log_batch(run, batch, record["takeovers"])
    if cfg.loss == "conrft" and cfg.learner_factory is None:  # the Q weight's warm-up schedule
        run.loss.q_weight = factories.q_weight_at(progress["frames"], cfg)
    out = {}
    for _ in range(int(round(cfg.updates_per_frame * batch.numel()))):
        out = run.update(run.replay.sample())
    row.update({f"train/{key}": out[key].item() for key in ("loss_qvalue", "bc_loss", "q_policy") if key in out})
    row["train/updates"] = progress["updates"]
    if progress["frames"] >= schedule.next_eval:
        result = run.evaluate()
        if run.eval_env is run.env and collector is not None:  # it moved the robot: the collector starts anew
            collector.reset()
            run.new_episode = True
        row.update({"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"]})
        schedule.next_eval += cfg.eval_every
    run.loggers.log(row, progress["frames"])
    progress["seconds"] = time.perf_counter() - run.started
    if progress["frames"] >= schedule.next_checkpoint:
        run.save()
        schedule.next_checkpoint += cfg.checkpoint_every
    return row


def recover(run: Run, schedule: Schedule) -> int:
    """Processes the journal's batches collected after the checkpoint, as they were when they arrived: the learner
    starts from the checkpoint's state and makes the updates those batches were due (none is collected again);
    the run's clock goes on from the time each was collected. Returns how many env steps it recovered."""
    before = run.progress["frames"]
    for entry in run.journal.entries(since=before):
        if run.progress["frames"] >= run.cfg.frames:
            break  # as the collecting loop stops: the rest waits for an invocation with a larger budget
        run.started = time.perf_counter() - entry.record["seconds"]
        process(run, entry.rows, entry.record, schedule)
    if run.progress["frames"] > before:
        print(f"recovered {run.progress['frames'] - before} env steps collected after the checkpoint")
    return run.progress["frames"] - before


def batches(collector, budget, progress: dict):
    """The collector's batches, with ``budget`` (if any) restored from ``progress`` before each is collected (the
    collector is synchronous: it steps the env only when asked for the next batch)."""
    if budget is not None:
        budget.restore(progress["frames"], progress["human_steps"])
    for batch in collector:
        yield batch
        if budget is not None:  # the caller has counted the batch
            budget.restore(progress["frames"], progress["human_steps"])


def collect(run: Run, schedule: Schedule, collector, intervener, bar) -> None:
    """Each batch the collector gives goes to the journal as it arrives, then to ``process``. The human budget
    (budgeted condition) is set from the run's counts before each batch: a resumed run's from its checkpoint and
    journal, and never off by the collector's probe of the policy when it was made."""
    cfg, progress = run.cfg, run.progress
    takeovers_before = progress["takeovers"]  # the intervener counts its takeovers from zero in each invocation
    kept = [*factories.stored_keys(cfg), *LOGGED]
    budget = getattr(intervener, "budget", None)
    for batch in batches(collector, budget, progress):
        batch = batch.reshape(-1)
        record = {
            "takeovers": takeovers_before + sum(getattr(intervener, "reasons", {}).values()),
            "seconds": time.perf_counter() - run.started,
            "new_episode": run.new_episode,
        }
        run.new_episode = False
        keys = [key for key in dict.fromkeys(kept) if key in batch.keys(include_nested=True)]
        run.journal.append(batch.select(*keys), progress["frames"], record)
        bar.update(batch.numel())
        row = process(run, batch, record, schedule, collector)
        if "eval/success_rate" in row:
            bar.set_postfix(success=row["eval/success_rate"], interventions=row["train/intervention_rate"])
        if progress["frames"] >= cfg.frames:
            break


def online_stage(run: Run) -> dict:
    """Recovers the batches collected after the checkpoint, then collects through the intervention policy,
    updates on demo/online batches, evaluates and checkpoints on schedule; any exit (Ctrl-C, SIGTERM, a robot that
    stops answering) saves first. Returns the intervener's takeover reasons."""
    cfg, progress = run.cfg, run.progress
    schedule, intervener, collector = Schedule.after(progress["frames"], cfg), None, None
    with sigterm_raises():  # a stopped run saves too
        try:
            recover(run, schedule)
            if not run.checkpointed:  # what the journal of the first batches is replayed onto
                run.save()
            intervener = factories.make_intervener(cfg, run.env)
            bound = torch.ones(kf_lab.conventions.ACTION_DIM)
            policy = InterventionPolicy(run.actor, intervener, low=-bound, high=bound)
            run.env.set_seed(10_000 + 1000 * cfg.seed + progress["frames"])
            remaining = cfg.frames - progress["frames"]
            bar = tqdm(total=cfg.frames, initial=progress["frames"], desc=f"online ({cfg.reward} reward)")
            if remaining > 0:
                collector = Collector(
                    run.env,
                    policy,
                    frames_per_batch=cfg.frames_per_batch,
                    total_frames=max(remaining, cfg.frames_per_batch),
                )
                run.new_episode = True
                collect(run, schedule, collector, intervener, bar)
            bar.close()
        except BaseException:  # keep every transition the buffers hold
            run.save()
            raise
        finally:
            if collector is not None:
                collector.shutdown()
    run.save()
    return dict(getattr(intervener, "reasons", {}))


def human_record(cfg: OnlineConfig, progress: dict) -> dict:
    """What the summary says of the simulated human: the condition, the env steps it drove over the run (the
    intervened ones), and in the budgeted condition its budget (``human_budget`` steps, none from online step
    ``human_until`` on; ``None`` in the assisted one)."""
    budget = factories.intervention_budget(cfg)
    return {
        "condition": cfg.condition,
        "human_steps": progress["human_steps"],
        "human_budget": None if budget is None else budget.total_steps,
        "human_until": None if budget is None else budget.until_step,
        "tool_rule": cfg.intervention.tool_tolerance is not None,
    }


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
        "learner_factory": cfg.learner_factory,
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
        **human_record(cfg, progress),
    }
    budget = (
        "-" if summary["human_budget"] is None else f"{summary['human_budget']} before step {summary['human_until']}"
    )
    table = markdown_table(
        ["task", "reward", "env steps", "minutes", f"success ({cfg.final_eval_episodes} eval)", "episode length"]
        + ["condition", "human steps", "human budget"],
        [
            [cfg.task, cfg.reward, progress["frames"], minutes, result["success_rate"], result["episode_length"]]
            + [cfg.condition, progress["human_steps"], budget]
        ],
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
