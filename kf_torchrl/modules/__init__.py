"""TensorDict modules: the diffusion keyframe generator, the observation backbone, the consistency actor, the critic,
the success classifier, a trainable pixel encoder."""

from .backbone import GridPooling, LatentBackbone, backbone_features
from .consistency_actor import ConsistencyActor, EDMConfig
from .critic import EnsembleCritic, EnsembleLinear
from .gaussian_actor import make_gaussian_actor
from .generator_checkpoints import load_generator, save_generator
from .generator_targets import GeneratorTargets
from .generator_training import GeneratorHistory, train_generator
from .instruction_embedding import SentenceEmbedding, TaskEmbedding
from .keyframe_generator import GeneratorConfig, KeyframeGenerator
from .pixel_backbone import ImageBackbone, PixelEncoder, load_pixel_encoder, save_pixel_encoder
from .success_classifier import SuccessClassifier, demo_end_labels, train_success_classifier

__all__ = [
    "ConsistencyActor",
    "EDMConfig",
    "EnsembleCritic",
    "EnsembleLinear",
    "GeneratorConfig",
    "GeneratorHistory",
    "GeneratorTargets",
    "GridPooling",
    "ImageBackbone",
    "KeyframeGenerator",
    "LatentBackbone",
    "PixelEncoder",
    "SentenceEmbedding",
    "SuccessClassifier",
    "TaskEmbedding",
    "backbone_features",
    "demo_end_labels",
    "load_generator",
    "load_pixel_encoder",
    "make_gaussian_actor",
    "save_generator",
    "save_pixel_encoder",
    "train_generator",
    "train_success_classifier",
]
