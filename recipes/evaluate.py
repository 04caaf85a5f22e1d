"""Evaluate a trained method: SR and Len with intervals, per task and overall.

    python recipes/evaluate.py --config recipes/configs/metaworld_quick.yaml method=autospeed \
        [key=value ...]

Reads ``<out_dir>/<method>/checkpoint.pt`` and writes ``<out_dir>/<method>/eval.json``; the
episodes are kept beside the checkpoint (:mod:`autospeed_rl.kept_evaluation`), where
``compare.py`` and ``frontier.py`` reuse them.
"""

import json
from pathlib import Path

from autospeed_rl.config import load_config
from autospeed_rl.kept_evaluation import checkpoint_episodes
from autospeed_rl.makers import reward_levels
from autospeed_rl.report import method_summary

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
method = cfg.method
run_dir = Path(cfg.out_dir) / method

# ---- evaluate ----------------------------------------------------------------------------
try:
    results = checkpoint_episodes(cfg, run_dir / "checkpoint.pt", progress=cfg.progress)
except ValueError as error:  # an incomplete run, or another horizon
    raise SystemExit(str(error)) from None
summary = method_summary(results, reward_levels=reward_levels(cfg))
(run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
print(
    f"{method}: SR {summary['sr']:.2f} {summary['sr_ci']}, Len {summary['len']:.1f} "
    f"{summary['len_ci']} over {summary['episodes']} episodes"
)
