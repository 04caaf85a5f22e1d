"""How often a trained checkpoint's per-step selection agrees with itself under new draws.

    python benchmarks/selection_agreement.py out/flow/unit/autospeed/checkpoint.pt [--rows 4096]
        [--draws 3] [--seed 0]

A generative head scores each candidate on one random noise and time, so scoring the same
rows twice need not select the same candidate; a ScoreCache's ``stale_agreed`` /
``stale_compared`` (stored errors against fresh ones) is to be read against this. The
checkpoint's loss (its run's config, per-step scoring, the "select" stage) scores ``--rows``
rows of its training data ``--draws`` times; printed: the fraction of rows whose selection
in each later draw equals the first draw's, and the fraction within one ratio of it.
"""

import argparse

import torch

from autospeed_rl.checkpoint import load_checkpoint
from autospeed_rl.makers import make_demonstrations, make_loss, make_training_buffer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--rows", type=int, default=4096)
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="draws the rows and the noise")
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    checkpoint = load_checkpoint(args.checkpoint)
    cfg = checkpoint.config
    cfg.autospeed.rescore_every = None  # per-step scoring: every draw scores every row
    rows, _ = make_demonstrations(cfg)
    batch = make_training_buffer(rows, checkpoint.spec, args.rows).sample()
    loss_fn = make_loss(cfg, checkpoint.policy, checkpoint.ratio_head, checkpoint.spec)
    loss_fn.stage = "select"
    with torch.no_grad():
        picks = [loss_fn(batch)["selected_index"] for _ in range(args.draws)]
    print(f"{args.checkpoint}: {args.rows} rows, {args.draws} draws")
    for draw, pick in enumerate(picks[1:], start=2):
        same = (pick == picks[0]).float().mean().item()
        near = ((pick - picks[0]).abs() <= 1).float().mean().item()
        print(f"draw {draw} against draw 1: same candidate {same:.3f}, within one ratio {near:.3f}")


if __name__ == "__main__":
    main()
