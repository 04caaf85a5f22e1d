"""Demonstrations: scripted Meta-World experts (full speed or human-paced) on disk."""

from autospeed_rl.data.metaworld_demos import (
    METAWORLD_DELTA_DIMS,
    DemoSettings,
    HumanPace,
    collect_metaworld,
    load_demonstrations,
)

__all__ = [
    "METAWORLD_DELTA_DIMS",
    "DemoSettings",
    "HumanPace",
    "collect_metaworld",
    "load_demonstrations",
]
