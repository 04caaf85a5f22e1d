"""What a trained AutoSpeed run's ratio head reads on its own demonstrations, per stage.

    python recipes/ratio_head.py --config recipes/configs/aloha_insertion.yaml \
        out_dir=RUNS data.dir=DATA [key=value ...]

Reads ``<out_dir>/autospeed/checkpoint.pt`` and the demonstrations of ``data.dir`` (the ones
the run trained on), runs the policy and its ratio head on every demonstration step (open
loop: the states the demonstrations visited, not the ones the policy visits), reads the ratio
with the run's ``execution.ratio_rule``, and prints its mean and quantiles per stage (0 free
motion, 1 near contact) beside the training selection the run logged at its last step
(``selected_ratio_free`` / ``selected_ratio_contact``). Set beside an evaluation's executed
ratio per stage (the compare report's "its ratio head asked for"), it tells where a stage
signal was lost: in training (the selection), in the head's fit of it (the demonstrations'
states), or in the states the policy visits (closed loop). Writes nothing.
"""

from pathlib import Path

import numpy as np
import torch

from autospeed_rl.checkpoint import load_checkpoint
from autospeed_rl.config import load_config
from autospeed_rl.data import load_demonstrations
from autospeed_rl.keys import RATIO_KEY

QUANTILES = (10, 50, 90)
BATCH = 512

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
run_dir = Path(cfg.out_dir) / "autospeed"
checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
if checkpoint.ratio_head is None:
    raise SystemExit(f"{run_dir / 'checkpoint.pt'}: a {checkpoint.method} run has no ratio head.")
actor = checkpoint.actor()
rows, _ = load_demonstrations(cfg.data.dir)
if "stage" not in rows.keys():
    raise SystemExit(f"{cfg.data.dir}: its demonstrations record no stage.")

# ---- the head on every demonstration step ------------------------------------------------
with torch.no_grad():
    read = [
        actor(rows[start : start + BATCH].select(*checkpoint.policy.in_keys).clone())[RATIO_KEY]
        for start in range(0, rows.shape[0], BATCH)
    ]
ratio = torch.cat(read).reshape(-1).double().numpy()
stage = rows["stage"].reshape(-1).numpy()


def selected_at_the_end(name: str) -> str:
    """The training selection of the run's last logged step, from its CSV log."""
    logs = sorted(run_dir.glob(f"logs/**/{name}.csv"))
    if not logs:
        return "not logged"
    return f"{float(logs[-1].read_text().split()[-1].split(',')[1]):.2f}"


# ---- per stage -------------------------------------------------------------------------
print(f"{run_dir / 'checkpoint.pt'} on {cfg.data.dir}: the ratio head's {cfg.execution.ratio_rule}")
print(
    "| stage | steps | mean | " + " | ".join(f"p{q}" for q in QUANTILES) + " | training selection |"
)
print("|---|---|---|" + "---|" * len(QUANTILES) + "---|")
for value, name in ((0, "free"), (1, "contact")):
    chosen = stage == value
    cells = [f"{v:.2f}" for v in (ratio[chosen].mean(), *np.percentile(ratio[chosen], QUANTILES))]
    if not chosen.any():  # a stage the demonstrations never reach
        cells = ["no step"] * (1 + len(QUANTILES))
    selected = selected_at_the_end(f"selected_ratio_{name}")
    print(f"| {name} | {chosen.sum()} | " + " | ".join(cells) + f" | {selected} |")
