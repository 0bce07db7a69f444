"""Kinematics-aware keyframe extraction (method section III-A) and anchor-centric stage-target sequences.

Given the per-frame latents of the two views, the composite feature ``f_t = concat(E(front), lambda * E(wrist))``
is smoothed with a Gaussian along time; the latent velocity ``v_t = ||f_t - f_{t-1}||`` and acceleration
``a_t = v_t - v_{t-1}`` expose turning points. Peaks of ``v`` and of ``|a|`` are the candidates; the ``K`` with the
highest transition score ``max(v, |a|)`` are the keyframes. The ``H``-long target sequence keeps them as anchors,
adds the final frame and fills the remaining slots from the other frames.

Everything is plain torch on one trajectory ``[T, D]``; ``extract_keyframes_batch`` runs a list of demos of
different lengths.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from .._validation import finite_float

SCORES = ("raw", "normalised")


@dataclass(frozen=True)
class KeyframeConfig:
    """Knobs of keyframe extraction; defaults are the paper's.

    Args:
        num_keyframes: K, keyframes selected per demonstration.
        horizon: H, length of the stage-target sequence (K anchors, the final frame, fillers).
        view_weight: lambda, weight of the wrist latent in the composite feature.
        smoothing_sigma: standard deviation, in frames, of the temporal Gaussian smoothing (0 disables it).
        min_separation: smallest distance in frames between two selected keyframes, so one transition is not
            picked twice (its velocity and acceleration peaks are usually a frame or two apart).
        fill: how the non-keyframe slots are chosen from the pool of other frames: ``"even"`` (evenly spaced over
            the pool, deterministic) or ``"random"`` (uniformly at random, given a generator).
        score: the transition score: ``"raw"``, the paper's ``max(v, |a|)``, or ``"normalised"``,
            ``max(v / max v, |a| / max |a|)`` over the trajectory. Velocity and acceleration are in different
            units (per frame, per frame squared) and ``|a|`` is usually several times smaller, so the raw score
            ranks almost only by velocity, i.e. mid-motion frames; normalising lets the starts and stops of
            motion, where milestones tend to fall, compete.

    Examples:
        >>> config = KeyframeConfig(num_keyframes=3, horizon=5, score="normalised")
        >>> config.num_keyframes, config.horizon, config.fill
        (3, 5, 'even')
        >>> KeyframeConfig(num_keyframes=6, horizon=6)
        Traceback (most recent call last):
        ...
        ValueError: horizon (6) must leave a slot for the final frame after 6 keyframes
        >>> KeyframeConfig(fill="linear")
        Traceback (most recent call last):
        ...
        ValueError: fill must be 'even' or 'random', got 'linear'
        >>> KeyframeConfig(num_keyframes=2.5)
        Traceback (most recent call last):
        ...
        ValueError: num_keyframes must be an int, got 2.5
    """

    num_keyframes: int = 6
    horizon: int = 8
    view_weight: float = 1.5
    smoothing_sigma: float = 1.5
    min_separation: int = 3
    fill: str = "even"
    score: str = "raw"

    def __post_init__(self):
        for name in ("num_keyframes", "horizon", "min_separation"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if self.num_keyframes < 1:
            raise ValueError(f"num_keyframes must be >= 1, got {self.num_keyframes}")
        if self.horizon < self.num_keyframes + 1:
            raise ValueError(
                f"horizon ({self.horizon}) must leave a slot for the final frame after {self.num_keyframes} keyframes"
            )
        finite_float("view_weight", self.view_weight, minimum=0)
        finite_float("smoothing_sigma", self.smoothing_sigma, minimum=0)
        if self.min_separation < 1:
            raise ValueError(f"min_separation must be >= 1, got {self.min_separation}")
        if self.fill not in ("even", "random"):
            raise ValueError(f"fill must be 'even' or 'random', got {self.fill!r}")
        if self.score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {self.score!r}")


def composite_feature(front: torch.Tensor, wrist: torch.Tensor, view_weight: float = 1.5) -> torch.Tensor:
    """``concat(front, view_weight * wrist)`` per frame; latents of any shape ``[T, ...]`` are flattened."""
    if front.shape[0] != wrist.shape[0]:
        raise ValueError(
            f"front and wrist latents cover different numbers of frames: {front.shape[0]} vs {wrist.shape[0]}"
        )
    return torch.cat([front.flatten(1).float(), view_weight * wrist.flatten(1).float()], dim=1)


def gaussian_smooth(feature: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian smoothing of ``[T, D]`` along time, with edge replication so the ends are not pulled to zero."""
    if sigma == 0:
        return feature
    radius = max(1, int(math.ceil(3 * sigma)))
    offsets = torch.arange(-radius, radius + 1, dtype=feature.dtype)
    kernel = torch.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = (kernel / kernel.sum()).view(1, 1, -1)
    signal = feature.T.unsqueeze(1)  # [D, 1, T]
    padded = torch.nn.functional.pad(signal, (radius, radius), mode="replicate")
    return torch.nn.functional.conv1d(padded, kernel).squeeze(1).T


def latent_kinematics(feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent velocity and acceleration of a ``[T, D]`` feature; both ``[T]``, zero where undefined (t < 1, 2)."""
    velocity = torch.zeros(feature.shape[0], dtype=feature.dtype)
    velocity[1:] = (feature[1:] - feature[:-1]).norm(dim=1)
    acceleration = torch.zeros_like(velocity)
    acceleration[2:] = velocity[2:] - velocity[1:-1]
    return velocity, acceleration


def find_peaks(signal: torch.Tensor) -> torch.Tensor:
    """Indices of strict local maxima of a 1-D signal (a plateau counts once, at its first frame)."""
    if signal.numel() < 3:
        return torch.empty(0, dtype=torch.long)
    left = signal[1:-1] > signal[:-2]
    right = signal[1:-1] >= signal[2:]
    return torch.nonzero(left & right & (signal[1:-1] > 0)).flatten() + 1


def transition_score(velocity: torch.Tensor, acceleration: torch.Tensor, score: str = "raw") -> torch.Tensor:
    """``max(v, |a|)``, or with ``score="normalised"`` each scaled by its maximum over the trajectory first."""
    if score not in SCORES:
        raise ValueError(f"score must be one of {SCORES}, got {score!r}")
    magnitude = acceleration.abs()
    if score == "normalised":
        velocity = velocity / velocity.max().clamp(min=1e-12)
        magnitude = magnitude / magnitude.max().clamp(min=1e-12)
    return torch.maximum(velocity, magnitude)


def select_keyframes(
    velocity: torch.Tensor, acceleration: torch.Tensor, num_keyframes: int, min_separation: int, score: str = "raw"
) -> torch.Tensor:
    """Turning-point mining then fixed-budget selection: the ``num_keyframes`` best-scoring peaks, sorted.

    Candidates are the peaks of ``v`` and of ``|a|``; they are taken greedily by the transition score
    (``transition_score``), skipping any within ``min_separation`` frames of one already taken. If fewer candidates
    survive than the budget (a very short or very still demo), the best-scoring remaining frames fill the budget
    under the same separation rule, and then any frames at all, so the result always has ``num_keyframes``
    distinct indices when the trajectory is long enough.
    """
    length = velocity.shape[0]
    if length < num_keyframes:
        raise ValueError(f"a trajectory of {length} frames cannot give {num_keyframes} keyframes")
    ranking = transition_score(velocity, acceleration, score)
    candidates = torch.unique(torch.cat([find_peaks(velocity), find_peaks(acceleration.abs())]))
    others = torch.tensor([t for t in range(length) if t not in set(candidates.tolist())], dtype=torch.long)
    chosen: list[int] = []
    for pool, separation in ((candidates, min_separation), (others, min_separation), (torch.arange(length), 1)):
        for index in pool[torch.argsort(ranking[pool], descending=True, stable=True)].tolist():
            if len(chosen) == num_keyframes:
                break
            if all(abs(index - taken) >= separation for taken in chosen):
                chosen.append(index)
    return torch.tensor(sorted(chosen), dtype=torch.long)


def anchor_centric_sequence(
    keyframes: torch.Tensor, length: int, horizon: int, fill: str = "even", generator: torch.Generator | None = None
) -> torch.Tensor:
    """``horizon`` distinct sorted frame indices: the keyframes, the final frame, and fillers from the other frames.

    Args:
        keyframes: selected keyframe indices.
        length: number of frames T of the trajectory.
        horizon: H.
        fill: ``"even"`` spreads the fillers evenly over the non-keyframe pool; ``"random"`` draws them uniformly.
        generator: random source for ``fill="random"``.
    """
    anchors = set(keyframes.tolist()) | {length - 1}
    if length < horizon:
        raise ValueError(f"a trajectory of {length} frames cannot give {horizon} distinct stage targets")
    if len(anchors) > horizon:
        raise ValueError(f"{len(anchors)} anchors (keyframes and final frame) exceed the horizon {horizon}")
    pool = torch.tensor([t for t in range(length) if t not in anchors], dtype=torch.long)
    missing = horizon - len(anchors)
    if missing == 0:
        fillers = torch.empty(0, dtype=torch.long)
    elif fill == "even":
        # Centres of ``missing`` equal slices of the pool, so fillers avoid the pool's ends.
        positions = ((torch.arange(missing, dtype=torch.float64) + 0.5) * len(pool) / missing).long()
        fillers = pool[positions]
    elif fill == "random":
        fillers = pool[torch.randperm(len(pool), generator=generator)[:missing]]
    else:
        raise ValueError(f"fill must be 'even' or 'random', got {fill!r}")
    return torch.sort(torch.cat([torch.tensor(sorted(anchors), dtype=torch.long), fillers])).values


def uniform_sequence(length: int, horizon: int) -> torch.Tensor:
    """The "w/o KE" baseline: ``horizon`` frames evenly spaced in time, ending on the final frame.

    Index ``h`` is ``round((h + 1) * (T - 1) / H)``: the stage targets split the episode into equal parts.
    """
    if length < horizon + 1:
        raise ValueError(f"a trajectory of {length} frames cannot give {horizon} distinct uniform targets")
    steps = torch.arange(1, horizon + 1, dtype=torch.float64) * (length - 1) / horizon
    return steps.round().long()


def extract_keyframes(
    front: torch.Tensor,
    wrist: torch.Tensor,
    config: KeyframeConfig = KeyframeConfig(),
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Keyframes and the stage-target sequence of one trajectory.

    Args:
        front: front-camera latents ``[T, ...]``.
        wrist: wrist-camera latents ``[T, ...]``.
        config: the knobs.
        generator: random source for ``config.fill == "random"``.

    Returns:
        A TensorDict with ``keyframes`` ``[K]``, ``sequence`` ``[H]`` (frame indices), and the per-frame
        ``velocity``, ``acceleration`` and ``score`` ``[T]`` (as a non-batched TensorDict, since their lengths
        differ).

    Examples:
        >>> import torch
        >>> t = torch.arange(60.0)
        >>> # a feature that moves in six bursts: a ramp with steps at 10, 20, ..., 50
        >>> front = torch.stack([torch.tanh(t - c) for c in (10, 20, 30, 40, 50)], dim=1)
        >>> out = extract_keyframes(front, torch.zeros(60, 1), KeyframeConfig(num_keyframes=5, horizon=7))
        >>> out["keyframes"].tolist()
        [10, 20, 30, 40, 50]
        >>> out["sequence"][-1].item()
        59
    """
    feature = gaussian_smooth(composite_feature(front, wrist, config.view_weight), config.smoothing_sigma)
    velocity, acceleration = latent_kinematics(feature)
    keyframes = select_keyframes(velocity, acceleration, config.num_keyframes, config.min_separation, config.score)
    sequence = anchor_centric_sequence(keyframes, feature.shape[0], config.horizon, config.fill, generator)
    return TensorDict(
        {
            "keyframes": keyframes,
            "sequence": sequence,
            "velocity": velocity,
            "acceleration": acceleration,
            "score": transition_score(velocity, acceleration, config.score),
        }
    )


def extract_keyframes_batch(
    fronts: list[torch.Tensor],
    wrists: list[torch.Tensor],
    config: KeyframeConfig = KeyframeConfig(),
    generator: torch.Generator | None = None,
) -> list[TensorDict]:
    """``extract_keyframes`` over demos of different lengths; raises naming the demo that is too short."""
    if len(fronts) != len(wrists):
        raise ValueError(f"{len(fronts)} front sequences but {len(wrists)} wrist sequences")
    results = []
    for index, (front, wrist) in enumerate(zip(fronts, wrists)):
        try:
            results.append(extract_keyframes(front, wrist, config, generator))
        except ValueError as error:
            raise ValueError(f"demo {index}: {error}") from error
    return results
