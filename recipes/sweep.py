"""What the benchmark sweep and the recipes that read its runs share: the methods (each a configuration of the one
online recipe), the budgets, where a run lives and its config, whether it finished, and its final actor.
``benchmark``, ``evaluate_runs`` and ``reward_agreement`` read runs through it."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import kf_lab

from torchrl.checkpoint import Checkpoint

from kf_recipes import commands, factories
from kf_recipes.factories import ConditionName, OnlineConfig

# name -> (label, OnlineConfig fields). Settings each method's authors recommend; see docs/benchmark.md.
METHODS = {
    "ours": ("Ours", {}),  # keyframe reward with generated targets, consistency actor, ConRFTLoss
    "ours_wo_ke": ("Ours w/o KE", {"targets": "uniform"}),  # generator trained on uniform time-split targets
    "hil_conrft": ("HIL-ConRFT (sparse)", {"reward": "sparse"}),
    # SAC from scratch (no offline stage) with demos in the buffer, HIL-SERL's critic target and entropy target.
    "hil_serl": ("HIL-SERL", {"reward": "sparse", "loss": "sac"}),
    # BC of the same actor on demos and corrections only; it reads no reward (sparse is the cheaper to compute).
    "hg_dagger": ("HG-DAgger", {"loss": "bc", "demo_fraction": 1.0, "reward": "sparse"}),
    # Not the paper's: the keyframe reward with the env's success completing the stages not yet reached, so that
    # success always earns the whole bonus. Run only when asked for.
    "ours_verified": ("Ours + verified success", {"reward": "keyframe_verified"}),
    # kf_torchrl's reward setting beside the paper's rule (docs/reward.md): its stage rule, the stage in the actor's
    # and critic's inputs, the episode ending once every stage is completed. Run only when asked for.
    "ours_default": (
        "Ours (kf_torchrl default)",
        {"stage_rule": "kf_torchrl", "stage_observation": True, "episode_rule": True},
    ),
    # Its ablation: the same reward and episode rule, the learner blind to the stage (docs/reward.md). Only when asked.
    "ours_default_wo_stage": (
        "Ours (kf_torchrl default) w/o stage input",
        {"stage_rule": "kf_torchrl", "stage_observation": False, "episode_rule": True},
    ),
}
PAPER_METHODS = ("ours", "ours_wo_ke", "hil_conrft", "hil_serl", "hg_dagger")  # Table I's, the default sweep
# name -> OnlineConfig fields. "default": one seed of the 4 x 5 sweep in about two hours on a 2-core CPU;
# "paper": the paper's lower bound of 40 minutes of interaction at 10 Hz (24k env steps), with the same offline
# stage as "default" so that only the online budget differs; "bc_start": that offline stage alone, no online step (the
# final evaluation measures every method's offline start on "paper"'s 50 held-out episodes); "smoke": checks the
# machinery in seconds (CI), its figures mean nothing.
BUDGETS = {
    "default": {
        "frames": 2000,
        "offline_updates": 3000,
        "eval_every": 1000,
        "eval_episodes": 10,
        "final_eval_episodes": 30,
    },
    "paper": {
        "frames": 24_000,
        "offline_updates": 3000,
        "eval_every": 3000,
        "eval_episodes": 10,
        "final_eval_episodes": 50,
    },
    "bc_start": {
        "frames": 0,
        "offline_updates": 3000,
        "eval_every": 3000,
        "eval_episodes": 10,
        "final_eval_episodes": 50,
    },
    "smoke": {
        "frames": 80,
        "frames_per_batch": 40,
        "offline_updates": 2,
        "eval_every": 80,
        "eval_episodes": 1,
        "final_eval_episodes": 1,
        "batch_size": 16,
        "checkpoint_every": 40,
        "hidden": (32,),
    },
}


def check_selection(tasks, methods, budget: str | None = None) -> None:
    """Raises ``ValueError`` for an unknown or empty selection of tasks or methods, or an unknown budget (None: no
    budget chosen, as where the runs' own settings give it)."""
    for name, chosen, known in (
        ("task", tasks, kf_lab.TASK_NAMES),
        ("method", methods, METHODS),
        *([] if budget is None else [("budget", (budget,), BUDGETS)]),
    ):
        unknown = [value for value in chosen if value not in known]
        if unknown or not chosen:
            raise ValueError(
                f"{f'unknown {name} {unknown}' if unknown else f'no {name} chosen'}; expected some of {tuple(known)}"
            )


def run_dir(sweep_dir: Path, task: str, method: str, seed: int) -> Path:
    return sweep_dir / "runs" / task / method / f"seed{seed}"


def artefacts_folder(artefacts_dir: Path, seed: int, per_seed: bool) -> Path:
    """Where the artefacts (one folder per task) of the runs of ``seed`` are: ``artefacts_dir``, or with
    ``per_seed`` (each seed's own draw) ``artefacts_dir/seed<seed>``."""
    return artefacts_dir / f"seed{seed}" if per_seed else artefacts_dir


def run_config(
    task: str,
    method: str,
    seed: int,
    *,
    budget: str,
    artefacts_dir: Path,
    sweep_dir: Path,
    artefacts_per_seed: bool = False,
    threads: int = 1,
    q_weight: float = OnlineConfig.q_weight,
    condition: ConditionName = "assisted",
    wandb: bool = False,
    wrist_encoder: bool = False,
) -> OnlineConfig:
    """The one online recipe, configured for this method, budget and condition (the simulated human's protocol,
    the same for every method), reading the task's artefacts (``artefacts_folder``; with ``wrist_encoder``, the wrist
    encoder among them, for every method) and writing under the sweep's folder (``threads`` may differ from a run's
    own: how, not what, it computes)."""
    return OnlineConfig(
        task=task,
        seed=seed,
        run_dir=artefacts_folder(artefacts_dir, seed, artefacts_per_seed) / task,
        resume=True,
        output_dir=run_dir(sweep_dir, task, method, seed),
        wandb=wandb,
        threads=threads,
        q_weight=q_weight,
        condition=condition,
        wrist_encoder=wrist_encoder,
        **{**BUDGETS[budget], **METHODS[method][1]},
    )


def recorded_config(output_dir: Path, threads: int | None = None) -> OnlineConfig:
    """The config of the run at ``output_dir``, as its ``settings.json`` records it (budget, condition, wrist encoder,
    artefacts folder and all), with ``output_dir`` where the run is now (a run folder may have moved) and
    ``threads`` if given (how, not what, it computes). What the recipes that read a finished run use, so that no
    setting has to be given again; raises ``FileNotFoundError`` where no run is."""
    path = output_dir / "settings.json"
    if not path.exists():
        raise FileNotFoundError(f"no run at {output_dir} (its settings.json): run the benchmark first")
    return commands.config_from_file(
        OnlineConfig, path, output_dir=str(output_dir), **({} if threads is None else {"threads": threads})
    )


def finished(config: OnlineConfig) -> bool:
    """Whether the run's summary covers the budget; raises if the run there was made with other settings."""
    path = config.output_dir / "summary.json"
    if not path.exists():
        return False
    summary = json.loads(path.read_text())
    settings = config.output_dir / "settings.json"
    if not settings.exists():
        raise ValueError(
            f"{config.output_dir} has a summary.json but no settings.json, so nothing shows which "
            "settings it was made with: pick another --output-dir"
        )
    # every setting, as a resumed run checks them; the inputs are compared by the sweep
    factories.check_resumable(config, json.loads(settings.read_text()), check_inputs=False)
    if summary["frames"] > config.frames:  # tabulated under this budget, it would pass for a shorter run
        raise ValueError(
            f"{config.output_dir} holds a run of {summary['frames']} online env steps, more than this budget's "
            f"{config.frames}: pick another --output-dir"
        )
    return summary["frames"] == config.frames


def recorded_inputs(config: OnlineConfig) -> dict:
    """The input fingerprints a run's ``settings.json`` records."""
    return json.loads((config.output_dir / "settings.json").read_text())["inputs"]


def final_actor(config: OnlineConfig):
    """A finished run's inputs, its final actor (from its checkpoint) and the weights it evaluates with
    (``factories.evaluation_weights``); raises if the run is not there, or the artefacts there now are not the
    inputs it read."""
    if not finished(config):  # also raises if the run there was made with other settings
        raise FileNotFoundError(f"no finished run at {config.output_dir} (its summary.json): run the benchmark first")
    if not (config.output_dir / "checkpoint").exists():
        raise FileNotFoundError(
            f"the run at {config.output_dir} has no checkpoint (runs kept in results/ keep their "
            "records only): use it where it ran"
        )
    # its actor's encoder and task vector must be the ones it trained with
    factories.check_resumable(config, json.loads((config.output_dir / "settings.json").read_text()))
    inputs = factories.load_inputs(config)
    encoder, generator, _, _, task_vector = inputs
    actor, loss = factories.make_learner(config, encoder, task_vector, generator.config.horizon)
    Checkpoint(loss=loss).load(config.output_dir / "checkpoint", components=["loss"])
    with warnings.catch_warnings():  # "no target network updater": none is needed, nothing is trained here
        warnings.filterwarnings("ignore", message="No target network updater")
        weights = factories.evaluation_weights(config, loss)
    return inputs, actor, weights
