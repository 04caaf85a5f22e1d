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

import numpy as np

from autospeed_rl.data._hdf5 import open_hdf5, read_array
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
    episodes = []
    for path in files:
        with open_hdf5(path) as file:
            action = read_array(file, "action", path)
            observations = [
                read_array(file, f"observations/{key}", path) for key in observation_keys
            ]
        for key, values in zip(observation_keys, observations, strict=True):
            if values.shape[0] != action.shape[0]:
                raise ValueError(
                    f"{path}: /action has {action.shape[0]} steps but /observations/{key} "
                    f"has {values.shape[0]}."
                )
        episodes.append(
            RecordedEpisode(
                source=str(path),
                observation=np.concatenate(
                    [values.reshape(len(values), -1) for values in observations], axis=1
                ),
                action=action.reshape(len(action), -1),
            )
        )
    meta = {
        "source": "act_hdf5",
        "src": str(src),
        "fps": float(fps),
        "tasks": [task or src.resolve().name],
        "observation_columns": [
            {"name": f"observations/{key}", "dim": int(np.prod(values.shape[1:]))}
            for key, values in zip(observation_keys, observations, strict=True)
        ],
    }
    return write_imported(episodes, meta, out_dir, settings, default_kind="absolute")
