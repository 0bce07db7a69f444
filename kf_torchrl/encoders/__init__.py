"""The visual encoder E: a VQ (or FSQ) auto-encoder over both camera views and its frozen TensorDictModule."""

from .vq import (
    RUNTIMES, EMAVectorQuantizer, FiniteScalarQuantizer, LatentEncoder, TrainHistory, VQAutoencoder, VQConfig,
    load_checkpoint, make_latent_encoder, prepare_frames, save_checkpoint, train_vq, usage_from_indices,
)

__all__ = [
    "RUNTIMES", "EMAVectorQuantizer", "FiniteScalarQuantizer", "LatentEncoder", "TrainHistory", "VQAutoencoder",
    "VQConfig", "load_checkpoint", "make_latent_encoder", "prepare_frames", "save_checkpoint", "train_vq",
    "usage_from_indices",
]
