"""The frozen encoder's convolutions and quantiser exported to ONNX and run by ONNX Runtime on the CPU
(``LatentEncoder(..., runtime="onnxruntime")``; needs the ``onnx`` extra)."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings

import torch
from torch import nn

from .autoencoder import VQAutoencoder


class EncodeAndQuantize(nn.Module):
    """What ONNX Runtime runs: the convolutions and the quantiser, eval mode (in one call: at batch 1 the
    quantiser's dozen small torch ops cost a good part of what the convolutions do)."""

    def __init__(self, autoencoder: VQAutoencoder):
        super().__init__()
        self.autoencoder = autoencoder

    @staticmethod
    def grid(autoencoder: VQAutoencoder, x: torch.Tensor) -> torch.Tensor:
        """The quantised grid, as both runtimes compute it."""
        return autoencoder.quantize_features(autoencoder.encoder(x))[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.grid(self.autoencoder, x)


def export_onnx(autoencoder: VQAutoencoder) -> bytes:
    """The encoder's convolutions and quantiser as an ONNX model with a dynamic batch dimension (input ``x``,
    output the quantised grid)."""
    try:
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
    except ImportError as error:
        raise ImportError(
            "runtime='onnxruntime' needs onnxruntime and onnxscript: pip install 'kf_torchrl[onnx]'"
        ) from error
    if any(p.device.type != "cpu" for p in autoencoder.parameters()):
        raise ValueError("runtime='onnxruntime' runs on the CPU: give it an auto-encoder on the CPU")
    size = autoencoder.config.image_size
    example = torch.zeros(2, 3, size, size)
    # The exporter prints its steps and logs ops it skips (torchvision's, not used here): keep the caller's
    # output clean.
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                EncodeAndQuantize(autoencoder).eval(),
                (example,),
                input_names=["x"],
                dynamo=True,
                dynamic_shapes=({0: torch.export.Dim.DYNAMIC},),
            )
    finally:
        exporter_log.setLevel(level)
    return program.model_proto.SerializeToString()


def onnx_session(model: bytes):
    """An ONNX Runtime CPU session of ``export_onnx``'s model."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    # As many threads as torch has, and none left spinning between calls: rendering shares these cores.
    options.intra_op_num_threads, options.inter_op_num_threads = torch.get_num_threads(), 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return onnxruntime.InferenceSession(model, options, providers=["CPUExecutionProvider"])
