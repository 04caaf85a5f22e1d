"""Candidate-generation throughput: `retime` (one batched matmul) against scipy/numpy loops.

    python benchmarks/retiming.py [--batch 256] [--ratios 8] [--horizon 16] [--dims 14]

Two baselines, both float32 like `retime`'s input:
- "loop over ratios": scipy.fft.dct on the whole batch, then one numpy basis product per ratio;
- "loop over samples and ratios": the same per window, as a dataset's __getitem__ would do it.
Prints candidate chunks per second for each and the speed-ups (issue floor: 20x the loop).
"""

import argparse
import math

import numpy as np
import scipy.fft
import torch
from timing import median_seconds

from autospeed_rl.retiming import retime, window_length


def loop_retime(window: np.ndarray, ratios, horizon: int) -> np.ndarray:
    """The direct way: for each ratio, DCT the window and evaluate the cosine basis at i r."""
    length = window.shape[-2]
    coeffs = scipy.fft.dct(window, type=2, norm="ortho", axis=-2)
    k = np.arange(length)
    scale = np.where(k == 0, math.sqrt(1 / length), math.sqrt(2 / length))
    out = []
    for r in ratios:
        times = np.arange(horizon) * r
        basis = scale * np.cos(np.pi * k * (times[:, None] + 0.5) / length)
        out.append(basis.astype(window.dtype) @ coeffs)
    return np.stack(out, axis=-3)


def per_sample_loop_retime(windows: np.ndarray, ratios, horizon: int) -> np.ndarray:
    return np.stack([loop_retime(window, ratios, horizon) for window in windows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--ratios", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--dims", type=int, default=14)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()

    ratios = [round(0.8 + 0.2 * m, 2) for m in range(args.ratios)]  # 0.8, 1.0, ..., 2.2
    length = window_length(args.horizon, ratios)
    window = torch.randn(args.batch, length, args.dims)
    window_np = window.numpy()
    methods = {
        "retime (batched matmul)": lambda: retime(window, ratios, args.horizon).numpy(),
        "loop over ratios": lambda: loop_retime(window_np, ratios, args.horizon),
        "loop over samples and ratios": lambda: per_sample_loop_retime(
            window_np, ratios, args.horizon
        ),
    }
    # Same answer first: a benchmark of different computations would mean nothing.
    reference = methods["retime (batched matmul)"]()
    for fn in methods.values():
        np.testing.assert_allclose(fn(), reference, atol=1e-4)

    print(
        f"B={args.batch} M={len(ratios)} H={args.horizon} D={args.dims} H0={length} "
        f"float32 torch_threads={torch.get_num_threads()}"
    )
    chunks = args.batch * len(ratios)
    # Timed one after the other, not interleaved: numpy's BLAS threads keep spinning after a
    # call and would steal torch's cores. The warm-up builds retime's cached operator.
    seconds = {name: median_seconds(fn, args.repeats) for name, fn in methods.items()}
    ours = seconds["retime (batched matmul)"]
    for name, t in seconds.items():
        print(
            f"{name:30s} {chunks / t:12.0f} chunks/s  {t * 1e3:8.3f} ms/batch"
            f"  speed-up of retime: {t / ours:7.1f}x"
        )


if __name__ == "__main__":
    main()
