"""robomimic-style HDF5 datasets, as LIBERO and robomimic ship them, read with h5py.

One file holds the demonstrations of one task (LIBERO ships a file per task,
``<SCENE>_<instruction>_demo.hdf5``)::

    /data                       attrs: problem_info (LIBERO: JSON with the task's
                                language_instruction), env_args, ...
    /data/demo_<i>/actions      [T, action_dim]
    /data/demo_<i>/obs/<key>    [T, dim...] low-dim observations, or [T, H, W, 3] uint8 images
    /data/demo_<i>/states       [T, S] simulator states (not read)

A folder of such files is one multi-task dataset, a task per file in file-name order (each
file its own task: robomimic's folders, which hold the same demonstrations at other
observation settings, ``low_dim_v141.hdf5`` beside ``image_v141.hdf5``, are refused as two
files of one task; pass the file). A file's demonstrations are read in the order of ``i``.
The ``/mask`` filter keys (robomimic's train / valid splits) are not read: every
demonstration is imported.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from autospeed_rl.data._hdf5 import dataset, open_hdf5, read_steps
from autospeed_rl.data.importing import ImportSettings, RecordedEpisode, write_imported
from autospeed_rl.data.video import resize_frames

__all__ = ["import_robomimic_hdf5"]

_DEMO = re.compile(r"demo_(\d+)")


def import_robomimic_hdf5(
    src: str | Path,
    out_dir: str | Path,
    settings: ImportSettings | None = None,
    *,
    observation_keys: Sequence[str],
    cameras: Sequence[str] = (),
    image_size: Sequence[int] | None = None,
    fps: float = 20.0,
) -> Path:
    """Imports every ``/data/demo_<i>`` of ``src`` (one ``.hdf5`` file, or a folder of them).

    ``observation_keys`` name datasets under each demonstration's ``obs/``, flattened and
    concatenated in order into ``"observation"`` (LIBERO's proprioception:
    ``joint_states``, ``gripper_states``; robomimic's: ``robot0_eef_pos``,
    ``robot0_eef_quat``, ``robot0_gripper_qpos``, ``object``). ``cameras`` name ``obs/``
    image datasets (``[T, H, W, 3]`` uint8: LIBERO's ``agentview_rgb`` and
    ``eye_in_hand_rgb``) read into ``("pixels", <name>)`` frames as recorded (LIBERO's
    renderer stores them upside down, and they are not turned here), resized to
    ``image_size`` ``(h, w)`` (None: as recorded; every camera must then have one size in
    every file). ``fps`` is the recording rate (robosuite's control rate, at which LIBERO and
    robomimic record, is 20 Hz). A file's task is its ``problem_info``'s
    ``language_instruction`` (LIBERO's), else its ``env_args``' ``env_name`` (robomimic's),
    else its file name less ``_demo``. Actions default to absolute, with a warning: LIBERO's
    and robomimic's are end-effector pose deltas and a gripper target, declared as
    ``ImportSettings(action_kinds=("delta",) * 6 + ("absolute",))``. Returns ``out_dir``.

    The frames are held in memory, and copied once more when the buffer is written: resize
    them where a dataset's would not fit twice.

    Raises:
        FileNotFoundError, ValueError: no ``.hdf5`` file, a file without demonstrations, two
            files of one task, a missing dataset, mismatched lengths, an image dataset that
            is not uint8 ``[T, H, W, 3]``, non-finite values, ...: the message names the
            file, the demonstration and the dataset.
    """
    settings = settings or ImportSettings()
    _check_names(observation_keys, cameras, image_size)
    src = Path(src)
    files = [src] if src.is_file() else sorted(src.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"{src}: no .hdf5 file.")
    episodes, tasks, first_widths = [], {}, None
    for task, path in enumerate(files):
        with open_hdf5(path) as file:
            name = _task_name(file, path)
            if name in tasks:
                raise ValueError(
                    f"{path}: its task {name!r} is {tasks[name]}'s too (two files of one task, "
                    "such as robomimic's low_dim and image files of the same demonstrations: "
                    "pass one file)."
                )
            tasks[name] = path.name
            for demo in _demos(file, path):
                group = f"data/{demo}"
                names = [f"{group}/obs/{key}" for key in observation_keys]
                action, observation, widths = read_steps(file, f"{group}/actions", names, path)
                if first_widths is None:
                    first_widths = widths
                elif widths != first_widths:
                    raise ValueError(
                        f"{path}: {demo}'s {list(observation_keys)} are {widths} wide, the "
                        f"first demonstration's {first_widths}."
                    )
                frames = {
                    camera: _frames(file, f"{group}/obs/{camera}", path, len(action), image_size)
                    for camera in cameras
                }
                episodes.append(
                    RecordedEpisode(f"{path}: {demo}", observation, action, task, frames)
                )
    meta = {
        "source": "robomimic_hdf5",
        "src": str(src),
        "fps": float(fps),
        "tasks": list(tasks),
        "task_files": list(tasks.values()),
        "observation_columns": [
            {"name": f"obs/{key}", "dim": width}
            for key, width in zip(observation_keys, first_widths, strict=True)
        ],
        "image_datasets": {camera: f"obs/{camera}" for camera in cameras},
    }
    return write_imported(episodes, meta, out_dir, settings, default_kind="absolute")


def _check_names(observation_keys, cameras, image_size) -> None:
    for name, keys in (("observation_keys", observation_keys), ("cameras", cameras)):
        if isinstance(keys, str):
            raise ValueError(f"{name} must be a sequence of obs/ dataset names, got {keys!r}.")
        if len(set(keys)) != len(keys):
            raise ValueError(f"{name} must name distinct datasets, got {list(keys)}.")
    if not observation_keys:
        raise ValueError(
            "observation_keys must name at least one obs/ dataset (LIBERO's proprioception: "
            "joint_states, gripper_states)."
        )
    both = sorted(set(observation_keys) & set(cameras))
    if both:
        raise ValueError(f"{both} named in both observation_keys and cameras.")
    if image_size is not None and not cameras:
        raise ValueError(f"image_size={list(image_size)} given, but no cameras to resize.")


def _task_name(file, path: Path) -> str:
    """The task of a file: ``problem_info``'s ``language_instruction``, else ``env_args``'
    ``env_name``, else the file's name less a trailing ``_demo``."""
    attrs = file["data"].attrs if "data" in file else {}
    for attr, field in (("problem_info", "language_instruction"), ("env_args", "env_name")):
        text = attrs.get(attr)
        if text is None:
            continue
        text = text.decode() if isinstance(text, bytes) else str(text)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise ValueError(f"{path}: /data's {attr} is not a JSON object: {text[:200]!r}.")
        if value.get(field):
            return str(value[field])
    return path.stem.removesuffix("_demo")


def _demos(file, path: Path) -> list[str]:
    """``/data``'s ``demo_<i>`` groups, in the order of ``i``."""
    if "data" not in file:
        raise ValueError(f"{path}: no /data group (it has {sorted(file)}).")
    demos = [name for name in file["data"] if _DEMO.fullmatch(name)]
    if not demos:
        raise ValueError(f"{path}: /data holds no demo_<i> group (it has {sorted(file['data'])}).")
    return sorted(demos, key=lambda name: int(_DEMO.fullmatch(name).group(1)))


def _frames(file, name: str, path: Path, steps: int, image_size) -> np.ndarray:
    """The image dataset ``name`` ``[T, H, W, 3]`` uint8 as frames ``[T, 3, h, w]``."""
    data = dataset(file, name, path)
    if data.dtype != np.uint8 or data.ndim != 4 or data.shape[-1] != 3:
        raise ValueError(
            f"{path}: /{name} must be uint8 images [steps, H, W, 3], got {data.dtype} {data.shape}."
        )
    if data.shape[0] != steps:
        raise ValueError(f"{path}: /{name} has {data.shape[0]} frames for {steps} steps.")
    frames = np.ascontiguousarray(np.asarray(data[()]).transpose(0, 3, 1, 2))
    return frames if image_size is None else resize_frames(frames, image_size)
