"""collect_successes: attempts until enough successes, each seeded, a clear stop when short."""

import contextlib
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from autospeed_rl.data.scripted import MAX_ATTEMPTS_PER_DEMO, collect_successes


def settings(num_demos, tasks=("a", "b"), seed=2):
    return SimpleNamespace(tasks=tasks, num_demos=num_demos, seed=seed, oversample=1)


def episode(length, seed):
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {"action": torch.full((length, 1), float(seed)), ("next", "done"): done}, [length]
    )


def test_failures_are_retried_with_the_next_seed():
    seeds, closed = {0: [], 1: []}, []

    @contextlib.contextmanager
    def make_recorder(task_id, task):
        def record(seed):
            seeds[task_id].append(seed)
            return episode(3, seed) if seed % 3 == 0 else None  # every third attempt

        yield record
        closed.append(task)

    rows, counts = collect_successes(settings(2), make_recorder, progress=False)
    assert closed == ["a", "b"]  # each task's recorder left once its episodes are in
    base = [2 * 1_000_003 + t * 10_007 for t in (0, 1)]
    assert seeds == {t: list(range(base[t], base[t] + len(seeds[t]))) for t in (0, 1)}
    successes = [[s for s in seeds[t] if s % 3 == 0] for t in (0, 1)]
    assert all(len(s) == 2 for s in successes)  # stops at num_demos
    assert seeds[0][-1] == successes[0][-1]
    assert counts["counts"]["a"] == {"attempts": len(seeds[0]), "successes": 2}
    assert counts["attempts"] == len(seeds[0]) + len(seeds[1]) and counts["successes"] == 4
    assert rows["episode"].unique().tolist() == [0, 1, 2, 3]
    kept = [float(s) for t in (0, 1) for s in successes[t]]
    assert rows["action"][::3, 0].tolist() == kept  # the successful episodes, in order


def test_a_task_short_of_successes_stops_after_the_allowed_attempts():
    calls, closed = [], []

    @contextlib.contextmanager
    def make_recorder(task_id, task):
        def record(seed):
            calls.append(seed)
            return episode(2, seed) if len(calls) == 1 else None  # one success, then none

        try:
            yield record
        finally:
            closed.append(task)

    with pytest.raises(RuntimeError, match=f"a: only 1 of {MAX_ATTEMPTS_PER_DEMO * 4} scripted"):
        collect_successes(settings(4), make_recorder, progress=False)
    assert len(calls) == MAX_ATTEMPTS_PER_DEMO * 4
    assert closed == ["a"]  # left on the error too
