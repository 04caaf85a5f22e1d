"""robomimic-style HDF5 datasets, as LIBERO and robomimic ship them, read with h5py.

One file holds the demonstrations of one task (LIBERO ships a file per task,
``<SCENE>_<instruction>_demo.hdf5``)::

    /data                       attrs: problem_info (LIBERO: JSON with the task's
                                language_instruction), env_args, ...
    /data/demo_<i>/actions      [T, action_dim]
    /data/demo_<i>/obs/<key>    [T, dim...] low-dim observations, or [T, H, W, 3] uint8 images
    /data/demo_<i>/states       [T, S] simulator states (not read)

A folder of such files is one multi-task dataset, a task per file in file-name order; a
file's demonstrations are read in the order of ``i``. The ``/mask`` filter keys (robomimic's
train / valid splits) are not read: every demonstration is imported.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from autospeed_rl.data._hdf5 import datasets, open_hdf5, read_steps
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
    renderer stores them upside down: they are not turned), resized to ``image_size``
    ``(h, w)`` (None: as recorded; every camera must then have one size in every file).
    ``fps`` is the recording rate (robosuite's control rate, at which LIBERO and robomimic
    record, is 20 Hz). Each file is a task, named by its ``problem_info``'s
    ``language_instruction`` where it has one, else by its file name less ``_demo``. Actions
    default to absolute (declare LIBERO's and robomimic's pose deltas:
    ``ImportSettings(action_kinds=("delta",) * 6 + ("absolute",))``). Returns ``out_dir``.

    Raises:
        FileNotFoundError, ValueError: no ``.hdf5`` file, a file without demonstrations, a
            missing dataset, mismatched lengths, an image dataset that is not uint8
            ``[T, H, W, 3]``, non-finite values, ...: the message names the file, the
            demonstration and the dataset.
    """
    settings = settings or ImportSettings()
    if not observation_keys:
        raise ValueError(
            "observation_keys must name at least one obs/ dataset (LIBERO's proprioception: "
            "joint_states, gripper_states)."
        )
    src = Path(src)
    files = [src] if src.is_file() else sorted(src.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"{src}: no .hdf5 file.")
    episodes, tasks, widths = [], [], None
    for task, path in enumerate(files):
        with open_hdf5(path) as file:
            tasks.append(_task_name(file, path))
            for demo in _demos(file, path):
                group = f"data/{demo}"
                names = [f"{group}/obs/{key}" for key in observation_keys]
                action, observation, widths = read_steps(file, f"{group}/actions", names, path)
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
        "tasks": tasks,
        "task_files": [path.name for path in files],
        "observation_columns": [
            {"name": f"obs/{key}", "dim": width}
            for key, width in zip(observation_keys, widths, strict=True)
        ],
        "image_datasets": {camera: f"obs/{camera}" for camera in cameras},
    }
    return write_imported(episodes, meta, out_dir, settings, default_kind="absolute")


def _task_name(file, path: Path) -> str:
    """LIBERO's language instruction, from ``/data``'s ``problem_info``; else the file's
    name less a trailing ``_demo``."""
    info = file["data"].attrs.get("problem_info") if "data" in file else None
    if info is not None:
        text = info.decode() if isinstance(info, bytes) else str(info)
        try:
            instruction = json.loads(text).get("language_instruction")
        except (json.JSONDecodeError, AttributeError):
            raise ValueError(
                f"{path}: /data's problem_info is not a JSON object: {text!r}."
            ) from None
        if instruction:
            return str(instruction)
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
    if name not in file:
        group = name.rsplit("/", 1)[0]
        raise ValueError(f"{path}: no /{name} dataset (it has {sorted(datasets(file[group]))}).")
    images = np.asarray(file[name][()])
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(
            f"{path}: /{name} must be uint8 images [steps, H, W, 3], got {images.dtype} "
            f"{images.shape}."
        )
    if images.shape[0] != steps:
        raise ValueError(f"{path}: /{name} has {images.shape[0]} frames for {steps} steps.")
    frames = np.ascontiguousarray(images.transpose(0, 3, 1, 2))
    return frames if image_size is None else resize_frames(frames, image_size)
