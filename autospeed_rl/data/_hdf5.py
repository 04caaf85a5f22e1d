"""Reading HDF5 files with h5py, for the importers: every error names the file and dataset."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def open_hdf5(path: Path):
    """``h5py.File(path, "r")``, or a ValueError naming a file h5py cannot read."""
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as error:
        raise ValueError(f"{path}: not a readable HDF5 file ({error}).") from None


def read_array(file, name: str, path: Path) -> np.ndarray:
    """The numeric ``[steps, dim...]`` dataset ``name`` of ``file``, in float64."""
    if name not in file:
        raise ValueError(f"{path}: no /{name} dataset (it has {sorted(datasets(file))}).")
    values = np.asarray(file[name][()])
    if not np.issubdtype(values.dtype, np.number) or values.ndim < 2:
        raise ValueError(
            f"{path}: /{name} must be a numeric [steps, dim] array, got {values.dtype} "
            f"{values.shape}."
        )
    return values.astype(np.float64)


def read_steps(
    file, action_name: str, observation_names: Sequence[str], path: Path
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The action ``[T, action_dim]`` and the named observation datasets, each flattened
    per step and concatenated in order, ``[T, obs_dim]``, with each one's width: every
    dataset checked to have the action's ``T`` steps."""
    action = read_array(file, action_name, path)
    observations = [read_array(file, name, path) for name in observation_names]
    for name, values in zip(observation_names, observations, strict=True):
        if values.shape[0] != action.shape[0]:
            raise ValueError(
                f"{path}: /{action_name} has {action.shape[0]} steps but /{name} has "
                f"{values.shape[0]}."
            )
    flat = [values.reshape(len(values), -1) for values in observations]
    widths = [values.shape[1] for values in flat]
    return action.reshape(len(action), -1), np.concatenate(flat, axis=1), widths


def datasets(file) -> list[str]:
    """The path of every dataset in ``file`` (or in a group of it)."""
    names = []
    file.visit(lambda name: names.append(name) if hasattr(file[name], "shape") else None)
    return names
