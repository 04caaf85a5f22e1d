"""TorchRL modules: the ratio head and chunk policies."""

from autospeed_rl.modules.chunk_policy import (
    ChunkPolicy,
    RegressionHead,
    StateEncoder,
    observation_stats,
)
from autospeed_rl.modules.ratio_head import RatioClassifier, RatioHead

__all__ = [
    "ChunkPolicy",
    "RatioClassifier",
    "RatioHead",
    "RegressionHead",
    "StateEncoder",
    "observation_stats",
]
