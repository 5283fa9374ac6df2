"""qmax: offline Q-learning with model-based rollout targets and their point-wise maximum."""

__version__ = "0.1.0"
