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
    keyframe_keys: Sequence[str] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial latents ``[N, D]`` and target-sequence latents ``[N, H, D]`` (views concatenated) of every demo.

    Args:
        demos: demo episodes (a ``DemoSet``), each holding the image keys the encoder reads.
        encoder: a module from image keys to ``latent_keys`` (e.g. ``LatentEncoder``).
        targets: ``"keyframes"`` (the anchor-centric keyframe sequence, "w/ KE") or ``"uniform"`` (H evenly spaced
            frames, "w/o KE").
        config: keyframe extraction knobs (H among them).
        latent_keys: the encoder's latent keys, front view first (the keyframe extraction weighs the second).
        keyframe_keys: the front and wrist keys the keyframes are found on, when they are not the first and last
            of ``latent_keys``: e.g. the VQ latents, while the sequences gather the frames of a feature the
            extraction does not read (a wrist CNN's); the encoder writes both.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> encoder = TensorDictModule(lambda x: x.float().flatten(1)[:, :4], ["image"], ["z"])
        >>> demo = TensorDict({"image": torch.arange(20 * 4, dtype=torch.uint8).view(20, 4, 1, 1)}, [20])
        >>> initial, sequences = demo_sequences([demo], encoder, "uniform", latent_keys=("z",))
        >>> initial.shape, sequences.shape
        (torch.Size([1, 4]), torch.Size([1, 8, 4]))
    """
    initial, sequences = _per_key(demos, encoder, targets, config, latent_keys, keyframe_keys)
    return (
        torch.cat([initial[key] for key in latent_keys], dim=-1),
        torch.cat([sequences[key] for key in latent_keys], dim=-1),
    )


def _per_key(demos, encoder, targets, config, latent_keys, keyframe_keys=None) -> tuple[dict, dict]:
    """Initial latents ``[N, D_v]`` and target sequences ``[N, H, D_v]`` per latent key."""
    if targets not in TARGET_KINDS:
        raise ValueError(f"targets must be one of {TARGET_KINDS}, got {targets!r}")
    front, wrist = keyframe_keys or (latent_keys[0], latent_keys[-1])
    config = config or KeyframeConfig()
    initial, sequences = {key: [] for key in latent_keys}, {key: [] for key in latent_keys}
    for episode in demos:
        latents = encoder(episode.select(*encoder.in_keys).to_tensordict())
        if targets == "keyframes":
            frames = extract_keyframes(latents[front], latents[wrist], config)["sequence"]
        else:
            frames = uniform_sequence(latents.batch_size[0], config.horizon)
        for key in latent_keys:
            initial[key].append(latents[key][0])
            sequences[key].append(latents[key][frames])
    return {key: torch.stack(v) for key, v in initial.items()}, {key: torch.stack(v) for key, v in sequences.items()}


def demo_mean_sequence(
    demos: Iterable,
    encoder: TensorDictModuleBase,
    targets: str = "keyframes",
    config: KeyframeConfig | None = None,
    latent_keys: Sequence[str] = ("image_latent", "wrist_image_latent"),
    keyframe_keys: Sequence[str] | None = None,
) -> dict[str, torch.Tensor]:
    """The demos' mean target sequence, ``[H, D_v]`` per latent key: the same targets for every episode, the
    baseline a generator conditioned on the initial frame has to beat (``FixedTargets`` makes it a target source).
    Arguments as ``demo_sequences``'.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> encoder = TensorDictModule(lambda x: x.float().flatten(1)[:, :4], ["image"], ["z"])
        >>> demos = [TensorDict({"image": torch.full((20, 4, 1, 1), v, dtype=torch.uint8)}, [20]) for v in (1, 3)]
        >>> demo_mean_sequence(demos, encoder, "uniform", latent_keys=("z",))["z"][0].tolist()
        [2.0, 2.0, 2.0, 2.0]
    """
    _, sequences = _per_key(demos, encoder, targets, config, latent_keys, keyframe_keys)
    return {key: sequence.mean(0) for key, sequence in sequences.items()}
