"""Evaluate finished benchmark runs again: where the failed episodes of their final evaluation stopped.

Runs finished before the online recipe recorded ``final_failed_episodes`` (the stage each failed final-evaluation
episode stopped in, and the failure modes the simulator latched) lack the benchmark table's part on where the
failed episodes stopped. This recipe loads each such run's final actor from its checkpoint and repeats its final
evaluation (``factories.final_evaluation``: the same seeds, weights and deterministic policy), checks that it
gives the success rate and episode length the run recorded, and only then adds the failed episodes to the run's
``summary.json``; nothing else of the run is touched. Each run is evaluated with the torch thread count it was
made with, as its settings record it: floats are summed in another order with another, and over a closed loop the
rounding changes episodes. A run that does not reproduce is an error, not a record (another machine's rounding can
change an episode too: evaluate a run where it was made). Runs that already have the record, and runs not finished,
are skipped.

Run: ``.venv/bin/python recipes/evaluate_runs.py --output-dir outputs/benchmark_paper``, then the
benchmark with ``--report-only`` (and its ``--keep-dir``, which copies the summaries there) for the table.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import kf_lab

import torch
from tqdm import tqdm

from kf_recipes import factories, sweep
from kf_recipes.commands import recipe_cli


@dataclass
class Config:
    """The sweep's selection and folder, as given to ``benchmark.py``; each run's own settings (budget, condition,
    artefacts, ...) are read from its ``settings.json``."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    methods: tuple[str, ...] = tuple(sweep.METHODS)
    seeds: tuple[int, ...] = (0,)
    output_dir: Path = Path("outputs/benchmark")
    """the benchmark's --output-dir, where the runs and their checkpoints are"""

    def __post_init__(self):
        sweep.check_selection(self.tasks, self.methods)

    def run_folder(self, task: str, method: str, seed: int) -> Path:
        return sweep.run_dir(self.output_dir, task, method, seed)


def evaluate_again(config: factories.OnlineConfig) -> list[dict]:
    """Repeats the final evaluation of the finished run ``config`` (``sweep.recorded_config``) describes; returns its
    failed episodes, or raises ``RuntimeError`` if it does not give the success rate and mean episode length the
    run's summary records."""
    (encoder, generator, extra, demos, _), actor, weights = sweep.final_actor(config)
    summary = json.loads((config.output_dir / "summary.json").read_text())
    # With the run's own thread count (its recorded config's): another one sums in another order, and over a closed
    # loop of 60-160 steps the rounding becomes other episodes (centrifuge tube loading's Ours, seed 0: 0.68 with 2
    # threads, 0.70 with 1).
    threads = config.threads
    before = torch.get_num_threads()
    env = factories.make_evaluation_env(config, encoder, generator, extra, demos.camera_sizes)
    torch.set_num_threads(threads)
    try:
        result = factories.final_evaluation(config, env, actor, weights)
    finally:
        env.close()
        torch.set_num_threads(before)  # a caller's (a notebook's) thread count is its own
    again = result["success_rate"], result["episode_length"]
    recorded = summary["final_success_rate"], summary["final_episode_length"]
    if summary["final_eval_episodes"] != config.final_eval_episodes or again != recorded:
        raise RuntimeError(
            f"{config.output_dir}: the final evaluation again gives success {again[0]}, episode length "
            f"{again[1]} over {config.final_eval_episodes} episodes, not the recorded {recorded[0]}, "
            f"{recorded[1]} over {summary['final_eval_episodes']} (with {threads} torch threads): "
            "nothing recorded; evaluate a run on the machine that made it"
        )
    return result["failed_episodes"]


def main(cfg: Config) -> dict[tuple[str, str, int], list[dict]]:
    """Returns the failed episodes recorded, by (task, method, seed) of the runs evaluated again."""
    recorded = {}
    runs = tqdm(list(itertools.product(cfg.tasks, cfg.methods, cfg.seeds)), desc="runs evaluated again")
    for task, method, seed in runs:
        folder = cfg.run_folder(task, method, seed)
        path = folder / "summary.json"
        config = sweep.recorded_config(folder) if (folder / "settings.json").exists() else None
        if config is None or not sweep.finished(config):
            runs.write(f"{task} {method} seed {seed}: not finished in {cfg.output_dir}, skipped")
            continue
        summary = json.loads(path.read_text())
        if "final_failed_episodes" in summary:
            runs.write(f"{task} {method} seed {seed}: already recorded, skipped")
            continue
        failed = evaluate_again(config)
        path.write_text(json.dumps(summary | {"final_failed_episodes": failed}, indent=2))
        recorded[task, method, seed] = failed
        runs.write(
            f"{task} {method} seed {seed}: reproduced (success {summary['final_success_rate']}); "
            f"{len(failed)} failed episodes recorded, stopped in {sorted({row['stage'] for row in failed})}"
        )
    return recorded


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
