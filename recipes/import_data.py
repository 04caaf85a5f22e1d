"""Import your own demonstrations (a LeRobot v3.0/v2.1 folder, ACT or robomimic HDF5).

    python recipes/import_data.py --format lerobot --src DIR out_dir=DIR2 [key=value ...]
    python recipes/import_data.py --format act_hdf5 --src DIR out_dir=DIR2 fps=50 task=NAME
    python recipes/import_data.py --format robomimic_hdf5 --src FILE_OR_DIR out_dir=DIR2 \
        'observation_keys=[joint_states,gripper_states]'   # LIBERO's files: a task each

Writes ``out_dir``: the replay buffer of steps and its meta.json, which the other recipes
train on with ``data.source=imported data.dir=DIR2``. The keys below (dotted overrides)
declare what the data cannot say itself; the printed summary says what was assumed.
"""

import argparse
import warnings

from omegaconf import OmegaConf

from autospeed_rl.data.act_hdf5 import import_act_hdf5
from autospeed_rl.data.importing import ImportSettings
from autospeed_rl.data.lerobot import import_lerobot
from autospeed_rl.data.robomimic_hdf5 import import_robomimic_hdf5
from autospeed_rl.retiming import window_length
from autospeed_rl.spec import DEFAULT_HORIZON, DEFAULT_RATIOS

# ---- config ----------------------------------------------------------------------------
DEFAULTS = {
    "out_dir": None,  # required
    "action_kinds": None,  # absolute | delta, or one per dim; null: the format's default
    "action_low": None,  # one per dim; null: from the dataset's stats (or its min/max)
    "action_high": None,
    "oversample": 1,  # the paper oversamples its real demonstrations 2x
    # episodes must cover the training window of this horizon and these ratios
    "horizon": DEFAULT_HORIZON,
    "ratios": list(DEFAULT_RATIOS),
    "min_length": None,  # null: that window's length
    "observation_columns": ["observation.state"],  # lerobot
    # lerobot: video features decoded into frames, e.g. [observation.images.top];
    # robomimic_hdf5: obs/ image datasets, e.g. [agentview_rgb, eye_in_hand_rgb]
    "cameras": [],
    "image_size": None,  # lerobot, robomimic_hdf5: [height, width] of the frames (null: as is)
    "video_tolerance_s": 1e-4,  # lerobot: the largest timestamp-to-frame distance
    # the datasets concatenated into the observation: under /observations (act_hdf5, null:
    # its default, qpos and qvel) or each demonstration's obs/ (robomimic_hdf5, required)
    "observation_keys": None,
    "fps": None,  # the HDF5 formats (null: the importer's default); LeRobot records its own
    "task": None,  # act_hdf5: the task's name (null: the folder's)
}
# the keys only some formats read (the others are every format's)
FORMAT_KEYS = {
    "lerobot": {"observation_columns", "cameras", "image_size", "video_tolerance_s"},
    "act_hdf5": {"observation_keys", "fps", "task"},
    "robomimic_hdf5": {"observation_keys", "cameras", "image_size", "fps"},
}
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--format", required=True, choices=sorted(FORMAT_KEYS))
parser.add_argument("--src", required=True, help="the dataset's folder (or robomimic file)")
parser.add_argument("overrides", nargs="*", help=f"key=value among {sorted(DEFAULTS)}")
args = parser.parse_args()
given = OmegaConf.from_dotlist(args.overrides)
cfg = OmegaConf.merge(DEFAULTS, given)
unknown = sorted(set(cfg) - set(DEFAULTS))
if unknown or cfg.out_dir is None:
    parser.error(f"out_dir=DIR is required; unknown keys: {unknown}")
unread = sorted((set().union(*FORMAT_KEYS.values()) - FORMAT_KEYS[args.format]) & set(given))
if unread:
    parser.error(f"--format {args.format} does not read {unread}")
if args.format == "robomimic_hdf5" and not cfg.observation_keys:
    parser.error("--format robomimic_hdf5 needs observation_keys=[...] (obs/ datasets)")


def as_tuple(value):
    return tuple(value) if OmegaConf.is_list(value) else value


def names(value):
    """A list of names from a list, or from one name given bare (``cameras=top``)."""
    return [value] if isinstance(value, str) else list(value)


min_length = cfg.min_length
if min_length is None:  # delta dims need the longer window of the two kinds
    kinds = names(cfg.action_kinds or [])
    min_length = window_length(cfg.horizon, list(cfg.ratios), delta="delta" in kinds)
settings = ImportSettings(
    action_kinds=as_tuple(cfg.action_kinds),
    action_low=as_tuple(cfg.action_low),
    action_high=as_tuple(cfg.action_high),
    oversample=cfg.oversample,
    min_length=min_length,
)

# ---- import ------------------------------------------------------------------------------
frames = {"cameras": names(cfg.cameras), "image_size": as_tuple(cfg.image_size)}
with warnings.catch_warnings(record=True) as assumed:
    warnings.simplefilter("always")
    if args.format == "lerobot":
        out = import_lerobot(
            args.src,
            cfg.out_dir,
            settings,
            observation_columns=names(cfg.observation_columns),
            tolerance_s=cfg.video_tolerance_s,
            **frames,
        )
    else:  # the HDF5 formats: what is left unset takes the importer's default
        chosen = {} if cfg.fps is None else {"fps": cfg.fps}
        if cfg.observation_keys is not None:
            chosen["observation_keys"] = names(cfg.observation_keys)
        if args.format == "act_hdf5":
            out = import_act_hdf5(args.src, cfg.out_dir, settings, task=cfg.task, **chosen)
        else:
            out = import_robomimic_hdf5(args.src, cfg.out_dir, settings, **frames, **chosen)
for warning in assumed:
    print(f"assumed: {warning.message}")

# ---- summary -----------------------------------------------------------------------------
meta = OmegaConf.create((out / "meta.json").read_text())
print(
    f"{out}: {meta.episodes} episodes, {meta.steps} steps at {meta.fps} Hz "
    f"(oversample {meta.oversample}), observation {meta.obs_dim} dims, "
    f"action {meta.action_dim} dims {list(meta.action_kinds)}, "
    f"bounds from {meta.action_bounds_from}, tasks {list(meta.tasks)}, cameras "
    f"{dict(meta.cameras) or 'none'}"
)
