"""Timing helpers shared by the benchmark scripts: medians, interleaved when compared."""

import statistics
import time
from collections.abc import Callable

import torch


def interleaved_medians(
    fns: dict, repeats: int, *, warmup: int = 1, device: torch.device | str = "cpu"
) -> dict:
    """Median seconds per call of each function, calling them in turn ``repeats`` times.

    Interleaving spreads the machine's noise over all of them alike; ``warmup`` untimed
    rounds come first (caches, one-off builds). On a CUDA ``device`` the clock is read after
    the GPU has finished what was queued (a call returns before its kernels have run).
    """
    cuda = torch.device(device).type == "cuda"

    def clock() -> float:
        if cuda:
            torch.cuda.synchronize(device)
        return time.perf_counter()

    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = clock()
            fn()
            times[name].append(clock() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def median_seconds(
    fn: Callable[[], object], repeats: int, *, warmup: int = 1, device: torch.device | str = "cpu"
) -> float:
    """Median seconds per call of ``fn`` (its work on ``device``)."""
    return interleaved_medians({"fn": fn}, repeats, warmup=warmup, device=device)["fn"]
