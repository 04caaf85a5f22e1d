"""AutoSpeed's training step per head at the committed configs' sizes: eager, compiled, bf16.

    python benchmarks/train_step.py [--heads mlp flow diffusion act] [--steps 6]
        [--variants eager compiled bf16] [--device cpu] [--profile] [--set key=value ...]

Each head is built as ``recipes/train.py`` builds it (``makers``: the policy, its ratio head,
the loss and the optimiser): ``mlp``, ``flow`` and ``diffusion`` from metaworld_mt10.yaml
(a 512-wide trunk, the DiT denoiser, batches of 256, M = 8), ``act`` from
aloha_transfer_cube.yaml (batches of 64, M = 5). Its batches are sampled from demonstrations
collected for the benchmark, one per task in a temporary folder: a step's time depends on
the batch, not on how many demonstrations it is drawn from. ``--set`` overrides every
config (``--set train.batch_size=16`` for a quick look).

One step = the loss's forward in its select stage (the paper's, most of training), the
backward and the optimiser's step, under each variant: ``eager`` (fp32, today's path),
``compiled`` (``train.compile``: :func:`autospeed_rl.acceleration.compile_policy`) and
``bf16`` (``train.precision=bf16``), timed interleaved (one step each, in turn) so that
machine noise hits all alike. Printed per head: the median step time of each variant and its
ratio to eager, the compile time (the first compiled step less an eager one), how often
bf16 selects another candidate than fp32 on the same batches, weights and draws, and the
policy's forward at batch 1 (what an evaluation step asks of the model), eager and
compiled. ``--profile`` adds the eager step's top operators by self time. ``--weights`` starts
every variant from a trained AutoSpeed checkpoint of the one head given (its config's
sizes): untrained weights predict nearly the same chunk for every row, and bf16's
agreement with fp32 says more on a trained policy's errors.
"""

import argparse
import itertools
import statistics
import tempfile
import time
from pathlib import Path

import torch
from timing import interleaved_medians

from autospeed_rl.acceleration import autocast, compile_policy
from autospeed_rl.checkpoint import read_checkpoint
from autospeed_rl.config import make_config
from autospeed_rl.makers import (
    candidate_bounds,
    image_statistics,
    make_demonstrations,
    make_loss,
    make_optimizer,
    make_policy,
    make_training_buffer,
    policy_cameras,
    speed_spec,
)
from autospeed_rl.modules import observation_stats

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs"
HEADS = {  # the config each head is timed at, and what makes it that head
    "mlp": ("metaworld_mt10.yaml", ["model.head=mlp"]),
    "flow": ("metaworld_mt10.yaml", ["model.head=flow"]),
    "diffusion": ("metaworld_mt10.yaml", ["model.head=diffusion"]),
    "act": ("aloha_transfer_cube.yaml", []),
}
VARIANTS = ("eager", "compiled", "bf16")
AGREEMENT_BATCHES = 4

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--heads", nargs="+", choices=list(HEADS), default=list(HEADS))
parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
parser.add_argument("--steps", type=int, default=6, help="timed steps per variant")
parser.add_argument("--device", default="cpu")
parser.add_argument("--profile", action="store_true")
parser.add_argument("--weights", help="a trained AutoSpeed checkpoint of the one head given")
parser.add_argument("--set", nargs="*", default=[], dest="overrides", metavar="KEY=VALUE")
args = parser.parse_args()
if args.weights and len(args.heads) != 1:
    parser.error(f"--weights are one head's: give that head alone, got --heads {args.heads}.")
device = torch.device(args.device)
trained = read_checkpoint(args.weights) if args.weights else None


def build(cfg, rows, meta, spec, buffer, *, compiled):
    """A fresh policy, loss and optimiser of ``cfg`` (the same weights every time)."""
    torch.manual_seed(cfg.seed)
    loc, scale = observation_stats(rows["observation"])
    policy, ratio_head = make_policy(cfg, meta, spec, loc, scale, image_statistics(cfg, rows, meta))
    if trained is not None:
        policy.load_state_dict(trained["policy"])
        ratio_head.load_state_dict(trained["ratio_head"])
    policy.to(device)  # before the loss, as train.py does
    if ratio_head is not None:
        ratio_head.to(device)
    if compiled:
        compile_policy(policy)
    loss_fn = make_loss(cfg, policy, ratio_head, spec, num_rows=len(buffer)).to(device)
    loss_fn.stage = "select"
    return policy, loss_fn, make_optimizer(cfg, loss_fn)


def train_step(loss_fn, optimizer, batches, precision):
    def step():
        with autocast(precision, device):
            losses = loss_fn(next(batches))
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()

    return step


def selection_agreement(loss_fn, buffer):
    """The fraction of rows whose bf16 selection is fp32's (same batch, weights and draw)."""
    agreed = total = 0
    with torch.no_grad():
        for i in range(AGREEMENT_BATCHES):
            batch = buffer.sample().to(device)
            picks = []
            for precision in ("fp32", "bf16"):
                torch.manual_seed(i)  # a generative head's draw: the same for both
                with autocast(precision, device):
                    picks.append(loss_fn(batch)["selected_index"])
            agreed += int((picks[0] == picks[1]).sum())
            total += picks[0].numel()
    return agreed / total


def forward_ms(policy, batch):
    """The policy's forward at batch 1 in eval mode, milliseconds (median of 20)."""
    policy.eval()
    one = batch[:1].select(*policy.in_keys).clone()
    with torch.no_grad():
        policy(one.clone())  # compiles, where it does
        times = []
        for _ in range(20):
            start = time.perf_counter()
            policy(one.clone())
            times.append(time.perf_counter() - start)
    policy.train()
    return 1e3 * statistics.median(times)


def benchmark(head):
    config, head_overrides = HEADS[head]
    with tempfile.TemporaryDirectory() as data_dir:
        cfg = make_config(
            CONFIGS / config,
            [*head_overrides, "method=autospeed", f"data.dir={data_dir}", "data.num_demos=1",
             "progress=false", *args.overrides],
        )  # fmt: skip
        rows, meta = make_demonstrations(cfg)
        spec = speed_spec(cfg, meta, "autospeed")
        buffer = make_training_buffer(
            rows, spec, cfg.train.batch_size, cameras=policy_cameras(cfg, meta),
            out_of_bounds=candidate_bounds(cfg, "autospeed"),
        )  # fmt: skip
        batches = [buffer.sample().to(device) for _ in range(8)]
        models = {
            v: build(cfg, rows, meta, spec, buffer, compiled=v == "compiled") for v in args.variants
        }
        steps = {
            v: train_step(
                loss_fn, optimizer, itertools.cycle(batches), "bf16" if v == "bf16" else "fp32"
            )
            for v, (_, loss_fn, optimizer) in models.items()
        }
        first_compiled = None
        if "compiled" in steps:  # its first step compiles (the warm-up round would hide it)
            start = time.perf_counter()
            steps["compiled"]()
            first_compiled = time.perf_counter() - start
        medians = interleaved_medians(steps, args.steps, device=device)

        print(
            f"\n{head} ({config}, batch {cfg.train.batch_size}, M = {len(spec.ratios)}, "
            f"H = {spec.horizon}, {args.steps} steps on {device}):"
        )
        for variant, seconds in medians.items():
            ratio = seconds / medians["eager"] if "eager" in medians else float("nan")
            print(f"  {variant:<9} {1e3 * seconds:9.1f} ms a step  ({ratio:.3f} x eager)")
        if first_compiled is not None:
            print(
                f"  compile: {first_compiled - medians['compiled']:.1f} s (the first step less one)"
            )
        if "bf16" in models:
            agreement = selection_agreement(models["bf16"][1], buffer)
            print(f"  bf16 selects fp32's candidate for {agreement:.3f} of the rows")
        forwards = {
            v: forward_ms(models[v][0], batches[0]) for v in ("eager", "compiled") if v in models
        }
        print(
            "  policy forward at batch 1: "
            + ", ".join(f"{v} {ms:.2f} ms" for v, ms in forwards.items())
        )
        if args.profile and "eager" in steps:
            with torch.profiler.profile() as profile:
                for _ in range(2):
                    steps["eager"]()
            print(profile.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


for head in args.heads:
    benchmark(head)
