"""What the online recipes share: the online run's settings (``OnlineConfig``) and the factories that build its
env, reward, learner, demo buffer rows and intervener from them, as TorchRL's sota-implementations keep theirs in a
``utils.py`` beside the scripts. ``train_online``, ``train_actor_learner``, the benchmark's runs, ``evaluate_runs``
and ``reward_agreement`` assemble the same pieces from here.
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import re
import typing
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import kf_lab
import kf_robot

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Unbounded
from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.objectives import LossModule
from tqdm import tqdm

from kf_torchrl import runs
from kf_torchrl._validation import positive_int
from kf_torchrl.data import episode_transitions, load_demos, monte_carlo_returns, relabel_rewards
from kf_torchrl.encoders import RUNTIMES, LatentEncoder, load_checkpoint
from kf_torchrl.evaluation import evaluate
from kf_torchrl.hil import (
    GamepadIntervener,
    Intervener,
    InterventionBudget,
    InterventionConfig,
    KeyboardIntervener,
    ScriptedIntervener,
)
from kf_torchrl.keyframes import demo_mean_sequence
from kf_torchrl.modules import (
    ConsistencyActor,
    EDMConfig,
    EnsembleCritic,
    GeneratorTargets,
    GridPooling,
    ImageBackbone,
    LatentBackbone,
    load_generator,
    load_pixel_encoder,
    make_gaussian_actor,
)
from kf_torchrl.objectives import BC_LOSSES, ConRFTLoss, HILSERLLoss
from kf_torchrl.runs import fingerprints
from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward, LatentEncoding, SparseSuccessReward

IMAGES = ("image", "wrist_image")  # what the encoder reads
VIEWS = ("image_latent", "wrist_image_latent")  # what the keyframe reward reads
POOLED = ("image_latent_pooled", "wrist_image_latent_pooled")  # what the actor and critic read, and the replay keeps
OBSERVATION = (*POOLED, "proprio")
WRIST_FEATURES = "wrist_image_features"  # the frozen wrist PixelEncoder's output, with --wrist-encoder
# The choices of OnlineConfig's options as Literal types, so that tyro lists them in --help and refuses others on
# the command line; __post_init__ checks the same tuples for configs built in code. Values recorded in results/ stay.
TaskName = Literal[kf_lab.TASK_NAMES]
RewardName = Literal["keyframe", "keyframe_verified", "sparse"]
TargetsName = Literal["keyframes", "uniform"]
TargetSourceName = Literal["generator", "mean_sequence", "validated"]
StageRuleName = Literal["paper", "kf_torchrl"]
LossName = Literal["conrft", "bc", "sac"]
BCLossName = Literal[BC_LOSSES]
RuntimeName = Literal[RUNTIMES]
IntervenerName = Literal["scripted", "keyboard", "gamepad", "none"]
ConditionName = Literal["assisted", "budgeted"]
REWARDS = typing.get_args(RewardName)
TARGET_SOURCES = typing.get_args(TargetSourceName)
STAGE_RULES = typing.get_args(StageRuleName)
LOSSES = typing.get_args(LossName)
INTERVENERS = typing.get_args(IntervenerName)
CONDITIONS = typing.get_args(ConditionName)
GENERATOR_DIRS = {"keyframes": "generator", "uniform": "generator_uniform"}  # under run_dir, by target kind
# package.module:function, as entry points name an object
FACTORY_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


def transition_keys(observed: tuple) -> tuple:
    """What the replay keeps of a transition whose observation is ``observed``."""
    return (
        *observed,
        "action",
        "intervened",
        *(("next", key) for key in (*observed, "reward", "done", "terminated", "truncated")),
    )


STORED = transition_keys(OBSERVATION)
# What the replay keeps besides STORED when the learner observes the reward machine's state: the stage at t and
# t + 1 (the backbones' inputs) and what CRM relabels from (the similarities to all H targets, the stored success,
# the verification). Only then: runs without it keep today's replay, so their checkpoints stay loadable.
STAGE_STORED = (
    "keyframe_stage",
    *(("next", key) for key in ("keyframe_stage", "keyframe_similarities", "keyframe_success")),
)


@dataclass
class OnlineConfig:
    """HIL-ConRFT online training (recipes/train_online.py); every online recipe and the benchmark's runs take it."""

    task: TaskName = "petri_dish_delidding"
    """lab task"""
    run_dir: Path | None = None
    """where pipeline.py put the demos, encoder and generator (default outputs/pipeline/<task>)"""
    reward: RewardName = "keyframe"
    """keyframe (KeyframeProgressReward with generated targets), keyframe_verified (the same, with the env's success
    completing the stages not yet reached: every success earns the whole bonus; not the paper's reward) or sparse
    (-0.05 per step, +10 on success)"""
    targets: TargetsName = "keyframes"
    """what the keyframe reward's generator was trained on: keyframes (w/ KE) or uniform (w/o KE, the ablation)"""
    target_source: TargetSourceName = "generator"
    """where the keyframe reward's targets come from: generator (the paper's: sampled at every reset from the first
    frame), mean_sequence (the demos' mean sequence of those targets, the same every episode) or validated (of the
    two, the one closer to the held-out demos' real sequences in the generator's evaluation.json)"""
    stage_rule: StageRuleName = "paper"
    """when the keyframe reward's stage advances: paper (the task preset's view weights and theta, one cosine over
    each view's latent) or kf_torchrl (DEFAULT_RULE: the per-cell cosine over the cells that vary across the demos,
    one view weighting and theta for every task; docs/reward.md)"""
    stage_observation: bool = False
    """the actor's and critic's backbones also read the keyframe reward's stage (keyframe_stage, one-hot of H + 1):
    the reward machine's state as an observation (Icarte et al., JAIR 2022), without which the reward is not Markov
    in the learner's inputs; needs a keyframe reward. Off: the first benchmark protocol's inputs"""
    crm: bool = False
    """counterfactual relabelling (CRM): every sampled training batch's rows are relabelled under a machine state
    drawn uniformly from 0..H (stage, reward and next stage as KeyframeProgressReward.relabel_machine_state gives
    them; same batch size and cost); needs --stage-observation"""
    episode_rule: bool = False
    """the paper's episode rule: an episode ends once all H stages are completed (terminate_on_success) or on a
    verification; in simulation the env's own success ends it, playing the person's verdict. Needs a keyframe reward.
    Training episodes only: evaluations in simulation end on the env's success or time limit. Off: episodes end on
    the env's success or the time limit only (the first benchmark protocol)"""
    loss: LossName = "conrft"
    """conrft (consistency actor, ConRFTLoss); bc (the same actor, BC term only: HG-DAgger's learner, use with
    --demo-fraction 1 so it learns from demos and corrections); sac (TanhNormal actor, HILSERLLoss: HIL-SERL's SAC)"""
    bc_loss: BCLossName = "reconstruction"
    """ConRFT BC term: reconstruction (the released code's) or consistency (true consistency training)"""
    learner_factory: str | None = None
    """a learner of your own instead of --loss's: the import path package.module:function of a function that takes a
    factories.LearnerParts (this config, a backbone maker, the observation keys, the action spec, the device) and
    returns (actor, loss), a TensorDict actor writing "action" and a TorchRL LossModule (docs/online_training.md).
    Its offline stage trains the whole loss on demo rows; --loss, --bc-loss and the ConRFT weights are not used"""
    frames: int = 6_000
    """online env steps (the paper's budget is 24k-36k: 40-60 minutes at 10 Hz); 0: the offline stage and the final
    evaluation only, which measures the offline start (the benchmark's --budget bc_start)"""
    frames_per_batch: int = 100
    """env steps per collector batch"""
    updates_per_frame: float = 1.0
    """learner updates per collected env step (update-to-data ratio)"""
    offline_updates: int = 3000
    """updates on demos alone before online training (BC term only, critic warm-up; docs/online_training.md)"""
    calql_weight: float = 0.0
    """Cal-QL weight in the offline stage's critic loss (Cal-ConRFT; 0: a plain TD warm-up); conrft loss only"""
    batch_size: int = 256
    online_capacity: int = 50_000
    """online replay capacity (FIFO beyond it); the demo buffer holds the demos plus as many interventions"""
    demo_fraction: float = 0.5
    """share of each batch drawn from the demo buffer (demos + interventions)"""
    lr: float = 3e-4
    gamma: float = 0.97
    tau: float = 0.005
    """soft target update rate"""
    bc_weight: float = 0.5
    q_weight: float = 0.1
    """lambda_Q (ConRFTLoss keeps the paper's 1.0 as its default; why the recipe's is lower: docs/online_training.md)"""
    q_warmup_frames: int = 0
    """online env steps over which the Q weight ramps linearly from 0 to q_weight (0: full weight at once)"""
    sample_bc: bool = True
    """BC also on the one-step sample the policy acts with (ConRFTLoss.sample_bc): keeps fine-tuning stable"""
    bc_on_demos_only: bool = True
    """apply the BC term to demo-buffer rows only (else to every row, as the released code does)"""
    exploration_sigma: float = 0.1
    """std of the exploration noise added to the policy's action while collecting"""
    hidden: tuple[int, ...] = (256, 256)
    """actor head and critic widths"""
    encoder_runtime: RuntimeName = "torch"
    """where the frozen encoder's convolutions run: torch, or onnxruntime (exported once at start; 1.4-2x the
    encoder's speed on a CPU, docs/reward.md). Latents agree to float rounding, not bit for bit"""
    pool: int = 2
    """VQ grid cells average-pooled on a side for the actor and critic inputs (2: 512-d latents become 128-d)"""
    wrist_encoder: bool = False
    """the actor and critic also read the features of the frozen wrist-camera PixelEncoder in run_dir/wrist_encoder
    (train_wrist_encoder.py, or kf-pipeline --wrist-pixels 64), computed once per env step and stored; for the
    precision tasks, where the pooled latents place an object too coarsely (docs/lab_tasks.md#headroom). Off: the
    first benchmark protocol's inputs"""
    intervener: IntervenerName = "scripted"
    """who may take over (HIL): scripted (the task's expert; simulation only), keyboard or gamepad (a person, e.g. on
    a robot; kf_torchrl.hil's devices, which need pynput or pygame), none (plain RL from demos)"""
    intervention: InterventionConfig = field(default_factory=InterventionConfig)
    """scripted intervener rules (stall, tool disagreement, workspace), takeover length, takeovers per episode; the
    tool rule is on in both conditions (--intervention.tool-tolerance None turns it off)"""
    condition: ConditionName = "assisted"
    """the simulated human's protocol (docs/online_training.md): assisted (the scripted expert takes over whenever a
    rule fires: the first benchmark protocol) or budgeted (the same rules within a human budget fixed for every
    method: at most --human-budget of the online steps driven by the expert, none from --human-until of them on;
    the intervener enforces it)"""
    human_budget: float = 0.1
    """budgeted: the most intervened env steps over the run, as a share of --frames (rounded down)"""
    human_until: float = 0.5
    """budgeted: the share of --frames from which no takeover starts or continues (0.5: none in the second half)"""
    eval_ema: bool = True
    """evaluate the EMA of the actor (ConRFT's target actor, tau) rather than its latest weights"""
    eval_every: int = 2000
    """env steps between evaluations"""
    eval_episodes: int = 10
    final_eval_episodes: int = 50
    video: bool = True
    """save the first final-evaluation episode (front view above the wrist view) as eval_episode.gif"""
    checkpoint_every: int = 3000
    """env steps between checkpoints"""
    resume: bool = False
    """continue from the run's last checkpoint"""
    robot_port: int | None = None
    """train on a robot: kf_robot's RobotEnv talking to the robot's server at this port (this client's CURVE key
    folder, if the server has keys, from $KF_ROBOT_KEYS); evaluations then run on the same robot between collector
    batches. The scripted intervener needs the simulator: pick another --intervener"""
    robot_host: str = "127.0.0.1"
    seed: int = 0
    output_dir: Path | None = None
    """default outputs/online/<task>/<reward>_seed<seed>"""
    wandb: bool = True
    """also log to wandb (offline mode; sync later with `wandb sync`)"""
    threads: int = 2
    """torch CPU threads"""

    def __post_init__(self):
        if self.task not in kf_lab.TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; expected one of {kf_lab.TASK_NAMES}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.targets not in GENERATOR_DIRS:
            raise ValueError(f"targets must be one of {tuple(GENERATOR_DIRS)}, got {self.targets!r}")
        if self.stage_rule not in STAGE_RULES:
            raise ValueError(f"stage_rule must be one of {STAGE_RULES}, got {self.stage_rule!r}")
        if self.target_source not in TARGET_SOURCES:
            raise ValueError(f"target_source must be one of {TARGET_SOURCES}, got {self.target_source!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.bc_loss not in BC_LOSSES:
            raise ValueError(f"bc_loss must be one of {BC_LOSSES}, got {self.bc_loss!r}")
        if self.encoder_runtime not in RUNTIMES:
            raise ValueError(f"encoder_runtime must be one of {RUNTIMES}, got {self.encoder_runtime!r}")
        for name in (
            "frames_per_batch",
            "batch_size",
            "eval_every",
            "eval_episodes",
            "final_eval_episodes",
            "checkpoint_every",
            "threads",
            "online_capacity",
        ):
            positive_int(name, getattr(self, name))
        for name in ("frames", "offline_updates", "q_warmup_frames"):
            positive_int(name, getattr(self, name), minimum=0)
        if min(self.updates_per_frame, self.calql_weight) < 0:
            raise ValueError("updates_per_frame and calql_weight must be >= 0")
        if self.intervener not in INTERVENERS:
            raise ValueError(f"intervener must be one of {INTERVENERS}, got {self.intervener!r}")
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        for name in ("human_budget", "human_until"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a share of the online steps in [0, 1], got {getattr(self, name)}")
        if self.condition == "budgeted" and self.intervener in ("keyboard", "gamepad"):
            raise ValueError("the budgeted condition budgets the simulated human: use --intervener scripted or none")
        if self.robot_port is not None and self.intervener == "scripted":
            raise ValueError(
                "the scripted intervener needs the simulator: with --robot-port pass --intervener "
                "keyboard, gamepad or none"
            )
        if (self.stage_observation or self.episode_rule) and self.reward == "sparse":
            raise ValueError("stage_observation and episode_rule need a keyframe reward, not --reward sparse")
        if self.crm and not self.stage_observation:
            raise ValueError("crm relabels the stage the learner observes: it needs --stage-observation")
        if self.crm and self.calql_weight:
            raise ValueError("crm relabels rewards, but Cal-QL's Monte Carlo returns are the visited stages' ones")
        if self.calql_weight and (self.loss != "conrft" or self.learner_factory is not None):
            raise ValueError("Cal-QL regularises ConRFT's critic: calql_weight needs --loss conrft, no learner_factory")
        if self.learner_factory is not None and not FACTORY_PATH.fullmatch(self.learner_factory):
            raise ValueError(f"learner_factory must read package.module:function, got {self.learner_factory!r}")
        self.run_dir = self.run_dir or Path("outputs/pipeline") / self.task
        self.output_dir = self.output_dir or Path("outputs/online") / self.task / f"{self.reward}_seed{self.seed}"


# What a resumed run may change: its budget, how it reports and how it computes (threads and the encoder's runtime
# change float rounding only). Anything else (the reward, the loss, the rules...) would continue a run made one way
# as if it had been made another.
# run_dir may move: the inputs' fingerprints, not their place, say whether a run reads what it read before.
RESUMABLE_CHANGES = (
    "frames",
    "resume",
    "output_dir",
    "run_dir",
    "threads",
    "encoder_runtime",
    "wandb",
    "video",
    "eval_every",
    "eval_episodes",
    "final_eval_episodes",
    "checkpoint_every",
)


def input_files(cfg: OnlineConfig) -> dict[str, Path]:
    """What the run reads under ``run_dir``, by name: the demos' manifest (it holds every array's CRC), the encoder,
    the generator of the reward's targets and the keyframe one (the actor's task vector)."""
    files = {"demos": cfg.run_dir / "demos" / "manifest.json", "encoder": cfg.run_dir / "encoder" / "encoder.pt"}
    if cfg.wrist_encoder:
        files["wrist_encoder"] = wrist_encoder_path(cfg.run_dir)
    if cfg.target_source == "validated":
        files["generator_evaluation"] = generator_evaluation_path(cfg)
    return files | {f"generator_{kind}": generator_path(cfg.run_dir, kind) for kind in {"keyframes", cfg.targets}}


def input_fingerprints(cfg: OnlineConfig) -> dict[str, str | None]:
    """``content_fingerprint`` of each of ``input_files`` (None where missing): the content, not the place, shows
    that two runs read the same inputs; artefacts made again (another machine, another library version) may differ."""
    return fingerprints(input_files(cfg))


def settings(cfg: OnlineConfig, inputs: bool = True) -> dict:
    """The config as JSON values (paths resolved) and (with ``inputs``) the fingerprints of its inputs, as saved in
    a run's ``settings.json``."""
    values = asdict(cfg) | ({"inputs": input_fingerprints(cfg)} if inputs else {})
    values["run_dir"] = cfg.run_dir.resolve()
    return json.loads(json.dumps(values, default=str))


def check_resumable(cfg: OnlineConfig, saved: dict, check_inputs: bool = True, current: dict | None = None) -> None:
    """Raises ``ValueError`` if ``cfg`` differs from a run's saved settings beyond ``RESUMABLE_CHANGES``, or (with
    ``check_inputs``) read other inputs than those ``run_dir`` holds now (unchecked inputs are not hashed).
    ``current``: ``settings(cfg, inputs=check_inputs)`` where the caller has it already (hashing costs I/O)."""
    allowed = RESUMABLE_CHANGES + (() if check_inputs else ("inputs",))
    current = settings(cfg, inputs=check_inputs) if current is None else current
    runs.check_resumable(saved, current, allowed, cfg.output_dir)


def generator_path(run_dir: Path, targets: str) -> Path:
    """Where ``pipeline.prepare`` puts the generator trained on ``targets`` sequences."""
    return run_dir / GENERATOR_DIRS[targets] / "generator.pt"


def wrist_encoder_path(run_dir: Path) -> Path:
    """Where ``train_wrist_encoder`` (run by ``pipeline.prepare`` with ``--wrist-pixels``) puts the wrist encoder."""
    return run_dir / "wrist_encoder" / "wrist_encoder.pt"


def load_wrist_encoder(cfg: OnlineConfig) -> TensorDictModule | None:
    """With ``wrist_encoder``, the frozen wrist ``PixelEncoder`` of ``run_dir`` as a module from ``wrist_image`` to
    ``WRIST_FEATURES``; else ``None``."""
    if not cfg.wrist_encoder:
        return None
    path = wrist_encoder_path(cfg.run_dir)
    if not path.exists():
        raise FileNotFoundError(
            f"--wrist-encoder reads {path}: make it with kf-train-wrist-encoder --run-dir {cfg.run_dir} (or "
            "kf-pipeline --wrist-pixels 64)"
        )
    return TensorDictModule(load_pixel_encoder(path), ["wrist_image"], [WRIST_FEATURES])


def observation_keys(cfg: OnlineConfig) -> tuple[str, ...]:
    """What the actor and critic observe (and the replay keeps of each observation): ``OBSERVATION``, and with
    ``wrist_encoder`` the wrist encoder's features."""
    return OBSERVATION + ((WRIST_FEATURES,) if cfg.wrist_encoder else ())


def generator_evaluation_path(cfg: OnlineConfig) -> Path:
    """The held-out evaluation ``train_generator`` writes beside the generator of the reward's targets."""
    return generator_path(cfg.run_dir, cfg.targets).parent / "evaluation.json"


def reward_target_source(cfg: OnlineConfig) -> str:
    """``generator`` or ``mean_sequence``: what ``cfg.target_source`` picks (``validated``: the source whose
    targets are closer, on average over the H stages, to the held-out demos' real sequences)."""
    if cfg.target_source != "validated":
        return cfg.target_source
    path = generator_evaluation_path(cfg)
    if not path.exists():
        raise FileNotFoundError(f"--target-source validated reads {path}, which train_generator.py writes")
    similarity = json.loads(path.read_text())["similarity"]
    generated, mean = (float(np.mean(similarity[name])) for name in ("generator", "mean sequence"))
    return "generator" if generated >= mean else "mean_sequence"


def load_inputs(cfg: OnlineConfig):
    """The frozen encoder, the generator of the reward's targets, its checkpoint's extra, the demos and the actor's
    task vector.

    The task vector is always the keyframe generator's instruction embedding, also when the reward reads the uniform
    generator (w/o KE): the ablation must differ from Ours in the reward's targets only, and each generator learns
    its own task embedding.
    """
    encoder = LatentEncoder(load_checkpoint(cfg.run_dir / "encoder" / "encoder.pt"), runtime=cfg.encoder_runtime)
    generator, extra = load_generator(generator_path(cfg.run_dir, cfg.targets), return_extra=True)
    demos = load_demos(cfg.run_dir / "demos")
    instructed = generator if cfg.targets == "keyframes" else load_generator(generator_path(cfg.run_dir, "keyframes"))
    with torch.no_grad():
        task_vector = instructed.instruction_encoder([extra["instruction"]])[0]
        if cfg.reward != "sparse" and reward_target_source(cfg) == "mean_sequence":
            extra = extra | {"mean_sequence": demo_mean_sequence(demos, encoder, cfg.targets, latent_keys=VIEWS)}
        if cfg.reward != "sparse" and cfg.stage_rule == "kf_torchrl":  # its cells are picked from the demo frames
            frames = torch.cat(demo_latents(demos, encoder))
            extra = extra | {"demo_latents": frames, "grid_cells": encoder.autoencoder.config.grid_size**2}
    return encoder, generator, extra, demos, task_vector


def demo_latents(demos, encoder: LatentEncoder) -> list[TensorDict]:
    """Each demo episode's latents of both views (``VIEWS``), ``[T + 1]`` frames per episode."""
    with torch.no_grad():
        return [encoder(episode.select(*IMAGES).to_tensordict()).select(*VIEWS) for episode in demos]


def make_reward(cfg: OnlineConfig, generator, extra: dict, seed: int, episode_rule: bool | None = None):
    """The run's reward transform; ``episode_rule`` (default ``cfg.episode_rule``) ends episodes once all H stages
    are completed."""
    if cfg.reward == "sparse":
        return SparseSuccessReward(success_key="is_success")
    # load_inputs puts in extra the demos' mean sequence where cfg.target_source picks it, and the demo frames'
    # latents where cfg.stage_rule needs them
    mean = extra.get("mean_sequence")
    source = GeneratorTargets(generator, extra["instruction"], seed=seed) if mean is None else FixedTargets(mean)
    kwargs = {
        "horizon": generator.config.horizon,
        "centre": extra["latent_centre"],
        "verified_key": "is_success" if cfg.reward == "keyframe_verified" else None,
        "terminate_on_success": cfg.episode_rule if episode_rule is None else episode_rule,
    }
    if cfg.stage_rule == "kf_torchrl":
        return KeyframeProgressReward.from_demos(source, extra["demo_latents"], extra["grid_cells"], **kwargs)
    return KeyframeProgressReward.from_preset(cfg.task, source, **kwargs)


def make_pooling(cfg: OnlineConfig, encoder: LatentEncoder) -> TensorDictModule:
    config = encoder.autoencoder.config
    return TensorDictModule(GridPooling(config.code_dim, config.grid_size, cfg.pool), list(VIEWS), list(POOLED))


def make_env(cfg: OnlineConfig, encoder: LatentEncoder, reward, sizes: tuple[int, int]) -> TransformedEnv:
    """The lab env with ground truth for the intervener and the evaluation, latents, pooled latents, the reward
    transform (``None``: the env's own reward, 1 on success)."""
    if cfg.robot_port is None:
        env = GymEnv(kf_lab.ENV_IDS[cfg.task], image_size=sizes[0], wrist_image_size=sizes[1])
    else:  # the lab env's spaces and keys, over the robot protocol
        env = GymEnv(
            kf_robot.ROBOT_ENV_ID,
            host=cfg.robot_host,
            port=cfg.robot_port,
            task=cfg.task,
            keys=os.environ.get("KF_ROBOT_KEYS"),
            image_size=sizes[0],
            wrist_image_size=sizes[1],
        )
    env.set_info_dict_reader(
        default_info_dict_reader(
            ["stage", "is_success"],
            spec={"stage": Unbounded(shape=(), dtype=torch.int64), "is_success": Unbounded(shape=(), dtype=torch.bool)},
        )
    )
    pooling, wrist = make_pooling(cfg, encoder), load_wrist_encoder(cfg)
    encodings = [
        LatentEncoding(encoder, latent_dims=(encoder.latent_dim,) * 2),
        LatentEncoding(pooling, latent_dims=(pooling.module.out_dim,) * 2),
    ]
    if wrist is not None:
        encodings.append(LatentEncoding(wrist, latent_dims=(wrist.module.out_dim,)))
    return TransformedEnv(
        env, Compose(InitTracker(), StepCounter(), *encodings, *([reward] if reward is not None else []))
    )


def make_evaluation_env(
    cfg: OnlineConfig, encoder: LatentEncoder, generator, extra: dict, sizes: tuple[int, int]
) -> TransformedEnv:
    """The env a run evaluates on: the training env's, with the reward's targets drawn from their own stream (seed
    + 1; they change no action, except through the stage a learner with ``stage_observation`` sees). Its episodes
    end on the env's success or time limit, never on the reward's stages: the evaluation measures the env's success.
    A learner blind to the stage reads nothing of the reward, so its evaluation env has none (no targets sampled
    at each reset, no similarity per step: the same episodes, sooner). The online recipes and ``evaluate_runs.py``
    share it."""
    if not cfg.stage_observation:
        return make_env(cfg, encoder, None, sizes)
    reward = make_reward(cfg, generator, extra, seed=cfg.seed + 1, episode_rule=False)
    return make_env(cfg, encoder, reward, sizes)


def stored_keys(cfg: OnlineConfig) -> tuple:
    """What the replay keeps of each transition: ``STORED`` (with the wrist encoder's features, with
    ``wrist_encoder``), and ``STAGE_STORED`` (with ``is_success`` for the verified rule) when the learner observes
    the stage."""
    stored = transition_keys(observation_keys(cfg))
    if not cfg.stage_observation:
        return stored
    return stored + STAGE_STORED + ((("next", "is_success"),) if cfg.reward == "keyframe_verified" else ())


@dataclass(frozen=True)
class LearnerParts:
    """What a learner factory (``OnlineConfig.learner_factory``, ``package.module:function``) receives: it returns
    ``(actor, loss)`` built from these.

    The actor is a ``TensorDictModule`` (or sequence) reading the observation keys and writing ``"action"`` in
    ``[-1, 1]``: the collector acts with it under ``ExplorationType.RANDOM`` (behind the intervener), evaluations
    under ``DETERMINISTIC``. The loss is a TorchRL ``LossModule`` holding the actor: the recipe sums the ``loss_*``
    entries of ``loss(batch)`` and steps one Adam (``cfg.lr``) over ``loss.parameters()``, soft-updates its target
    networks (``cfg.tau``) if it has any, evaluates with ``target_actor_network_params`` when it has them and
    ``cfg.eval_ema``, and checkpoints ``loss.state_dict()``. Its batches are ``DemoOnlineReplay`` samples:
    ``stored_keys(cfg)`` plus ``"from_demo"`` (and ``"mc_return"`` on the offline stage's demo rows). It must set
    its own value estimator (``loss.make_value_estimator(gamma=cfg.gamma)``).

    Attributes:
        cfg: the run's config (``hidden``, ``gamma``, ``exploration_sigma``... for the factory to read).
        backbone: makes a new ``LatentBackbone`` at each call (one per network), reading ``observation_keys`` and
            writing ``"observation_features"`` (its ``feature_dim``), with the task vector (and the stage, with
            ``stage_observation``) the built-in learners' backbones have.
        observation_keys: what the policy observes (for a factory that builds its own backbone).
        action_spec: the env's action space, ``Bounded(-1, 1, (7,))``.
        device: where the recipe keeps the learner (its replay and collector are on the CPU).

    Examples:
        >>> from kf_torchrl.modules import ConsistencyActor
        >>> def consistency_bc(parts):  # the built-in "bc" learner, written as a factory
        ...     actor = ConsistencyActor(parts.backbone(), parts.action_spec.shape[-1], hidden=parts.cfg.hidden)
        ...     return actor, ConRFTLoss(actor, None, bc_weight=parts.cfg.bc_weight, q_weight=0.0)
        >>> backbone = lambda: LatentBackbone(("z",), (4,), None)
        >>> parts = LearnerParts(OnlineConfig(hidden=(8,)), backbone, ("z",), Bounded(-1, 1, (7,)), torch.device("cpu"))
        >>> actor, loss = consistency_bc(parts)
        >>> actor(TensorDict({"z": torch.zeros(3, 4)}, [3]))["action"].shape
        torch.Size([3, 7])
    """

    cfg: OnlineConfig
    backbone: Callable[[], LatentBackbone]
    observation_keys: tuple[str, ...]
    action_spec: Bounded
    device: torch.device


def load_learner_factory(path: str) -> Callable[[LearnerParts], tuple]:
    """The function ``package.module:function`` names (its module imported, so it must be on ``sys.path``)."""
    module_name, _, name = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ImportError(
            f"learner_factory {path!r}: cannot import {module_name!r} ({error}); install it or put it on PYTHONPATH"
        ) from error
    factory = getattr(module, name, None)
    if not callable(factory):
        raise ValueError(f"learner_factory {path!r}: {module_name} has no function {name!r}")
    return factory


def factory_learner(cfg: OnlineConfig, parts: LearnerParts):
    """``(actor, loss)`` from the config's learner factory, checked."""
    made = load_learner_factory(cfg.learner_factory)(parts)
    if not (isinstance(made, tuple) and len(made) == 2):
        raise TypeError(f"learner_factory {cfg.learner_factory!r} must return (actor, loss), got {type(made)}")
    actor, loss = made
    if not isinstance(actor, torch.nn.Module) or not isinstance(loss, LossModule):
        raise TypeError(
            f"learner_factory {cfg.learner_factory!r} must return a TensorDict module and a TorchRL LossModule, "
            f"got {type(actor).__name__} and {type(loss).__name__}"
        )
    return actor.to(parts.device), loss.to(parts.device)


def make_backbone(cfg: OnlineConfig, encoder: LatentEncoder, task_vector: torch.Tensor, horizon: int = 0):
    """The actor's and the critic's observation backbone: the pooled latents of both views (with ``wrist_encoder``
    the wrist encoder's features too), proprioception, the task vector, and with ``stage_observation`` the keyframe
    reward's stage (``horizon``: the reward's H)."""
    if cfg.stage_observation and horizon < 1:
        raise ValueError("stage_observation: the backbone needs the keyframe reward's horizon H")
    stage = {"stage_key": "keyframe_stage", "num_stages": horizon + 1} if cfg.stage_observation else {}
    dim = make_pooling(cfg, encoder).module.out_dim
    wrist = load_wrist_encoder(cfg)
    keys, dims = (
        (POOLED, (dim, dim)) if wrist is None else ((*POOLED, WRIST_FEATURES), (dim, dim, wrist.module.out_dim))
    )
    return LatentBackbone(keys, dims, "proprio", kf_lab.conventions.STATE_DIM, task_vector=task_vector, **stage)


def make_learner(
    cfg: OnlineConfig, encoder: LatentEncoder, task_vector: torch.Tensor, horizon: int = 0, device: str = "cpu"
):
    """The actor and its loss (``ConRFTLoss``, with or without a critic, or ``HILSERLLoss``, or what the config's
    ``learner_factory`` makes) on the same backbone and widths; with ``stage_observation`` the backbones read
    ``keyframe_stage`` (``horizon``: the reward's H)."""
    backbone = functools.partial(make_backbone, cfg, encoder, task_vector, horizon)
    action_dim = kf_lab.conventions.ACTION_DIM
    if cfg.learner_factory is not None:
        keys = (*observation_keys(cfg), *(("keyframe_stage",) if cfg.stage_observation else ()))
        spec = Bounded(-1.0, 1.0, (action_dim,))
        return factory_learner(cfg, LearnerParts(cfg, backbone, keys, spec, torch.device(device)))
    if cfg.loss == "sac":
        actor = make_gaussian_actor(backbone(), action_dim, hidden=cfg.hidden)
        # One member: SACLoss makes its own ensemble of num_qvalue_nets copies. HIL-SERL's target entropy.
        loss = HILSERLLoss(
            actor,
            EnsembleCritic(backbone(), action_dim, num_critics=1, hidden=cfg.hidden),
            num_qvalue_nets=2,
            target_entropy=-action_dim / 2,
        )
        loss.make_value_estimator(gamma=cfg.gamma)
        return actor, loss
    actor = ConsistencyActor(
        backbone(), action_dim, hidden=cfg.hidden, edm=EDMConfig(), exploration_sigma=cfg.exploration_sigma
    )
    critic = EnsembleCritic(backbone(), action_dim, num_critics=2, hidden=cfg.hidden) if cfg.loss == "conrft" else None
    loss = ConRFTLoss(
        actor,
        critic,
        bc_weight=cfg.bc_weight,
        q_weight=cfg.q_weight if critic else 0.0,
        bc_loss=cfg.bc_loss,
        bc_mask_key="from_demo" if cfg.bc_on_demos_only else None,
        gamma=cfg.gamma,
        sample_bc=cfg.sample_bc,
    )
    return actor, loss


def q_weight_at(frames: int, cfg: OnlineConfig) -> float:
    """The actor loss's Q weight after ``frames`` online env steps: ramped linearly from 0 over
    ``q_warmup_frames`` (from pure imitation to the full loss), then ``q_weight``."""
    return cfg.q_weight * (min(1.0, frames / cfg.q_warmup_frames) if cfg.q_warmup_frames else 1.0)


def demo_buffer_rows(demos, encoder: LatentEncoder, reward, cfg: OnlineConfig) -> TensorDict:
    """Every demo transition with latents, the reward the online env would give it, and its discounted return to
    go (``mc_return``, for Cal-QL in the offline stage; the replay does not keep it)."""
    rows, pooling, wrist = [], make_pooling(cfg, encoder), load_wrist_encoder(cfg)
    for episode in tqdm(demos, desc="demo transitions"):
        episode = episode.to_tensordict()
        episode.update(pooling(encoder(episode.select(*IMAGES))).select(*VIEWS, *POOLED))
        if wrist is not None:
            with torch.no_grad():
                episode.update(wrist(episode.select("wrist_image")).select(WRIST_FEATURES))
        transitions = episode_transitions(episode, (*observation_keys(cfg), *VIEWS))
        if cfg.reward != "keyframe":  # the reward reads success; demos succeed where they terminate
            transitions["next", "is_success"] = transitions["next", "terminated"].clone()
        rows.append(
            monte_carlo_returns(relabel_rewards(transitions, reward, VIEWS).select(*stored_keys(cfg)), cfg.gamma)
        )
    return torch.cat(rows)


def bc_actor(
    cfg: OnlineConfig, encoder: LatentEncoder, task_vector: torch.Tensor, demos, wrist_pixels: int, updates: int
) -> tuple[ConsistencyActor, list[float]]:
    """The online recipe's consistency actor trained by BC alone (its offline stage's BC term, HG-DAgger's learner)
    on the demos' transitions, reading the pooled latents, proprioception and the task vector, and with
    ``wrist_pixels`` (a side in px; 0: none) a trainable ``PixelEncoder`` of the wrist camera trained with it
    (``ImageBackbone``). What ``train_wrist_encoder`` trains its encoder with, and what ``headroom`` measures.
    Returns the actor and every update's BC loss."""
    pooling = make_pooling(cfg, encoder)
    rows = []
    for episode, views in zip(demos, demo_latents(demos, encoder)):
        episode = episode.to_tensordict()[:-1]  # the last row holds the final observation, no action
        with torch.no_grad():
            rows.append(pooling(views[:-1]).select(*POOLED).update(episode.select("proprio", "wrist_image", "action")))
    rows = torch.cat(rows)
    backbone = make_backbone(replace(cfg, wrist_encoder=False, stage_observation=False), encoder, task_vector)
    backbone = ImageBackbone(backbone, "wrist_image", wrist_pixels) if wrist_pixels else backbone
    actor = ConsistencyActor(backbone, kf_lab.conventions.ACTION_DIM, hidden=cfg.hidden)
    loss = ConRFTLoss(actor, None, bc_weight=cfg.bc_weight, q_weight=0.0, bc_loss=cfg.bc_loss, sample_bc=cfg.sample_bc)
    optimiser, losses = torch.optim.Adam(loss.parameters(), lr=cfg.lr), []
    for _ in tqdm(range(updates), desc=f"BC, wrist pixels {wrist_pixels or 'none'}", leave=False):
        total, _ = loss.actor_loss(rows[torch.randint(len(rows), (cfg.batch_size,))])
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        losses.append(total.item())
    return actor, losses


def evaluation_seeds(seed: int) -> tuple[int, int]:
    """The first env seeds of a run's periodic and of its final evaluations: held out (demos use seeds from 0, the
    generator's evaluation 50000, collection 10000 + 1000 * seed onwards)."""
    first = 200_000 + 1000 * seed
    return first, first + 500


def evaluation_weights(cfg: OnlineConfig, loss):
    """The weights a run evaluates with: the EMA (target) actor's with ``eval_ema``, else the actor's own (None).
    SACLoss keeps no target actor: HIL-SERL's runs evaluate the latest weights, and so do a learner factory's
    losses without one."""
    if not cfg.eval_ema:
        return None
    if cfg.learner_factory is not None:
        return getattr(loss, "target_actor_network_params", None)
    return loss.target_actor_network_params if cfg.loss != "sac" else None


def has_target_networks(loss) -> bool:
    """Whether ``loss`` has target networks for ``SoftUpdate`` (which refuses a loss without)."""
    return any(name.startswith("target_") and name.endswith("_params") for name, _ in loss.named_children())


def final_evaluation(cfg: OnlineConfig, env: TransformedEnv, actor, weights=None, video: Path | None = None) -> dict:
    """A run's final evaluation (``kf_torchrl.evaluation.evaluate`` on its final seeds): the one call that the online
    recipes and the re-evaluation of a finished run (``evaluate_runs``) share, so that the latter reproduces the
    former."""
    return evaluate(
        env,
        actor,
        cfg.final_eval_episodes,
        evaluation_seeds(cfg.seed)[1],
        kf_lab.TASKS[cfg.task].max_episode_steps,
        weights,
        video,
    )


def intervention_budget(cfg: OnlineConfig) -> InterventionBudget | None:
    """The human budget of a run in the budgeted condition (from step 0: a resumed run restores where it stands),
    ``None`` in the assisted one. It follows ``frames``: a run resumed with more frames gets the longer run's."""
    if cfg.condition == "assisted":
        return None
    return InterventionBudget.share(cfg.frames, cfg.human_budget, cfg.human_until)


def make_intervener(cfg: OnlineConfig, env: TransformedEnv) -> Intervener:
    """The scripted expert (reads the simulator's state; in the budgeted condition within the run's human budget,
    its ``budget``), a person at a keyboard or a gamepad, or nobody."""
    if cfg.intervener == "scripted":
        # TorchRL's env wrappers forward unknown attributes to the Gymnasium env: unwrapped is the LabEnv
        return ScriptedIntervener(
            kf_lab.ScriptedExpert(env.base_env.unwrapped, "expert").act,
            cfg.intervention,
            seed=cfg.seed,
            stage_steps=kf_lab.expert_stage_steps(cfg.task),
            budget=intervention_budget(cfg),
        )
    return {"keyboard": KeyboardIntervener, "gamepad": GamepadIntervener, "none": NoIntervention}[cfg.intervener]()


class NoIntervention(Intervener):
    """Lets the policy act at every step (where no scripted expert exists: a person's device goes here)."""

    def __call__(self, tensordict):
        return None

    def reset(self):
        pass
