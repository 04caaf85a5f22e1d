"""What the scripted collectors share: attempts until enough successes, per task."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict
from tqdm import tqdm

from autospeed_rl.data.oversample import oversample

__all__ = ["MAX_ATTEMPTS_PER_DEMO", "collect_successes"]

#: Attempts allowed per demonstration asked for: peg-insert-side's expert at the human pace
#: fails in most of its attempts (the README has the rate), and a limit close to that rate
#: would make a collection succeed or stop by luck.
MAX_ATTEMPTS_PER_DEMO = 5


def collect_successes(
    settings,
    make_recorder: Callable[[int, str], Callable[[int], TensorDict | None]],
    *,
    delta_dims: Sequence[int] | None = None,
    progress: bool = True,
) -> tuple[TensorDict, dict]:
    """``settings.num_demos`` successful episodes per task of ``settings.tasks``.

    ``make_recorder(task_id, task)`` returns ``record(seed)``: one episode ``[steps]`` from
    the seeded initial state, or None when it failed. Attempt ``a`` of task ``t`` uses seed
    ``settings.seed * 1_000_003 + t * 10_007 + a``, so a rerun records the same episodes; a
    task that needs more than ``MAX_ATTEMPTS_PER_DEMO num_demos`` attempts is an error. Each
    episode gets its ``"episode"`` id and is oversampled by ``settings.oversample``
    (``delta_dims`` of its actions integrated as a path).

    Returns the rows and the meta.json fields ``counts`` (per task ``attempts`` and
    ``successes``), ``attempts`` and ``successes``.
    """
    rows, counts = [], {}
    for task_id, task in enumerate(settings.tasks):
        record = make_recorder(task_id, task)
        attempts = successes = 0
        bar = tqdm(total=settings.num_demos, desc=f"collect {task}", disable=not progress)
        while successes < settings.num_demos:
            if attempts >= MAX_ATTEMPTS_PER_DEMO * settings.num_demos:
                raise RuntimeError(
                    f"{task}: only {successes} of {attempts} scripted attempts succeeded "
                    f"({settings})."
                )
            demo = record(settings.seed * 1_000_003 + task_id * 10_007 + attempts)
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
