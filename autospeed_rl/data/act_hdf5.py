"""ACT-style HDF5 episodes from a local folder, read with h5py.

ACT (Zhao et al., 2023) records one file per episode, ``episode_<i>.hdf5``::

    /action                        [T, action_dim]  commanded joint positions
    /observations/qpos             [T, nq]          measured joint positions
    /observations/qvel             [T, nq]          (optional) joint velocities
    /observations/images/<camera>  [T, H, W, 3]     (optional, skipped here)

A whole folder is one task (ACT keeps one folder per task).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from autospeed_rl.data._hdf5 import open_hdf5, read_steps
from autospeed_rl.data.importing import ImportSettings, RecordedEpisode, write_imported

__all__ = ["import_act_hdf5"]

_EPISODE = re.compile(r"episode_(\d+)\.hdf5")


def import_act_hdf5(
    src: str | Path,
    out_dir: str | Path,
    settings: ImportSettings | None = None,
    *,
    observation_keys: Sequence[str] = ("qpos", "qvel"),
    fps: float = 50.0,
    task: str | None = None,
) -> Path:
    """Imports every ``episode_<i>.hdf5`` of ``src`` (in the order of ``i``) into ``out_dir``.

    ``observation_keys`` name datasets under ``/observations`` concatenated, in order, into
    ``"observation"``; ``fps`` is the recording rate (ACT's is 50 Hz); ``task`` the task's
    name (defaults to the folder's). Actions default to absolute (ACT commands joint
    positions). Camera images are not read. Returns ``out_dir``.

    Raises:
        FileNotFoundError, ValueError: no episode file, a missing dataset, mismatched
            lengths between the action and an observation, non-finite values, ...: the
            message names the file and the dataset.
    """
    settings = settings or ImportSettings()
    src = Path(src)
    files = sorted(
        (path for path in src.glob("episode_*.hdf5") if _EPISODE.fullmatch(path.name)),
        key=lambda path: int(_EPISODE.fullmatch(path.name).group(1)),
    )
    if not files:
        raise FileNotFoundError(f"{src}: no episode_<i>.hdf5 file.")
    names = [f"observations/{key}" for key in observation_keys]
    episodes = []
    for path in files:
        with open_hdf5(path) as file:
            action, observation, widths = read_steps(file, "action", names, path)
        episodes.append(RecordedEpisode(str(path), observation, action))
    meta = {
        "source": "act_hdf5",
        "src": str(src),
        "fps": float(fps),
        "tasks": [task or src.resolve().name],
        "observation_columns": [
            {"name": name, "dim": width} for name, width in zip(names, widths, strict=True)
        ],
    }
    return write_imported(episodes, meta, out_dir, settings, default_kind="absolute")
