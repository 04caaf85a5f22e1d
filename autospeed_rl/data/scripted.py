"""What the scripted collectors share: attempts until enough successes, per task, and the
cameras they record."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager

import torch
from tensordict import TensorDict

from autospeed_rl._progress import progress_bar
from autospeed_rl.data.oversample import oversample

__all__ = [
    "MAX_ATTEMPTS_PER_DEMO",
    "attempt_seed",
    "camera_meta",
    "camera_settings",
    "collect_successes",
    "image_size_of",
]

#: Attempts allowed per demonstration asked for: peg-insert-side's expert at the human pace
#: fails in most of its attempts (docs/metaworld.md, "MT10 at the human pace"), and a limit
#: close to that rate would make a collection succeed or stop by luck.
MAX_ATTEMPTS_PER_DEMO = 5
#: The settings of the recorded cameras, left out of a collection's without cameras.
CAMERA_SETTINGS = ("cameras", "image_size", "render_quality")


def attempt_seed(seed: int, task_id: int, attempt: int) -> int:
    """The seed of attempt ``attempt`` at task ``task_id`` of a collection seeded ``seed``:
    ``seed * 1_000_003 + task_id * 10_007 + attempt``, distinct for every task and attempt
    (up to 10,007 attempts a task), so a rerun records the same episodes."""
    return seed * 1_000_003 + task_id * 10_007 + attempt


def collect_successes(
    settings,
    make_recorder: Callable[[int, str], AbstractContextManager[Callable[[int], TensorDict | None]]],
    *,
    delta_dims: Sequence[int] | None = None,
    progress: bool = True,
) -> tuple[TensorDict, dict]:
    """``settings.num_demos`` successful episodes per task of ``settings.tasks``.

    ``make_recorder(task_id, task)`` is a context manager giving ``record(seed)``: one
    episode ``[steps]`` from the seeded initial state, or None when it failed; it is left
    (its simulator closed) once the task has its episodes, or on an error. Attempt ``a`` of
    task ``t`` uses seed ``attempt_seed(settings.seed, t, a)``; a task that needs more than
    ``MAX_ATTEMPTS_PER_DEMO num_demos`` attempts is an error. Each episode gets its
    ``"episode"`` id and is oversampled by ``settings.oversample`` (``delta_dims`` of its
    actions integrated as a path).

    Returns the rows and the meta.json fields ``counts`` (per task ``attempts`` and
    ``successes``), ``attempts`` and ``successes``.
    """
    rows, counts = [], {}
    for task_id, task in enumerate(settings.tasks):
        attempts = successes = 0
        bar = progress_bar(total=settings.num_demos, desc=f"collect {task}", enabled=progress)
        with make_recorder(task_id, task) as record:
            while successes < settings.num_demos:
                if attempts >= MAX_ATTEMPTS_PER_DEMO * settings.num_demos:
                    raise RuntimeError(
                        f"{task}: only {successes} of {attempts} scripted attempts succeeded "
                        f"({settings})."
                    )
                demo = record(attempt_seed(settings.seed, task_id, attempts))
                attempts += 1
                if demo is None:
                    continue
                demo["episode"] = torch.full((demo.shape[0],), len(rows))
                rows.append(oversample(demo, settings.oversample, delta_dims=delta_dims))
                successes += 1
                bar.update()
        bar.close()
        counts[task] = {"attempts": attempts, "successes": successes}
    totals = {key: sum(c[key] for c in counts.values()) for key in ("attempts", "successes")}
    return torch.cat(rows), {"counts": counts, **totals}


def image_size_of(cfg) -> dict:
    """``{"image_size": (h, w)}`` of a config's ``data.image_size``, or nothing where it is
    null (the simulator's own default size, which its settings class holds)."""
    size = cfg.data.image_size
    return {} if size is None else {"image_size": tuple(size)}


def camera_settings(values: dict) -> dict:
    """A collection's settings for meta.json: ``cameras`` and ``image_size`` as lists, or
    left out when no camera is recorded, so that a state-only collection keeps the settings
    it had before cameras could be recorded (and is reused, not collected again)."""
    if not values["cameras"]:
        return {k: v for k, v in values.items() if k not in CAMERA_SETTINGS}
    return {**values, "cameras": list(values["cameras"]), "image_size": list(values["image_size"])}


def camera_meta(settings) -> dict:
    """meta.json's ``render_quality`` of a collection with cameras (how its frames were
    rendered, which an evaluation must repeat), or nothing."""
    return {"render_quality": settings.render_quality} if settings.cameras else {}
