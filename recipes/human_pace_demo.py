"""Human pace demo: one Meta-World demonstration at the human pace against the expert's.

    python recipes/human_pace_demo.py [--out-dir out/human_pace] [--task drawer-close-v3]

Records the scripted expert at full speed and at the human pace (``pace_model: human``:
a cruise pace per episode, slower near contact, pauses and corrective motions there; see
:mod:`autospeed_rl.data.metaworld_demos`) from the same initial state, prints their lengths
and hand speeds by stage, and plots the hand speed of both over time with the near-contact
steps shaded.
"""

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from autospeed_rl.data import DemoSettings, collect_metaworld, load_demonstrations
from autospeed_rl.data.metaworld_demos import hand_position
from autospeed_rl.report import stage_speed

# ---- config ---------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out-dir", type=Path, default=Path("out/human_pace"))
parser.add_argument("--task", default="drawer-close-v3")
parser.add_argument("--seed", type=int, default=0, help="the demonstrations' seed")
args = parser.parse_args()

# ---- the same first attempt, at each pace -------------------------------------------------
paces = {"expert (pace none)": ("none", 1.0), "human pace": ("human", 0.15)}
demos = {}
for label, (model, pace_min) in paces.items():
    settings = DemoSettings((args.task,), 1, model, pace_min, seed=args.seed)
    rows, _ = load_demonstrations(collect_metaworld(settings, args.out_dir / model))
    hand = hand_position(rows["observation"]).double().numpy()
    speed = np.linalg.norm(np.diff(hand, axis=0), axis=-1)  # one episode: no boundary
    demos[label] = (speed, rows["stage"][:-1].numpy(), rows["pause"][:-1].numpy())
    by_stage = stage_speed(*demos[label][:2])
    print(
        f"{label:>18}: {len(rows)} steps, hand speed {by_stage['free'] * 1000:.2f} mm/step in "
        f"free motion, {by_stage['contact'] * 1000:.2f} near contact"
    )

# ---- plot ----------------------------------------------------------------------------------
fig, axes = plt.subplots(len(demos), 1, figsize=(9, 5), sharex=True, sharey=True)
for ax, (label, (speed, stage, pause)) in zip(axes, demos.items(), strict=True):
    steps = np.arange(len(speed))
    ax.fill_between(steps, 0, 1, where=stage == 1, color="orange", alpha=0.25,
                    transform=ax.get_xaxis_transform(), label="near contact")  # fmt: skip
    ax.fill_between(steps, 0, 1, where=pause, color="grey", alpha=0.35,
                    transform=ax.get_xaxis_transform(), label="pause")  # fmt: skip
    ax.plot(steps, speed * 1000, color="tab:blue", label="hand speed")
    ax.set(title=f"{args.task}: {label}", ylabel="mm / step")
    ax.legend(loc="upper right", fontsize=7)
axes[-1].set_xlabel("control step")
fig.tight_layout()
args.out_dir.mkdir(parents=True, exist_ok=True)
fig.savefig(args.out_dir / "hand_speed.png", dpi=110)
print(f"wrote {args.out_dir / 'hand_speed.png'}")
