"""Independent references for the tests: the paper's formulas written with numpy and scipy."""

import math

import numpy as np
import scipy.fft


def paper_retime(window: np.ndarray, ratios, horizon: int) -> np.ndarray:
    """A~ = B(r) C with C = scipy's orthonormal DCT-II, B written out element by element."""
    length = window.shape[0]
    coeffs = scipy.fft.dct(window, type=2, norm="ortho", axis=0)
    out = np.zeros((len(ratios), horizon, window.shape[1]))
    for m, r in enumerate(ratios):
        for i in range(horizon):
            for k in range(length):
                alpha = 1 / math.sqrt(2) if k == 0 else 1.0
                basis = (
                    math.sqrt(2 / length) * alpha * math.cos(math.pi * k * (i * r + 0.5) / length)
                )
                out[m, i] += basis * coeffs[k]
    return out


def paper_retime_delta(deltas: np.ndarray, ratios, horizon: int) -> np.ndarray:
    """Integrate to the path [0, cumsum], retime the path at i r for i = 0..H, difference."""
    path = np.concatenate([np.zeros((1, deltas.shape[1])), np.cumsum(deltas, axis=0)])
    return np.diff(paper_retime(path, ratios, horizon + 1), axis=1)


def act_temporal_ensemble(chunks: dict, steps: int, decay: float) -> np.ndarray:
    """ACT's `all_time_actions` loop (imitate_episodes.py), for chunks issued at some steps.

    `chunks` maps an issue step t to its chunk [H, D]. Step t executes the exp(-decay * i)
    weighted mean of every stored prediction for t, i = 0 the oldest; a step with none holds
    the last action.
    """
    horizon, dims = next(iter(chunks.values())).shape
    all_time_actions = np.zeros((steps, steps + horizon, dims))
    populated = np.zeros((steps, steps + horizon), dtype=bool)
    executed, last = [], np.zeros(dims)
    for t in range(steps):
        if t in chunks:
            all_time_actions[t, t : t + horizon] = chunks[t]
            populated[t, t : t + horizon] = True
        actions_for_curr_step = all_time_actions[:, t][populated[:, t]]
        if len(actions_for_curr_step):
            weights = np.exp(-decay * np.arange(len(actions_for_curr_step)))
            weights = weights / weights.sum()
            last = (actions_for_curr_step * weights[:, None]).sum(axis=0)
        executed.append(last)
    return np.stack(executed)
