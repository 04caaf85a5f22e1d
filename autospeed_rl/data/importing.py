"""What every importer shares: checking episodes, declaring action kinds and bounds, writing.

An importer reads its format into :class:`RecordedEpisode` objects and hands them, with the
format's metadata, to :func:`write_imported`, which checks them, oversamples them when asked,
and writes the common layout of :mod:`autospeed_rl.data.storage`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from autospeed_rl.data.oversample import oversample
from autospeed_rl.data.storage import (
    ACTION_KINDS,
    delta_dims_of,
    episode_ends,
    write_demonstrations,
)
from autospeed_rl.keys import PIXELS_KEY
from autospeed_rl.locks import folder_lock
from autospeed_rl.retiming import window_length
from autospeed_rl.spec import DEFAULT_HORIZON, DEFAULT_RATIOS

__all__ = ["ImportSettings", "RecordedEpisode", "write_imported"]


@dataclass
class RecordedEpisode:
    """One recorded episode as an importer read it.

    Attributes:
        source: where it came from (a file, and the episode within it), for error messages.
        observation: ``[L, obs_dim]`` the numeric observation columns, concatenated.
        action: ``[L, action_dim]``.
        task: the index of its task in the dataset's task list.
        frames: ``{camera: [L, 3, h, w]}`` uint8, each camera's frame at each step (every
            episode the same cameras at the same size).
    """

    source: str
    observation: np.ndarray
    action: np.ndarray
    task: int = 0
    frames: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class ImportSettings:
    """The user's declarations and options, shared by every format.

    Attributes:
        action_kinds: ``"absolute"`` or ``"delta"`` per action dim, or one kind for all of
            them; None takes the format's default (and says so in a warning and in
            ``meta.json``'s ``action_kinds_assumed``).
        action_low, action_high: the action bounds, one value per dim; None takes them from
            the dataset's statistics (its own ``stats.json`` where it has one, else the
            data's min and max).
        oversample: the integer factor of :func:`~autospeed_rl.data.oversample`; the
            recorded fps is multiplied by it.
        min_length: the shortest episode accepted, the training window
            (:attr:`SpeedCandidates.window_length`): a shorter one is an error. Defaults to
            the window of the default spec (``DEFAULT_HORIZON``, ``DEFAULT_RATIOS``); pass
            your training config's.
    """

    action_kinds: tuple[str, ...] | str | None = None
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    oversample: int = 1
    min_length: int = window_length(DEFAULT_HORIZON, DEFAULT_RATIOS)

    def __post_init__(self) -> None:
        if int(self.min_length) != self.min_length or self.min_length < 1:
            raise ValueError(f"min_length must be an integer >= 1, got {self.min_length}.")


def write_imported(
    episodes: Sequence[RecordedEpisode],
    meta: dict,
    out_dir: str | Path,
    settings: ImportSettings,
    *,
    default_kind: str,
    stats_bounds: tuple[list[float], list[float]] | None = None,
) -> Path:
    """Checks ``episodes``, declares their actions, oversamples them, writes ``out_dir``.

    ``meta`` holds the format's own fields (``source``, ``fps``, ``tasks``, ...);
    ``stats_bounds`` the action bounds of the dataset's statistics file, if it has one.
    """
    if not episodes:
        raise ValueError(f"{meta.get('src', 'the dataset')}: no episode to import.")
    fps = meta.get("fps")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(
            f"{meta.get('src', 'the dataset')}: fps must be finite and > 0, got {fps}."
        )
    action_dim = _check_episodes(episodes, settings.min_length)
    kinds, assumed = _action_kinds(settings.action_kinds, action_dim, default_kind)
    low, high, bounds_from = _action_bounds(settings, episodes, action_dim, stats_bounds)
    delta_dims = delta_dims_of(kinds)
    factor = int(settings.oversample)
    rows = []
    for index, episode in enumerate(episodes):
        length = episode.action.shape[0]
        row = TensorDict(
            {
                "observation": torch.as_tensor(episode.observation, dtype=torch.float32),
                "action": torch.as_tensor(episode.action, dtype=torch.float32),
                "task": torch.full((length, 1), episode.task),
                "episode": torch.full((length,), index),
                "step": torch.arange(length),
                ("next", "done"): episode_ends([length]),
                **{
                    (PIXELS_KEY, name): torch.as_tensor(images)
                    for name, images in episode.frames.items()
                },
            },
            batch_size=[length],
        )
        rows.append(oversample(row, factor, delta_dims=delta_dims) if factor > 1 else row)
    meta = {
        **meta,
        "fps": meta["fps"] * factor,
        "oversample": factor,
        "action_kinds": kinds,
        "action_kinds_assumed": assumed,
        "action_low": low,
        "action_high": high,
        "action_bounds_from": bounds_from,
    }
    with folder_lock(out_dir, "an import"):
        return write_demonstrations(torch.cat(rows), meta, out_dir)


def _check_episodes(episodes: Sequence[RecordedEpisode], min_length: int) -> int:
    """The action dim, once every episode is checked: shapes, lengths, finite values."""
    action_dim = obs_dim = cameras = None
    for episode in episodes:
        action, observation = episode.action, episode.observation
        if action.ndim != 2 or observation.ndim != 2:
            raise ValueError(
                f"{episode.source}: action and observation must be [steps, dim], got "
                f"{action.shape} and {observation.shape}."
            )
        if action.shape[0] != observation.shape[0]:
            raise ValueError(
                f"{episode.source}: the action has {action.shape[0]} steps but the "
                f"observation {observation.shape[0]}."
            )
        if action.shape[0] < min_length:
            raise ValueError(
                f"{episode.source}: {action.shape[0]} steps, shorter than the "
                f"{min_length} steps of the training window (min_length)."
            )
        if action_dim is None:
            action_dim, obs_dim = action.shape[1], observation.shape[1]
        elif (action.shape[1], observation.shape[1]) != (action_dim, obs_dim):
            raise ValueError(
                f"{episode.source}: action dim {action.shape[1]} and observation dim "
                f"{observation.shape[1]} differ from the first episode's {action_dim} and "
                f"{obs_dim}."
            )
        sizes = {name: tuple(images.shape[2:]) for name, images in episode.frames.items()}
        for name, images in episode.frames.items():
            expected = (action.shape[0], 3)
            if images.dtype != np.uint8 or images.ndim != 4 or images.shape[:2] != expected:
                raise ValueError(
                    f"{episode.source}: the frames of {name!r} must be uint8 "
                    f"[{action.shape[0]}, 3, h, w], got {images.dtype} {images.shape}."
                )
        if cameras is None:
            cameras = sizes
        elif sizes != cameras:
            raise ValueError(
                f"{episode.source}: its cameras {sorted(sizes)} (or their sizes) differ from "
                f"the first episode's {cameras}."
            )
        for name, values in (("action", action), ("observation", observation)):
            bad = ~np.isfinite(values)
            if bad.any():
                step, dim = np.argwhere(bad)[0]
                raise ValueError(
                    f"{episode.source}: {name} holds {int(bad.sum())} non-finite value(s), "
                    f"the first {values[step, dim]} at step {step}, dim {dim}."
                )
    return int(action_dim)


def _action_kinds(declared, action_dim: int, default_kind: str) -> tuple[list[str], bool]:
    if declared is None:
        warnings.warn(
            f"no action kinds declared: assuming every one of the {action_dim} action dims "
            f"is {default_kind!r} (pass action_kinds to declare them).",
            stacklevel=3,
        )
        return [default_kind] * action_dim, True
    kinds = [declared] * action_dim if isinstance(declared, str) else list(declared)
    if len(kinds) != action_dim:
        raise ValueError(
            f"action_kinds names {len(kinds)} dims but the actions have {action_dim}: {kinds}."
        )
    bad = [kind for kind in kinds if kind not in ACTION_KINDS]
    if bad:
        raise ValueError(f"action_kinds must be among {ACTION_KINDS}, got {bad}.")
    return kinds, False


def _action_bounds(settings: ImportSettings, episodes, action_dim: int, stats_bounds):
    low, high = settings.action_low, settings.action_high
    if (low is None) != (high is None):
        raise ValueError("give both action_low and action_high, or neither.")
    if low is not None:
        bounds, source = (list(map(float, low)), list(map(float, high))), "given"
    elif stats_bounds is not None:
        bounds, source = stats_bounds, "stats"
    else:
        actions = np.concatenate([episode.action for episode in episodes])
        bounds, source = (actions.min(0).tolist(), actions.max(0).tolist()), "data"
    for name, values in zip(("action_low", "action_high"), bounds, strict=True):
        if len(values) != action_dim or not all(math.isfinite(v) for v in values):
            raise ValueError(
                f"{name} ({source}) must hold {action_dim} finite values, got {values}."
            )
    if any(lo > hi for lo, hi in zip(*bounds, strict=True)):
        raise ValueError(f"action_low exceeds action_high somewhere: {bounds}.")
    return [float(v) for v in bounds[0]], [float(v) for v in bounds[1]], source
