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
