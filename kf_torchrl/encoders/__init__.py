"""The visual encoder E: a VQ (or FSQ) auto-encoder over both camera views and its frozen TensorDictModule.

One module per job: ``quantizers`` (``EMAVectorQuantizer``, ``FiniteScalarQuantizer``), ``autoencoder``
(``VQConfig``, ``VQAutoencoder``), ``latent_encoder`` (``LatentEncoder``, run by torch or, through
``onnx_runtime``, by ONNX Runtime), ``training`` (``train_vq``, ``DemoTimes``) and ``checkpoints`` (``save_checkpoint``,
``load_checkpoint``). Import them from here.
"""

from .autoencoder import VQAutoencoder, VQConfig
from .checkpoints import load_checkpoint, save_checkpoint
from .latent_encoder import RUNTIMES, LatentEncoder, make_latent_encoder
from .quantizers import EMAVectorQuantizer, FiniteScalarQuantizer, usage_from_indices
from .training import DemoTimes, TrainHistory, prepare_frames, train_vq

__all__ = [
    "RUNTIMES",
    "DemoTimes",
    "EMAVectorQuantizer",
    "FiniteScalarQuantizer",
    "LatentEncoder",
    "TrainHistory",
    "VQAutoencoder",
    "VQConfig",
    "load_checkpoint",
    "make_latent_encoder",
    "prepare_frames",
    "save_checkpoint",
    "train_vq",
    "usage_from_indices",
]
