"""TensorDict modules: the diffusion keyframe generator."""

from .keyframe_generator import (
    GeneratorConfig, GeneratorHistory, GeneratorTargets, KeyframeGenerator, SentenceEmbedding, TaskEmbedding,
    load_generator, save_generator, train_generator,
)

__all__ = ["GeneratorConfig", "GeneratorHistory", "GeneratorTargets", "KeyframeGenerator", "SentenceEmbedding",
           "TaskEmbedding", "load_generator", "save_generator", "train_generator"]
