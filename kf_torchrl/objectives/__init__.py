"""Loss modules: the HIL-ConRFT objective."""

from .conrft import BC_LOSSES, ConRFTLoss

__all__ = ["BC_LOSSES", "ConRFTLoss"]
