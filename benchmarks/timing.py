"""Timing helpers shared by the benchmark scripts: medians, interleaved when compared."""

import statistics
import time
from collections.abc import Callable


def interleaved_medians(fns: dict, repeats: int, *, warmup: int = 1) -> dict:
    """Median seconds per call of each function, calling them in turn ``repeats`` times.

    Interleaving spreads the machine's noise over all of them alike; ``warmup`` untimed
    rounds come first (caches, one-off builds).
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def median_seconds(fn: Callable[[], object], repeats: int, *, warmup: int = 1) -> float:
    """Median seconds per call of ``fn``."""
    return interleaved_medians({"fn": fn}, repeats, warmup=warmup)["fn"]
