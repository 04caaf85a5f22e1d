"""Generative heads: optimisation-step time with M = 8 candidates against M = 1, and sampling.

    python benchmarks/generative_overhead.py [--batch 256] [--horizon 16] [--dims 14] [--steps 20]
        [--hidden 256] [--trunk 256]

For each head (diffusion and flow, DiT denoiser of make_chunk_policy's default size, no
ratio head), the loss step (forward, backward, Adam) with ratios=[1.0] and with 8 ratios
are timed interleaved on the same batch; the medians and their ratio are printed (issue
floor: <= 1.5 for the DiT head). Then the latency of sampling one chunk (B = 1) and a batch
of 256 at 10 denoising steps.

The M = 8 step runs the denoiser on B x M chunks (once without autograd to score every
candidate, once with it on the selected one) while the encoder and trunk run once, so the
ratio falls as the encoder and trunk grow: --hidden/--trunk widen them (a vision encoder,
as in the paper's BAKU policies, is far heavier than this state MLP).
"""

import argparse

import torch
from tensordict import TensorDict
from timing import interleaved_medians, median_seconds

from autospeed_rl.modules import make_chunk_policy
from autospeed_rl.objectives import AutoSpeedLoss

RATIOS = [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]


def make_step(head, ratios, args):
    torch.manual_seed(0)
    policy = make_chunk_policy(
        args.obs_dim,
        args.dims,
        args.horizon,
        head=head,
        num_steps=10,
        hidden=args.hidden,
        trunk_cells=tuple(args.trunk),
    )
    loss_fn = AutoSpeedLoss(policy, ratios=ratios, horizon=args.horizon)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-4)
    data = TensorDict(
        {
            "observation": torch.randn(args.batch, args.obs_dim),
            ("autospeed", "candidates"): torch.randn(
                args.batch, len(ratios), args.horizon, args.dims
            ),
        },
        [args.batch],
    )

    def step():
        loss_fn(data)["loss_policy"].backward()
        optimizer.step()
        optimizer.zero_grad()

    return step, policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--dims", type=int, default=14)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--hidden", type=int, default=256, help="encoder width")
    parser.add_argument("--trunk", type=int, nargs="+", default=[256], help="trunk hidden sizes")
    args = parser.parse_args()
    print(
        f"B={args.batch} H={args.horizon} D={args.dims} obs_dim={args.obs_dim} "
        f"steps={args.steps} hidden={args.hidden} trunk={args.trunk} "
        f"torch_threads={torch.get_num_threads()}"
    )
    for head in ("diffusion", "flow"):
        vanilla, policy = make_step(head, [1.0], args)
        autospeed, _ = make_step(head, RATIOS, args)
        medians = interleaved_medians({"M=1": vanilla, "M=8": autospeed}, args.steps)
        one, eight = medians["M=1"], medians["M=8"]
        print(
            f"{head:9s} (DiT) step: M=1 {one * 1e3:8.1f} ms  M=8 {eight * 1e3:8.1f} ms  "
            f"ratio {eight / one:.3f}"
        )
        with torch.no_grad():
            for batch in (1, args.batch):
                td = TensorDict({"observation": torch.randn(batch, args.obs_dim)}, [batch])
                latency = median_seconds(lambda td=td, policy=policy: policy(td.clone()), 10)
                print(
                    f"{head:9s} (DiT) sampling, 10 steps, B={batch:3d}: {latency * 1e3:8.2f} ms "
                    f"per call ({latency * 1e3 / batch:.3f} ms per chunk)"
                )


if __name__ == "__main__":
    main()
