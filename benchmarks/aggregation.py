"""Per-step overhead of NonlinearTemporalAggregation on a TorchRL env.

    python benchmarks/aggregation.py [--horizon 16] [--dims 14] [--steps 2000]

The same PointMassEnv is stepped bare (one action per step) and through
TransformedEnv(env, NonlinearTemporalAggregation(H)) with a new chunk and ratio every step
(the most work NTA does: a full ring of 4 H chunks once warm), interleaved, for B = 1 and
B = 16. Printed: median microseconds per step of each and the overhead (issue 18's floor:
<= 0.15 ms per step at B = 1).
"""

import argparse
import statistics
import time

import torch
from torchrl.envs import TransformedEnv

from autospeed_rl.envs import PointMassEnv
from autospeed_rl.transforms import NonlinearTemporalAggregation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--dims", type=int, default=14)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    print(
        f"H={args.horizon} D={args.dims} steps={args.steps} torch_threads={torch.get_num_threads()}"
    )

    for batch in (1, 16):
        shape = (batch,) if batch > 1 else ()

        bare, base = (
            PointMassEnv(args.dims, batch_size=shape, max_steps=10**9, end_on_success=False)
            for _ in range(2)
        )
        nta = TransformedEnv(base, NonlinearTemporalAggregation(args.horizon))
        bare_td, nta_td = bare.reset(), nta.reset()
        actions = 0.5 * torch.rand(64, *shape, args.dims)
        chunks = 0.5 * torch.rand(64, *shape, args.horizon, args.dims)
        ratios = 0.8 + torch.rand(64, *shape, 1)
        times = {"bare": [], "nta": []}
        for step in range(args.steps + 8 * args.horizon):  # the first 4 H fill the ring
            i = step % 64
            bare_td.set("action", actions[i])
            start = time.perf_counter()
            bare.step(bare_td)
            elapsed_bare = time.perf_counter() - start
            nta_td.set(("vla_action", "chunk"), chunks[i]).set(("autospeed", "ratio"), ratios[i])
            start = time.perf_counter()
            nta.step(nta_td)
            elapsed_nta = time.perf_counter() - start
            if step >= 8 * args.horizon:
                times["bare"].append(elapsed_bare)
                times["nta"].append(elapsed_nta)
        bare_us = statistics.median(times["bare"]) * 1e6
        nta_us = statistics.median(times["nta"]) * 1e6
        print(
            f"B={batch:3d}  bare step {bare_us:8.1f} us   NTA step {nta_us:8.1f} us   "
            f"overhead {(nta_us - bare_us) / 1e3:.3f} ms/step"
        )


if __name__ == "__main__":
    main()
