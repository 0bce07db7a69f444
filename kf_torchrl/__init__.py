"""kf_torchrl: keyframe-guided stage-wise rewards and human-in-the-loop consistency-policy RL for TorchRL."""

__version__ = "0.1.0"
