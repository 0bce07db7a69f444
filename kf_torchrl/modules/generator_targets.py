"""``GeneratorTargets``: the keyframe generator as a TensorDict module writing one target sequence per reset."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .._validation import positive_int
from .keyframe_generator import KeyframeGenerator


class GeneratorTargets(TensorDictModuleBase):
    """The generator as a TensorDict module, the default target source of ``KeyframeProgressReward``.

    Reads the initial latents of each view, samples one target sequence per batch element and writes one
    ``[*batch, H, D_v]`` entry per latent key under ``targets_key``.

    Args:
        generator: a trained ``KeyframeGenerator``.
        instruction: the instruction used when the tensordict carries none.
        latent_keys: per-view latent keys, in the generator's ``latent_dims`` order.
        instruction_key: optional non-tensor entry with one instruction per batch element.
        targets_key: where ``forward`` writes the targets.
        samples: sequences sampled per batch element and averaged. One sample is one plausible sequence; their
            mean is closer to the conditional mean, which is what a reward target should be (on petri dish
            de-lidding, 20 demos: fused centred cosine to held-out keyframes 0.46 for one sample, 0.58 for 4,
            0.64 for 16).
        seed: seeds the sampler's noise, so a run is reproducible.

    Examples:
        >>> from kf_torchrl.modules import GeneratorConfig, TaskEmbedding
        >>> config = GeneratorConfig(horizon=3, latent_dims=(4, 2), width=8, layers=1, heads=2, sampling_steps=2)
        >>> generator = KeyframeGenerator(config, TaskEmbedding(["go"], dim=2))
        >>> td = TensorDict({"front": torch.randn(5, 4), "wrist": torch.randn(5, 2)}, batch_size=[5])
        >>> source = GeneratorTargets(generator, "go", latent_keys=("front", "wrist"), samples=2, seed=0)
        >>> out = source(td.clone())
        >>> out["keyframe_targets", "front"].shape, out["keyframe_targets", "wrist"].shape
        (torch.Size([5, 3, 4]), torch.Size([5, 3, 2]))
        >>> again = GeneratorTargets(generator, "go", latent_keys=("front", "wrist"), samples=2, seed=0)(td.clone())
        >>> bool((again["keyframe_targets"] == out["keyframe_targets"]).all())  # same seed, same targets
        True
    """

    def __init__(
        self,
        generator: KeyframeGenerator,
        instruction: str,
        latent_keys: Sequence = ("image_latent", "wrist_image_latent"),
        instruction_key: str = "instruction",
        targets_key: str = "keyframe_targets",
        samples: int = 16,
        seed: int | None = None,
    ):
        super().__init__()
        self.samples = positive_int("samples", samples)
        if len(latent_keys) != len(generator.config.latent_dims):
            raise ValueError(
                f"{len(latent_keys)} latent keys for a generator of {len(generator.config.latent_dims)} views"
            )
        self.generator, self.instruction = generator.eval(), instruction
        self.latent_keys, self.instruction_key, self.targets_key = list(latent_keys), instruction_key, targets_key
        self.in_keys, self.out_keys = list(latent_keys), [(targets_key, key) for key in latent_keys]
        self._noise = torch.Generator().manual_seed(seed) if seed is not None else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        initial = torch.cat(
            [tensordict.get(key).reshape(-1, tensordict.get(key).shape[-1]).float() for key in self.latent_keys], dim=-1
        )
        instructions = self._instructions(tensordict, initial.shape[0])
        repeated = initial.repeat_interleave(self.samples, dim=0)
        sequences = self.generator.sample(
            repeated, [text for text in instructions for _ in range(self.samples)], generator=self._noise
        )
        sequences = sequences.view(initial.shape[0], self.samples, *sequences.shape[1:]).mean(1)
        views = sequences.split(list(self.generator.config.latent_dims), dim=-1)
        tensordict.set(
            self.targets_key,
            TensorDict(
                {key: view.reshape(*batch, *view.shape[1:]) for key, view in zip(self.latent_keys, views)}, batch
            ),
        )
        return tensordict

    def _instructions(self, tensordict: TensorDictBase, count: int) -> list[str]:
        """One instruction per flattened batch element: the tensordict's own (one shared string or one per
        element) or the default."""
        value = tensordict.get(self.instruction_key, None)
        if value is None:
            return [self.instruction] * count
        # TensorDict stores a string as NonTensorData (one value for the whole batch) and per-element strings as a
        # (possibly nested) NonTensorStack.
        value = value.data if isinstance(value, NonTensorData) else value
        value = value.tolist() if isinstance(value, NonTensorStack) else value
        if isinstance(value, str):
            return [value] * count
        flat = list(_flatten(value))
        if len(flat) != count or not all(isinstance(text, str) for text in flat):
            raise ValueError(
                f"{self.instruction_key!r} must hold one string or one string per batch element "
                f"({count}), got {value!r}"
            )
        return flat


def _flatten(value):
    for item in value:
        if isinstance(item, (list, tuple)):
            yield from _flatten(item)
        else:
            yield item
