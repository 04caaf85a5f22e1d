"""Demonstrations on disk: scripted-expert collectors, importers, and their shared layout."""

from autospeed_rl.data.act_hdf5 import import_act_hdf5
from autospeed_rl.data.aloha_demos import AlohaDemoSettings, collect_aloha
from autospeed_rl.data.importing import ImportSettings
from autospeed_rl.data.lerobot import export_lerobot, import_lerobot
from autospeed_rl.data.metaworld_demos import (
    DemoSettings,
    HumanPace,
    collect_metaworld,
)
from autospeed_rl.data.oversample import oversample
from autospeed_rl.data.robomimic_hdf5 import import_robomimic_hdf5
from autospeed_rl.data.storage import (
    ACTION_KINDS,
    delta_dims_of,
    episode_ends,
    load_demonstrations,
    reuse_collection,
    write_demonstrations,
)

__all__ = [
    "ACTION_KINDS",
    "AlohaDemoSettings",
    "DemoSettings",
    "HumanPace",
    "ImportSettings",
    "collect_aloha",
    "collect_metaworld",
    "delta_dims_of",
    "episode_ends",
    "export_lerobot",
    "import_act_hdf5",
    "import_lerobot",
    "import_robomimic_hdf5",
    "load_demonstrations",
    "oversample",
    "reuse_collection",
    "write_demonstrations",
]
