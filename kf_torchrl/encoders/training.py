"""Training of the VQ auto-encoder on uint8 frames of both views: ``prepare_frames``, ``train_vq``, ``TrainHistory``,
and ``DemoTimes``, the optional time-contrastive term that aligns the demos' latents by their progress."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tqdm import tqdm

from .._validation import finite_float, positive_int
from .autoencoder import VQAutoencoder, VQConfig
from .quantizers import usage_from_indices


def prepare_frames(model: VQAutoencoder, frames, chunk: int = 256) -> torch.Tensor:
    """Resizes uint8 frames ``[N, H, W, 3]`` (a tensor or a list of them, e.g. memmapped views of several
    sizes) once to the model's resolution, as ``uint8 [N_total, 3, S, S]``, so training does not resize per step.

    Examples:
        >>> model = VQAutoencoder(VQConfig(image_size=16, hidden_channels=(8,)))
        >>> prepare_frames(model, [torch.zeros(5, 32, 32, 3, dtype=torch.uint8),
        ...                        torch.zeros(3, 20, 24, 3, dtype=torch.uint8)]).shape
        torch.Size([8, 3, 16, 16])
    """
    sets = [frames] if isinstance(frames, torch.Tensor) else list(frames)
    if not sets:
        raise ValueError("prepare_frames needs at least one set of frames")
    out = []
    for images in sets:
        images = torch.as_tensor(images)
        for start in range(0, images.shape[0], chunk):
            out.append(model.resize(images[start : start + chunk]).contiguous())
    return torch.cat(out)


# Frames of two demos closer than this in normalised time are left out of each other's negatives: they are most
# likely in the same stage, and pushing them apart would teach the encoder the demos' differences, not their stages.
SAME_TIME_MARGIN = 0.05


class DemoTimes:
    """Where each training frame sits in its demo, for a time-contrastive term (as in time-contrastive networks,
    Sermanet et al. 2018, across demos rather than cameras): a frame's positive is the frame of another demo, of the
    same set (view), at the same normalised time ``t / (L - 1)``; the other positives of the batch are its negatives,
    less those within ``SAME_TIME_MARGIN`` of its time. The loss is InfoNCE on the cosine of the flattened latents,
    the similarity the reward thresholds, so frames at one stage of different demos are pulled together and frames
    of different stages apart, whatever pixels the reconstruction loss is spent on (a seated pipette tip is a few
    pixels). It sees no labels: only the demos' frame order.

    No library offers this pairing over a demo set (lightly's and pytorch-metric-learning's losses take the pairs as
    given), so it is written here.

    Args:
        episode_lengths: per set of frames (as passed to ``train_vq``, e.g. front then wrist), the lengths of its
            demos in order; each set needs at least two demos.

    Examples:
        >>> times = DemoTimes([[3, 5], [3, 5]])  # two views of two demos: 16 frames
        >>> times.tau[:8].tolist()
        [0.0, 0.5, 1.0, 0.0, 0.25, 0.5, 0.75, 1.0]
        >>> times.positives(torch.tensor([1, 9]), torch.Generator().manual_seed(0)).tolist()  # same view, other demo
        [5, 13]
        >>> latents = torch.randn(4, 6, requires_grad=True)
        >>> loss = times.loss(latents, torch.tensor([1, 9, 5, 13]), temperature=0.1)
        >>> loss.ndim, bool(loss > 0)
        (0, True)
    """

    def __init__(self, episode_lengths: Sequence[Sequence[int]]):
        starts, lengths, first, taus, sets = [], [], [], [], []
        offset = 0
        for view, episodes in enumerate(episode_lengths):
            episodes = [int(length) for length in episodes]
            if len(episodes) < 2 or min(episodes) < 1:
                raise ValueError(
                    f"a time-contrastive term needs >= 2 non-empty demos per set, set {view} has {episodes}"
                )
            first.append(len(starts))
            for length in episodes:
                starts.append(offset)
                lengths.append(length)
                taus.append(torch.arange(length) / max(length - 1, 1))
                sets.append(torch.full((length,), view))
                offset += length
        self.start, self.length = torch.tensor(starts), torch.tensor(lengths)
        self.first = torch.tensor(first + [len(starts)])  # episodes of set v: first[v] .. first[v + 1] - 1
        self.tau, self.set = torch.cat(taus), torch.cat(sets)
        self.episode = torch.repeat_interleave(torch.arange(len(starts)), self.length)

    @property
    def frames(self) -> int:
        """Frames over all sets."""
        return int(self.tau.numel())

    def positives(self, indices: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """For each frame index, the frame at the nearest normalised time of another demo of its set, drawn
        uniformly among them."""
        view = self.set[indices]
        count = self.first[view + 1] - self.first[view]
        own = self.episode[indices] - self.first[view]
        other = (torch.rand(indices.shape, generator=generator) * (count - 1)).long()
        other = self.first[view] + other + (other >= own).long()  # skips the frame's own demo
        return self.start[other] + (self.tau[indices] * (self.length[other] - 1)).round().long()

    def loss(self, latents: torch.Tensor, indices: torch.Tensor, temperature: float) -> torch.Tensor:
        """InfoNCE of ``latents [2B, D]``, anchors then their positives, whose frame indices are ``indices``."""
        half = latents.shape[0] // 2
        unit = F.normalize(latents.flatten(1), dim=1)
        logits = unit[:half] @ unit[half:].T / temperature
        anchor, positive = indices[:half], indices[half:]
        close = (self.tau[anchor, None] - self.tau[None, positive]).abs() < SAME_TIME_MARGIN
        close &= self.set[anchor, None] == self.set[None, positive]
        close.fill_diagonal_(False)
        return F.cross_entropy(logits.masked_fill(close, float("-inf")), torch.arange(half))


@dataclass
class TrainHistory:
    """What ``train_vq`` measured: one row per logged step.

    Args:
        rows: one dict per logged step: ``step``, the averaged losses, codebook ``usage`` and ``perplexity``,
            ``restarted_codes``, ``lr`` and ``seconds`` since the start.
        seconds: wall-clock duration of the whole run.

    Examples:
        >>> frames = torch.randint(0, 256, (8, 16, 16, 3), dtype=torch.uint8)
        >>> config = VQConfig(image_size=8, hidden_channels=(4,), latent_channels=2, codebook_size=4)
        >>> _, history = train_vq(frames, config, steps=3, batch_size=2, log_every=2, progress=False)
        >>> [row["step"] for row in history.rows], history.final["step"], history.seconds > 0
        ([2, 3], 3, True)
        >>> TrainHistory(rows=[{"step": 1, "loss": 0.5}, {"step": 2, "loss": 0.25}], seconds=1.0).final["loss"]
        0.25
    """

    rows: list[dict]
    seconds: float

    @property
    def final(self) -> dict:
        """The last logged row."""
        return self.rows[-1]


def _check_rates(lr: float, temperature: float, weight: float, episode_lengths) -> None:
    for name, value in (("lr", lr), ("temperature", temperature)):
        finite_float(name, value, minimum=0, inclusive=False)
    finite_float("time_contrastive_weight", weight, minimum=0)
    if weight and episode_lengths is None:
        raise ValueError("a time-contrastive term (time_contrastive_weight > 0) needs the demos' episode_lengths")


def _demo_times(episode_lengths, frames: int) -> DemoTimes:
    times = DemoTimes(episode_lengths)
    if times.frames != frames:
        raise ValueError(f"episode_lengths cover {times.frames} frames, the frames are {frames}")
    return times


def _forward(model, data, indices, times: DemoTimes | None, weight: float, temperature: float):
    """The model's output on the frames ``indices`` and the loss terms, ``"loss"`` (with the time-contrastive
    term where ``times`` is given) first."""
    out = model(data[indices].float().div_(255))
    terms = {key: out[key] for key in ("loss", "loss_reconstruction", "loss_commitment")}
    if times is not None:
        terms["loss_time_contrastive"] = times.loss(out["latent"], indices, temperature)
        terms["loss"] = terms["loss"] + weight * terms["loss_time_contrastive"]
    return out, terms


def train_vq(
    frames,
    config: VQConfig | None = None,
    steps: int = 2000,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    log_every: int = 50,
    logger_callback: Callable[[int, dict], None] | None = None,
    progress: bool = True,
    model: VQAutoencoder | None = None,
    episode_lengths: Sequence[Sequence[int]] | None = None,
    time_contrastive_weight: float = 0.0,
    temperature: float = 0.1,
) -> tuple[VQAutoencoder, TrainHistory]:
    """Trains a ``VQAutoencoder`` on uint8 frames of both views with Adam; returns it (eval mode) and the history.

    Args:
        frames: ``uint8 [N, H, W, 3]`` frames or a list of such tensors (front and wrist frames, of any sizes).
        config: model configuration (ignored when ``model`` is given).
        steps: optimiser steps.
        batch_size: frames per step, drawn uniformly with replacement.
        lr: Adam learning rate (cosine-decayed to a tenth over the run).
        seed: seeds the initialisation and the batch draws.
        log_every: steps between logged rows (losses averaged over them, usage measured on the last batch).
        logger_callback: called with ``(step, metrics)`` for every logged row, e.g. to write a CSV logger.
        progress: show a tqdm progress bar.
        model: continue training this model instead of building one from ``config``.
        episode_lengths: per set of ``frames``, the lengths of its demos in order (``DemoTimes``); needed with a
            time-contrastive term.
        time_contrastive_weight: weight of ``DemoTimes.loss`` in the loss (a step then adds a positive from another
            demo per frame); 0, the default, trains and draws batches as without ``episode_lengths``.
        temperature: of the time-contrastive InfoNCE.

    Examples:
        >>> frames = torch.randint(0, 256, (16, 24, 24, 3), dtype=torch.uint8)
        >>> config = VQConfig(image_size=16, hidden_channels=(8, 8), latent_channels=4, codebook_size=16)
        >>> model, history = train_vq(frames, config, steps=4, batch_size=4, log_every=2, progress=False)
        >>> [row["step"] for row in history.rows], sorted(history.final)[:3]
        ([2, 4], ['loss', 'loss_commitment', 'loss_reconstruction'])
    """
    for name, value in (("steps", steps), ("batch_size", batch_size), ("log_every", log_every)):
        positive_int(name, value)
    _check_rates(lr, temperature, time_contrastive_weight, episode_lengths)
    torch.manual_seed(seed)
    model = model if model is not None else VQAutoencoder(config)
    data = prepare_frames(model, frames)
    times = _demo_times(episode_lengths, data.shape[0]) if time_contrastive_weight else None
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps, eta_min=lr / 10)
    model.train()
    rows, sums, restarted, start = [], {}, 0, time.perf_counter()
    bar = tqdm(range(1, steps + 1), desc=f"train {model.config.quantizer} encoder", disable=not progress)
    for step in bar:
        indices = torch.randint(data.shape[0], (batch_size,), generator=generator)
        if times is not None:
            indices = torch.cat([indices, times.positives(indices, generator)])
        out, terms = _forward(model, data, indices, times, time_contrastive_weight, temperature)
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        optimizer.step()
        schedule.step()
        for key, value in terms.items():
            sums[key] = sums.get(key, 0.0) + value.item()
        restarted += getattr(model.quantizer, "last_restarted", 0)
        if step % log_every == 0 or step == steps:
            count = step - (rows[-1]["step"] if rows else 0)
            row = {"step": step, **{key: value / count for key, value in sums.items()}}
            row |= usage_from_indices(out["indices"], model.config.num_codes) | {"restarted_codes": restarted}
            row |= {"lr": schedule.get_last_lr()[0], "seconds": time.perf_counter() - start}
            rows.append(row)
            sums, restarted = {}, 0
            bar.set_postfix(
                recon=f"{row['loss_reconstruction']:.4f}", usage=f"{row['usage']:.2f}", ppl=f"{row['perplexity']:.0f}"
            )
            if logger_callback is not None:
                logger_callback(step, row)
    model.eval()
    return model, TrainHistory(rows, time.perf_counter() - start)
