"""Generative heads: optimisation-step time with M = 8 candidates against M = 1, and sampling.

    python benchmarks/generative_overhead.py [--batch 256] [--horizon 16] [--dims 14] [--steps 20]
        [--hidden 256] [--trunk 256] [--rows 5000] [--every 200] [--device cpu]

For each head (diffusion and flow, DiT denoiser of make_chunk_policy's default size, no
ratio head), the loss step (forward, backward, Adam) on batches drawn from ``--rows``
random rows is timed interleaved with ratios=[1.0], with 8 ratios scored every step (the
paper's), and with 8 ratios and a ScoreCache re-scoring a row once its errors are
``--every`` steps old (after ``--every`` + 2 rows / batch untimed steps, so that the cache
is in its steady state); the medians and their ratios to M = 1 are printed, with the
fraction of rows the cached step scored and how often a re-scored row's stale selection
was the fresh one (issue floor: <= 1.3). Then the latency of sampling one chunk (B = 1)
and a batch of 256 at 10 denoising steps.

The M = 8 step runs the denoiser on B x M chunks (once without autograd to score every
candidate, once with it on the selected one) while the encoder and trunk run once, so the
ratio falls as the encoder and trunk grow: --hidden/--trunk widen them (a vision encoder,
as in the paper's BAKU policies, is far heavier than this state MLP). ``--device cuda`` times
the same on a GPU (the rows held there too).
"""

import argparse

import torch
from tensordict import TensorDict
from timing import interleaved_medians, median_seconds

from autospeed_rl.modules import make_chunk_policy
from autospeed_rl.objectives import AutoSpeedLoss, ScoreCache

RATIOS = [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]


def make_step(head, ratios, args, *, every=None):
    torch.manual_seed(0)
    policy = make_chunk_policy(
        args.obs_dim,
        args.dims,
        args.horizon,
        head=head,
        num_steps=10,
        hidden=args.hidden,
        trunk_cells=tuple(args.trunk),
    ).to(args.device)  # before the loss: it keeps references to the policy's buffers
    cache = None if every is None else ScoreCache(args.rows, len(ratios), every=every)
    loss_fn = AutoSpeedLoss(policy, ratios=ratios, horizon=args.horizon, score_cache=cache)
    loss_fn.to(args.device)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=1e-4)
    data = TensorDict(
        {
            "observation": torch.randn(args.rows, args.obs_dim),
            ("autospeed", "candidates"): torch.randn(
                args.rows, len(ratios), args.horizon, args.dims
            ),
            "index": torch.arange(args.rows),
        },
        [args.rows],
        device=args.device,
    )
    rows = torch.Generator().manual_seed(1)  # every set-up draws the same batches
    losses = {}

    def step():
        batch = draw()
        losses.update(loss_fn(batch))
        losses["loss_policy"].backward()
        optimizer.step()
        optimizer.zero_grad()

    def draw():
        return data[torch.randint(args.rows, (args.batch,), generator=rows).to(args.device)]

    return step, policy, losses, loss_fn, draw


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--dims", type=int, default=14)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--hidden", type=int, default=256, help="encoder width")
    parser.add_argument("--trunk", type=int, nargs="+", default=[256], help="trunk hidden sizes")
    parser.add_argument("--rows", type=int, default=5000, help="rows the batches are drawn from")
    parser.add_argument("--every", type=int, default=200, help="the cache's re-scoring age")
    parser.add_argument("--device", default="cpu", help="where the steps run (cpu, cuda)")
    args = parser.parse_args()
    print(
        f"B={args.batch} H={args.horizon} D={args.dims} obs_dim={args.obs_dim} "
        f"steps={args.steps} hidden={args.hidden} trunk={args.trunk} device={args.device} "
        f"torch_threads={torch.get_num_threads()}"
    )
    for head in ("diffusion", "flow"):
        vanilla, policy, *_ = make_step(head, [1.0], args)
        autospeed, _, _, per_step, draw = make_step(head, RATIOS, args)
        cached, _, out, *_ = make_step(head, RATIOS, args, every=args.every)
        for _ in range(args.every + 2 * args.rows // args.batch):
            cached()
        before = float(out["stale_agreed"]), float(out["stale_compared"])
        medians = interleaved_medians(
            {"M=1": vanilla, "M=8": autospeed, "cached": cached}, args.steps, device=args.device
        )
        one, eight, kept = medians["M=1"], medians["M=8"], medians["cached"]
        agreed, compared = float(out["stale_agreed"]), float(out["stale_compared"])
        print(
            f"{head:9s} (DiT) step: M=1 {one * 1e3:8.1f} ms  M=8 {eight * 1e3:8.1f} ms "
            f"(ratio {eight / one:.3f})  M=8 cached every {args.every} {kept * 1e3:8.1f} ms "
            f"(ratio {kept / one:.3f}; last step scored {float(out['scored_fraction']):.3f} "
            f"of its rows; stale selections agreeing with fresh ones {agreed:.0f}/"
            f"{compared:.0f} = {agreed / max(compared, 1):.3f}, of which "
            f"{agreed - before[0]:.0f}/{compared - before[1]:.0f} in the timed steps)"
        )
        # the per-step criterion's own repeatability: one batch, two draws, the same weights
        with torch.no_grad():
            batch = draw()
            first, second = (per_step(batch)["selected_index"] for _ in range(2))
        print(
            f"{head:9s} (DiT) per-step selection, the same batch and weights under two draws: "
            f"{float((first == second).float().mean()):.3f} agree"
        )
        with torch.no_grad():
            for batch in (1, args.batch):
                td = TensorDict(
                    {"observation": torch.randn(batch, args.obs_dim)}, [batch], device=args.device
                )
                latency = median_seconds(
                    lambda td=td, policy=policy: policy(td.clone()), 10, device=args.device
                )
                print(
                    f"{head:9s} (DiT) sampling, 10 steps, B={batch:3d}: {latency * 1e3:8.2f} ms "
                    f"per call ({latency * 1e3 / batch:.3f} ms per chunk)"
                )


if __name__ == "__main__":
    main()
