"""``demo_sequences``: every demonstration's stage-target sequence, as the generator learns it."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict.nn import TensorDictModuleBase

from .extraction import KeyframeConfig, extract_keyframes, uniform_sequence

TARGET_KINDS = ("keyframes", "uniform")


def demo_sequences(
    demos: Iterable,
    encoder: TensorDictModuleBase,
    targets: str = "keyframes",
    config: KeyframeConfig | None = None,
    latent_keys: Sequence[str] = ("image_latent", "wrist_image_latent"),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial latents ``[N, D]`` and target-sequence latents ``[N, H, D]`` (views concatenated) of every demo.

    Args:
        demos: demo episodes (a ``DemoSet``), each holding the image keys the encoder reads.
        encoder: a module from image keys to ``latent_keys`` (e.g. ``LatentEncoder``).
        targets: ``"keyframes"`` (the anchor-centric keyframe sequence, "w/ KE") or ``"uniform"`` (H evenly spaced
            frames, "w/o KE").
        config: keyframe extraction knobs (H among them).
        latent_keys: the encoder's latent keys, front view first (the keyframe extraction weighs the second).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> encoder = TensorDictModule(lambda x: x.float().flatten(1)[:, :4], ["image"], ["z"])
        >>> demo = TensorDict({"image": torch.arange(20 * 4, dtype=torch.uint8).view(20, 4, 1, 1)}, [20])
        >>> initial, sequences = demo_sequences([demo], encoder, "uniform", latent_keys=("z",))
        >>> initial.shape, sequences.shape
        (torch.Size([1, 4]), torch.Size([1, 8, 4]))
    """
    if targets not in TARGET_KINDS:
        raise ValueError(f"targets must be one of {TARGET_KINDS}, got {targets!r}")
    config = config or KeyframeConfig()
    initial, sequences = [], []
    for episode in demos:
        latents = encoder(episode.select(*encoder.in_keys).to_tensordict())
        if targets == "keyframes":
            frames = extract_keyframes(latents[latent_keys[0]], latents[latent_keys[-1]], config)["sequence"]
        else:
            frames = uniform_sequence(latents.batch_size[0], config.horizon)
        both = torch.cat([latents[key] for key in latent_keys], dim=-1)
        initial.append(both[0])
        sequences.append(both[frames])
    return torch.stack(initial), torch.stack(sequences)
