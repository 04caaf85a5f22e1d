"""TorchRL environments."""

from autospeed_rl.envs.point_mass import PointMassEnv

__all__ = ["PointMassEnv"]
