"""TorchRL modules: chunk policies and their heads, camera encoders, and the ratio head."""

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
from autospeed_rl.modules.image_encoders import (
    BATCH_NORMS,
    IMAGE_ENCODERS,
    IMAGENET_STATS,
    CameraEncoder,
    ConvNet,
    FrozenBatchNorm2d,
    ResNet18,
    image_stats,
    load_backbone_weights,
    random_shift,
)
from autospeed_rl.modules.ratio_head import (
    RATIO_RULES,
    RatioClassifier,
    RatioHead,
    ratio_from_logits,
)

__all__ = [
    "BATCH_NORMS",
    "IMAGE_ENCODERS",
    "IMAGENET_STATS",
    "RATIO_RULES",
    "ACTChunkPolicy",
    "CameraEncoder",
    "ChunkPolicy",
    "ConvNet",
    "DiTDenoiser",
    "DiffusionHead",
    "FlowMatchingHead",
    "FrozenBatchNorm2d",
    "MLPDenoiser",
    "RatioClassifier",
    "RatioHead",
    "RegressionHead",
    "ResNet18",
    "StateEncoder",
    "StateNormalizer",
    "TimeEmbedding",
    "beta_schedule",
    "image_stats",
    "load_backbone_weights",
    "make_chunk_policy",
    "observation_stats",
    "random_shift",
    "ratio_from_logits",
]
