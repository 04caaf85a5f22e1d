"""How fast the demonstrations can be replayed within the action bounds, per stage.

    python recipes/feasible_speed.py --config recipes/configs/metaworld_quick.yaml \
        [--ratios 0.8 1.0 ... 6.0] [key=value ...]

For every demonstration step, the largest ratio ``r`` of ``--ratios`` such that the step's
future, retimed at ``r`` and at every smaller ratio of the grid, stays within the action
bounds (:class:`~autospeed_rl.transforms.SpeedCandidates`' feasibility, the rule that
``autospeed.out_of_bounds=infeasible`` trains under): the room a ratio set can use there.
Prints its quantiles per stage (0 free motion, 1 near contact, where the data records
stages) and over all steps. A ratio set whose top is above what most steps allow is cut by
the bounds, not by the cost; a top below it leaves that room unused. As in training, only a
candidate's valid steps count: near an episode's end a fast candidate is mostly padding, and
feasible. Reads the config's demonstrations (a scripted source collects them first, as
``train.py`` does); writes nothing else.
"""

import argparse

import numpy as np
import torch
from torchrl.envs.transforms import ActionChunkTransform

from autospeed_rl.config import make_config
from autospeed_rl.keys import FEASIBLE_KEY
from autospeed_rl.makers import make_demonstrations
from autospeed_rl.spec import SpeedSpec
from autospeed_rl.transforms import SpeedCandidates

QUANTILES = (10, 25, 50, 75, 90)

# ---- config ----------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--config", required=True)
parser.add_argument("--ratios", type=float, nargs="+", default=np.arange(0.8, 6.01, 0.2).round(1))
parser.add_argument("overrides", nargs="*")
args = parser.parse_args()
try:
    cfg = make_config(args.config, args.overrides)
except ValueError as error:
    parser.error(str(error))
ratios = sorted(float(r) for r in args.ratios)
if 1.0 not in ratios or len(set(ratios)) != len(ratios):
    # the ratio closest to 1 is kept feasible whatever it asks: it must be the demonstration
    parser.error(f"--ratios must be distinct and hold 1.0, got {ratios}.")

# ---- each step's future at every ratio of the grid ---------------------------------------
rows, meta = make_demonstrations(cfg)
spec = SpeedSpec.from_meta(meta, ratios=ratios, horizon=cfg.model.horizon)
candidates = SpeedCandidates.from_spec(spec)
flat = rows.select("action", ("next", "done")).unsqueeze(0)
windows = ActionChunkTransform(candidates.window_length)(flat).squeeze(0)
feasible = candidates(windows.select(("vla_action", "chunk"), "action_is_pad"))[FEASIBLE_KEY]

# ---- the largest ratio feasible together with every smaller one, per stage -----------------
prefix = feasible.long().cumprod(dim=-1).bool()  # feasible up to here along the sorted grid
top = (torch.tensor(ratios) * prefix).amax(dim=-1).numpy()
groups = {"all steps": np.ones(len(top), dtype=bool)}
if "stage" in rows.keys():
    stage = rows["stage"].reshape(-1).numpy()
    groups = {"free motion": stage == 0, "near contact": stage == 1, **groups}
print(f"largest feasible ratio on the grid {ratios[0]:g}..{ratios[-1]:g} ({len(ratios)} ratios)")
print("| steps | count | " + " | ".join(f"p{q}" for q in QUANTILES) + " |")
print("|---|---|" + "---|" * len(QUANTILES))
for name, chosen in groups.items():
    values = np.percentile(top[chosen], QUANTILES) if chosen.any() else [np.nan] * len(QUANTILES)
    print(f"| {name} | {chosen.sum()} | " + " | ".join(f"{v:.1f}" for v in values) + " |")
