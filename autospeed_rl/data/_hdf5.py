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


def dataset(file, name: str, path: Path):
    """The dataset ``name`` of ``file`` (not read), or a ValueError listing the datasets of
    the group it was looked for in."""
    if name not in file or not hasattr(file[name], "shape"):
        parent = name.rsplit("/", 1)[0] if "/" in name else ""
        group = file[parent] if parent and parent in file else file
        raise ValueError(f"{path}: no /{name} dataset (/{parent} has {sorted(datasets(group))}).")
    return file[name]


def read_array(file, name: str, path: Path) -> np.ndarray:
    """The numeric ``[steps, dim...]`` dataset ``name`` of ``file``, in float64, finite."""
    data = dataset(file, name, path)
    if not np.issubdtype(data.dtype, np.number) or data.ndim < 2:
        raise ValueError(
            f"{path}: /{name} must be a numeric [steps, dim] array, got {data.dtype} {data.shape}."
        )
    values = np.asarray(data[()], dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        step = int(np.argwhere(bad)[0][0])
        raise ValueError(
            f"{path}: /{name} holds {int(bad.sum())} non-finite value(s), the first at step {step}."
        )
    return values


def read_steps(
    file, action_name: str, observation_names: Sequence[str], path: Path
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The action ``[T, action_dim]`` and the named observation datasets, each flattened
    per step and concatenated in order, ``[T, obs_dim]``, with each one's width: every
    dataset checked to have the action's ``T`` steps."""
    if not observation_names:
        raise ValueError(f"{path}: no observation dataset named (observation_keys is empty).")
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


def datasets(group) -> list[str]:
    """The path of every dataset in ``group`` (a file, or a group of it), from it."""
    names = []
    group.visit(lambda name: names.append(name) if hasattr(group[name], "shape") else None)
    return names
