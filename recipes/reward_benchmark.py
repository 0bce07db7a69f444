"""The reward benchmark: how well each progress reward follows the true stage and tells success from failure.

Held-out rollouts of each lab task (seeds from 60000: new object positions, the same ones for every kind): the
scripted non-expert's successes, and the same demonstrator taken off course into each of the task's failure modes
(``FAILURES``), which run to the time limit. Each rollout is recorded once (both cameras at the demos' sizes, the
simulator's stage and failure flags; ``rollouts.pt``, reused while the settings match) and every reward scores the
same frames, from the images alone (the simulator's state never enters a reward):

- ``paper``: ``KeyframeProgressReward`` as the paper has it: the task preset's view weights and theta, targets from
  the keyframe generator (w/ KE);
- ``paper w/o KE``: the same with the generator trained on uniform sequences;
- ``paper, mean sequence``: the same with the demos' mean keyframe sequence as every episode's targets (the
  baseline the generator has to beat);
- ``kf_torchrl default``: ``KeyframeProgressReward.from_demos`` (``DEFAULT_RULE``, ``train_online.py --stage-rule
  kf_torchrl``): the per-cell cosine over the cells that vary across the demos' frames, one view weighting and
  theta for every task, the keyframe generator's targets;
- ``paper, demo thresholds`` and ``kf_torchrl default, demo thresholds``: the same two rules with one theta per
  stage set from the task's held-out demos (``demo_thresholds``: each demo matched to its targets in order, stage
  h's theta the lowest of their similarities at target h, so each completes every stage; they are the generator's
  evaluation demos, which it was not trained on);
- ``paper, wrist CNN, mean sequence`` (where the artefacts have a wrist encoder: ``kf-pipeline --wrist-pixels 64``
  or ``kf-train-wrist-encoder``): the paper's rule with the wrist view read by the wrist ``PixelEncoder`` that
  behaviour cloning trained on the demos (the features an online run with ``--wrist-encoder`` computes for its actor
  anyway) instead of the VQ latents; its targets are the demos' mean sequence, the frames the keyframes are found on
  in the VQ latents, and its theta ``WRIST_CNN_THRESHOLD``, one for every task;
- ``clock``: a progress index that counts only time (``clock_progress`` over the demos' mean length);
- ``success classifier``: ``SuccessClassifier`` on the frozen latents, trained on the demos' last frames against
  their other frames (as HIL-SERL and LeRobot train theirs); progress jumps to H, the whole bonus, the first time
  P(success) >= 0.5, as a classifier-rewarded episode ends there.

Per reward: Spearman of its progress against the true stage (mean over the successful rollouts); the AUC of success
against failure of the episode return and of the stage bonus alone (failures run to the time limit, so the return
also counts length); the false-completion rate (failed rollouts that reach all H stages); the share of successes
that do; the encoding and reward time per step beside the env's own (physics and rendering). Then a table per
failure mode, a figure of progress against time for a success and each failure mode, and the goal of issue 30
(Spearman >= 0.9, false completion <= 5 %, bonus AUC >= 0.95, ahead of the clock and the classifier on Spearman and
false completion), met or not, per keyframe reward.

Run: ``.venv/bin/python recipes/reward_benchmark.py --tasks petri_dish_delidding`` on the artefacts of
``recipes/pipeline.py --task T --prepare-only --generators keyframes uniform`` (``--artefacts-dir``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import kf_lab

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from tqdm import tqdm

from kf_recipes.commands import recipe_cli
from kf_recipes.factories import IMAGES, VIEWS, WRIST_FEATURES, demo_latents, generator_path, wrist_encoder_path
from kf_torchrl._validation import positive_int
from kf_torchrl.data import load_demos
from kf_torchrl.encoders import LatentEncoder, load_checkpoint
from kf_torchrl.keyframes import demo_mean_sequence
from kf_torchrl.modules import GeneratorTargets, load_generator, load_pixel_encoder
from kf_torchrl.record import markdown_table, plot_progress, save_results
from kf_torchrl.reward_metrics import (
    BENCHMARK_DEFAULTS,
    benchmark_tables,
    classifier_progress,
    clock_progress,
    encode_episodes,
    goal,
    keyframe_progress,
    measures,
)
from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward, demo_thresholds, geometric_bonuses

FAILURES = {
    "petri_dish_delidding": (
        kf_lab.FailureMode("premature_release", "tool", stage=3, delay=2, value=-1.0),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.015),
        kf_lab.FailureMode("stall_while_lifting", "stall", stage=2, delay=2),
    ),
    "centrifuge_tube_loading": (
        kf_lab.FailureMode("early_drop", "tool", stage=2, delay=3, value=-1.0),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.015),
        kf_lab.FailureMode("stall_before_insertion", "stall", stage=2, delay=3),
    ),
    "liquid_transfer": (
        kf_lab.FailureMode("early_dispense", "tool", stage=3, delay=1, value=1.0),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.018),
        kf_lab.FailureMode("stall_before_spraying", "stall", stage=2, delay=2),
    ),
    "tip_attachment": (
        kf_lab.FailureMode("skipped_insertion", "up", stage=1),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.004),
        kf_lab.FailureMode("stall_during_insertion", "stall", stage=1),
    ),
    # The protocols go off course late in the chain, after most of the work: a reward must still not pay in full.
    "pipetting_protocol": (
        kf_lab.FailureMode("early_dispense", "tool", stage=6, delay=1, value=1.0),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.004),
        kf_lab.FailureMode("stall_before_ejecting", "stall", stage=7, delay=2),
    ),
    "sample_run": (
        kf_lab.FailureMode("early_drop", "tool", stage=6, delay=3, value=-1.0),
        kf_lab.FailureMode("misjudged_position", "offset", value=0.015),
        kf_lab.FailureMode("stall_before_closing", "stall", stage=8, delay=2),
    ),
}
for _variant in kf_lab.VARIANT_TASKS:  # a variant (a subclass of its task, at any depth) fails the ways its task does
    FAILURES[_variant] = next(
        FAILURES[cls.name] for cls in kf_lab.TASKS[_variant].__mro__[1:] if getattr(cls, "name", None) in FAILURES
    )


@dataclass
class Config:
    """The reward benchmark on held-out scripted rollouts."""

    tasks: tuple[str, ...] = kf_lab.PAPER_TASKS
    """lab tasks (the paper's four by default; FAILURES covers every task)"""
    artefacts_dir: Path = Path("outputs/pipeline")
    """where each task's demos, encoder and generators are (<artefacts-dir>/<task>)"""
    episodes: int = BENCHMARK_DEFAULTS["episodes"]
    """held-out rollouts of each kind (successes, each failure mode); rollouts of a kind that end the other way
    (a failure that still succeeds) are left out and counted"""
    seed: int = BENCHMARK_DEFAULTS["seed"]
    """first held-out seed"""
    classifier_steps: int = BENCHMARK_DEFAULTS["classifier_steps"]
    """training steps of the success classifier"""
    end_frames: int = BENCHMARK_DEFAULTS["end_frames"]
    """last frames of each demo labelled success for the classifier"""
    output_dir: Path = Path("outputs/reward_benchmark")
    """tables, figures and the recorded rollouts go to <output-dir>/<task>"""
    threads: int = BENCHMARK_DEFAULTS["threads"]
    """torch CPU threads"""
    thresholds: tuple[float, ...] = ()
    """also score the paper's rule and the kf_torchrl default at each of these theta (rows "paper, theta 0.6", ...;
    not drawn in the figure): to choose theta on development rollouts (--seed 70000), never on the held-out ones"""

    def __post_init__(self):
        unknown = set(self.tasks) - set(kf_lab.TASK_NAMES)
        if unknown or not self.tasks:
            raise ValueError(f"tasks must be among {kf_lab.TASK_NAMES}, got {self.tasks}")
        for name in ("episodes", "classifier_steps", "end_frames"):
            positive_int(name, getattr(self, name))


class OffCourseExpert(kf_lab.ScriptedExpert):
    """The scripted non-expert, taken off course in ``mode`` (``None``: on course).

    Its plans wait to be aligned before they grasp or descend, so on three tasks and the sample run an ``offset``
    leaves it hovering beside the object (no failure flag, the time runs out); on tip attachment and the pipetting
    protocol it presses off-centre, where the nozzle misses the opening (6 of the first 10 held-out seeds raise
    ``misalignment`` on each). ``flags`` in the results says which flags each kind raised.
    """

    def __init__(self, env, mode: kf_lab.FailureMode | None, seed: int):
        super().__init__(env, "non_expert", seed=seed)
        self.mode, self.steps_in_stage = mode, 0
        if mode is not None and mode.kind == "offset":
            self.target_offset = np.array([mode.value, 0.0, 0.0])

    def act(self) -> np.ndarray:
        action, mode, task = super().act(), self.mode, self.env.task
        if mode is None or mode.kind == "offset":
            return action
        self.steps_in_stage += task.stage == mode.stage
        if task.stage >= mode.stage and self.steps_in_stage > mode.delay:
            if mode.kind == "tool":
                action[6] = mode.value
            elif mode.kind == "up":
                action[:6] = (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
            else:
                action[:6] = 0.0
        return action


def record_rollout(env, mode: kf_lab.FailureMode | None, seed: int) -> dict:
    """One rollout's frames ``[T + 1]``, true stages ``[T + 1]``, success, failure flags and env seconds per step."""
    expert = OffCourseExpert(env, mode, seed)
    obs, info = env.reset(seed=seed)
    frames, stages, seconds = [obs], [int(info["stage"])], 0.0
    for _ in range(env.task.max_episode_steps):
        action = expert.act()
        start = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        seconds += time.perf_counter() - start
        frames.append(obs)
        stages.append(int(info["stage"]))
        if terminated or truncated:
            break
    images = TensorDict({key: torch.as_tensor(np.stack([f[key] for f in frames])) for key in IMAGES}, [len(frames)])
    return {
        "kind": "success" if mode is None else mode.name,
        "seed": seed,
        "success": bool(info["is_success"]),
        "frames": images,
        "stage": torch.tensor(stages),
        "flags": sorted(key[len("failure_") :] for key, value in info.items() if key.startswith("failure_") and value),
        "env_seconds_per_step": seconds / (len(frames) - 1),
    }


def record_rollouts(cfg: Config, task: str, sizes) -> tuple[list[dict], dict]:
    """The task's held-out rollouts, recorded once and reused while the settings match; and how many of each kind
    ended the other way (left out)."""
    settings = {"task": task, "episodes": cfg.episodes, "seed": cfg.seed, "sizes": list(sizes)}
    settings["failures"] = [vars(mode) for mode in FAILURES[task]]
    path = cfg.output_dir / task / "rollouts.pt"
    if path.exists():
        saved = torch.load(path, weights_only=False)
        if saved["settings"] == settings:
            return saved["rollouts"], saved["left_out"]
    env = kf_lab.LabEnv(task, image_size=sizes[0], wrist_image_size=sizes[1])
    rollouts, left_out = [], {}
    for mode in (None, *FAILURES[task]):
        kind = "success" if mode is None else mode.name
        for i in tqdm(range(cfg.episodes), desc=f"{task} rollouts: {kind}"):
            rollout = record_rollout(env, mode, cfg.seed + i)
            if rollout["success"] == (mode is None):
                rollouts.append(rollout)
            else:
                left_out[kind] = left_out.get(kind, 0) + 1
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"settings": settings, "rollouts": rollouts, "left_out": left_out}, path)
    return rollouts, left_out


# theta of the wrist-CNN rows; chosen on development rollouts (seed 70000) of tip attachment and centrifuge tube
# loading among 0.4-0.9 (results/reward_benchmark_wrist_cnn/README.md)
WRIST_CNN_THRESHOLD = 0.4


@dataclass
class Artefacts:
    """What the rewards of one task are built from."""

    encoder: LatentEncoder
    generators: dict  # target kind -> (generator, extra)
    demos: object
    demo_latents: list[TensorDict]  # each demo's, for the kf_torchrl rule's cells and the success classifier
    holdout_latents: list[TensorDict]  # each held-out demo's (the generator's evaluation demos), for demo thresholds
    wrist_cnn: TensorDictModule | None  # the wrist PixelEncoder (wrist_image -> WRIST_FEATURES), where there is one


def load_artefacts(cfg: Config, task: str) -> Artefacts:
    run = cfg.artefacts_dir / task
    encoder = LatentEncoder(load_checkpoint(run / "encoder" / "encoder.pt"))
    generators = {
        kind: load_generator(generator_path(run, kind), return_extra=True) for kind in ("keyframes", "uniform")
    }
    demos = load_demos(run / "demos", verify="size")
    holdout = demo_latents(load_demos(run / "holdout_demos", verify="size"), encoder)
    path = wrist_encoder_path(run)
    wrist_cnn = TensorDictModule(load_pixel_encoder(path), ["wrist_image"], [WRIST_FEATURES]) if path.exists() else None
    return Artefacts(encoder, generators, demos, demo_latents(demos, encoder), holdout, wrist_cnn)


def keyframe_rewards(cfg: Config, task: str, artefacts: Artefacts) -> dict:
    """The keyframe rewards compared: name -> a function making a fresh transform (its target source seeded)."""
    generator, extra = artefacts.generators["keyframes"]
    centre, horizon = extra["latent_centre"], generator.config.horizon
    mean = demo_mean_sequence(artefacts.demos, artefacts.encoder, "keyframes", latent_keys=VIEWS)

    def preset(source, **kwargs):
        return KeyframeProgressReward.from_preset(task, source, **{"horizon": horizon, "centre": centre, **kwargs})

    def targets(kind):  # a fresh seeded source for each transform made
        model, info = artefacts.generators[kind]
        return GeneratorTargets(model, info["instruction"], seed=cfg.seed)

    def generated(kind, **kwargs):
        return lambda: preset(targets(kind), **kwargs)

    frames, cells = torch.cat(artefacts.demo_latents), artefacts.encoder.autoencoder.config.grid_size**2

    def default_rule(**kwargs):  # as train_online.py --stage-rule kf_torchrl builds it
        return lambda: KeyframeProgressReward.from_demos(
            targets("keyframes"), frames, cells, centre=centre, horizon=horizon, **kwargs
        )

    def calibrated(make):  # theta per stage from the held-out demos, under the rule's own similarity and targets
        return lambda: make(threshold=demo_thresholds(make()(), artefacts.holdout_latents))()

    rewards = {
        "paper": generated("keyframes"),
        "paper w/o KE": generated("uniform"),
        "paper, mean sequence": lambda: preset(FixedTargets(mean)),
        "kf_torchrl default": default_rule(),
        "paper, demo thresholds": calibrated(lambda **kwargs: generated("keyframes", **kwargs)),
        "kf_torchrl default, demo thresholds": calibrated(default_rule),
    }
    for theta in cfg.thresholds:
        rewards[f"paper, theta {theta:g}"] = generated("keyframes", threshold=theta)
        rewards[f"kf_torchrl default, theta {theta:g}"] = default_rule(threshold=theta)
    if artefacts.wrist_cnn is not None:
        wrist_cnn = wrist_cnn_rule(artefacts, centre, preset)
        rewards["paper, wrist CNN, mean sequence"] = wrist_cnn
        for theta in cfg.thresholds:
            rewards[f"paper, wrist CNN, mean sequence, theta {theta:g}"] = lambda theta=theta: wrist_cnn(
                threshold=theta
            )
    return rewards


def wrist_cnn_rule(artefacts: Artefacts, centre: dict, preset):
    """The paper's rule on the VQ front latents and the wrist CNN's features: a function making a fresh transform.
    Its targets are the demos' mean sequence of both (the keyframes found on the VQ latents of both views); its centre
    the generator's for the front view and the demo frames' mean feature for the wrist."""
    keys = ("image_latent", WRIST_FEATURES)
    encoder = TensorDictSequential(artefacts.encoder, artefacts.wrist_cnn)
    with torch.no_grad():
        mean = demo_mean_sequence(artefacts.demos, encoder, "keyframes", latent_keys=keys, keyframe_keys=VIEWS)
        features = torch.cat([artefacts.wrist_cnn.module(episode["wrist_image"]) for episode in artefacts.demos])
    centres = {"image_latent": centre["image_latent"], WRIST_FEATURES: features.mean(0)}
    return lambda threshold=WRIST_CNN_THRESHOLD: preset(
        FixedTargets(mean), latent_keys=keys, centre=centres, threshold=threshold
    )


def benchmark_task(cfg: Config, task: str) -> dict:
    artefacts = load_artefacts(cfg, task)
    rollouts, left_out = record_rollouts(cfg, task, artefacts.demos.camera_sizes)
    latents, encode_seconds = encode_episodes(artefacts.encoder, [rollout["frames"] for rollout in rollouts])
    cnn_seconds = 0.0
    if artefacts.wrist_cnn is not None:  # its features beside the latents, for the rows that read them
        features, cnn_seconds = encode_episodes(artefacts.wrist_cnn, [rollout["frames"] for rollout in rollouts])
        latents = [episode.update(more) for episode, more in zip(latents, features)]
    bonuses, penalty = geometric_bonuses(8), -0.05
    progress, seconds, thresholds = {}, {}, {}
    for name, make_reward in keyframe_rewards(cfg, task, artefacts).items():
        reward = make_reward()
        bonuses, penalty, thresholds[name] = reward.bonuses, reward.step_penalty, reward.threshold
        scored = [keyframe_progress(rollout, reward) for rollout in tqdm(latents, desc=f"{task} {name}")]
        progress[name] = [stages for stages, _ in scored]
        reads_cnn = WRIST_FEATURES in reward.in_keys
        seconds[name] = encode_seconds + cnn_seconds * reads_cnn + float(np.mean([s for _, s in scored]))
    length = float(np.mean(artefacts.demos.lengths)) - 1
    progress["clock"] = [clock_progress(len(r) - 1, len(bonuses), length) for r in latents]
    seconds["clock"] = 0.0
    progress["success classifier"], seconds["success classifier"] = classifier_progress(
        artefacts.demo_latents, latents, len(bonuses), VIEWS, cfg.end_frames, cfg.classifier_steps
    )
    seconds["success classifier"] += encode_seconds
    rows = {
        name: measures(rollouts, series, bonuses, penalty) | {"seconds_per_step": seconds[name]}
        for name, series in progress.items()
    }
    for name, threshold in thresholds.items():
        rows[name]["threshold"] = threshold
    goals = {name: goal(rows, name) for name in rows if name not in ("clock", "success classifier")}
    env_seconds = float(np.mean([r["env_seconds_per_step"] for r in rollouts]))
    counts = {kind: sum(r["kind"] == kind for r in rollouts) for kind in dict.fromkeys(r["kind"] for r in rollouts)}
    flags = {kind: sorted({f for r in rollouts if r["kind"] == kind for f in r["flags"]}) for kind in counts}
    text = (
        f"{task}: {counts} held-out rollouts (seeds from {cfg.seed}; left out, ended the other way: {left_out}); "
        f"failure flags raised: {flags}; env step (physics and rendering) {1000 * env_seconds:.1f} ms\n\n"
        + benchmark_tables(rows, goals)
    )
    out = cfg.output_dir / task
    save_results(
        out,
        "benchmark",
        text,
        {
            "rows": rows,
            "goals": goals,
            "counts": counts,
            "left_out": left_out,
            "flags": flags,
            "env_seconds_per_step": env_seconds,
        },
    )
    title = f"{task}: progress on held-out rollouts (seed {rollouts[0]['seed']} of each kind)"
    drawn = {name: series for name, series in progress.items() if ", theta " not in name}
    plot_progress(rollouts, drawn, len(bonuses), len(kf_lab.TASKS[task].stages), out / "benchmark.png", title)
    print(f"\n{text}\n\n{out / 'benchmark.md'}, {out / 'benchmark.png'}")
    return {"rows": rows, "goals": goals}


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    results = {task: benchmark_task(cfg, task) for task in cfg.tasks}
    if len(cfg.tasks) > 1:
        summary = markdown_table(
            ["task", "reward", "Spearman", "AUC, stage bonus", "false completion", "goal criteria met"],
            [
                [
                    task,
                    name,
                    row["spearman"],
                    row["auc_bonus"],
                    row["false_completion"],
                    f"{sum(result['goals'][name].values())} / 5" if name in result["goals"] else "",
                ]
                for task, result in results.items()
                for name, row in result["rows"].items()
            ],
        )
        save_results(cfg.output_dir, "summary", summary, {t: r["goals"] for t, r in results.items()})
        print(f"\n{summary}\n\n{cfg.output_dir / 'summary.md'}")
    return results


def cli() -> None:
    recipe_cli(main, Config)


if __name__ == "__main__":
    cli()
