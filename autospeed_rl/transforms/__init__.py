"""TorchRL transforms: SpeedCandidates (replay buffers); NTA and ACT's ensembling (envs)."""

from autospeed_rl.aggregation import aggregate_step
from autospeed_rl.transforms.nonlinear_temporal_aggregation import NonlinearTemporalAggregation
from autospeed_rl.transforms.speed_candidates import SpeedCandidates
from autospeed_rl.transforms.temporal_ensemble import TemporalEnsemble

__all__ = ["NonlinearTemporalAggregation", "SpeedCandidates", "TemporalEnsemble", "aggregate_step"]
