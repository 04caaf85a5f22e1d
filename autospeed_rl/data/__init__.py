"""Demonstrations on disk: scripted-expert collectors and their shared storage layout."""

from autospeed_rl.data.metaworld_demos import (
    DemoSettings,
    HumanPace,
    collect_metaworld,
)
from autospeed_rl.data.storage import (
    ACTION_KINDS,
    delta_dims_of,
    episode_ends,
    load_demonstrations,
    write_demonstrations,
)

__all__ = [
    "ACTION_KINDS",
    "DemoSettings",
    "HumanPace",
    "collect_metaworld",
    "delta_dims_of",
    "episode_ends",
    "load_demonstrations",
    "write_demonstrations",
]
