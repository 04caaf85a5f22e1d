"""Optimisation-step time of a chunk policy under AutoSpeedLoss (M = 8) against vanilla (M = 1).

    python benchmarks/loss_overhead.py [--batch 256] [--horizon 16] [--dims 14] [--steps 60]
        [--ratio-detach] [--error-space action|unit|path] [--ratio-cells 128] [--device cpu]
        [--hidden 256] [--feature-dim 256] [--trunk 256]

One step = loss forward, backward and the recipes' optimiser step (``make_optimizer``: AdamW),
on a batch whose rows near their episode's end pad their candidates' tails, as real ones do.
Five set-ups, timed interleaved (one step each, in turn) so that machine noise hits all
alike: M = 1 (ratios=[1.0], vanilla) and M = 8, each without and with a ratio head of
``--ratio-cells`` hidden sizes (default: ``autospeed.ratio_cells``'s default), and M = 8 with a
linear ratio head (``autospeed.ratio_cells=[]``).
Printed: the median step times, the ratios M = 8 / M = 1 at equal modules (the cost of
selection) and each full method (M = 8 and its ratio head) against vanilla behaviour cloning
with none (issue floor: <= 1.15). ``--ratio-detach`` stops the ratio loss at the features, as
the Meta-World configs do; ``--error-space unit`` compares the first three dims as deltas at
unit speed, as they do.

In the action space three more set-ups time vanilla and the two full methods written in
plain torch (the policy's and the ratio head's own layers called on tensors, the masked
errors, the cost's arg-min over the feasible candidates, the selected candidate's MSE and the
ratio head's cross-entropy; no TensorDict, no checks, no diagnostics), under the same
optimiser: their ratios are what the arithmetic alone costs, the floor any implementation of
the loss could reach at these sizes. ``--device cuda`` times all of them on a GPU.
``--hidden``, ``--feature-dim`` and ``--trunk`` size the policy (``ChunkPolicy``'s defaults;
metaworld_mt10.yaml's policy is ``--hidden 512 --feature-dim 512 --trunk 512 512``): the
ratio head's share of the step falls as the policy grows.
"""

import argparse
import math

import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from tensordict import TensorDict
from timing import interleaved_medians

from autospeed_rl.config import AutoSpeedConfig
from autospeed_rl.errors import ERROR_SPACES
from autospeed_rl.makers import make_optimizer
from autospeed_rl.modules import ChunkPolicy, RatioHead
from autospeed_rl.objectives import AutoSpeedLoss

RATIOS = [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
# the dims compared as deltas outside the action space: a Meta-World arm's xyz
DELTA_DIMS = [0, 1, 2]
OPTIMIZER_CONFIG = OmegaConf.create({"train": {"lr": 1e-4}})


def make_batch(ratios, args):
    """A batch of ``args.batch`` rows and their candidates at ``ratios``."""
    torch.manual_seed(1)
    # As in a real batch, the rows close to their episode's end (a fifth: episodes of about
    # 200 steps, the fastest candidate reaching 2.2 H ahead) pad their candidates' tails.
    remaining = torch.randint(1, int(max(RATIOS) * args.horizon) + 1, (args.batch, 1))
    valid_steps = (remaining / torch.tensor(ratios)).floor().clamp(max=args.horizon)
    valid_steps = torch.where(torch.rand(args.batch, 1) < 0.2, valid_steps, args.horizon)
    data = TensorDict(
        {
            "observation": torch.randn(args.batch, args.obs_dim),
            ("autospeed", "candidates"): torch.randn(
                args.batch, len(ratios), args.horizon, args.dims
            ),
            ("autospeed", "candidates_is_pad"): torch.arange(args.horizon)
            >= valid_steps.unsqueeze(-1),
            ("autospeed", "feasible"): valid_steps > 0,
        },
        [args.batch],
    )
    return data


def chunk_policy(args):
    return ChunkPolicy(
        args.obs_dim,
        args.dims,
        args.horizon,
        hidden=args.hidden,
        feature_dim=args.feature_dim,
        trunk_cells=tuple(args.trunk),
    )


def make_step(ratios, head_cells, args, detach):
    torch.manual_seed(0)
    # on the device before the loss: it keeps references to the policy's buffers
    policy = chunk_policy(args).to(args.device)
    head = (
        None
        if head_cells is None
        else RatioHead(policy.feature_dim, ratios, num_cells=head_cells).to(args.device)
    )
    loss_fn = AutoSpeedLoss(
        policy,
        head,
        ratios=ratios,
        horizon=args.horizon,
        ratio_detach=detach,
        error_space=args.error_space,
        delta_dims=None if args.error_space == "action" else DELTA_DIMS,
    ).to(args.device)
    optimizer = make_optimizer(OPTIMIZER_CONFIG, loss_fn)
    data = make_batch(ratios, args).to(args.device)

    def step():
        losses = loss_fn(data)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        total.backward()
        optimizer.step()
        optimizer.zero_grad()

    return step


def make_plain_step(ratios, head_cells, args, detach):
    """The step of :func:`make_step` (action space) in plain torch, on the same modules."""
    torch.manual_seed(0)
    policy = chunk_policy(args)
    head = (
        None
        if head_cells is None
        else RatioHead(policy.feature_dim, ratios, num_cells=head_cells).module.mlp
    )
    modules = torch.nn.ModuleList([policy] + ([] if head is None else [head])).to(args.device)
    optimizer = make_optimizer(OPTIMIZER_CONFIG, modules)  # it reads only .parameters()
    data = make_batch(ratios, args).to(args.device)
    observation = data["observation"]
    candidates = data["autospeed", "candidates"]
    pad = data["autospeed", "candidates_is_pad"]
    infeasible = ~data["autospeed", "feasible"]
    divisor = torch.tensor([math.log(args.horizon * r) for r in ratios], device=args.device)
    dims_sum = torch.ones(args.dims, device=args.device)

    def masked_mse(errors, pad):  # [B, M, H, D], [B, M, H] -> [B, M]
        # squared in place out of autograd, as the loss does: no second buffer of B x M x H x D
        squared = errors.square() if errors.requires_grad else errors.square_()
        per_step = squared @ dims_sum
        valid = (~pad).sum(-1).clamp_min(1) * args.dims
        return per_step.masked_fill(pad, 0.0).sum(-1) / valid

    def step():
        features = policy.trunk(policy.encoder(observation))
        chunk = policy.head(features)
        with torch.no_grad():
            cost = masked_mse(chunk.unsqueeze(1) - candidates, pad) / divisor
            index = cost.masked_fill(infeasible, math.inf).argmin(-1)
        rows = torch.arange(len(index), device=args.device)
        target, target_pad = candidates[rows, index], pad[rows, index]
        total = masked_mse((chunk - target).unsqueeze(1), target_pad.unsqueeze(1)).mean()
        if head is not None:
            logits = head(features.detach() if detach else features)
            total = total + F.cross_entropy(logits, index)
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
    parser.add_argument("--ratio-detach", action="store_true")
    parser.add_argument("--error-space", choices=ERROR_SPACES, default="action")
    parser.add_argument("--ratio-cells", type=int, nargs="*", default=AutoSpeedConfig().ratio_cells)
    parser.add_argument("--device", default="cpu", help="where the steps run (cpu, cuda)")
    parser.add_argument("--hidden", type=int, default=256, help="the state encoder's width")
    parser.add_argument("--feature-dim", type=int, default=256, help="the features' size")
    parser.add_argument("--trunk", type=int, nargs="+", default=[256], help="trunk hidden sizes")
    args = parser.parse_args()

    # the ratio head's hidden sizes: none for vanilla, the chosen head, a linear one
    heads = {"no": None, "chosen": tuple(args.ratio_cells), "linear": ()}
    names = {
        "no": "no ratio head",
        "chosen": f"ratio head {list(args.ratio_cells)}",
        "linear": "linear ratio head",
    }
    setups = [(1, "no"), (8, "no"), (1, "chosen"), (8, "chosen"), (8, "linear")]
    methods = {
        (m, head): make_step(
            [1.0] if m == 1 else RATIOS, heads[head], args, detach=args.ratio_detach
        )
        for m, head in setups
    }
    plain = args.error_space == "action"
    if plain:  # the same steps in plain torch: vanilla and the full method
        for m, head in ((1, "no"), (8, "chosen"), (8, "linear")):
            ratios = [1.0] if m == 1 else RATIOS
            methods["plain", m, head] = make_plain_step(
                ratios, heads[head], args, detach=args.ratio_detach
            )
    medians = interleaved_medians(methods, args.steps, warmup=5, device=args.device)

    print(
        f"B={args.batch} H={args.horizon} D={args.dims} obs_dim={args.obs_dim} "
        f"steps={args.steps} ratio_detach={args.ratio_detach} error_space={args.error_space} "
        f"hidden={args.hidden} feature_dim={args.feature_dim} trunk={args.trunk} "
        f"device={args.device} torch_threads={torch.get_num_threads()}"
    )
    for setup, median in medians.items():
        *plain_torch, m, head = setup
        label = f"{'plain torch ' if plain_torch else ''}M={m}, {names[head]}"
        print(f"{label:38s} {median * 1e3:8.3f} ms/step (median)")
    for head in ("no", "chosen"):
        ratio = medians[8, head] / medians[1, head]
        print(f"selection overhead M=8 / M=1, {names[head]}: {ratio:.3f}")
    for head in ("chosen", "linear"):
        whole = medians[8, head] / medians[1, "no"]
        print(f"autospeed (M=8 + {names[head]}) / vanilla (M=1, no head): {whole:.3f}")
    if plain:
        for head in ("chosen", "linear"):
            whole = medians["plain", 8, head] / medians["plain", 1, "no"]
            print(f"plain torch: M=8 + {names[head]} / M=1, no head: {whole:.3f}")


if __name__ == "__main__":
    main()
