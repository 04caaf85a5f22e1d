"""TorchRL modules: chunk policies and their heads, and the ratio head."""

from autospeed_rl.modules.act_policy import ACTChunkPolicy
from autospeed_rl.modules.chunk_policy import (
    ChunkPolicy,
    RegressionHead,
    StateEncoder,
    StateNormalizer,
    observation_stats,
)
from autospeed_rl.modules.denoisers import DiTDenoiser, MLPDenoiser, TimeEmbedding
from autospeed_rl.modules.factory import make_chunk_policy
from autospeed_rl.modules.generative_heads import DiffusionHead, FlowMatchingHead, beta_schedule
from autospeed_rl.modules.ratio_head import (
    RATIO_RULES,
    RatioClassifier,
    RatioHead,
    ratio_from_logits,
)

__all__ = [
    "RATIO_RULES",
    "ACTChunkPolicy",
    "ChunkPolicy",
    "DiTDenoiser",
    "DiffusionHead",
    "FlowMatchingHead",
    "MLPDenoiser",
    "RatioClassifier",
    "RatioHead",
    "RegressionHead",
    "StateEncoder",
    "StateNormalizer",
    "TimeEmbedding",
    "beta_schedule",
    "make_chunk_policy",
    "observation_stats",
    "ratio_from_logits",
]
