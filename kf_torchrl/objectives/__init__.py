"""Loss modules: the HIL-ConRFT objective (BC only without a critic: HG-DAgger) and HIL-SERL's SAC."""

from .conrft import BC_LOSSES, ConRFTLoss
from .hil_serl import HILSERLLoss

__all__ = ["BC_LOSSES", "ConRFTLoss", "HILSERLLoss"]
