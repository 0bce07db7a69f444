"""HIL-ConRFT online training on a lab task: the paper's Algorithm 1, end to end.

Loads the demos, the frozen encoder and the keyframe generator; builds the lab env with ``LatentEncoding`` and the
reward (``KeyframeProgressReward`` with generated targets, or ``SparseSuccessReward``); fills the demo buffer with
the demos (rewards relabelled by the same transform); optionally pre-trains on demos alone (BC term and a critic
warm-up); then collects with a TorchRL ``Collector`` through an ``InterventionPolicy`` (the scripted expert takes
over when the policy stalls or heads for a failure), routes interventions to the demo buffer, and updates actor and
critic on 50/50 demo/online batches. Evaluates in deterministic mode on held-out seeds, logs success rate,
intervention rate and episode length against env steps and wall-clock time (CSV, plus wandb offline), checkpoints
(networks, optimiser, both buffers, counters) and resumes with ``--resume``.

Run: ``.venv/bin/python recipes/train_online.py --task petri_dish_delidding [--reward sparse] [--frames 24000]``
(demos, encoder and generator default to those made by ``pipeline.py``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import collect_demos
import kf_lab
import kf_robot
import matplotlib
import numpy as np
import torch
import tyro
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.checkpoint import Checkpoint, GlobalRNGState
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate
from torchrl.record.loggers import CSVLogger, WandbLogger
from tqdm import tqdm

from kf_torchrl.data import DemoOnlineReplay, episode_transitions, load_demos, monte_carlo_returns, relabel_rewards
from kf_torchrl.encoders import RUNTIMES, LatentEncoder, load_checkpoint
from kf_torchrl.hil import (
    GamepadIntervener, InterventionConfig, InterventionPolicy, Intervener, KeyboardIntervener, ScriptedIntervener,
)
from kf_torchrl.modules import (
    ConsistencyActor, EDMConfig, EnsembleCritic, GeneratorTargets, GridPooling, LatentBackbone, load_generator,
    make_gaussian_actor,
)
from kf_torchrl.objectives import BC_LOSSES, ConRFTLoss, HILSERLLoss
from kf_torchrl.record import markdown_table, save_results, save_video
from kf_torchrl.transforms import KeyframeProgressReward, LatentEncoding, SparseSuccessReward

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

VIEWS = ("image_latent", "wrist_image_latent")  # what the keyframe reward reads
POOLED = ("image_latent_pooled", "wrist_image_latent_pooled")  # what the actor and critic read, and the replay keeps
OBSERVATION = (*POOLED, "proprio")
REWARDS = ("keyframe", "keyframe_verified", "sparse")
LOSSES = ("conrft", "bc", "sac")
INTERVENERS = ("scripted", "keyboard", "gamepad", "none")
GENERATOR_DIRS = {"keyframes": "generator", "uniform": "generator_uniform"}  # under run_dir, by target kind
STORED = (*OBSERVATION, "action", "intervened",
          *(("next", key) for key in (*OBSERVATION, "reward", "done", "terminated", "truncated")))


@dataclass
class Config:
    """HIL-ConRFT online training."""

    task: str = "petri_dish_delidding"
    """lab task"""
    run_dir: Path | None = None
    """where pipeline.py put the demos, encoder and generator (default outputs/pipeline/<task>)"""
    reward: str = "keyframe"
    """keyframe (KeyframeProgressReward with generated targets), keyframe_verified (the same, with the env's success
    completing the stages not yet reached: every success earns the whole bonus; not the paper's reward) or sparse
    (-0.05 per step, +10 on success)"""
    targets: str = "keyframes"
    """what the keyframe reward's generator was trained on: keyframes (w/ KE) or uniform (w/o KE, the ablation)"""
    loss: str = "conrft"
    """conrft (consistency actor, ConRFTLoss); bc (the same actor, BC term only: HG-DAgger's learner, use with
    --demo-fraction 1 so it learns from demos and corrections); sac (TanhNormal actor, HILSERLLoss: HIL-SERL's SAC)"""
    bc_loss: str = "reconstruction"
    """ConRFT BC term: reconstruction (the released code's) or consistency (true consistency training)"""
    frames: int = 6_000
    """online env steps (the paper's budget is 24k-36k: 40-60 minutes at 10 Hz)"""
    frames_per_batch: int = 100
    """env steps per collector batch"""
    updates_per_frame: float = 1.0
    """learner updates per collected env step (update-to-data ratio)"""
    offline_updates: int = 3000
    """updates on demos alone before online training (BC term only, critic warm-up); 1000 left the policy at 0
    success on petri dish de-lidding, 3000 reached 0.75 (8 episodes)"""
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
    """lambda_Q. The paper's 1.0 made the ConRFT runs unlearn their offline start in the first 1000 online steps
    (README: the benchmark, three seeds); ConRFTLoss itself keeps the paper's 1.0 as its default"""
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
    encoder_runtime: str = "torch"
    """where the frozen encoder's convolutions run: torch, or onnxruntime (exported once at start; 1.4-2x the
    encoder's speed on a CPU, README: reward cost). Latents agree to float rounding, not bit for bit"""
    pool: int = 2
    """VQ grid cells average-pooled on a side for the actor and critic inputs (2: 512-d latents become 128-d)"""
    intervener: str = "scripted"
    """who may take over (HIL): scripted (the task's expert; simulation only), keyboard or gamepad (a person, e.g. on
    a robot; kf_torchrl.hil's devices, which need pynput or pygame), none (plain RL from demos)"""
    intervention: InterventionConfig = field(default_factory=InterventionConfig)
    """scripted intervener rules (stall, tool disagreement, workspace), takeover length, per-episode budget"""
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
    """train on a robot: kf_robot's RobotEnv talking to the robot's server at this port (its secret, if any, from
    $KF_ROBOT_SECRET); evaluations then run on the same robot between collector batches. The scripted intervener
    needs the simulator: pick another --intervener"""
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
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.bc_loss not in BC_LOSSES:
            raise ValueError(f"bc_loss must be one of {BC_LOSSES}, got {self.bc_loss!r}")
        if self.encoder_runtime not in RUNTIMES:
            raise ValueError(f"encoder_runtime must be one of {RUNTIMES}, got {self.encoder_runtime!r}")
        if min(self.frames, self.frames_per_batch, self.batch_size, self.eval_every, self.eval_episodes,
               self.final_eval_episodes, self.checkpoint_every, self.threads, self.online_capacity) < 1:
            raise ValueError("frames, frames_per_batch, batch_size, eval/checkpoint periods, episode counts and "
                             "threads must be >= 1")
        if min(self.updates_per_frame, self.offline_updates, self.calql_weight, self.q_warmup_frames) < 0:
            raise ValueError("updates_per_frame, offline_updates, calql_weight and q_warmup_frames must be >= 0")
        if self.intervener not in INTERVENERS:
            raise ValueError(f"intervener must be one of {INTERVENERS}, got {self.intervener!r}")
        if self.robot_port is not None and self.intervener == "scripted":
            raise ValueError("the scripted intervener needs the simulator: with --robot-port pass --intervener "
                             "keyboard, gamepad or none")
        if self.calql_weight and self.loss != "conrft":
            raise ValueError(f"Cal-QL regularises ConRFT's critic: calql_weight needs --loss conrft, not {self.loss}")
        self.run_dir = self.run_dir or Path("outputs/pipeline") / self.task
        self.output_dir = self.output_dir or Path("outputs/online") / self.task / f"{self.reward}_seed{self.seed}"


# What a resumed run may change: its budget, how it reports and how it computes (threads and the encoder's runtime
# change float rounding only). Anything else (the reward, the loss, the rules...) would continue a run made one way
# as if it had been made another.
# run_dir may move: the inputs' fingerprints, not their place, say whether a run reads what it read before.
RESUMABLE_CHANGES = ("frames", "resume", "output_dir", "run_dir", "threads", "encoder_runtime", "wandb", "video",
                     "eval_every", "eval_episodes", "final_eval_episodes", "checkpoint_every")


def input_files(cfg: Config) -> dict[str, Path]:
    """What the run reads under ``run_dir``, by name: the demos' manifest (it holds every array's CRC), the encoder,
    the generator of the reward's targets and the keyframe one (the actor's task vector)."""
    files = {"demos": cfg.run_dir / "demos" / "manifest.json", "encoder": cfg.run_dir / "encoder" / "encoder.pt"}
    return files | {f"generator_{kind}": generator_path(cfg.run_dir, kind) for kind in {"keyframes", cfg.targets}}


# Where a checkpoint's own inputs lay, as its recipe was given them (absolute paths from the benchmark, relative ones
# from pipeline.py): a place, not content, so not fingerprinted (those inputs are fingerprinted themselves).
RECORDED_PLACES = ("demos_path", "demos", "encoder")


def _hash_value(digest, value) -> None:
    """Feeds ``value`` (a checkpoint's tensors, containers and scalars) to ``digest`` in a fixed order."""
    if isinstance(value, torch.Tensor):
        flat = value.detach().cpu().contiguous().reshape(-1)
        digest.update(f"tensor {value.dtype} {tuple(value.shape)};".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"dict {len(value)};".encode())
        for key in sorted(value, key=str):
            _hash_value(digest, key)
            _hash_value(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(f"{type(value).__name__} {len(value)};".encode())
        for item in value:
            _hash_value(digest, item)
    else:  # str, int, float, bool, None
        digest.update(f"{type(value).__name__} {value!r};".encode())


def content_fingerprint(path: Path) -> str:
    """SHA-256 of what an input holds: a JSON file's bytes (the demos' manifest holds every array's CRC); for a
    checkpoint, its tensors, config and metadata less ``RECORDED_PLACES``, so the same weights trained in another
    folder (or saved under another file name, or by another torch version) give the same fingerprint.

    Examples:
        >>> import tempfile
        >>> from kf_torchrl.encoders import VQAutoencoder, VQConfig, save_checkpoint
        >>> model, folder = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,))), Path(tempfile.mkdtemp())
        >>> here = save_checkpoint(model, folder / "a.pt", extra={"demos_path": "outputs/demos"})
        >>> there = save_checkpoint(model, folder / "b.pt", extra={"demos_path": "/elsewhere/demos"})
        >>> content_fingerprint(here) == content_fingerprint(there)
        True
    """
    if path.suffix != ".pt":
        return hashlib.sha256(path.read_bytes()).hexdigest()
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(blob.get("extra"), dict):
        blob["extra"] = {key: value for key, value in blob["extra"].items() if key not in RECORDED_PLACES}
    digest = hashlib.sha256()
    _hash_value(digest, blob)
    return digest.hexdigest()


def input_fingerprints(cfg: Config) -> dict[str, str | None]:
    """``content_fingerprint`` of each of ``input_files`` (None where missing): the content, not the place, shows
    that two runs read the same inputs; artefacts made again (another machine, another library version) may differ."""
    return {name: content_fingerprint(path) if path.exists() else None
            for name, path in sorted(input_files(cfg).items())}


def settings(cfg: Config, inputs: bool = True) -> dict:
    """The config as JSON values (paths resolved) and (with ``inputs``) the fingerprints of its inputs, as saved in
    a run's ``settings.json``."""
    values = asdict(cfg) | ({"inputs": input_fingerprints(cfg)} if inputs else {})
    values["run_dir"] = cfg.run_dir.resolve()
    return json.loads(json.dumps(values, default=str))


def check_resumable(cfg: Config, saved: dict, check_inputs: bool = True) -> None:
    """Raises ``ValueError`` if ``cfg`` differs from a checkpoint's saved settings beyond ``RESUMABLE_CHANGES``,
    or (with ``check_inputs``) read other inputs than those ``run_dir`` holds now."""
    current = settings(cfg, inputs=check_inputs)  # unchecked inputs are not read (hashing them costs I/O)
    allowed = RESUMABLE_CHANGES + (() if check_inputs else ("inputs",))
    different = sorted(key for key in saved.keys() | current.keys()
                       if key not in allowed and saved.get(key) != current.get(key))
    if different:
        raise ValueError(f"{cfg.output_dir} holds a run made with other settings ("
                         + ", ".join(f"{key}: {saved.get(key)!r} there, {current.get(key)!r} now" for key in different)
                         + "): resume it with its own settings or pick another --output-dir")


def generator_path(run_dir: Path, targets: str) -> Path:
    """Where ``pipeline.prepare`` puts the generator trained on ``targets`` sequences."""
    return run_dir / GENERATOR_DIRS[targets] / "generator.pt"


def load_inputs(cfg: Config):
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
    return encoder, generator, extra, demos, task_vector


def make_reward(cfg: Config, generator, extra: dict, seed: int):
    if cfg.reward == "sparse":
        return SparseSuccessReward(success_key="is_success")
    return KeyframeProgressReward.from_preset(cfg.task, GeneratorTargets(generator, extra["instruction"], seed=seed),
                                              horizon=generator.config.horizon, centre=extra["latent_centre"],
                                              verified_key="is_success" if cfg.reward == "keyframe_verified" else None)


def make_pooling(cfg: Config, encoder: LatentEncoder) -> TensorDictModule:
    config = encoder.autoencoder.config
    return TensorDictModule(GridPooling(config.code_dim, config.grid_size, cfg.pool), list(VIEWS), list(POOLED))


def make_env(cfg: Config, encoder: LatentEncoder, reward, sizes: tuple[int, int]) -> TransformedEnv:
    """The lab env with ground truth for the intervener and the evaluation, latents, pooled latents, the reward."""
    if cfg.robot_port is None:
        env = GymEnv(kf_lab.ENV_IDS[cfg.task], image_size=sizes[0], wrist_image_size=sizes[1])
    else:  # the lab env's spaces and keys, over the robot protocol
        env = GymEnv(kf_robot.ROBOT_ENV_ID, host=cfg.robot_host, port=cfg.robot_port, task=cfg.task,
                     secret=os.environ.get("KF_ROBOT_SECRET"), image_size=sizes[0], wrist_image_size=sizes[1])
    env.set_info_dict_reader(default_info_dict_reader(["stage", "is_success"], spec={
        "stage": Unbounded(shape=(), dtype=torch.int64), "is_success": Unbounded(shape=(), dtype=torch.bool)}))
    pooling = make_pooling(cfg, encoder)
    return TransformedEnv(env, Compose(
        InitTracker(), StepCounter(), LatentEncoding(encoder, latent_dims=(encoder.latent_dim,) * 2),
        LatentEncoding(pooling, latent_dims=(pooling.module.out_dim,) * 2), reward))


def make_evaluation_env(cfg: Config, encoder: LatentEncoder, generator, extra: dict,
                        sizes: tuple[int, int]) -> TransformedEnv:
    """The env a run evaluates on: the training env's, with the reward's targets drawn from their own stream (seed
    + 1; they change no action). The online recipes and ``evaluate_runs.py`` share it."""
    return make_env(cfg, encoder, make_reward(cfg, generator, extra, seed=cfg.seed + 1), sizes)


def make_learner(cfg: Config, encoder: LatentEncoder, task_vector: torch.Tensor):
    """The actor and its loss (``ConRFTLoss``, with or without a critic, or ``HILSERLLoss``) on the same backbone
    and widths."""
    dim = make_pooling(cfg, encoder).module.out_dim

    def backbone():
        return LatentBackbone(POOLED, (dim, dim), "proprio", kf_lab.conventions.STATE_DIM, task_vector=task_vector)

    action_dim = kf_lab.conventions.ACTION_DIM
    if cfg.loss == "sac":
        actor = make_gaussian_actor(backbone(), action_dim, hidden=cfg.hidden)
        # One member: SACLoss makes its own ensemble of num_qvalue_nets copies. HIL-SERL's target entropy.
        loss = HILSERLLoss(actor, EnsembleCritic(backbone(), action_dim, num_critics=1, hidden=cfg.hidden),
                           num_qvalue_nets=2, target_entropy=-action_dim / 2)
        loss.make_value_estimator(gamma=cfg.gamma)
        return actor, loss
    actor = ConsistencyActor(backbone(), action_dim, hidden=cfg.hidden, edm=EDMConfig(),
                             exploration_sigma=cfg.exploration_sigma)
    critic = EnsembleCritic(backbone(), action_dim, num_critics=2, hidden=cfg.hidden) if cfg.loss == "conrft" else None
    loss = ConRFTLoss(actor, critic, bc_weight=cfg.bc_weight, q_weight=cfg.q_weight if critic else 0.0,
                      bc_loss=cfg.bc_loss,
                      bc_mask_key="from_demo" if cfg.bc_on_demos_only else None, gamma=cfg.gamma,
                      sample_bc=cfg.sample_bc)
    return actor, loss


def q_weight_at(frames: int, cfg: Config) -> float:
    """The actor loss's Q weight after ``frames`` online env steps: ramped linearly from 0 over
    ``q_warmup_frames`` (from pure imitation to the full loss), then ``q_weight``."""
    return cfg.q_weight * (min(1.0, frames / cfg.q_warmup_frames) if cfg.q_warmup_frames else 1.0)


def demo_buffer_rows(demos, encoder: LatentEncoder, reward, cfg: Config) -> TensorDict:
    """Every demo transition with latents, the reward the online env would give it, and its discounted return to
    go (``mc_return``, for Cal-QL in the offline stage; the replay does not keep it)."""
    rows, pooling = [], make_pooling(cfg, encoder)
    for episode in tqdm(demos, desc="demo transitions"):
        episode = episode.to_tensordict()
        episode.update(pooling(encoder(episode.select("image", "wrist_image"))).select(*VIEWS, *POOLED))
        transitions = episode_transitions(episode, (*OBSERVATION, *VIEWS))
        if cfg.reward != "keyframe":  # the reward reads success; demos succeed where they terminate
            transitions["next", "is_success"] = transitions["next", "terminated"].clone()
        rows.append(monte_carlo_returns(relabel_rewards(transitions, reward, VIEWS).select(*STORED), cfg.gamma))
    return torch.cat(rows)


def evaluation_seeds(seed: int) -> tuple[int, int]:
    """The first env seeds of a run's periodic and of its final evaluations: held out (demos use seeds from 0, the
    generator's evaluation 50000, collection 10000 + 1000 * seed onwards)."""
    first = 200_000 + 1000 * seed
    return first, first + 500


def evaluation_weights(cfg: Config, loss):
    """The weights a run evaluates with: the EMA (target) actor's with ``eval_ema``, else the actor's own (None).
    SACLoss keeps no target actor: HIL-SERL's runs evaluate the latest weights."""
    return loss.target_actor_network_params if cfg.eval_ema and cfg.loss != "sac" else None


def final_evaluation(cfg: Config, env: TransformedEnv, actor, weights=None, video: Path | None = None) -> dict:
    """A run's final evaluation (``evaluate`` on its final seeds): the one call that the online recipes and the
    re-evaluation of a finished run (``evaluate_runs.py``) share, so that the latter reproduces the former."""
    return evaluate(env, actor, cfg.final_eval_episodes, evaluation_seeds(cfg.seed)[1],
                    kf_lab.TASKS[cfg.task].max_episode_steps, weights, video)


def evaluate(env: TransformedEnv, actor, episodes: int, seed: int, max_steps: int, weights=None,
             video: Path | None = None) -> dict:
    """Deterministic-mode rollouts on held-out seeds, no interventions; ``weights`` (e.g. the EMA actor's) are
    swapped into the actor for the evaluation; ``video``: where to save the first episode (both cameras, GIF).

    Returns the success rate, the mean episode length and ``failed_episodes``: for each failed episode the stage it
    stopped in and the failure modes the simulator latched (none from a robot, which has no such ground truth)."""
    successes, lengths, failed = [], [], []
    # The simulated task, with its latched failures; on a robot the task's class: stage names, no failures.
    task = getattr(env.base_env.unwrapped, "task", None)
    swap = weights.to_module(actor) if weights is not None else contextlib.nullcontext()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad(), swap:
        for episode in range(episodes):
            env.set_seed(seed + episode)
            data = env.rollout(max_steps, actor, break_when_any_done=True)
            successes.append(bool(data["next", "is_success"].any()))
            lengths.append(data.batch_size[0])
            if not successes[-1]:
                stage = int(data["next", "stage"][-1])
                failed.append({"stage": task.stage_name(stage) if task is not None else str(stage),
                               "failure_modes": sorted(mode for mode, flagged in getattr(task, "failures", {}).items()
                                                       if flagged)})
            if video is not None and episode == 0:
                views = [torch.cat([data[key], data["next", key][-1:]]).numpy() for key in ("image", "wrist_image")]
                save_video(list(zip(*views)), video)
    return {"success_rate": float(np.mean(successes)), "episode_length": float(np.mean(lengths)),
            "failed_episodes": failed}


def make_intervener(cfg: Config, env: TransformedEnv) -> Intervener:
    """The scripted expert (reads the simulator's state), a person at a keyboard or a gamepad, or nobody."""
    if cfg.intervener == "scripted":
        # TorchRL's env wrappers forward unknown attributes to the Gymnasium env: unwrapped is the LabEnv
        return ScriptedIntervener(kf_lab.ScriptedExpert(env.base_env.unwrapped, "expert").act, cfg.intervention,
                                  seed=cfg.seed, stage_steps=kf_lab.expert_stage_steps(cfg.task))
    return {"keyboard": KeyboardIntervener, "gamepad": GamepadIntervener, "none": NoIntervention}[cfg.intervener]()


class NoIntervention(Intervener):
    """Lets the policy act at every step (where no scripted expert exists: a person's device goes here)."""

    def __call__(self, tensordict):
        return None

    def reset(self):
        pass


class Loggers:
    """CSV (always) and wandb (offline) through TorchRL's loggers; every row is also kept for the figure."""

    def __init__(self, cfg: Config, name: str):
        self.loggers = [CSVLogger(exp_name=name, log_dir=str(cfg.output_dir))]
        if cfg.wandb:
            self.loggers.append(WandbLogger(exp_name=name, offline=True, save_dir=str(cfg.output_dir),
                                            project="kf_torchrl", config=settings(cfg)))
        self.history: list[dict] = []

    def log(self, row: dict, step: int) -> None:
        self.history.append({"frames": step, **row})
        for logger in self.loggers:
            for key, value in row.items():
                logger.log_scalar(key, value, step=step)


class EpisodeLog:
    """One row per finished training episode (success, length, share of intervened steps, return, env steps and
    seconds at its end), for curves averaged over episodes; an episode may span collector batches. The return
    shows how far the reward agrees with success: what it pays the failed episodes against the successful ones."""

    def __init__(self, rows: list[dict] | None = None):
        self.rows, self._steps, self._intervened, self._return = rows or [], 0, 0, 0.0

    def add(self, batch: TensorDict, frames_before: int, seconds: float) -> None:
        done, success = batch["next", "done"].reshape(-1), batch["next", "is_success"].reshape(-1)
        intervened, reward, start = batch["intervened"].reshape(-1), batch["next", "reward"].reshape(-1), 0
        for end in (done.nonzero().flatten() + 1).tolist():
            self._steps += end - start
            self._intervened += int(intervened[start:end].sum())
            self._return += float(reward[start:end].sum())
            self.rows.append({"frames": frames_before + end, "seconds": seconds, "success": bool(success[end - 1]),
                              "length": self._steps, "intervention_rate": self._intervened / self._steps,
                              "return": self._return})
            self._steps, self._intervened, self._return, start = 0, 0, 0.0, end
        self._steps += len(done) - start
        self._intervened += int(intervened[start:].sum())
        self._return += float(reward[start:].sum())


def plot_curves(history: list[dict], path: Path, title: str) -> None:
    """Success rate (evaluation), intervention rate and episode length (training) against env steps."""
    panels = [("eval/success_rate", "success rate (eval)"), ("train/intervention_rate", "intervention rate"),
              ("train/episode_length", "episode length")]
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for axis, (key, label) in zip(axes, panels):
        points = [(row["frames"], row[key]) for row in history if key in row]
        if points and key.startswith("eval"):
            axis.plot(*zip(*points), marker="o")
        elif points:  # per collector batch, faint, under its running mean over ten batches
            frames, values = map(np.asarray, zip(*points))
            axis.plot(frames, values, alpha=0.3, label="per batch")
            window = min(10, len(values))
            axis.plot(frames[window - 1:], np.convolve(values, np.ones(window) / window, mode="valid"),
                      label=f"mean of {window}")
            axis.legend(fontsize=8)
        axis.set_xlabel("env steps")
        axis.set_title(label)
        axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


@contextlib.contextmanager
def sigterm_raises():
    """Within it, SIGTERM (how ``kill``, a scheduler or a closing session stops a process) raises ``SystemExit`` in
    the main thread, as Ctrl-C raises ``KeyboardInterrupt``, so that a stopped run saves its checkpoint on the way
    out instead of losing what it did since the last one; a second SIGTERM is ignored so that it cannot cut the
    saving short. Outside the main thread, where Python sets no signal handlers, it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(cfg: Config) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path, settings_path = cfg.output_dir / "checkpoint", cfg.output_dir / "settings.json"
    resuming = cfg.resume and checkpoint_path.exists()
    if resuming and not settings_path.exists():
        raise ValueError(f"{cfg.output_dir} holds a checkpoint but no settings.json (it was saved before runs recorded "
                         "their settings), so nothing shows it was made with these settings: delete it to start "
                         "afresh or pick another --output-dir")
    if resuming:
        check_resumable(cfg, json.loads(settings_path.read_text()))
    else:
        settings_path.write_text(json.dumps(settings(cfg), indent=1))
    encoder, generator, extra, demos, task_vector = load_inputs(cfg)
    sizes = collect_demos.camera_sizes(demos)

    # -- networks, loss, optimiser, replay
    actor, loss = make_learner(cfg, encoder, task_vector)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optimiser = torch.optim.Adam(loss.parameters(), lr=cfg.lr, fused=True)
    reward = make_reward(cfg, generator, extra, seed=cfg.seed)
    demo_rows = demo_buffer_rows(demos, encoder, reward, cfg)
    # Capacities fixed by the config, not by --frames, so a run resumed with a larger budget loads its buffers.
    replay = DemoOnlineReplay(demo_capacity=len(demo_rows) + cfg.online_capacity, online_capacity=cfg.online_capacity,
                              demo_fraction=cfg.demo_fraction, batch_size=cfg.batch_size)
    progress = {"frames": 0, "updates": 0, "episodes": 0, "takeovers": 0, "seconds": 0.0, "offline_done": False}
    checkpoint = Checkpoint(loss=loss, optimiser=optimiser, replay=replay, rng=GlobalRNGState())
    if resuming:
        checkpoint.load(checkpoint_path)
        progress.update(json.loads((cfg.output_dir / "progress.json").read_text()))
        print(f"resumed from {checkpoint_path} at {progress['frames']} env steps, {progress['updates']} updates")
    else:
        replay.add_demos(demo_rows.exclude("mc_return"))

    def save():
        checkpoint.save(checkpoint_path)
        (cfg.output_dir / "history.json").write_text(json.dumps(loggers.history))
        (cfg.output_dir / "episodes.json").write_text(json.dumps(episodes.rows))
        (cfg.output_dir / "progress.json").write_text(json.dumps(progress))  # last: marks the save complete

    def update(batch: TensorDict) -> TensorDict:
        out = loss(batch)
        optimiser.zero_grad(set_to_none=True)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        optimiser.step()
        updater.step()
        progress["updates"] += 1
        return out

    eval_weights = evaluation_weights(cfg, loss)
    name = f"{cfg.task}__{cfg.reward}__{cfg.targets}__{cfg.loss}__{cfg.seed}"
    loggers, episodes = Loggers(cfg, name), EpisodeLog()
    if progress["frames"] or progress["offline_done"]:  # resumed: the figure covers the whole run
        loggers.history = json.loads((cfg.output_dir / "history.json").read_text())
        episodes.rows = json.loads((cfg.output_dir / "episodes.json").read_text())
    env = make_env(cfg, encoder, reward, sizes)
    # One robot serves one client: its evaluations run on the training env, between collector batches.
    eval_env = env if cfg.robot_port is not None else make_evaluation_env(cfg, encoder, generator, extra, sizes)
    max_steps, eval_seed = kf_lab.TASKS[cfg.task].max_episode_steps, evaluation_seeds(cfg.seed)[0]
    started = time.perf_counter() - progress["seconds"]

    # -- optional offline stage: imitation and a critic warm-up on demos only
    if not progress["offline_done"] and cfg.offline_updates and cfg.loss != "sac":  # SAC (HIL-SERL): none
        q_weight, loss.q_weight = loss.q_weight, 0.0
        loss.calql_weight = cfg.calql_weight
        demo_rows["from_demo"] = torch.ones(len(demo_rows), dtype=torch.bool)
        for _ in tqdm(range(cfg.offline_updates), desc="offline (demos)"):  # demo rows only, with mc_return
            out = update(demo_rows[torch.randint(len(demo_rows), (cfg.batch_size,))])
        loss.q_weight, loss.calql_weight = q_weight, 0.0
        result = evaluate(eval_env, actor, cfg.eval_episodes, eval_seed, max_steps, eval_weights)
        loggers.log({"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"],
                     "train/bc_loss": out["bc_loss"].item(), "time/seconds": time.perf_counter() - started,
                     **({"train/calql_loss": out["calql_loss"].item()} if "calql_loss" in out else {})}, 0)
        print(f"after {cfg.offline_updates} offline updates: eval success {result['success_rate']:.2f}")
        progress["offline_done"] = True
        progress["seconds"] = time.perf_counter() - started  # a resumed run's clock includes the offline stage
        save()

    # -- online stage
    intervener = make_intervener(cfg, env)
    bound = torch.ones(kf_lab.conventions.ACTION_DIM)
    policy = InterventionPolicy(actor, intervener, low=-bound, high=bound)
    env.set_seed(10_000 + 1000 * cfg.seed + progress["frames"])
    remaining = cfg.frames - progress["frames"]
    collector = Collector(env, policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=max(remaining, cfg.frames_per_batch))
    next_eval = (progress["frames"] // cfg.eval_every + 1) * cfg.eval_every
    next_checkpoint = (progress["frames"] // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    bar = tqdm(total=cfg.frames, initial=progress["frames"], desc=f"online ({cfg.reward} reward)")
    takeovers_before = progress["takeovers"]  # the intervener counts from zero in each invocation
    with sigterm_raises():  # a stopped run saves too
        try:
            for batch in collector if remaining > 0 else []:
                batch = batch.reshape(-1)
                replay.extend(batch.select(*STORED))
                progress["frames"] += batch.numel()
                bar.update(batch.numel())
                episodes.add(batch, progress["frames"] - batch.numel(), time.perf_counter() - started)
                done = batch["next", "done"].squeeze(-1)
                row = {"train/intervention_rate": batch["intervened"].float().mean().item(),
                       "time/seconds": time.perf_counter() - started}
                if done.any():
                    row["train/episode_length"] = batch["next", "step_count"][done].float().mean().item()
                    row["train/success"] = batch["next", "is_success"][done].float().mean().item()
                    progress["episodes"] += int(done.sum())
                progress["takeovers"] = takeovers_before + sum(getattr(intervener, "reasons", {}).values())
                row["train/takeovers"] = progress["takeovers"]
                if cfg.loss == "conrft":
                    loss.q_weight = q_weight_at(progress["frames"], cfg)
                for _ in range(int(round(cfg.updates_per_frame * batch.numel()))):
                    out = update(replay.sample())
                row.update({f"train/{key}": out[key].item() for key in ("loss_qvalue", "bc_loss", "q_policy")
                            if key in out})
                row["train/updates"] = progress["updates"]
                if progress["frames"] >= next_eval:
                    result = evaluate(eval_env, actor, cfg.eval_episodes, eval_seed, max_steps, eval_weights)
                    if eval_env is env:  # the evaluation moved the robot: the collector starts a new episode
                        collector.reset()
                    row.update({"eval/success_rate": result["success_rate"],
                                "eval/episode_length": result["episode_length"]})
                    bar.set_postfix(success=result["success_rate"], interventions=row["train/intervention_rate"])
                    next_eval += cfg.eval_every
                loggers.log(row, progress["frames"])
                progress["seconds"] = time.perf_counter() - started
                if progress["frames"] >= next_checkpoint:
                    save()
                    next_checkpoint += cfg.checkpoint_every
                if progress["frames"] >= cfg.frames:
                    break
        except BaseException:  # a robot that stops answering, Ctrl-C, SIGTERM: keep every transition the buffers hold
            save()
            raise
        finally:
            collector.shutdown()
    bar.close()
    save()

    # -- final evaluation, table, figure
    video = cfg.output_dir / "eval_episode.gif" if cfg.video else None
    result = final_evaluation(cfg, eval_env, actor, eval_weights, video)
    minutes = (time.perf_counter() - started) / 60
    loggers.log({"eval/success_rate": result["success_rate"], "eval/episode_length": result["episode_length"]},
                progress["frames"])
    eval_env.close()
    if env is not eval_env:
        env.close()
    summary = {"task": cfg.task, "reward": cfg.reward, "targets": cfg.targets, "loss": cfg.loss,
               "bc_loss": cfg.bc_loss, "calql_weight": cfg.calql_weight, "q_weight": cfg.q_weight, "seed": cfg.seed,
               "frames": progress["frames"], "updates": progress["updates"], "minutes": minutes,
               "final_success_rate": result["success_rate"], "final_episode_length": result["episode_length"],
               "final_eval_episodes": cfg.final_eval_episodes, "final_failed_episodes": result["failed_episodes"],
               "intervention_reasons": dict(getattr(intervener, "reasons", {}))}
    table = markdown_table(["task", "reward", "env steps", "minutes", f"success ({cfg.final_eval_episodes} eval)",
                            "episode length"],
                           [[cfg.task, cfg.reward, progress["frames"], minutes, result["success_rate"],
                             result["episode_length"]]])
    save_results(cfg.output_dir, "summary", table, summary)
    (cfg.output_dir / "history.json").write_text(json.dumps(loggers.history))
    (cfg.output_dir / "episodes.json").write_text(json.dumps(episodes.rows))
    plot_curves(loggers.history, cfg.output_dir / "curves.png", f"{cfg.task}, {cfg.reward} reward")
    print(f"\n{table}\n\nfigure {cfg.output_dir / 'curves.png'}"
          f"{f', evaluation video {video}' if video else ''}; logs and checkpoint in {cfg.output_dir}")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Config))
