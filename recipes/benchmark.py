"""The paper's comparison in simulation (its section IV, Table I): lab tasks x methods x seeds.

Every method is a configuration of ``train_online`` (``METHODS``): the same encoder, demos, observations,
intervention rules, budget and seeds, only the method differs. The sweep

1. prepares the demos, encoder and generators of each task with unfinished runs, with ``artefacts.prepare`` (shared
   with the main job; skipped when on disk),
2. runs every (task, method, seed) not finished yet: a finished run has its ``summary.json``; an interrupted one
   resumes from its checkpoint, so a sweep stopped at any point continues in a later invocation; every run of a
   task must have read the same demos, encoder and generators (their fingerprints, in each ``settings.json``),
3. writes Table I (final deterministic success per task and method, mean and spread over seeds; steps to 80%
   success) as Markdown and JSON, and the learning-curve figure (success, intervention rate and episode length of
   the training episodes against training time, running average over 10 episodes, one row per task).

Runs go one after another in this process, or over ``--workers`` Ray worker processes on this machine, or onto a
running Ray cluster with ``--ray-address`` (every node needs this repository and its environment at the same path).
Ray rather than a home-made scheduler: it places, retries and reports the runs, on one machine or many.

Run: ``kf-benchmark`` (or ``.venv/bin/python recipes/benchmark.py``) (the full 4 x 5 sweep, one seed, default budget,
2 workers); ``--tasks``, ``--methods``, ``--seeds`` select a subset; ``--budget paper`` gives the paper's interaction
budget, ``--budget bc_start`` the offline start alone (no online step); ``--condition budgeted`` keeps every run's
simulated human to a fixed budget; ``--report-only`` writes the table and figure from the selected runs that have
finished, starting none; ``--keep-dir`` copies the runs' small records (no checkpoints), each as the run ends, and
the table and figure (unless runs kept there are outside the selection) to a folder kept in the repository
(``results/``), from which ``--report-only`` rebuilds the table on any machine, and whose runs a sweep given the
same ``--keep-dir`` on another machine counts as finished.
``--stop-file F`` drains a sweep: once ``F`` exists no further preparation or run starts, the running ones finish and
are tabulated (a run's checkpoint lives in ``outputs/``, which a new machine does not have, so a finished run is all
that survives it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab

import matplotlib
import numpy as np
from tqdm import tqdm

from kf_recipes import factories, sweep
from kf_recipes.artefacts import ArtefactsConfig, prepare
from kf_recipes.commands import config_to_json, recipe_cli, run_recipe
from kf_recipes.factories import ConditionName, OnlineConfig
from kf_recipes.sweep import BUDGETS, METHODS, PAPER_METHODS, check_selection, finished, recorded_inputs, run_dir
from kf_torchrl._validation import positive_int
from kf_torchrl.data import manifest_differences
from kf_torchrl.record import markdown_table, save_results
from kf_torchrl.runs import content_fingerprint

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SUCCESS_GOAL = 0.8
CURVE_WINDOW = 10  # episodes in the learning curves' running average


@dataclass
class Config:
    """Tasks x methods x seeds of train_online, with Table I and the learning-curve figure."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    """the paper's four by default (Table I); the protocol tasks are kf_lab.PROTOCOL_TASKS"""
    methods: tuple[str, ...] = PAPER_METHODS
    seeds: tuple[int, ...] = (0,)
    budget: str = "default"
    """default (about two hours for one seed of 4 x 5 here), paper (24k env steps per run), bc_start (paper's offline
    stage and final evaluation, no online step: every method's offline start) or smoke"""
    condition: ConditionName = "assisted"
    """the simulated human's protocol in every run, the same for every method (OnlineConfig.condition): assisted (the
    expert takes over whenever a rule fires) or budgeted (within a human budget fixed for every method)"""
    workers: int = 2
    """Ray worker processes on this machine (1: every run in this process, no Ray)"""
    ray_address: str | None = None
    """a running Ray cluster to send the runs to ("auto" or host:port) instead of local workers"""
    threads: int = 0
    """torch threads per run (0: this machine's cores divided by the workers)"""
    q_weight: float = OnlineConfig.q_weight
    """lambda_Q of the ConRFT-based methods (Ours, w/o KE, HIL-ConRFT); the online recipe's 0.1 (the paper's 1.0
    made them unlearn at this budget)"""
    wandb: bool = False
    """also log each run to wandb (offline)"""
    pipeline: ArtefactsConfig = field(default_factory=ArtefactsConfig)
    """demos, encoder and generator sizes (its task and online fields are not used here); --pipeline.wrist-pixels 64
    also trains a wrist encoder per task, which every method's runs then read (--wrist-encoder)"""
    artefacts_dir: Path = Path("outputs/pipeline")
    """per-task demos, encoder and generators (shared with recipes/pipeline.py)"""
    artefacts_per_seed: bool = False
    """each seed's runs read artefacts of their own, drawn from that seed (ArtefactsConfig.seed: its demos, encoder,
    generators, wrist encoder), under artefacts_dir/seed<k>/<task>, so the spread over seeds includes the artefacts';
    off: every seed reads artefacts_dir/<task>, drawn from --pipeline.seed"""
    allow_rebuilt_draws: bool = False
    """runs of one task (and seed) may read different builds of their draw: its artefacts made again from the same
    seeds, settings and code on a machine that gives other bits (protocol 2.2, docs/benchmark.md); the table names
    the cells that mix builds and counts the pairs across builds. Off: such a table is refused"""
    output_dir: Path = Path("outputs/benchmark")
    report_only: bool = False
    """start no run: write the table and figure from the selected runs already finished in output_dir"""
    keep_dir: Path | None = None
    """a folder of kept results, e.g. in the repository: its runs count as finished (their records are copied into
    output_dir first), each run's records (RUN_RECORDS, no checkpoints) are copied there as it ends, and the table,
    the figure and every finished run's records at the end; --report-only --output-dir there rebuilds the table on
    any machine"""
    stop_file: Path | None = None
    """once this file exists, no further preparation or run starts (each job looks as it starts): the running runs
    finish and are tabulated, the others are left for a later invocation"""

    def __post_init__(self):
        check_selection(self.tasks, self.methods, self.budget)
        positive_int("workers", self.workers)
        positive_int("threads", self.threads, minimum=0)
        if len(set(self.seeds)) != len(self.seeds) or not self.seeds:
            raise ValueError(f"seeds must be distinct and not empty, got {self.seeds}")
        self.threads = self.threads or max(1, (os.cpu_count() or 1) // self.workers)
        # absolute: Ray workers need not start in this directory
        self.artefacts_dir, self.output_dir = self.artefacts_dir.resolve(), self.output_dir.resolve()
        self.keep_dir = self.keep_dir and self.keep_dir.resolve()
        self.stop_file = self.stop_file and self.stop_file.resolve()
        if self.keep_dir == self.output_dir:
            raise ValueError("keep_dir must differ from output_dir (it is where the records are copied)")


def run_config(cfg: Config, task: str, method: str, seed: int) -> OnlineConfig:
    """The one online recipe, configured for this method and this sweep's budget and folders."""
    return sweep.run_config(
        task,
        method,
        seed,
        budget=cfg.budget,
        artefacts_dir=cfg.artefacts_dir,
        artefacts_per_seed=cfg.artefacts_per_seed,
        sweep_dir=cfg.output_dir,
        threads=cfg.threads,
        q_weight=cfg.q_weight,
        condition=cfg.condition,
        wandb=cfg.wandb,
        wrist_encoder=bool(cfg.pipeline.wrist_pixels),
    )


def run_group(key: tuple, per_seed: bool) -> tuple:
    """The runs a run of ``key`` (task, method, seed) must share its inputs with: its task's, with ``per_seed`` its
    task and seed's."""
    return (key[0], key[2]) if per_seed else (key[0],)


def check_same_inputs(inputs: dict[tuple, dict], per_seed: bool = False, allow_rebuilt: bool = False) -> None:
    """Raises ``ValueError`` if two runs of one task (with ``per_seed``, of one task and seed) read different demos,
    encoders or generators (``inputs``: (task, method, seed) -> fingerprints): one table compares the methods on the
    same inputs, and artefacts made again, on another machine or with other library versions, need not be the
    same. With ``allow_rebuilt`` (protocol 2.2) it only prints which runs read which build."""
    first = {}
    for key, fingerprints in sorted(inputs.items()):
        group = run_group(key, per_seed)
        for name, digest in fingerprints.items():
            other, other_digest = first.setdefault((group, name), (key, digest))
            if digest != other_digest and not allow_rebuilt:
                raise ValueError(
                    f"{'/'.join(map(str, key))} read another {name} than {'/'.join(map(str, other))} "
                    f"({str(digest)[:12]} against {str(other_digest)[:12]}): runs of one task "
                    f"{'and seed ' if per_seed else ''}in one table must share their inputs; pick another "
                    "--output-dir or --artefacts-dir, or --allow-rebuilt-draws where they are one draw built again"
                )
    for line in mixed_builds(inputs, per_seed):
        print(f"runs reading different builds of one draw: {line}")


def same_build(inputs: dict, other: dict) -> bool:
    """Whether two runs' fingerprints agree on every input both read (``ours_wo_ke`` also reads the uniform
    generator, HIL-SERL's runs no other)."""
    return all(inputs[name] == other[name] for name in inputs.keys() & other.keys())


def mixed_builds(inputs: dict[tuple, dict], per_seed: bool = False) -> list[str]:
    """A line per task (with ``per_seed``, task and seed) whose runs read different builds (``inputs``: (task,
    method, seed) -> fingerprints): each build by its demos' fingerprint, or the first input that differs where the
    demos agree, and the methods that read it."""
    groups = {}
    for key, fingerprints in sorted(inputs.items()):
        groups.setdefault(run_group(key, per_seed), {})[key] = fingerprints
    lines = []
    for group, runs in groups.items():
        names = sorted({name for fingerprints in runs.values() for name in fingerprints})
        differing = [name for name in names if len({f[name] for f in runs.values() if name in f}) > 1]
        if not differing:
            continue
        name = "demos" if "demos" in differing else differing[0]
        builds = {}
        for (_, method, _), fingerprints in runs.items():
            builds.setdefault(str(fingerprints.get(name))[:8], []).append(method)
        described = "; ".join(f"{name} {digest} ({', '.join(methods)})" for digest, methods in builds.items())
        lines.append(f"{', seed '.join(map(str, group))}: {described}")
    return lines


def prepare_task(cfg: Config, task: str, seed: int) -> Path:
    """Demos, encoder and the generators this sweep's methods read, for one task and the runs of ``seed`` (the
    keyframe generator always: every actor's task vector comes from it)."""
    generators = sorted({"keyframes"} | {METHODS[method][1].get("targets", "keyframes") for method in cfg.methods})
    draw = seed if cfg.artefacts_per_seed else cfg.pipeline.seed
    return prepare(
        dataclasses.replace(
            cfg.pipeline, task=task, output_dir=task_artefacts(cfg, task, seed), generators=tuple(generators), seed=draw
        )
    )


def task_artefacts(cfg: Config, task: str, seed: int) -> Path:
    """The folder of the demos, encoder and generators the runs of ``task`` and ``seed`` read."""
    return sweep.artefacts_folder(cfg.artefacts_dir, seed, cfg.artefacts_per_seed) / task


def unless_stopped(stop_file: Path | None, function: callable, args: tuple) -> bool:
    """Calls ``function(*args)`` unless ``stop_file`` exists; returns whether it was called."""
    if stop_file is not None and stop_file.exists():
        return False
    function(*args)
    return True


def execute(
    cfg: Config, jobs: list[tuple[str, callable, tuple]], on_success: Callable[[str], None] = lambda name: None
) -> tuple[list[str], list[str]]:
    """Runs ``(name, function, args)`` jobs here or on Ray workers, calling ``on_success(name)`` as each one ends
    well; returns the names of those that failed (their errors are printed; the others still run) and of those not
    started because ``cfg.stop_file`` existed."""
    failed, not_started = [], []
    if not jobs:  # nothing to start Ray for
        return failed, not_started
    if cfg.workers == 1 and cfg.ray_address is None:
        for name, function, args in jobs:
            print(f"\n== {name}")
            try:
                if unless_stopped(cfg.stop_file, function, args):
                    on_success(name)
                else:
                    not_started.append(name)
            except Exception:  # noqa: BLE001 -- one broken run must not stop the sweep; it is reported at the end
                traceback.print_exc()
                failed.append(name)
        return failed, not_started
    import ray  # the sweep extra: pip install -e ".[sweep]"

    environment = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    # Runs log to their own directories (CSV, summary); their progress bars would interleave on the driver.
    ray.init(
        address=cfg.ray_address,
        num_cpus=None if cfg.ray_address else cfg.workers,
        log_to_driver=False,
        runtime_env={"env_vars": environment},
        include_dashboard=False,
        ignore_reinit_error=True,
    )
    try:
        remote = ray.remote(num_cpus=cfg.threads if cfg.ray_address else 1)(unless_stopped)
        pending = {remote.remote(cfg.stop_file, function, args): name for name, function, args in jobs}
        with tqdm(total=len(pending), desc="sweep jobs") as bar:
            while pending:
                [ready], _ = ray.wait(list(pending))
                name = pending.pop(ready)
                try:
                    if ray.get(ready):
                        on_success(name)
                    else:
                        not_started.append(name)
                except Exception:  # noqa: BLE001 -- as above
                    traceback.print_exc()
                    failed.append(name)
                bar.set_postfix_str(f"last: {name}")
                bar.update()
    finally:
        ray.shutdown()
    return failed, not_started


def running_average(values: list[float], window: int = CURVE_WINDOW) -> np.ndarray:
    """Mean of each value and the up to ``window - 1`` before it."""
    cumulative = np.cumsum(np.insert(np.asarray(values, dtype=float), 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (cumulative[1:] - cumulative[np.arange(1, len(values) + 1) - counts]) / counts


def periodic_evaluations(history: list[dict]) -> list[tuple[int, float]]:
    """(env steps, success rate) of each periodic evaluation (0: after the offline stage); the run's last
    evaluation row is its final one, reported on its own."""
    return [(row["frames"], row["eval/success_rate"]) for row in history if "eval/success_rate" in row][:-1]


def steps_to_goal(evaluations: list[tuple[int, float]], goal: float = SUCCESS_GOAL) -> int | None:
    """Env steps at the first periodic evaluation with success >= goal."""
    return next((frames for frames, rate in evaluations if rate >= goal), None)


# What a finished run's table row and curves are made of (and its settings, checked), without its checkpoint.
RUN_RECORDS = ("settings.json", "summary.json", "history.json", "episodes.json")


def copy_records(source: Path, target: Path, keys) -> None:
    """Copies the ``RUN_RECORDS`` (and ``machine.json``, which runs recorded after the others) of the runs ``keys``
    ((task, method, seed)) from one sweep directory to another."""
    for key in keys:
        origin, copy = run_dir(source, *key), run_dir(target, *key)
        copy.mkdir(parents=True, exist_ok=True)
        for name in RUN_RECORDS:
            shutil.copy2(origin / name, copy / name)
        if (origin / "machine.json").exists():
            shutil.copy2(origin / "machine.json", copy / "machine.json")


def kept_runs(sweep_dir: Path) -> list[tuple[str, str, int]]:
    """The (task, method, seed) of every finished run in a sweep directory (the ones with a ``summary.json``)."""
    return [
        (path.parent.parent.parent.name, path.parent.parent.name, int(path.parent.name.removeprefix("seed")))
        for path in sorted((sweep_dir / "runs").glob("*/*/seed*/summary.json"))
    ]


def demos_manifest(cfg: Config, task: str, seed: int) -> Path:
    """The manifest of the demos the runs of ``task`` and ``seed`` read."""
    return task_artefacts(cfg, task, seed) / "demos" / "manifest.json"


def kept_manifest(cfg: Config, task: str, seed: int, build: str) -> Path:
    """Where ``keep_dir`` keeps the demos' manifest of one build of the draw the runs of ``task`` and ``seed`` read
    (``build``: the manifest's fingerprint, as the runs' settings record it); a draw built again with other bits
    (protocol 2.2) keeps one per build."""
    folder = sweep.artefacts_folder(cfg.keep_dir / "artefacts", seed, cfg.artefacts_per_seed) / task
    return folder / f"demos_{build[:12]}.json"


def keep_manifest(cfg: Config, task: str, seed: int) -> None:
    """Keeps the demos' manifest of a kept run's artefacts, once per build: the checksums of every array, by which
    demos made again elsewhere show where they differ (``report_other_demos``)."""
    made = demos_manifest(cfg, task, seed)
    kept = kept_manifest(cfg, task, seed, content_fingerprint(made))
    if not kept.exists():
        kept.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(made, kept)


def report_other_demos(cfg: Config, prepared: Sequence[tuple[str, int]]) -> None:
    """Prints where the demos just prepared differ from each build the kept runs of the same task and seed read,
    unless they are one of them."""
    for task, seed in prepared:
        made = demos_manifest(cfg, task, seed)
        kept = kept_manifest(cfg, task, seed, content_fingerprint(made))
        others = sorted(path for path in kept.parent.glob("demos_*.json") if path != kept)
        if kept.exists() or not others:
            continue
        for other in others:
            differences = manifest_differences(json.loads(other.read_text()), json.loads(made.read_text()))
            print(f"the demos of {task}, seed {seed}, differ from those of its kept runs ({other}):")
            print("\n".join(f"  {line}" for line in differences))


def load_run(config: OnlineConfig) -> dict:
    read = lambda name: json.loads((config.output_dir / f"{name}.json").read_text())  # noqa: E731
    evaluations = periodic_evaluations(read("history"))
    return {
        **read("summary"),
        "inputs": read("settings").get("inputs", {}),  # none recorded by runs made before fingerprints were
        "evaluations": evaluations,
        "steps_to_goal": steps_to_goal(evaluations),
        "episodes": read("episodes"),
    }


def seeds_note(seeds: Sequence[int], of: Sequence[int]) -> str:
    """`` (seed 0)``, `` (seeds 0, 2)``: which seeds a cell holds where it lacks some of the table's ``of``."""
    if len(seeds) == len(of):
        return ""
    return f" (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))})"


def spread(values: dict[int, float], seeds: Sequence[int]) -> str:
    """Mean ± std of ``values`` (by seed), and which seeds they are where some of the table's ``seeds`` are
    missing."""
    if not values:
        return "-"
    rates = list(values.values())
    text = f"{rates[0]:.2f}" if len(rates) == 1 else f"{np.mean(rates):.2f} ± {np.std(rates, ddof=1):.2f}"
    return text + seeds_note(list(values), seeds)


def paired_comparison(results: dict, method: str, reference: str = "ours") -> tuple[int, int, int, float, float]:
    """``reference`` against ``method`` over the (task, seed) pairs both finished, which share their held-out
    evaluation states: (ahead, level, behind, mean difference of final success, one-sided sign-test p of being
    ahead that often by chance, ties dropped)."""
    pairs = [
        (run["final_success_rate"], results[task, method, seed]["final_success_rate"])
        for (task, name, seed), run in results.items()
        if name == reference and (task, method, seed) in results
    ]
    if not pairs:
        raise ValueError(f"no (task, seed) has finished runs of both {reference!r} and {method!r}")
    differences = np.array([ours - other for ours, other in pairs])
    ahead, behind = int((differences > 1e-9).sum()), int((differences < -1e-9).sum())
    untied = ahead + behind
    p_value = sum(math.comb(untied, k) for k in range(ahead, untied + 1)) / 2**untied
    return ahead, len(pairs) - untied, behind, float(differences.mean()), p_value


def returns_by_outcome(runs: dict[int, dict], seeds: Sequence[int]) -> str:
    """Mean return of the successful / the failed training episodes of ``runs`` (by seed), pooled over the runs
    whose every episode logged its return (not those made, or begun, before episodes logged it), and which seeds
    they are where some of the table's ``seeds`` are missing."""
    logged = {
        seed: run["episodes"]
        for seed, run in runs.items()
        if run["episodes"] and all("return" in episode for episode in run["episodes"])
    }
    if not logged:
        return "-"
    episodes = [episode for run_episodes in logged.values() for episode in run_episodes]
    means = [[episode["return"] for episode in episodes if episode["success"] == outcome] for outcome in (True, False)]
    return " / ".join(f"{np.mean(values):.2f}" if values else "-" for values in means) + seeds_note(list(logged), seeds)


def failures_by_stage(runs: dict[int, dict], seeds: Sequence[int]) -> str:
    """The failed final-evaluation episodes of ``runs`` (by seed), pooled: how many stopped in each stage, then how
    many the simulator flagged with each failure mode, over the runs that recorded them (not those made before
    the evaluation did), and which seeds they are where some of the table's ``seeds`` are missing."""
    recorded = {seed: run["final_failed_episodes"] for seed, run in runs.items() if "final_failed_episodes" in run}
    if not recorded:
        return "-"
    failed = [episode for episodes in recorded.values() for episode in episodes]
    if not failed:
        return "none failed" + seeds_note(list(recorded), seeds)
    stages = counts(episode["stage"] for episode in failed)
    modes = counts(mode for episode in failed for mode in episode["failure_modes"]) or "no failure mode flagged"
    return f"{stages}; {modes}" + seeds_note(list(recorded), seeds)


def human_steps(runs: dict[int, dict], seeds: Sequence[int]) -> str:
    """Mean env steps the simulated human drove in ``runs`` (by seed), over the runs that recorded them (not those
    made before summaries did), then in the budgeted condition ``of`` their budget (``N before step U``), and which
    seeds they are where some of the table's ``seeds`` are missing."""
    recorded = {seed: run for seed, run in runs.items() if "human_steps" in run}
    if not recorded:
        return "-"
    budgets = sorted(
        {(run["human_budget"], run["human_until"]) for run in recorded.values() if run["human_budget"] is not None}
    )
    text = f"{np.mean([run['human_steps'] for run in recorded.values()]):.0f}"
    if budgets:
        text += " of " + ", ".join(f"{total} before step {until}" for total, until in budgets)
    return text + seeds_note(list(recorded), seeds)


def counts(names) -> str:
    """``Lift 3, Grasp 1``: how often each name occurs, most frequent first."""
    return ", ".join(f"{name} {n}" for name, n in Counter(names).most_common())


def task_rows(cfg: Config, results: dict) -> tuple[list, list, list, list, list, list]:
    """Per task, one cell per method: final success (with the mean over tasks as a last row), the periodic
    evaluations, steps to the goal, the training episodes' returns, where the failed evaluations stopped and the
    env steps the simulated human drove."""
    success_rows, curve_rows, steps_rows, return_rows, failure_rows, human_rows = [], [], [], [], [], []
    for task in cfg.tasks:
        success_row, curve_row, steps_row, return_row, failure_row, human_row = ([task] for _ in range(6))
        for method in cfg.methods:
            by_seed = {seed: results[task, method, seed] for seed in cfg.seeds if (task, method, seed) in results}
            success_row.append(spread({seed: run["final_success_rate"] for seed, run in by_seed.items()}, cfg.seeds))
            return_row.append(returns_by_outcome(by_seed, cfg.seeds))
            failure_row.append(failures_by_stage(by_seed, cfg.seeds))
            human_row.append(human_steps(by_seed, cfg.seeds))
            runs = list(by_seed.values())
            curves = [[rate for _, rate in run["evaluations"]] for run in runs]
            length = min(map(len, curves), default=0)
            curve_row.append(" / ".join(f"{np.mean([c[i] for c in curves]):.1f}" for i in range(length)) or "-")
            reached = [run["steps_to_goal"] for run in runs if run["steps_to_goal"] is not None]
            steps_row.append(
                f"{np.mean(reached):.0f} ({len(reached)}/{len(runs)})"
                if reached
                else f"not reached (0/{len(runs)})"
                if runs
                else "-"
            )
        success_rows.append(success_row)
        curve_rows.append(curve_row)
        steps_rows.append(steps_row)
        return_rows.append(return_row)
        failure_rows.append(failure_row)
        human_rows.append(human_row)
    task_means = {
        method: {
            seed: np.mean([results[task, method, seed]["final_success_rate"] for task in cfg.tasks])
            for seed in cfg.seeds
            if all((task, method, seed) in results for task in cfg.tasks)
        }
        for method in cfg.methods
    }
    success_rows.append(
        [
            "**mean over tasks**",
            *(f"**{spread(task_means[m], cfg.seeds)}**" if task_means[m] else "-" for m in cfg.methods),
        ]
    )
    return success_rows, curve_rows, steps_rows, return_rows, failure_rows, human_rows


def paired_rows(cfg: Config, results: dict, reference: str = "ours") -> list[list]:
    """``reference`` against each other method of the table, paired by task and seed (methods with no pair are
    left out)."""
    rows = []
    for method in (method for method in cfg.methods if method != reference):
        try:
            ahead, level, behind, difference, p_value = paired_comparison(results, method, reference)
        except ValueError:  # no (task, seed) where both finished: nothing to pair
            continue
        across = sum(
            not same_build(run.get("inputs", {}), results[task, method, seed].get("inputs", {}))
            for (task, name, seed), run in results.items()
            if name == reference and (task, method, seed) in results
        )
        rows.append(
            [
                METHODS[method][0],
                ahead + level + behind,
                across,
                f"{ahead} / {level} / {behind}",
                f"{difference:+.3f}",
                f"{p_value:.3f}",
            ]
        )
    return rows


def write_table(cfg: Config, results: dict) -> Path:
    """Table I: final success per task and method (mean ± std over seeds) and the mean over tasks (mean ± std
    over the seeds that finished every task, of each seed's mean over tasks); the periodic
    evaluations along the run (mean over seeds); the env steps to the first periodic evaluation at >= 80% success
    (mean over the seeds that got there, and how many did); the training episodes' return, successful / failed;
    where the final evaluation's failed episodes stopped; the env steps the simulated human drove; Ours paired
    against each other method."""
    labels = [METHODS[method][0] for method in cfg.methods]
    success_rows, curve_rows, steps_rows, return_rows, failure_rows, human_rows = task_rows(cfg, results)
    budget = BUDGETS[cfg.budget]
    text = (
        f"Final success rate, deterministic evaluation of {budget['final_eval_episodes']} held-out episodes "
        f"after {budget['frames']} online env steps with the simulated human in the {cfg.condition} condition "
        f"(mean ± std over seeds {list(cfg.seeds)}; a cell that names seeds averages only those):\n\n"
        + markdown_table(["task", *labels], success_rows)
        + f"\n\nPeriodic evaluations ({budget['eval_episodes']} episodes every {budget['eval_every']} env steps; "
        "the first is after the offline stage, where a method has one):\n\n"
        + markdown_table(["task", *labels], curve_rows)
        + f"\n\nEnv steps to the first periodic evaluation with success >= {SUCCESS_GOAL:.0%} (0: already after "
        "the offline stage):\n\n" + markdown_table(["task", *labels], steps_rows)
    )
    if any(cell != "-" for row in return_rows for cell in row[1:]):
        text += (
            "\n\nReturn of the training episodes under each method's own reward, successful / failed (mean "
            "over the episodes of all seeds; how far the reward agrees with success; - for runs made before "
            "episodes logged their return):\n\n" + markdown_table(["task", *labels], return_rows)
        )
    if any(cell != "-" for row in failure_rows for cell in row[1:]):
        text += (
            "\n\nWhere the failed episodes of the final evaluation stopped: the stage they were in, then the "
            "failure modes the simulator flagged (summed over seeds; - for runs made before the evaluation "
            "recorded them):\n\n" + markdown_table(["task", *labels], failure_rows)
        )
    if any(cell != "-" for row in human_rows for cell in row[1:]):
        text += (
            "\n\nEnv steps driven by the simulated human (the intervened ones, mean over seeds; in the budgeted "
            "condition of its budget, N before step U: at most N env steps, none from online step U on; - for runs "
            "made before summaries recorded them):\n\n" + markdown_table(["task", *labels], human_rows)
        )
    for reference in ("ours", "ours_default"):  # the paper's rule, and kf_torchrl's where the sweep has it
        rows = paired_rows(cfg, results, reference) if reference in cfg.methods else []
        if rows:
            label = METHODS[reference][0]
            text += (
                f"\n\n{label} against each method, paired by task and seed (the same held-out evaluation "
                "states): final success ahead / level / behind, the mean difference, and the one-sided sign-test "
                "p of being ahead that often by chance (ties dropped); pairs across builds: those whose two runs "
                "read different builds of their draw (protocol 2.2):\n\n"
                + markdown_table(
                    ["method", "pairs", "pairs across builds", f"{label} ahead / level / behind", "mean difference"]
                    + ["p"],
                    rows,
                )
            )
    # runs that recorded no fingerprints (made before they were recorded) belong to no build
    builds = mixed_builds({key: run.get("inputs", {}) for key, run in results.items()}, cfg.artefacts_per_seed)
    if builds:
        text += "\n\nCells whose runs read different builds of their draw (protocol 2.2):\n\n" + "\n".join(
            f"- {line}" for line in builds
        )
    payload = {
        "budget": cfg.budget,
        "budget_settings": budget,
        "condition": cfg.condition,
        "seeds": list(cfg.seeds),
        "runs": [
            {key: value for key, value in run.items() if key != "episodes"} | {"method": method}
            for (task, method, seed), run in sorted(results.items())
        ],
    }
    return save_results(cfg.output_dir, "table", text, payload)


def seed_band(curves: list[tuple[np.ndarray, np.ndarray]], points: int = 200):
    """(x, mean, low, high) of (x, y) curves over the x range they all cover: the seeds of one method, whose runs
    log their episodes at different times."""
    end = min(x[-1] for x, _ in curves)
    grid = np.linspace(max(x[0] for x, _ in curves), end, points) if len(curves) > 1 else curves[0][0]
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, values.mean(0), values.min(0), values.max(0)


def plot_learning_curves(cfg: Config, results: dict) -> Path:
    """Training episodes' success, intervention rate and length against training minutes, one row per task; with
    several seeds, their mean and (shaded) their range. A task whose runs have no training episode (no online
    step: the bc_start budget, or none finished yet) has its panels say so."""
    panels = [("success", "success rate"), ("intervention_rate", "intervention rate"), ("length", "episode length")]
    # the title and the legend above the panels keep a fixed height in inches, whatever the number of rows
    height = 2.8 * len(cfg.tasks) + 0.4
    figure, axes = plt.subplots(len(cfg.tasks), 3, figsize=(13, height), squeeze=False)
    colours = dict(zip(METHODS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for row, task in zip(axes, cfg.tasks):
        for method in cfg.methods:
            runs = [results[task, method, seed]["episodes"] for seed in cfg.seeds if (task, method, seed) in results]
            runs = [episodes for episodes in runs if episodes]
            if not runs:
                continue
            for axis, (key, _) in zip(row, panels):
                curves = [
                    (
                        np.array([episode["seconds"] / 60 for episode in episodes]),
                        running_average([float(episode[key]) for episode in episodes]),
                    )
                    for episodes in runs
                ]
                minutes, mean, low, high = seed_band(curves)
                axis.plot(minutes, mean, color=colours[method], label=METHODS[method][0])
                if len(runs) > 1:
                    axis.fill_between(minutes, low, high, color=colours[method], alpha=0.15, linewidth=0)
        for axis, (_, label) in zip(row, panels):
            if not axis.lines:
                axis.text(0.5, 0.5, "no training episodes", ha="center", va="center", transform=axis.transAxes)
            axis.set_title(f"{task}: {label}", fontsize=9)
            axis.set_xlabel("training time (min)")
            axis.grid(alpha=0.3)
    handles = {label: handle for axis in axes.flat for handle, label in zip(*axis.get_legend_handles_labels())}
    if handles:  # no finished episode yet: nothing to name
        figure.legend(
            handles.values(),
            handles.keys(),
            loc="upper center",
            ncol=len(handles),
            fontsize=8,
            bbox_to_anchor=(0.5, 1 - 0.3 / height),
            frameon=False,
        )
    figure.suptitle(
        f"training episodes, running average over {CURVE_WINDOW} episodes ({cfg.budget} budget); "
        "over several seeds: mean and range (the table says how many)",
        y=1 - 0.05 / height,
    )
    figure.tight_layout(rect=(0, 0, 1, 1 - 0.4 / height))
    path = cfg.output_dir / "learning_curves.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def run_all(cfg: Config, configs: dict[tuple, OnlineConfig]) -> tuple[list[str], list[str]]:
    """Starts the runs ``configs`` ((task, method, seed) -> settings), each in its own process, and keeps each one
    in ``cfg.keep_dir`` as it ends; returns ``execute``'s failed and not-started names."""
    commands = cfg.output_dir / "commands"  # the settings each run was started with
    names = {"/".join(map(str, key)): key for key in configs}

    def keep(name: str) -> None:  # at once, so a machine lost mid-sweep loses only the runs still going
        if cfg.keep_dir is not None:
            copy_records(cfg.output_dir, cfg.keep_dir, [names[name]])
            keep_manifest(cfg, names[name][0], names[name][2])

    return execute(
        cfg,
        [
            (
                name,
                run_recipe,
                ("train_online", config_to_json(configs[key]), commands / f"{'_'.join(map(str, key))}.json"),
            )
            for name, key in names.items()
        ],
        on_success=keep,
    )


def main(cfg: Config) -> dict:
    started = time.perf_counter()
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    configs = {
        (task, method, seed): run_config(cfg, task, method, seed)
        for task in cfg.tasks
        for method in cfg.methods
        for seed in cfg.seeds
    }
    if cfg.keep_dir is not None:  # runs kept by earlier sweeps (e.g. on another machine) are finished here too
        copy_records(
            cfg.keep_dir,
            cfg.output_dir,
            [
                key
                for key in configs
                if not run_dir(cfg.output_dir, *key).exists()
                and (run_dir(cfg.keep_dir, *key) / "summary.json").exists()
            ],
        )
    unfinished = [key for key, config in configs.items() if not finished(config)]
    todo = [] if cfg.report_only else unfinished
    print(f"{len(configs) - len(unfinished)} of {len(configs)} runs already finished; running {len(todo)}")
    # one preparation per task, or per task and seed where each seed has artefacts of its own
    needed = dict.fromkeys((task, seed if cfg.artefacts_per_seed else cfg.seeds[0]) for task, _, seed in todo)
    failed, not_prepared = execute(
        cfg,
        [
            (f"prepare {task}" + (f" seed {seed}" if cfg.artefacts_per_seed else ""), prepare_task, (cfg, task, seed))
            for task, seed in needed
        ],
    )
    if failed:
        raise RuntimeError(f"preparation failed for {failed}; no run started")
    if not_prepared:  # a drained sweep starts no run, as some would lack their artefacts
        todo = []
    elif cfg.keep_dir is not None:
        report_other_demos(cfg, list(needed))
    # the finished runs' recorded inputs, and the artefacts the runs about to start will read
    check_same_inputs(
        {
            key: recorded_inputs(config) if key not in todo else factories.input_fingerprints(config)
            for key, config in configs.items()
            if key not in unfinished or key in todo
        },
        per_seed=cfg.artefacts_per_seed,
        allow_rebuilt=cfg.allow_rebuilt_draws,
    )
    failed, not_started = run_all(cfg, {key: configs[key] for key in todo})
    # finished now: those that were (checked above, not again), and those of this invocation that ran to the end
    results = {
        key: load_run(config)
        for key, config in configs.items()
        if key not in unfinished or (key in todo and finished(config))
    }
    table, figure = write_table(cfg, results), plot_learning_curves(cfg, results)
    if cfg.keep_dir is not None:
        copy_records(cfg.output_dir, cfg.keep_dir, results)
        left_out = sorted(set(kept_runs(cfg.keep_dir)) - set(results))
        if left_out:  # a table of a subset must not replace the kept table of the whole sweep
            print(
                f"the table in {cfg.keep_dir} stays as it was: {len(left_out)} runs kept there are not in this "
                f"selection ({', '.join('/'.join(map(str, key)) for key in left_out[:3])}, ...); "
                f"rebuild it with --report-only --output-dir {cfg.keep_dir} and a selection that covers them"
            )
        else:
            for path in (table, table.with_suffix(".json"), figure):
                shutil.copy2(path, cfg.keep_dir / path.name)
    minutes = (time.perf_counter() - started) / 60
    print(
        f"\n{table.read_text()}\n\ntable {table} (and .json), figure {figure}; this invocation took {minutes:.1f} "
        f"min for {len(todo) - len(not_started)} runs"
    )
    if not_prepared or not_started:
        left = ", ".join([*not_prepared, *not_started])
        print(f"{cfg.stop_file} exists, so these did not start (a later invocation starts them): {left}")
    if failed:
        raise RuntimeError(f"{len(failed)} runs failed: {failed}; run the sweep again to retry them")
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
