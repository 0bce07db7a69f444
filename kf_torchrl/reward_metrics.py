"""How well a progress reward tracks the truth and tells success from failure, and the clock it must beat.

A progress reward is a machine with a stage ``M_t`` in ``0..H``: ``stage_rewards`` pays what the keyframe reward
pays for any such sequence (the step penalty plus the bonus of every stage newly reached), so rewards that are
not transforms (a clock, a success classifier) are scored on the same terms. ``clock_progress`` is the progress
index that knows only the time; ``keyframe_progress`` replays an episode's latents through the keyframe reward;
``classifier_progress`` scores a success classifier trained on demos as such a machine. ``encode_episodes``,
``measures`` (with ``rank_correlation`` and ``success_auc``), ``goal``, ``benchmark_tables`` and
``BENCHMARK_DEFAULTS`` are the reward benchmark's (``recipes/reward_benchmark.py``,
``benchmarks/external_reward_check.py``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch
from scipy.stats import mannwhitneyu, spearmanr
from tensordict import TensorDictBase

from .modules import SuccessClassifier, demo_end_labels, train_success_classifier
from .record import markdown_table

# The reward benchmark's defaults, shared by recipes/reward_benchmark.py and benchmarks/external_reward_check.py:
# held-out rollouts of each kind, the first held-out seed, the success classifier's training steps and the last frames
# of each demo it takes as successes, and the torch CPU threads the scoring runs on.
BENCHMARK_DEFAULTS = {"episodes": 10, "seed": 60_000, "classifier_steps": 500, "end_frames": 5, "threads": 1}


def rank_correlation(progress, truth) -> float:
    """Spearman's rho between a progress index and the true stage; 0 where either side never changes (a progress
    index stuck at one stage tracks nothing).

    Examples:
        >>> round(rank_correlation([0, 1, 1, 2], [0, 0, 1, 1]), 3), rank_correlation([3, 3, 3], [0, 1, 2])
        (0.707, 0.0)
    """
    progress, truth = np.asarray(progress, dtype=float), np.asarray(truth, dtype=float)
    if progress.shape != truth.shape:
        raise ValueError(f"progress {progress.shape} and truth {truth.shape} must have the same shape")
    return float(spearmanr(progress, truth).statistic) if progress.std() > 0 and truth.std() > 0 else 0.0


def success_auc(successes, failures) -> float:
    """P(a success's score > a failure's), ties counting half (the Mann-Whitney AUC); NaN without both kinds.

    Examples:
        >>> success_auc([3.0, 2.0], [1.0, 2.0]), success_auc([1.0], [])
        (0.875, nan)
    """
    successes, failures = list(successes), list(failures)
    if not successes or not failures:
        return float("nan")
    return float(mannwhitneyu(successes, failures).statistic / (len(successes) * len(failures)))


def stage_rewards(progress, bonuses, step_penalty: float = -0.05) -> torch.Tensor:
    """The reward of each step of a progress sequence: ``step_penalty`` plus the bonuses of the stages newly
    reached (``bonuses[n - 1]`` for stage n), as ``KeyframeProgressReward`` pays them.

    Args:
        progress: the stage after each step, ``[T]`` integers in ``0..H``, never decreasing.
        bonuses: the H stage bonuses (``geometric_bonuses``).
        step_penalty: added every step.

    Examples:
        >>> [round(r, 2) for r in stage_rewards([0, 2, 2, 3], torch.tensor([1.0, 2.0, 3.0])).tolist()]
        [-0.05, 2.95, -0.05, 2.95]
    """
    progress = torch.as_tensor(progress).long()
    bonuses = torch.as_tensor(bonuses, dtype=torch.float32)
    if progress.ndim != 1 or progress.min() < 0 or progress.max() > len(bonuses):
        raise ValueError(f"progress must be [T] stages in 0..{len(bonuses)}, got {progress.tolist()}")
    if (progress.diff() < 0).any():
        raise ValueError("progress must never decrease")
    paid = torch.cat([torch.zeros(1), bonuses.cumsum(0)])  # bonus paid once stage n is reached
    before = torch.cat([torch.zeros(1, dtype=torch.long), progress[:-1]])
    return step_penalty + paid[progress] - paid[before]


def clock_progress(steps: int, horizon: int, length: float) -> torch.Tensor:
    """The progress index of a clock: ``floor(H t / length)`` after step t = 1..steps, capped at H; with ``length``
    a typical episode's (say the demos' mean), it passes the H stages evenly over such an episode, whatever
    happens in it.

    Examples:
        >>> clock_progress(6, horizon=4, length=4).tolist()
        [1, 2, 3, 4, 4, 4]
    """
    if not length > 0:
        raise ValueError(f"length must be > 0, got {length}")
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.floor(horizon * t / length).clamp(max=horizon).long()


def keyframe_progress(latents: TensorDictBase, reward) -> tuple[torch.Tensor, float]:
    """A ``KeyframeProgressReward``'s stage after each step of one episode's latents ``[T + 1]`` (its latent keys),
    replayed through the transform as online (``relabel_rewards``, the targets drawn at the first frame), and the
    reward's seconds per step. Checks that ``stage_rewards`` of that progress is what the transform paid.

    Examples:
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.transforms import FixedTargets, KeyframeProgressReward
        >>> reward = KeyframeProgressReward(FixedTargets({"z": torch.eye(3)[1:]}), horizon=2, latent_keys=("z",),
        ...                                 view_weights=(1.0,), threshold=0.9)
        >>> progress, seconds = keyframe_progress(TensorDict({"z": torch.eye(3)}, [3]), reward)
        >>> progress.tolist()
        [1, 2]
    """
    from .data import relabel_rewards  # the data package imports the transforms, which import nothing from here

    keys = list(reward.in_keys)
    steps = latents.batch_size[0] - 1
    zeros = torch.zeros(steps, 1, dtype=torch.bool)
    following = latents[1:].select(*keys).clone()
    following.update({"reward": torch.zeros(steps, 1), "done": zeros, "terminated": zeros})
    transitions = latents[:-1].select(*keys).clone().set("next", following)
    start = time.perf_counter()
    out = relabel_rewards(transitions, reward, keys)
    seconds = (time.perf_counter() - start) / steps
    progress = out["next", reward.stage_key].reshape(-1)
    paid = stage_rewards(progress, reward.bonuses, reward.step_penalty)
    if not torch.allclose(out["next", "reward"].reshape(-1), paid, atol=1e-4):
        raise RuntimeError("stage_rewards does not reproduce what the reward paid: is it a KeyframeProgressReward?")
    return progress, seconds


def encode_episodes(encoder, episodes: Sequence[TensorDictBase], timed_frames: int = 30) -> tuple[list, float]:
    """Each episode's latents, and the encoder's seconds per step as online: one frame at a time (every view),
    timed over the first ``timed_frames`` frames of the first episode.

    Args:
        encoder: a ``LatentEncoder`` (any ``TensorDictModule`` from image keys to latent keys).
        episodes: each episode's frames, ``[T + 1]``, holding the encoder's ``in_keys`` (other keys are not read).
        timed_frames: frames of the first episode encoded one at a time for the timing.

    Returns:
        The latents of each episode (``[T + 1]``, only the encoder's ``out_keys``) and the seconds per step.

    Examples:
        >>> from tensordict import TensorDict
        >>> from kf_torchrl.encoders import LatentEncoder, VQAutoencoder, VQConfig
        >>> encoder = LatentEncoder(VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4)))
        >>> frames = {"image": torch.zeros(5, 32, 32, 3, dtype=torch.uint8),
        ...           "wrist_image": torch.zeros(5, 24, 24, 3, dtype=torch.uint8)}
        >>> latents, seconds = encode_episodes(encoder, [TensorDict(frames, [5])] * 2)
        >>> len(latents), sorted(latents[0].keys()), latents[0]["image_latent"].shape, seconds > 0
        (2, ['image_latent', 'wrist_image_latent'], torch.Size([5, 64]), True)
    """
    with torch.no_grad():
        latents = [
            encoder(episode.select(*encoder.in_keys).to_tensordict()).select(*encoder.out_keys) for episode in episodes
        ]
        frames = episodes[0].select(*encoder.in_keys).to_tensordict()[:timed_frames]
        start = time.perf_counter()
        for t in range(frames.batch_size[0]):
            encoder(frames[t : t + 1].clone())
    return latents, (time.perf_counter() - start) / frames.batch_size[0]


def classifier_progress(
    demo_latents: Sequence[TensorDictBase],
    episodes: Sequence[TensorDictBase],
    horizon: int,
    latent_keys: Sequence[str],
    end_frames: int = BENCHMARK_DEFAULTS["end_frames"],
    steps: int = BENCHMARK_DEFAULTS["classifier_steps"],
    seed: int = 0,
) -> tuple[list[torch.Tensor], float]:
    """A success classifier's stage after each step of each episode, scored beside a progress reward of H stages:
    a ``SuccessClassifier`` on ``latent_keys``, trained on each demo's last ``end_frames`` frames against its other
    frames (``demo_end_labels``, as HIL-SERL and LeRobot train theirs), is at 0, then at H, the whole bonus, from
    the first step it judges P(success) >= 0.5 (a classifier-rewarded episode ends there). Also returns the
    classifier's seconds per step.

    Args:
        demo_latents: each demo's latents, ``[T + 1]`` frames holding ``latent_keys``.
        episodes: each scored episode's latents, ``[T + 1]`` frames.
        horizon: H, the stages of the rewards it is scored beside.
        latent_keys: the per-view latents the classifier reads.
        end_frames: the last frames of each demo labelled success.
        steps: the classifier's training steps.
        seed: seeds its initial weights, its batch draws and its dropout.

    Examples:
        >>> from tensordict import TensorDict
        >>> demo = TensorDict({"z": torch.cat([torch.zeros(15, 2), torch.ones(5, 2)])}, [20])
        >>> episode = TensorDict({"z": torch.cat([torch.zeros(6, 2), torch.ones(2, 2)])}, [8])
        >>> progress, seconds = classifier_progress([demo, demo], [episode], horizon=4, latent_keys=("z",), steps=50)
        >>> progress[0].tolist()
        [0, 0, 0, 0, 0, 4, 4]
    """
    torch.manual_seed(seed)  # the initial weights come from the global RNG, whose state depends on what ran before
    classifier = SuccessClassifier([demo_latents[0][key].shape[-1] for key in latent_keys], latent_keys)
    labels = demo_end_labels([latents.batch_size[0] for latents in demo_latents], end_frames)
    train_success_classifier(classifier, torch.cat(list(demo_latents)), labels, steps=steps, seed=seed)
    progress, seconds = [], 0.0
    with torch.no_grad():
        for latents in episodes:
            start = time.perf_counter()
            fired = classifier(latents[1:].clone())[classifier.out_keys[0]].reshape(-1) >= 0  # P(success) >= 0.5
            seconds += (time.perf_counter() - start) / (latents.batch_size[0] - 1)
            progress.append(horizon * fired.long().cummax(0).values)
    return progress, seconds / len(episodes)


def stage_bonus(stages: int, bonuses) -> float:
    """The bonus paid for reaching ``stages`` stages, summed exactly (float64, rounded to 1e-6). Taken back out of a
    float32 return instead, it carries a rounding error that grows with the episode's length, and an AUC would rank
    two episodes paid the same bonus by it.

    Examples:
        >>> stage_bonus(2, torch.tensor([4.0, 6.0, 8.0])), stage_bonus(0, torch.tensor([4.0, 6.0, 8.0]))
        (10.0, 0.0)
    """
    return round(float(torch.as_tensor(bonuses, dtype=torch.float64)[:stages].sum()), 6)


def measures(episodes: list[dict], progress: list[torch.Tensor], bonuses, step_penalty: float = -0.05) -> dict:
    """The reward benchmark's measures of one reward's progress over labelled episodes, overall and per kind.

    Args:
        episodes: one dict per episode with ``kind`` (``"success"`` or a failure mode's name), ``success`` (bool)
            and ``stage`` (the true stage of each of its ``T + 1`` frames).
        progress: the reward's stage after each of the episode's ``T`` steps.
        bonuses: the H stage bonuses.
        step_penalty: the reward of every step.

    Returns:
        ``spearman`` (mean over successes of the rank correlation of progress and true stage), ``auc_return`` and
        ``auc_bonus`` (``success_auc`` of the episode return and of the bonus alone), ``false_completion`` (the
        share of failures reaching all H stages), ``success_completion``, ``bonus_success``, per failure kind
        (``modes``) its mean bonus, stages and false completion, and each episode's scores (``episodes``).

    Examples:
        >>> episodes = [{"kind": "success", "success": True, "stage": torch.tensor([0, 1, 2])},
        ...             {"kind": "stall", "success": False, "stage": torch.tensor([0, 0, 0])}]
        >>> out = measures(episodes, [torch.tensor([1, 2]), torch.tensor([0, 1])], torch.tensor([4.0, 6.0]))
        >>> round(out["spearman"], 6), out["auc_bonus"], out["false_completion"], out["modes"]["stall"]["bonus"]
        (1.0, 1.0, 0.0, 4.0)
    """
    horizon = len(bonuses)
    scored = []
    for episode, stages in zip(episodes, progress):
        bonus = stage_bonus(int(stages[-1]), bonuses)
        scored.append(
            {
                "kind": episode["kind"],
                "success": bool(episode["success"]),
                "spearman": rank_correlation(stages.numpy(), torch.as_tensor(episode["stage"])[1:].numpy()),
                "return": round(bonus + step_penalty * len(stages), 6),
                "bonus": bonus,
                "stages": int(stages[-1]),
                "complete": int(stages[-1]) == horizon,
            }
        )
    won = [row for row in scored if row["success"]]
    lost = [row for row in scored if not row["success"]]
    return {
        "spearman": _mean(won, "spearman"),
        "auc_return": success_auc([r["return"] for r in won], [r["return"] for r in lost]),
        "auc_bonus": success_auc([r["bonus"] for r in won], [r["bonus"] for r in lost]),
        "false_completion": _mean(lost, "complete"),
        "success_completion": _mean(won, "complete"),
        "bonus_success": _mean(won, "bonus"),
        "modes": {
            kind: {
                key: _mean([r for r in lost if r["kind"] == kind], column)
                for key, column in (("bonus", "bonus"), ("stages", "stages"), ("false_completion", "complete"))
            }
            for kind in dict.fromkeys(row["kind"] for row in lost)
        },
        "episodes": scored,
    }


def _mean(rows: list[dict], key: str) -> float:
    """The mean of one measure over rows; NaN where there are none."""
    return float(np.mean([row[key] for row in rows])) if rows else float("nan")


def goal(rows: dict, name: str, peers: tuple[str, ...] = ("clock", "success classifier")) -> dict:
    """The reward issue's goal for the reward ``name`` among ``measures`` rows, criterion by criterion: Spearman
    >= 0.9, false completion <= 5 %, stage-bonus AUC >= 0.95, and ahead of each peer on Spearman and on false
    completion (below it, or both at 0, where no reward can be ahead).

    Examples:
        >>> rows = {"ours": {"spearman": 0.95, "false_completion": 0.0, "auc_bonus": 1.0},
        ...         "clock": {"spearman": 0.9, "false_completion": 1.0, "auc_bonus": 0.2}}
        >>> all(goal(rows, "ours", peers=("clock",)).values())
        True
    """
    row = rows[name]
    return {
        "Spearman >= 0.9": row["spearman"] >= 0.9,
        "false completion <= 5%": row["false_completion"] <= 0.05,
        "bonus AUC >= 0.95": row["auc_bonus"] >= 0.95,
        "Spearman above the peers": all(row["spearman"] > rows[peer]["spearman"] for peer in peers),
        "false completion below the peers": all(
            row["false_completion"] < rows[peer]["false_completion"] or row["false_completion"] == 0 for peer in peers
        ),
    }


def benchmark_tables(rows: dict, goals: dict) -> str:
    """The reward benchmark's tables in Markdown: ``measures`` per reward (with its ``seconds_per_step``), the stage
    bonus and false completion per failure mode, the ``goal`` criteria per reward in ``goals``, and, where a row's
    ``threshold`` is one theta per stage, each row's theta.

    Examples:
        >>> episodes = [{"kind": "success", "success": True, "stage": torch.tensor([0, 1, 2])},
        ...             {"kind": "stall", "success": False, "stage": torch.tensor([0, 0, 0])}]
        >>> progress = {"ours": [torch.tensor([1, 2]), torch.tensor([0, 1])], "clock": [torch.tensor([1, 2])] * 2}
        >>> rows = {name: measures(episodes, series, torch.tensor([4.0, 6.0])) | {"seconds_per_step": 0.001}
        ...         for name, series in progress.items()}
        >>> text = benchmark_tables(rows, {"ours": goal(rows, "ours", peers=("clock",))})
        >>> print(text.splitlines()[2])
        | ours | 1.000 | 1.000 | 1.000 | 0.000 | 1.000 | 10.000 | 1.00 |
    """
    main = markdown_table(
        [
            "reward",
            "Spearman (successes)",
            "AUC, return",
            "AUC, stage bonus",
            "false completion",
            "successes completing",
            "bonus, success",
            "encode + reward ms / step",
        ],
        [
            [
                name,
                row["spearman"],
                row["auc_return"],
                row["auc_bonus"],
                row["false_completion"],
                row["success_completion"],
                row["bonus_success"],
                f"{1000 * row['seconds_per_step']:.2f}",
            ]
            for name, row in rows.items()
        ],
    )
    kinds = list(next(iter(rows.values()))["modes"])
    modes = markdown_table(
        ["reward", *(f"{kind}: bonus / complete" for kind in kinds)],
        [
            [name, *(f"{row['modes'][k]['bonus']:.2f} / {row['modes'][k]['false_completion']:.2f}" for k in kinds)]
            for name, row in rows.items()
        ],
    )
    criteria = list(next(iter(goals.values())))
    met = markdown_table(
        ["reward", *criteria], [[name, *("yes" if ok else "no" for ok in g.values())] for name, g in goals.items()]
    )
    text = f"{main}\n\nStage bonus (of 10) and false completion by failure mode:\n\n{modes}\n\nGoal:\n\n{met}"
    thetas = {name: row["threshold"] for name, row in rows.items() if "threshold" in row}
    if any(isinstance(theta, Sequence) for theta in thetas.values()):  # per-stage thetas are worth reading
        listed = {name: theta if isinstance(theta, Sequence) else [theta] for name, theta in thetas.items()}
        table = markdown_table(
            ["reward", "theta (per stage)"], [[k, ", ".join(f"{t:.3f}" for t in v)] for k, v in listed.items()]
        )
        text += f"\n\nTheta:\n\n{table}"
    return text
