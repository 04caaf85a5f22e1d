"""Retiming demo: one demonstration replayed at several speeds by DCT retiming.

    python recipes/retiming_demo.py [--out-dir out/demo] [--ratios 0.6 1.0 1.4 2.0]

A reach-then-insert demonstration (a fast free-space reach, a slow precise insertion, a
gripper that closes on the way) is cut into a future window at one step and retimed at each
speed ratio, twice: as absolute positions (joint-position control) and as per-step deltas
(end-effector delta control, retimed as a path). It prints what each candidate covers in H
steps and plots both kinds to a PNG.
"""

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from autospeed_rl.retiming import retime, window_length

# ---- config ---------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out-dir", type=Path, default=Path("out/demo"))
parser.add_argument("--ratios", type=float, nargs="+", default=[0.6, 1.0, 1.4, 2.0])
parser.add_argument("--horizon", type=int, default=16)
parser.add_argument("--start", type=int, default=10, help="the step whose future is retimed")
args = parser.parse_args()

# ---- a demonstration: x moves fast then slows into the insertion, z descends late ---------
steps = 120
s = torch.linspace(0, 1, steps, dtype=torch.float64)
x = torch.tanh(6 * s) * 0.3  # fast reach, saturating: the precise stage moves little
z = 0.2 - 0.15 * torch.sigmoid(30 * (s - 0.5))  # the insertion descent
gripper = torch.where(s < 0.3, 1.0, -1.0).to(torch.float64)  # absolute even in a delta arm
positions = torch.stack([x, z, gripper], dim=-1)  # [T, 3]
deltas = torch.diff(positions[:, :2], dim=0, prepend=positions[:1, :2])  # [T, 2]

# ---- retime the future window at each ratio ------------------------------------------------
ratios = args.ratios
length = max(window_length(args.horizon, ratios, delta=d) for d in (False, True))
window = positions[args.start : args.start + length]
delta_window = torch.cat([deltas[args.start : args.start + length], window[:, 2:]], dim=-1)
absolute = retime(window, ratios, args.horizon)  # [M, H, 3]
delta = retime(delta_window, ratios, args.horizon, delta_dims=[0, 1])  # [M, H, 3]

print(f"window H0={length} from step {args.start}, horizon H={args.horizon}")
print(f"{'ratio':>6} {'x after H (abs)':>16} {'x covered (delta)':>18} {'gripper at H-1':>15}")
for m, r in enumerate(ratios):
    covered = delta[m, :, 0].sum().item()
    print(
        f"{r:6.2f} {absolute[m, -1, 0].item():16.4f} {covered:18.4f} "
        f"{absolute[m, -1, 2].item():15.3f}"
    )
truth = [positions[args.start + round((args.horizon - 1) * r), 0].item() for r in ratios]
print("demonstration x at step start + (H-1) r, rounded:", [round(v, 4) for v in truth])

# ---- plot ------------------------------------------------------------------------------------
args.out_dir.mkdir(parents=True, exist_ok=True)
fig, axes = plt.subplots(1, 3, figsize=(15, 4))
t_demo = torch.arange(length)
axes[1].plot(t_demo, window[:, 0], "k.", label="demonstration window")
axes[2].plot(t_demo + 1, torch.cumsum(delta_window[:, 0], 0), "k.", label="demonstration path")
for m, r in enumerate(ratios):
    t = torch.arange(args.horizon) * r  # where in demonstration time each candidate step lands
    axes[0].plot(absolute[m, :, 0], "-o", ms=3, label=f"r={r:g}")
    axes[1].plot(t, absolute[m, :, 0], "-o", ms=3, label=f"r={r:g}")
    axes[2].plot(t + r, torch.cumsum(delta[m, :, 0], 0), "-o", ms=3, label=f"r={r:g}")
axes[0].set(title="candidates: faster ratios get further", xlabel="control step i", ylabel="x")
axes[1].set(title="absolute dims: A~ = B(r) DCT(A)", xlabel="demonstration step", ylabel="x")
axes[2].set(title="delta dims: the path, retimed", xlabel="demonstration step", ylabel="x path")
for ax in axes:
    ax.legend(fontsize=8)
fig.tight_layout()
png = args.out_dir / "retiming_demo.png"
fig.savefig(png, dpi=120)
print(f"wrote {png}")
