"""Optimisation-step time of a chunk policy under AutoSpeedLoss (M = 8) against vanilla (M = 1).

    python benchmarks/loss_overhead.py [--batch 256] [--horizon 16] [--dims 14] [--steps 60]

One step = loss forward, backward and an Adam step. Four set-ups, timed interleaved (one
step each, in turn) so that machine noise hits all alike: M = 1 (ratios=[1.0], vanilla) and
M = 8, each without and with a ratio head. Printed: the median step times and the ratios
M = 8 / M = 1 at equal modules (the cost of selection; issue floor: <= 1.10) and AutoSpeed
with its ratio head against vanilla behaviour cloning with none (the whole method's cost).
"""

import argparse

import torch
from tensordict import TensorDict
from timing import interleaved_medians

from autospeed_rl.modules import ChunkPolicy, RatioHead
from autospeed_rl.objectives import AutoSpeedLoss


def make_step(ratios, batch, obs_dim, horizon, dims, with_head):
    torch.manual_seed(0)
    policy = ChunkPolicy(obs_dim, dims, horizon)
    head = RatioHead(policy.feature_dim, ratios) if with_head else None
    loss_fn = AutoSpeedLoss(policy, head, ratios=ratios, horizon=horizon)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-4)
    data = TensorDict(
        {
            "observation": torch.randn(batch, obs_dim),
            ("autospeed", "candidates"): torch.randn(batch, len(ratios), horizon, dims),
            ("autospeed", "candidates_is_pad"): torch.zeros(batch, len(ratios), horizon).bool(),
            ("autospeed", "feasible"): torch.ones(batch, len(ratios)).bool(),
        },
        [batch],
    )

    def step():
        losses = loss_fn(data)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        total.backward()
        optimizer.step()
        optimizer.zero_grad()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--dims", type=int, default=14)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()

    sizes = (args.batch, args.obs_dim, args.horizon, args.dims)
    ratios = [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
    methods = {
        (m, head): make_step([1.0] if m == 1 else ratios, *sizes, with_head=head)
        for head in (False, True)
        for m in (1, 8)
    }
    medians = interleaved_medians(methods, args.steps, warmup=5)

    print(
        f"B={args.batch} H={args.horizon} D={args.dims} obs_dim={args.obs_dim} "
        f"steps={args.steps} torch_threads={torch.get_num_threads()}"
    )
    for (m, head), median in medians.items():
        label = f"M={m}, {'with' if head else 'no'} ratio head"
        print(f"{label:26s} {median * 1e3:8.3f} ms/step (median)")
    for head in (False, True):
        ratio = medians[8, head] / medians[1, head]
        print(f"selection overhead M=8 / M=1, {'with' if head else 'no'} ratio head: {ratio:.3f}")
    whole = medians[8, True] / medians[1, False]
    print(f"autospeed (M=8 + ratio head) / vanilla (M=1, no head): {whole:.3f}")


if __name__ == "__main__":
    main()
