"""Candidate predictability: how well each speed of the demonstrations can be predicted, per stage.

    python recipes/predictability.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

AutoSpeed picks, per sample, the candidate of lowest ``J_m = E_m / (w + log(H r_m))``. The
denominator is the same in every stage, so which stage ends up faster is decided by how the
error ``E_m`` grows with ``r_m`` there: the paper's claim (fast in free motion, slow near
contact) needs ``E_r / E_1`` to rise faster with ``r`` near contact. The errors of an AutoSpeed
policy cannot show that curve, since it fits best the candidates it picked; so this trains an
oracle instead: an MLP of ``model.trunk_cells`` with one output chunk per candidate, each
trained on its own candidate (the mean of their ``autospeed.error_space`` errors, every
candidate alike) on four of every five demonstrations (``episode % 5 != 0``), with the
config's ``train.steps``, ``batch_size``, ``lr`` and ``seed``. On the held-out fifth it
prints, per stage and error space, the median of ``E_m / E_{r=1}`` over the rows where every
candidate is feasible, and the mean ratio the cost (``autospeed.w``) picks from these errors
over all rows of the stage (infeasible candidates masked), after the fraction of each stage's
rows where each candidate is feasible (within the action bounds, unless
``autospeed.out_of_bounds=allow``). A stage without rows, or
without a row where every candidate is feasible (the expert at full speed, ``data.pace_model=
none``, saturates the bound in free motion), gets null for what needs them. Writes
``<out_dir>/predictability.json``.
"""

import json
from pathlib import Path

import torch

from autospeed_rl.config import load_config
from autospeed_rl.errors import ERROR_SPACES
from autospeed_rl.keys import FEASIBLE_KEY
from autospeed_rl.makers import (
    candidate_bounds,
    make_demonstrations,
    make_training_buffer,
    speed_spec,
)
from autospeed_rl.modules import observation_stats
from autospeed_rl.objectives import (
    CandidateOracle,
    composite_cost,
    fit_oracle,
    oracle_candidate_errors,
)
from autospeed_rl.report import STAGE_NAMES

HELD_OUT_EVERY = 5  # episodes whose index is a multiple of this are held out

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
torch.manual_seed(cfg.seed)
out_path = Path(cfg.out_dir) / "predictability.json"

# ---- data, the speed spec, the held-out episodes -------------------------------------------
rows, meta = make_demonstrations(cfg)
if "stage" not in rows.keys():
    raise SystemExit(f"{cfg.data.dir} has no 'stage' per step: only scripted data knows it.")
spec = speed_spec(cfg, meta, "autospeed")
if 1.0 not in spec.ratios:
    raise SystemExit(f"autospeed.ratios={list(spec.ratios)} must hold 1.0, the reference.")
reference = spec.ratios.index(1.0)
ratios = torch.tensor(spec.ratios)
held_out = rows["episode"] % HELD_OUT_EVERY == 0
train_rows, test_rows = rows[~held_out], rows[held_out]
loc, scale = observation_stats(train_rows["observation"])
num_tasks = len(meta["tasks"])

# ---- the oracle: one output chunk per candidate ------------------------------------------
oracle = CandidateOracle(
    loc, scale, num_tasks, len(spec.ratios), spec.horizon, spec.action_dim, cfg.model.trunk_cells
)


def errors(batch, error_space):
    """``[B, M]``: each candidate against the oracle's own chunk for it."""
    return oracle_candidate_errors(
        oracle, batch, ratios=ratios, delta_dims=spec.delta_dims, error_space=error_space
    )


buffer = make_training_buffer(train_rows, spec, cfg.train.batch_size)
fit_oracle(
    oracle, buffer.sample, steps=cfg.train.steps, lr=cfg.train.lr, ratios=ratios,
    delta_dims=spec.delta_dims, error_space=cfg.autospeed.error_space,
    log=lambda step, loss: print(f"step {step}: oracle loss {loss:.3e}"),
    log_every=cfg.train.log_every,
)  # fmt: skip

# ---- per stage: how the error grows with the ratio, and what the cost picks ---------------
# every held-out row, once; feasible as the config's training makes them
bounds = candidate_bounds(cfg, "autospeed")
test = make_training_buffer(test_rows, spec, len(test_rows), out_of_bounds=bounds)[:]
feasible, stage = test[FEASIBLE_KEY], test["stage"].reshape(-1)
results = {"ratios": list(spec.ratios), "w": spec.w, "held_out_rows": len(test_rows)}
# null where the held-out rows have none of the stage
results["feasible_fraction"] = {
    name: feasible[stage == code].float().mean(dim=0).tolist() if (stage == code).any() else None
    for code, name in STAGE_NAMES
}
with torch.no_grad():
    for error_space in ERROR_SPACES:
        error = errors(test, error_space)
        cost = composite_cost(error, ratios, spec.horizon, spec.w).masked_fill(~feasible, torch.inf)
        picked = ratios[cost.argmin(dim=-1)]
        results[error_space] = {}
        for code, name in STAGE_NAMES:
            in_stage = stage == code
            rows_all_feasible = in_stage & feasible.all(dim=-1)
            relative = error[rows_all_feasible] / error[rows_all_feasible][:, reference, None]
            # null without a row to take it over: an expert at the action bound (pace "none")
            # leaves no free-motion row where the faster candidates are feasible
            results[error_space][name] = {
                "rows": int(in_stage.sum()),
                "rows_all_feasible": int(rows_all_feasible.sum()),
                "median_relative_error": (
                    relative.median(dim=0).values.tolist() if len(relative) else None
                ),
                "picked_ratio_mean": picked[in_stage].mean().item() if in_stage.any() else None,
            }

print(f"on {len(test_rows)} held-out rows, ratios {list(spec.ratios)}:")
for name, fractions in results["feasible_fraction"].items():
    shown = "no rows" if fractions is None else " ".join(f"{value:5.2f}" for value in fractions)
    print(f"feasible {name:>7}: {shown}")
print("median E_r / E_1 (over the rows where every candidate is feasible):")
for error_space in ERROR_SPACES:
    for name, row in results[error_space].items():
        curve = row["median_relative_error"]
        curve = "no such row" if curve is None else " ".join(f"{value:5.2f}" for value in curve)
        picked = row["picked_ratio_mean"]
        picked = f"the cost picks {picked:.2f} on average" if picked is not None else "no rows"
        print(
            f"{error_space:>6} {name:>7} ({row['rows_all_feasible']:5d} rows): {curve}  | {picked}"
        )
out_path.parent.mkdir(parents=True, exist_ok=True)
out_path.write_text(json.dumps(results, indent=1))
print(f"wrote {out_path}")
