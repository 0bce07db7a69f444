"""Training of the keyframe generator by flow matching: ``train_generator`` and its ``GeneratorHistory``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tqdm import tqdm

from .._validation import finite_float, positive_int
from .keyframe_generator import KeyframeGenerator


@dataclass
class GeneratorHistory:
    """Loss per logged step and the training time.

    Args:
        rows: one ``{"step", "loss"}`` dict per logged step, the loss averaged over the steps since the last row.
        seconds: wall-clock duration of the training run.

    Examples:
        >>> from kf_torchrl.modules import GeneratorConfig, TaskEmbedding
        >>> config = GeneratorConfig(horizon=2, latent_dims=(3,), width=8, layers=1, heads=2)
        >>> generator = KeyframeGenerator(config, TaskEmbedding(["go"], dim=2))
        >>> history = train_generator(torch.randn(4, 3), torch.randn(4, 2, 3), ["go"] * 4, generator, steps=4,
        ...                           batch_size=4, log_every=2, progress=False)
        >>> [sorted(row) for row in history.rows], history.seconds > 0
        ([['loss', 'step'], ['loss', 'step']], True)
        >>> GeneratorHistory()
        GeneratorHistory(rows=[], seconds=0.0)
    """

    rows: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def train_generator(
    initial: torch.Tensor,
    targets: torch.Tensor,
    instructions: Sequence[str],
    generator: KeyframeGenerator,
    steps: int = 3000,
    batch_size: int = 64,
    lr: float = 3e-4,
    seed: int = 0,
    log_every: int = 100,
    progress: bool = True,
    logger_callback=None,
) -> GeneratorHistory:
    """Fits the generator to (initial latents ``[N, D]``, target sequences ``[N, H, D]``, instructions).

    Examples:
        >>> from kf_torchrl.modules import GeneratorConfig, TaskEmbedding
        >>> config = GeneratorConfig(horizon=2, latent_dims=(3,), width=8, layers=1, heads=2)
        >>> generator = KeyframeGenerator(config, TaskEmbedding(["go"], dim=2))
        >>> history = train_generator(torch.randn(4, 3), torch.randn(4, 2, 3), ["go"] * 4, generator, steps=4,
        ...                           log_every=2, progress=False)
        >>> [row["step"] for row in history.rows]
        [2, 4]
    """
    if initial.shape[0] != targets.shape[0] or initial.shape[0] != len(instructions):
        raise ValueError(
            f"{initial.shape[0]} initial latents, {targets.shape[0]} sequences and {len(instructions)} "
            f"instructions: they must match"
        )
    for name, value in (("steps", steps), ("batch_size", batch_size), ("log_every", log_every)):
        positive_int(name, value)
    finite_float("lr", lr, minimum=0, inclusive=False)
    torch.manual_seed(seed)
    generator.fit_normalisation(initial, targets)
    optimiser = torch.optim.AdamW(generator.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps, eta_min=lr / 10)
    history, running, start = GeneratorHistory(), 0.0, time.perf_counter()
    generator.train()
    for step in tqdm(range(1, steps + 1), desc="generator", disable=not progress):
        batch = torch.randint(0, initial.shape[0], (batch_size,))
        loss = generator.loss(initial[batch], targets[batch], [instructions[i] for i in batch.tolist()])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        running += loss.item()
        if step % log_every == 0:
            row = {"step": step, "loss": running / log_every}
            history.rows.append(row)
            running = 0.0
            if logger_callback is not None:
                logger_callback(step, row)
    generator.eval()
    history.seconds = time.perf_counter() - start
    return history
