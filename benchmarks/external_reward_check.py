"""The keyframe reward's whole path, with its documented defaults, on a manipulation env from outside this repository.

Gymnasium-Robotics' Fetch pick-and-place from two cameras (``fetch_scripted.py``: the scene's external camera,
256 px, and a camera that follows the gripper, 128 px, the lab tasks' sizes), with scripted demos written for it:

1. demos: ``demos`` non-expert successes (seeds from 0) in the project's demo format, and ``holdout_demos`` more
   (seeds from 50000) for the generator's held-out evaluation;
2. the encoder, the keyframe targets and the generator made by ``recipes/train_encoder.py`` and
   ``recipes/train_generator.py``, run as commands (``run_recipe``: the settings each was started with are kept
   under ``commands/``) at their defaults but for what the pipeline sets (``recipes/artefacts.py``: the step counts,
   the encoder's architecture and threads, the demo count and camera sizes); the generator's held-out evaluation is
   train_generator's own (``generator/evaluation.json``);
3. the reward: ``KeyframeProgressReward`` with its default view weights and threshold (no task preset), targets from
   the generator, cosines centred on the generator checkpoint's ``latent_centre``;
4. held-out rollouts (seeds from 60000): ``episodes`` successes of the non-expert and as many taken off course in
   each failure mode of ``fetch_scripted.FAILURES``, scored from their frames as ``recipes/reward_benchmark.py``
   scores the lab tasks' (``kf_torchrl.reward_metrics``, at its ``BENCHMARK_DEFAULTS``), beside the demos' mean
   keyframe sequence as targets, kf_torchrl's default rule (``KeyframeProgressReward.from_demos``,
   ``DEFAULT_RULE``: the per-cell cosine over the cells that vary across the demos' frames, the generator's
   targets), each of the two and the mean sequence with one theta per stage set from the held-out demos
   (``demo_thresholds``), a clock
   and a success classifier trained on the demos' end frames.

Then, as a diagnostic, the best similarity each default target reaches over an episode, and the default reward at
other thetas (``--thresholds``).

Writes under ``--output-dir``: the demos, the encoder, the generator, the recorded rollouts (each made once and
reused; a folder made with other settings is refused, ``settings.json``), the settings the recipes were started with
(``commands/``), ``benchmark.md`` / ``benchmark.json``
(the reward benchmark's tables and goal, the generator's held-out evaluation, the diagnostic, the time of every
stage) and ``benchmark.png`` (progress against time for one rollout of each kind).

Run: ``.venv/bin/python benchmarks/external_reward_check.py [--episodes 10] [--output-dir ...]`` (needs
``pip install -e .[external]``: gymnasium-robotics).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import kf_lab  # noqa: F401  (first: sets MUJOCO_GL=egl before anything imports mujoco)

import fetch_scripted as fetch
import numpy as np
import torch
import tyro
from tensordict import TensorDict
from tqdm import tqdm

from kf_recipes import artefacts
from kf_recipes.commands import config_to_json, run_recipe
from kf_recipes.factories import IMAGES, VIEWS, demo_latents
from kf_torchrl.data import DemoWriter, load_demos, make_episode, relabel_rewards
from kf_torchrl.encoders import LatentEncoder, VQConfig, load_checkpoint
from kf_torchrl.keyframes import KeyframeConfig, demo_mean_sequence
from kf_torchrl.modules import GeneratorTargets, load_generator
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
from kf_torchrl.transforms import DEFAULT_RULE, FixedTargets, KeyframeProgressReward, demo_thresholds

TASK = "fetch_pick_and_place"


def recipe_defaults(config_class) -> dict:
    """A recipe config's documented defaults, from its dataclass fields (its ``__post_init__`` wants a lab task)."""
    defaults = {}
    for item in dataclasses.fields(config_class):
        if item.default is not dataclasses.MISSING:
            defaults[item.name] = item.default
        elif item.default_factory is not dataclasses.MISSING:
            defaults[item.name] = item.default_factory()
    return defaults


PIPELINE = recipe_defaults(artefacts.ArtefactsConfig)


@dataclass
class Config:
    """The keyframe reward's whole path on Fetch pick-and-place; every default is the pipeline's, the library's or
    the reward benchmark's."""

    demos: int = 20
    """non-expert training demos (the paper's count, as the lab tasks collect; the pipeline's own default is the
    task's, which Fetch does not have)"""
    holdout_demos: int = PIPELINE["holdout_demos"]
    """held-out demos for the generator's evaluation and the demo thresholds"""
    image_size: int = PIPELINE["image_size"]
    """front camera side in pixels"""
    wrist_image_size: int = PIPELINE["wrist_image_size"]
    """wrist camera side in pixels"""
    max_episode_steps: int = 120
    """time limit (about 2.5 times the non-expert's mean demo; Fetch's own 50 is shorter than some demos)"""
    encoder: VQConfig = field(default_factory=lambda: PIPELINE["encoder"])
    """the encoder's architecture and quantiser"""
    encoder_steps: int = PIPELINE["encoder_steps"]
    """encoder training steps"""
    encoder_threads: int = PIPELINE["encoder_threads"]
    """torch CPU threads while the encoder trains (its weights depend on it)"""
    generator_steps: int = PIPELINE["generator_steps"]
    """generator training steps"""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """keyframe extraction knobs"""
    episodes: int = BENCHMARK_DEFAULTS["episodes"]
    """held-out rollouts of each kind (successes, each failure mode); those that end the other way are left out"""
    seed: int = BENCHMARK_DEFAULTS["seed"]
    """first held-out rollout seed"""
    classifier_steps: int = BENCHMARK_DEFAULTS["classifier_steps"]
    """training steps of the success classifier"""
    end_frames: int = BENCHMARK_DEFAULTS["end_frames"]
    """last frames of each demo labelled success for the classifier"""
    thresholds: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6)
    """theta of the diagnostic sweep beside the default (generator targets, the default view weights)"""
    threads: int = BENCHMARK_DEFAULTS["threads"]
    """torch CPU threads outside the encoder's training (the generator trains on them)"""
    output_dir: Path = Path("outputs/external_reward_check")
    """where the demos, the artefacts, the rollouts and the tables go"""


def run_episode(env: fetch.FetchCameras, picker: fetch.ScriptedPicker, seed: int) -> dict:
    """One episode from ``reset(seed=seed)``: observations ``[T + 1]``, actions, rewards, true stages, the env's
    success and latched failure flags, and the env's seconds per step (physics and both renders)."""
    obs, info = env.reset(seed=seed)
    observations, actions, rewards, stages, seconds = [obs], [], [], [int(info["stage"])], 0.0
    terminated = False
    for _ in range(env.max_episode_steps):
        action = picker.act()
        start = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        seconds += time.perf_counter() - start
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        stages.append(int(info["stage"]))
        if terminated or truncated:
            break
    flags = sorted(key[len("failure_") :] for key, value in info.items() if key.startswith("failure_") and value)
    return {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "stages": stages,
        "terminated": bool(terminated),
        "success": bool(info["is_success"]),
        "flags": flags,
        "env_seconds_per_step": seconds / len(actions),
    }


def collect_demos(cfg: Config, path: Path, count: int, first_seed: int) -> None:
    """``count`` successful non-expert demos (seeds tried in order from ``first_seed``) in the demo format."""
    if (path / "manifest.json").exists():
        return
    env = fetch.FetchCameras(cfg.image_size, cfg.wrist_image_size, cfg.max_episode_steps)
    metadata = {
        "task": TASK,
        "env_id": f"gymnasium_robotics/{fetch.ENV_ID}",
        "instruction": fetch.INSTRUCTION,
        "stages": list(fetch.STAGES),
        "failure_modes": [mode.name for mode in fetch.FAILURES],
        "control_hz": fetch.CONTROL_HZ,
        "image_size": cfg.image_size,
        "wrist_image_size": cfg.wrist_image_size,
        "demonstrator": "non_expert",
    }
    seeds = []
    with DemoWriter(path, metadata) as writer, tqdm(total=count, desc=f"demos in {path}") as progress:
        for seed in range(first_seed, first_seed + 3 * count):
            episode = run_episode(env, fetch.ScriptedPicker(env, "non_expert", seed=seed), seed)
            if episode["success"]:
                keys = ("observations", "actions", "rewards", "terminated", "stages")
                writer.add_episode(make_episode(*(episode[key] for key in keys)))
                seeds.append(seed)
                progress.update()
            if len(seeds) == count:
                break
        else:
            raise RuntimeError(f"only {len(seeds)} of {count} demos succeeded; nothing was written")
        writer.metadata.update(seeds=seeds, successes=[True] * count)
    env.close()


def make_encoder(cfg: Config, demos: Path, path: Path) -> LatentEncoder:
    """The VQ encoder, trained by the train_encoder recipe on the demos at ``demos`` (its task from their metadata;
    its batch size, learning rate and seed; the pipeline's steps, architecture and threads) unless already there."""
    if not path.exists():
        settings = {
            "demos_path": str(demos),
            "output_dir": str(path.parent),
            "model": config_to_json(cfg.encoder),
            "steps": cfg.encoder_steps,
            "threads": cfg.encoder_threads,
        }
        run_recipe("train_encoder", settings, cfg.output_dir / "commands" / "train_encoder.json")
    return LatentEncoder(load_checkpoint(path))


def make_generator(cfg: Config, demos: Path, encoder: Path, path: Path):
    """The keyframe generator (w/ KE targets), trained by the train_generator recipe (its width, depth, batch size,
    learning rate and seed) unless already there, and evaluated by it on the held-out demos (the reward's default
    view weights: Fetch has no task preset); returns the generator, its extra (the latent centre) and the
    evaluation, per predictor the fused centred cosine of its targets to the held-out demos' own keyframe sequences,
    per stage."""
    evaluation = path.parent / "evaluation.json"
    if not evaluation.exists():  # the recipe trains a generator not yet there, and evaluates it
        settings = {
            "demos_path": str(demos),
            "encoder_path": str(encoder),
            "holdout_path": str(cfg.output_dir / "holdout_demos"),
            "output_dir": str(path.parent),
            "targets": "keyframes",
            "keyframes": config_to_json(cfg.keyframes),
            "steps": cfg.generator_steps,
            "threads": cfg.threads,
        }
        run_recipe("train_generator", settings, cfg.output_dir / "commands" / "train_generator.json")
    generator, extra = load_generator(path, return_extra=True)
    return generator, extra, json.loads(evaluation.read_text())["similarity"]


def record_rollouts(cfg: Config) -> tuple[list[dict], dict]:
    """The held-out rollouts (frames ``[T + 1]``, true stages, success, flags), recorded once and reused while the
    settings match; and how many of each kind ended the other way (left out)."""
    settings = {"episodes": cfg.episodes, "seed": cfg.seed, "sizes": [cfg.image_size, cfg.wrist_image_size]}
    settings |= {"max_episode_steps": cfg.max_episode_steps, "failures": [vars(mode) for mode in fetch.FAILURES]}
    path = cfg.output_dir / "rollouts.pt"
    if path.exists():
        saved = torch.load(path, weights_only=False)
        if saved["settings"] == settings:
            return saved["rollouts"], saved["left_out"]
    env = fetch.FetchCameras(cfg.image_size, cfg.wrist_image_size, cfg.max_episode_steps)
    rollouts, left_out = [], {}
    for mode in (None, *fetch.FAILURES):
        kind = "success" if mode is None else mode.name
        for i in tqdm(range(cfg.episodes), desc=f"rollouts: {kind}"):
            seed = cfg.seed + i
            episode = run_episode(env, fetch.ScriptedPicker(env, "non_expert", mode, seed=seed), seed)
            if episode["success"] != (mode is None):
                left_out[kind] = left_out.get(kind, 0) + 1
                continue
            frames = episode.pop("observations")
            images = {key: torch.as_tensor(np.stack([f[key] for f in frames])) for key in IMAGES}
            rollouts.append(
                {
                    "kind": kind,
                    "seed": seed,
                    "success": episode["success"],
                    "frames": TensorDict(images, [len(frames)]),
                    "stage": torch.tensor(episode["stages"]),
                    "flags": episode["flags"],
                    "env_seconds_per_step": episode["env_seconds_per_step"],
                }
            )
    env.close()
    torch.save({"settings": settings, "rollouts": rollouts, "left_out": left_out}, path)
    return rollouts, left_out


def score(cfg: Config, demos, holdout, encoder, generator, extra, rollouts) -> tuple[dict, dict, list[TensorDict]]:
    """Each reward's measures over the rollouts (``reward_metrics.measures``, with its seconds per step), its
    progress per rollout, and the rollouts' latents; ``holdout``: the held-out demos' latents, which set the demo
    thresholds' rows (``demo_thresholds``)."""
    latents, encode_seconds = encode_episodes(encoder, [rollout["frames"] for rollout in rollouts])
    horizon, centre = generator.config.horizon, extra["latent_centre"]
    mean = demo_mean_sequence(demos, encoder, "keyframes", cfg.keyframes, VIEWS)
    per_demo = demo_latents(demos, encoder)
    cells = encoder.autoencoder.config.grid_size**2

    def generated():
        return GeneratorTargets(generator, extra["instruction"], seed=cfg.seed)

    def default(**kwargs):  # the documented defaults: no preset, view_weights and threshold as the transform has them
        return KeyframeProgressReward(generated(), horizon=horizon, centre=centre, **kwargs)

    def mean_sequence(**kwargs):
        return KeyframeProgressReward(FixedTargets(mean), horizon=horizon, centre=centre, **kwargs)

    def default_rule(**kwargs):  # as train_online.py --stage-rule kf_torchrl builds it
        return KeyframeProgressReward.from_demos(
            generated(), torch.cat(per_demo), cells, centre=centre, horizon=horizon, **kwargs
        )

    rewards = {
        "default": default(),
        "default, mean sequence": mean_sequence(),
        "kf_torchrl default": default_rule(),
        # theta per stage from the held-out demos (the generator's evaluation demos, which it was not trained on)
        "default, demo thresholds": default(threshold=demo_thresholds(default(), holdout)),
        "kf_torchrl default, demo thresholds": default_rule(threshold=demo_thresholds(default_rule(), holdout)),
        "default, mean sequence, demo thresholds": mean_sequence(threshold=demo_thresholds(mean_sequence(), holdout)),
    }
    progress, seconds = {}, {}
    for name, reward in rewards.items():
        scored = [keyframe_progress(latent, reward) for latent in tqdm(latents, desc=name)]
        progress[name] = [stages for stages, _ in scored]
        seconds[name] = encode_seconds + float(np.mean([s for _, s in scored]))
    bonuses, penalty = reward.bonuses, reward.step_penalty
    length = float(np.mean(demos.lengths)) - 1
    progress["clock"] = [clock_progress(len(latent) - 1, horizon, length) for latent in latents]
    seconds["clock"] = 0.0
    progress["success classifier"], seconds["success classifier"] = classifier_progress(
        per_demo, latents, horizon, VIEWS, cfg.end_frames, cfg.classifier_steps
    )
    seconds["success classifier"] += encode_seconds
    rows = {
        name: measures(rollouts, series, bonuses, penalty) | {"seconds_per_step": seconds[name]}
        for name, series in progress.items()
    }
    for name, reward in rewards.items():
        rows[name]["threshold"] = reward.threshold
    return rows, progress, latents


def diagnose(cfg: Config, generator, extra, rollouts: list[dict], latents: list[TensorDict]) -> dict:
    """Why the default reward goes as far as it does: the best fused similarity each of its targets reaches over an
    episode (mean over each kind's rollouts; a stage advances at theta), and its measures at other thetas."""

    def reward(threshold=None):
        source = GeneratorTargets(generator, extra["instruction"], seed=cfg.seed)  # the default row's draws
        options = {} if threshold is None else {"threshold": threshold}
        return KeyframeProgressReward(
            source, horizon=generator.config.horizon, centre=extra["latent_centre"], **options
        )

    best, default = {}, reward()
    for rollout, latent in zip(rollouts, latents):
        best.setdefault(rollout["kind"], []).append(best_similarity(latent, default))
    sweep = {}
    for threshold in cfg.thresholds:
        scored = reward(threshold)
        progress = [keyframe_progress(latent, scored)[0] for latent in latents]
        sweep[threshold] = measures(rollouts, progress, scored.bonuses, scored.step_penalty)
    return {"best_similarity": {k: torch.stack(v).mean(0).tolist() for k, v in best.items()}, "sweep": sweep}


def best_similarity(latents: TensorDict, reward: KeyframeProgressReward) -> torch.Tensor:
    """The best fused similarity to each of the H targets over one episode, replayed through the transform as
    ``keyframe_progress`` replays it (``keyframe_similarities``: every observation against every target)."""
    keys, steps = list(reward.in_keys), latents.batch_size[0] - 1
    following = latents[1:].select(*keys).clone()
    zeros = torch.zeros(steps, 1, dtype=torch.bool)
    following.update({"reward": torch.zeros(steps, 1), "done": zeros, "terminated": zeros})
    transitions = latents[:-1].select(*keys).clone().set("next", following)
    return relabel_rewards(transitions, reward, keys)["next", reward.similarities_key].max(0).values


def check_settings(cfg: Config) -> None:
    """Records what the artefacts are made with; refuses an output folder whose artefacts were made otherwise."""
    made_by = ("demos", "holdout_demos", "image_size", "wrist_image_size", "max_episode_steps", "encoder")
    made_by += ("encoder_steps", "encoder_threads", "generator_steps", "keyframes")
    settings = {name: value for name, value in dataclasses.asdict(cfg).items() if name in made_by}
    path = cfg.output_dir / "settings.json"
    if path.exists() and json.loads(path.read_text()) != json.loads(json.dumps(settings)):
        raise ValueError(f"{cfg.output_dir} holds artefacts made with other settings ({path}): pick another folder")
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=2))


def report(cfg: Config, rows: dict, goals: dict, rollouts: list[dict], left_out: dict, extra: dict) -> str:
    """The reward benchmark's header line and tables, then the generator's evaluation and the time of each stage."""
    counts = {kind: sum(r["kind"] == kind for r in rollouts) for kind in dict.fromkeys(r["kind"] for r in rollouts)}
    flags = {kind: sorted({f for r in rollouts if r["kind"] == kind for f in r["flags"]}) for kind in counts}
    env_ms = 1000 * float(np.mean([r["env_seconds_per_step"] for r in rollouts]))
    defaults = inspect.signature(KeyframeProgressReward).parameters
    evaluation = markdown_table(
        ["predictor", *(f"stage {h + 1}" for h in range(cfg.keyframes.horizon)), "mean"],
        [[name, *values, float(np.mean(values))] for name, values in extra["evaluation"].items()],
    )
    clock = markdown_table(["stage", "seconds"], [[name, f"{s:.0f}"] for name, s in extra["seconds"].items()])
    best = markdown_table(
        ["rollouts", *(f"target {h + 1}" for h in range(cfg.keyframes.horizon))],
        [[kind, *values] for kind, values in extra["best_similarity"].items()],
    )
    columns = ("spearman", "auc_return", "auc_bonus", "false_completion", "success_completion", "bonus_success")
    sweep = markdown_table(
        ["theta", "Spearman (successes)", "AUC, return", "AUC, stage bonus", "false completion"]
        + ["successes completing", "bonus, success"],
        [[f"{theta:g}", *(row[c] for c in columns)] for theta, row in extra["sweep"].items()],
    )
    return (
        f"{TASK} ({fetch.ENV_ID}, gymnasium-robotics): {counts} held-out rollouts (seeds from {cfg.seed}; left "
        f"out, ended the other way: {left_out}); failure flags raised: {flags}; env step (physics and rendering) "
        f"{env_ms:.1f} ms. default: KeyframeProgressReward at its defaults (view weights "
        f"{defaults['view_weights'].default}, theta {defaults['threshold'].default}), generator targets; kf_torchrl "
        f"default: KeyframeProgressReward.from_demos (DEFAULT_RULE {DEFAULT_RULE}), generator targets.\n\n"
        + benchmark_tables(rows, goals)
        + f"\n\nThe generator on {cfg.holdout_demos} held-out demos (fused centred cosine to their own keyframe "
        f"sequence, the reward's default view weights):\n\n{evaluation}\n\nThe default reward's best fused "
        f"similarity to each of its targets over an episode (mean over the rollouts of each kind; a stage advances "
        f"once its target reaches theta):\n\n{best}\n\nThe same reward at other thetas (a diagnostic, not the "
        f"defaults):\n\n{sweep}\n\nTime (this machine, this run):\n\n{clock}"
    )


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    check_settings(cfg)
    out, seconds, start = cfg.output_dir, {}, time.perf_counter()

    def lap(name: str) -> None:
        nonlocal start
        seconds[name] = time.perf_counter() - start
        start = time.perf_counter()

    collect_demos(cfg, out / "demos", cfg.demos, 0)
    collect_demos(cfg, out / "holdout_demos", cfg.holdout_demos, 50_000)
    demos = load_demos(out / "demos", min_length=cfg.keyframes.horizon + 1)
    lap("demos (training and held-out)")
    encoder = make_encoder(cfg, out / "demos", out / "encoder" / "encoder.pt")
    lap("encoder")
    generator, extra, evaluation = make_generator(
        cfg, out / "demos", out / "encoder" / "encoder.pt", out / "generator" / "generator.pt"
    )
    lap("generator")
    rollouts, left_out = record_rollouts(cfg)
    lap("held-out rollouts")
    holdout = demo_latents(load_demos(out / "holdout_demos", min_length=cfg.keyframes.horizon + 1), encoder)
    rows, progress, latents = score(cfg, demos, holdout, encoder, generator, extra, rollouts)
    goals = {name: goal(rows, name) for name in rows if name not in ("clock", "success classifier")}
    lap("scoring (encoding, rewards, classifier)")
    diagnosis = diagnose(cfg, generator, extra, rollouts, latents)
    lap("diagnosis (similarities, theta sweep)")
    seconds["total"] = sum(seconds.values())
    text = report(cfg, rows, goals, rollouts, left_out, {"evaluation": evaluation, "seconds": seconds} | diagnosis)
    results = {"rows": rows, "goals": goals, "left_out": left_out, "generator_evaluation": evaluation}
    env_seconds = float(np.mean([r["env_seconds_per_step"] for r in rollouts]))
    results |= {"diagnosis": diagnosis, "seconds": seconds, "env_seconds_per_step": env_seconds}
    save_results(out, "benchmark", text, results)
    title = f"Fetch pick-and-place: progress on held-out rollouts (seed {rollouts[0]['seed']} of each kind)"
    plot_progress(rollouts, progress, generator.config.horizon, len(fetch.STAGES), out / "benchmark.png", title)
    print(f"\n{text}\n\n{out / 'benchmark.md'}, {out / 'benchmark.png'}")
    return results


if __name__ == "__main__":
    main(tyro.cli(Config))
