"""TorchRL transforms: SpeedCandidates (replay buffers)."""

from autospeed_rl.transforms.speed_candidates import SpeedCandidates

__all__ = ["SpeedCandidates"]
