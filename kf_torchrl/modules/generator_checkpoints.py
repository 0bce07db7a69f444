"""Generator checkpoints: ``save_generator`` / ``load_generator`` store and restore a ``KeyframeGenerator``'s config,
instruction embedding and weights in the ``kf_torchrl.checkpoints`` convention."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from ..checkpoints import GENERATOR_FORMAT, load_checkpoint_file, save_checkpoint_file
from .instruction_embedding import SentenceEmbedding, TaskEmbedding
from .keyframe_generator import GeneratorConfig, KeyframeGenerator

#: The keys of a generator checkpoint besides its ``"format"`` marker (files without the marker have only these).
CHECKPOINT_KEYS = frozenset({"config", "instruction_encoder", "state_dict", "extra"})


def save_generator(generator: KeyframeGenerator, path: str | Path, extra: dict | None = None) -> Path:
    """Saves config, instruction encoder description and weights (a sentence encoder's own weights are not copied).

    Examples:
        >>> import tempfile, os
        >>> config = GeneratorConfig(horizon=2, latent_dims=(3,), width=8, layers=1, heads=2)
        >>> generator = KeyframeGenerator(config, TaskEmbedding(["go"], dim=2))
        >>> path = save_generator(generator, os.path.join(tempfile.mkdtemp(), "generator.pt"), extra={"task": "t"})
        >>> loaded, extra = load_generator(path, return_extra=True)
        >>> loaded.config == config, loaded.instruction_encoder.instructions, extra
        (True, ['go'], {'task': 't'})
    """
    state = {
        name: value
        for name, value in generator.state_dict().items()
        if not name.startswith("instruction_encoder._model")
    }
    return save_checkpoint_file(
        path,
        GENERATOR_FORMAT,
        {
            "config": asdict(generator.config),
            "instruction_encoder": generator.instruction_encoder.spec(),
            "state_dict": state,
        },
        extra,
    )


def load_generator(path: str | Path, return_extra: bool = False):
    """Rebuilds a generator saved by ``save_generator`` (in eval mode); with ``return_extra``, also its metadata.

    Files without the ``"format"`` marker (``CHECKPOINT_KEYS`` alone) load too."""
    checkpoint = load_checkpoint_file(path, GENERATOR_FORMAT, "generator", unmarked_keys=CHECKPOINT_KEYS)
    config = checkpoint["config"]
    config = GeneratorConfig(**{**config, "latent_dims": tuple(config["latent_dims"])})
    spec = checkpoint["instruction_encoder"]
    encoder = TaskEmbedding(spec["instructions"], spec["dim"]) if spec["kind"] == "task" else SentenceEmbedding()
    generator = KeyframeGenerator(config, encoder)
    # A sentence encoder's own weights come from its package, not the checkpoint; everything else must match.
    missing, unexpected = generator.load_state_dict(checkpoint["state_dict"], strict=False)
    missing = [key for key in missing if not key.startswith("instruction_encoder._model.")]
    if missing or unexpected:
        raise ValueError(f"{path}: checkpoint does not fit the generator (missing {missing}, unexpected {unexpected})")
    generator.eval()
    return (generator, checkpoint["extra"]) if return_extra else generator
