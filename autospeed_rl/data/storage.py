"""Demonstrations on disk: one replay-buffer row per step, plus ``meta.json``.

Every source (the scripted collectors, the LeRobot and HDF5 importers) writes the same
layout, which the recipes train on:

- ``DIR/buffer``: a :class:`~torchrl.data.LazyMemmapStorage` with one row per step:
  ``observation`` ``[obs_dim]`` float32, ``action`` ``[action_dim]`` float32, ``task``
  ``[1]`` long, ``episode`` and ``step`` long, ``("next", "done")`` ``[1]`` (True on each
  episode's last step), and whatever else the source records (``stage``, ``pace``, ...);
  camera frames, when recorded, are uint8 ``("pixels", camera)`` ``[3, h, w]`` columns
  (a frame per step, as the state: what the camera saw before the step's action);
- ``DIR/meta.json``: at least the counts (``episodes``, ``steps``), ``fps``, ``tasks``,
  ``obs_dim``, ``action_dim``, and the declared ``action_kinds`` (``"absolute"`` or
  ``"delta"`` per action dim), ``action_low`` / ``action_high``, and ``cameras``: the
  recorded cameras and their image size, ``{camera: [h, w]}`` (empty without frames).

Writes go to a staging folder beside ``DIR`` that is renamed into place at the end, so an
interrupted or failed write leaves nothing half-written; they replace only a folder of this
layout (never another folder, the working folder or the source being imported). Loading
reads plain arrays, each file checked against its declared shape: the state and actions
into memory, the frames (``3 h w`` bytes a step and camera) memory-mapped copy-on-write,
so that only the frames a batch samples are read and a change to them never reaches the
disk. Nothing is unpickled, nothing written back.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from autospeed_rl.keys import PIXELS_KEY
from autospeed_rl.retiming import ACTION_KINDS, delta_dims_of

__all__ = [
    "ACTION_KINDS",
    "REQUIRED_COLUMNS",
    "REQUIRED_META",
    "check_target",
    "delta_dims_of",
    "episode_ends",
    "is_demonstrations_folder",
    "load_demonstrations",
    "read_json",
    "reuse_collection",
    "staged",
    "write_demonstrations",
]

REQUIRED_COLUMNS = ("observation", "action", "task", "episode", "step", ("next", "done"))
REQUIRED_META = (
    "source",
    "episodes",
    "steps",
    "fps",
    "tasks",
    "obs_dim",
    "action_dim",
    "action_kinds",
    "action_low",
    "action_high",
)


def episode_ends(lengths: Sequence[int]) -> torch.Tensor:
    """``[sum(lengths), 1]`` bool: True on the last step of each episode."""
    done = torch.zeros(sum(lengths), 1, dtype=torch.bool)
    done[torch.as_tensor(lengths).cumsum(0) - 1] = True
    return done


def write_demonstrations(rows: TensorDict, meta: dict, out_dir: str | Path) -> Path:
    """Writes ``rows`` (one per step) and ``meta`` to ``out_dir`` atomically; returns it.

    ``meta`` is completed with the counts and dimensions read off ``rows`` and
    ``delta_dims`` (from ``action_kinds``); an existing ``out_dir`` is replaced only once
    the new one is complete.
    """
    missing = [key for key in REQUIRED_COLUMNS if key not in rows.keys(True)]
    if missing:
        raise KeyError(f"demonstration rows lack {missing}; they need {list(REQUIRED_COLUMNS)}.")
    if rows.batch_dims != 1:
        raise ValueError(f"demonstration rows must be flat [steps], got {tuple(rows.shape)}.")
    action_dim = rows["action"].shape[-1]
    if len(meta.get("action_kinds", ())) != action_dim:
        raise ValueError(
            f"meta['action_kinds'] must name the kind of each of the {action_dim} action dims, "
            f"got {meta.get('action_kinds')}."
        )
    episodes = int(rows["next", "done"].sum())
    cameras = camera_sizes(rows)
    meta = {
        **meta,
        "episodes": episodes,
        "steps": int(rows.shape[0]),
        "obs_dim": int(rows["observation"].shape[-1]),
        "action_dim": int(action_dim),
        "delta_dims": delta_dims_of(meta["action_kinds"]),
        "cameras": cameras,
        "mean_episode_length": float(rows.shape[0] / max(episodes, 1)),
    }
    absent = [key for key in REQUIRED_META if key not in meta]
    if absent:
        raise KeyError(f"meta.json would lack {absent}.")
    sources = [meta["src"]] if "src" in meta else []
    with staged(out_dir, sources=sources) as staging:
        buffer = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(rows.shape[0], scratch_dir=staging / "buffer")
        )
        buffer.extend(rows)
        (staging / "meta.json").write_text(json.dumps(meta, indent=2))
    return Path(out_dir)


def camera_sizes(rows: TensorDict) -> dict[str, list[int]]:
    """``{camera: [h, w]}`` of the rows' ``("pixels", camera)`` frames (empty without them).

    Each must be uint8 ``[steps, 3, h, w]``: a frame is stored as the camera gave it, not as
    floats (four times the bytes).
    """
    if PIXELS_KEY not in rows.keys():
        return {}
    frames = rows.get(PIXELS_KEY)
    if not isinstance(frames, TensorDictBase) or not frames.keys():
        raise ValueError(
            f"{PIXELS_KEY!r} must hold one uint8 [steps, 3, h, w] entry per camera, got "
            f"{type(frames).__name__}."
        )
    sizes = {}
    for camera, images in frames.items():
        if not isinstance(images, torch.Tensor):
            raise ValueError(f"({PIXELS_KEY!r}, {camera!r}) must be one camera's frames.")
        if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(
                f"({PIXELS_KEY!r}, {camera!r}) must be uint8 [steps, 3, h, w], got "
                f"{images.dtype} {tuple(images.shape)}."
            )
        sizes[camera] = [int(images.shape[2]), int(images.shape[3])]
    return sizes


def is_demonstrations_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder of this layout (``meta.json`` naming a ``source`` and
    the ``steps``, and ``buffer/``), the only kind of folder a write may replace."""
    path = Path(path)
    try:
        meta = read_json(path / "meta.json")
    except (OSError, ValueError):
        return False
    return (
        isinstance(meta, dict) and {"source", "steps"} <= meta.keys() and (path / "buffer").is_dir()
    )


def check_target(
    out_dir: str | Path,
    *,
    replaceable: Callable[[Path], bool] = is_demonstrations_folder,
    sources: Sequence[str | Path] = (),
) -> None:
    """Refuses a write to ``out_dir`` that could destroy what it was not meant to replace.

    ``out_dir`` may not be the working folder, a source being read (``sources``), or a
    folder above either; if it exists it must be empty or ``replaceable`` (by default a
    demonstrations folder).
    """
    target = Path(out_dir).resolve()
    protected = {"the working folder": Path.cwd().resolve()}
    protected.update({f"the source {source}": Path(source).resolve() for source in sources})
    for what, path in protected.items():
        if path == target or path.is_relative_to(target):
            raise ValueError(f"refusing to write {out_dir}: it is or holds {what}.")
    if target.exists() and not (target.is_dir() and not any(target.iterdir())):
        if not replaceable(target):
            raise FileExistsError(
                f"{out_dir} exists and is not a folder this library wrote: refusing to replace "
                "it. Choose another folder, or remove it yourself."
            )


@contextlib.contextmanager
def staged(
    out_dir: str | Path,
    *,
    replaceable: Callable[[Path], bool] = is_demonstrations_folder,
    sources: Sequence[str | Path] = (),
) -> Iterator[Path]:
    """A staging folder beside ``out_dir`` that replaces it once the block completes.

    :func:`check_target` first: ``out_dir`` must be absent, empty or ``replaceable``, and
    neither the working folder, a ``source`` nor a folder above one. On any error the
    staging folder is removed and ``out_dir`` is left as it was.
    """
    check_target(out_dir, replaceable=replaceable, sources=sources)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        yield staging
        if out_dir.exists():  # moved aside first: a failure leaves it under its own name
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-old-", dir=out_dir.parent))
            out_dir.rename(old / out_dir.name)
            staging.rename(out_dir)
            shutil.rmtree(old)
        else:
            staging.rename(out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def reuse_collection(
    out_dir: str | Path, source: str, settings: dict, *, unrecorded: Mapping | None = None
) -> bool:
    """Whether ``out_dir`` already holds the ``source`` collection of these ``settings``.

    An absent or empty folder: False. A folder of another source (imported data, say) is
    refused, as is one that is not a demonstrations folder; a collection of other
    settings is to be replaced, and the warning names the settings that differ.
    ``unrecorded`` maps a setting that a collection may not record (one added after it was
    written) to the value such a collection was made with: where the recorded settings lack
    a key of ``settings``, they are read as holding that value.
    """
    check_target(out_dir)
    out_dir = Path(out_dir)
    if not is_demonstrations_folder(out_dir):
        return False  # absent or empty
    meta = read_json(out_dir / "meta.json")
    if meta["source"] != source:
        raise ValueError(
            f"{out_dir} holds {meta['source']} demonstrations: a {source} collection would "
            "replace them. To train on them set data.source=imported; to collect, choose "
            "another data.dir."
        )
    recorded = meta.get("settings") or {}
    implied = {key: value for key, value in (unrecorded or {}).items() if key in settings}
    old = {**implied, **recorded}
    if old == settings:
        return True
    changed = [
        f"{key} {old.get(key)!r} -> {settings.get(key)!r}"
        for key in sorted(old.keys() | settings.keys())
        if old.get(key) != settings.get(key)
    ]
    warnings.warn(
        f"{out_dir} holds {source} demonstrations of other settings ({'; '.join(changed)}): "
        "collecting them again replaces them.",
        stacklevel=2,
    )
    return False


def load_demonstrations(out_dir: str | Path) -> tuple[TensorDict, dict]:
    """The demonstration rows and meta.json, from plain arrays: the state and actions read
    into memory, the frames memory-mapped copy-on-write.

    Nothing is unpickled, and the files are only read (a change to the rows never reaches
    the disk). Each array's file must hold exactly the bytes its declared shape and dtype
    need, and every float must be finite: a truncated, padded or corrupted dataset is
    refused, naming the file (or the column and its first bad row).
    """
    out_dir = Path(out_dir)
    meta_path = out_dir / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(
            f"no meta.json in {out_dir}: collect or import the demonstrations first."
        )
    meta = read_json(meta_path)
    missing = [key for key in REQUIRED_META if key not in meta]
    if missing:
        raise ValueError(f"{meta_path} lacks {missing}: not a dataset of this library.")
    rows = _read_arrays(out_dir / "buffer", mapped=(PIXELS_KEY,)).exclude("index")
    if rows.batch_dims != 1 or rows.shape[0] != meta["steps"]:
        raise ValueError(
            f"{out_dir}: meta.json counts {meta['steps']} steps but the buffer holds "
            f"{tuple(rows.shape)}."
        )
    absent = [key for key in REQUIRED_COLUMNS if key not in rows.keys(True)]
    if absent:
        raise ValueError(f"{out_dir / 'buffer'} lacks the columns {absent}.")
    for key, value in rows.items(include_nested=True, leaves_only=True):
        if value.is_floating_point() and not torch.isfinite(value).all():  # frames are uint8
            bad = ~torch.isfinite(value).reshape(len(value), -1).all(-1)
            row = int(bad.nonzero()[0])
            raise ValueError(
                f"{out_dir}: {key!r} holds a non-finite value (first at row {row}, episode "
                f"{int(rows['episode'][row])}): the dataset is corrupted."
            )
    recorded = camera_sizes(rows)
    if recorded != meta.get("cameras", {}):
        raise ValueError(
            f"{meta_path} declares the cameras {meta.get('cameras', {})} but the buffer holds "
            f"frames of {recorded}."
        )
    return rows, meta


def read_json(path: Path):
    """The JSON in ``path``; a file that does not parse is a ValueError naming it."""
    try:
        return json.loads(path.read_text())
    except ValueError as error:
        raise ValueError(f"{path}: not valid JSON ({error}).") from None


def _read_arrays(folder: Path, *, mapped: Sequence[str] = (), map_all: bool = False) -> TensorDict:
    """A memmap folder of tensordict's layout (``meta.json`` per folder, one ``KEY.memmap``
    per tensor), each file checked against its declared shape and copied into memory, but
    for the columns under the sub-folders ``mapped``: memory-mapped copy-on-write (``mode
    "c"``: written pages stay in memory, the file is never changed)."""
    declared = read_json(folder / "meta.json")
    if not isinstance(declared, dict) or "shape" not in declared:
        raise ValueError(f"{folder / 'meta.json'}: not a tensordict memmap description.")
    columns = {}
    for key, entry in declared.items():
        if not isinstance(entry, dict):
            continue  # the folder's own shape, device and type
        if "/" in key or "\\" in key or key in ("", ".", ".."):
            raise ValueError(f"{folder / 'meta.json'}: {key!r} is not a column name.")
        if entry.get("type") == "TensorDict":
            columns[key] = _read_arrays(folder / key, map_all=map_all or key in mapped)
            continue
        path = folder / f"{key}.memmap"
        try:
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."))
            shape = [int(size) for size in entry["shape"]]
        except (KeyError, AttributeError, TypeError, ValueError):
            raise ValueError(
                f"{folder / 'meta.json'}: {key!r} has no valid shape and dtype."
            ) from None
        expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        actual = path.stat().st_size if path.exists() else None
        if actual != expected:
            raise ValueError(
                f"{path}: {'missing' if actual is None else f'{actual} bytes'}, but its "
                f"declared shape {shape} of {dtype} needs {expected} bytes."
            )
        if map_all and expected:
            data = torch.from_numpy(np.memmap(path, dtype=np.uint8, mode="c"))
        else:
            data = torch.from_numpy(np.fromfile(path, dtype=np.uint8))
        columns[key] = data.view(dtype).reshape(shape)
    try:
        return TensorDict(columns, batch_size=declared["shape"])
    except RuntimeError as error:  # a column whose leading dims are not the declared rows
        raise ValueError(f"{folder / 'meta.json'}: {error}") from None
