"""Reading HDF5 files with h5py, for the importers: every error names the file and dataset."""

from __future__ import annotations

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


def datasets(file) -> list[str]:
    """The path of every dataset in ``file`` (or in a group of it)."""
    names = []
    file.visit(lambda name: names.append(name) if hasattr(file[name], "shape") else None)
    return names
