"""Demonstrations on disk: one replay-buffer row per step, plus ``meta.json``.

Every source (the scripted collectors, the LeRobot and HDF5 importers) writes the same
layout, which the recipes train on:

- ``DIR/buffer``: a :class:`~torchrl.data.LazyMemmapStorage` with one row per step:
  ``observation`` ``[obs_dim]`` float32, ``action`` ``[action_dim]`` float32, ``task``
  ``[1]`` long, ``episode`` and ``step`` long, ``("next", "done")`` ``[1]`` (True on each
  episode's last step), and whatever else the source records (``stage``, ``pace``, ...);
- ``DIR/meta.json``: at least the counts (``episodes``, ``steps``), ``fps``, ``tasks``,
  ``obs_dim``, ``action_dim``, and the declared ``action_kinds`` (``"absolute"`` or
  ``"delta"`` per action dim), ``action_low`` / ``action_high``.

Writes go to a staging folder beside ``DIR`` that is renamed into place at the end, so an
interrupted or failed write leaves nothing half-written. Loading memory-maps plain arrays:
nothing is unpickled.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from autospeed_rl.retiming import ACTION_KINDS, delta_dims_of

__all__ = [
    "ACTION_KINDS",
    "REQUIRED_COLUMNS",
    "REQUIRED_META",
    "delta_dims_of",
    "episode_ends",
    "load_demonstrations",
    "settings_match",
    "staged",
    "write_demonstrations",
]

REQUIRED_COLUMNS = ("observation", "action", "task", "episode", "step", ("next", "done"))
REQUIRED_META = (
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
    meta = {
        **meta,
        "episodes": episodes,
        "steps": int(rows.shape[0]),
        "obs_dim": int(rows["observation"].shape[-1]),
        "action_dim": int(action_dim),
        "delta_dims": delta_dims_of(meta["action_kinds"]),
        "mean_episode_length": float(rows.shape[0] / max(episodes, 1)),
    }
    absent = [key for key in REQUIRED_META if key not in meta]
    if absent:
        raise KeyError(f"meta.json would lack {absent}.")
    with staged(out_dir) as staging:
        buffer = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(rows.shape[0], scratch_dir=staging / "buffer")
        )
        buffer.extend(rows)
        (staging / "meta.json").write_text(json.dumps(meta, indent=2))
    return Path(out_dir)


@contextlib.contextmanager
def staged(out_dir: str | Path) -> Iterator[Path]:
    """A staging folder beside ``out_dir`` that replaces it once the block completes.

    On any error the staging folder is removed and ``out_dir`` is left as it was.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        yield staging
        if out_dir.exists():
            shutil.rmtree(out_dir)
        staging.rename(out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def settings_match(out_dir: str | Path, settings: dict) -> bool:
    """Whether ``out_dir`` holds demonstrations collected with exactly these settings."""
    meta_path = Path(out_dir) / "meta.json"
    return meta_path.exists() and json.loads(meta_path.read_text()).get("settings") == settings


def load_demonstrations(out_dir: str | Path) -> tuple[TensorDict, dict]:
    """The demonstration rows (memory-mapped, plain arrays: nothing is unpickled) and meta.json."""
    out_dir = Path(out_dir)
    meta_path = out_dir / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(
            f"no meta.json in {out_dir}: collect or import the demonstrations first."
        )
    meta = json.loads(meta_path.read_text())
    rows = TensorDict.load_memmap(out_dir / "buffer").exclude("index")
    if rows.shape[0] != meta["steps"]:
        raise ValueError(
            f"{out_dir}: meta.json counts {meta['steps']} steps but the buffer holds "
            f"{rows.shape[0]}."
        )
    return rows, meta
