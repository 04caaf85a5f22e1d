"""Vanilla against AutoSpeed on the same demonstrations, seeds and evaluation episodes.

    python recipes/compare.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

Collects (or reuses) the demonstrations, trains vanilla (ratios [1.0], executed with ACT's
temporal ensembling) and AutoSpeed (executed with NTA), evaluates both on the same episode
seeds and writes into ``out_dir``: results.json, episodes.json, report.md, ratio_traces.png
and sr_len.png. Prints the report. ``eval.high_gain=true`` (ALOHA) evaluates both once more
with the stiffer position controller (``env.high_gain``) and reports that too.
"""

from pathlib import Path

from omegaconf import OmegaConf

from autospeed_rl.config import load_config
from autospeed_rl.experiment import METHODS, evaluate_checkpoint, prepare_demonstrations, train
from autospeed_rl.report import write_report

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
out_dir = Path(cfg.out_dir)

# ---- data --------------------------------------------------------------------------------
rows, meta = prepare_demonstrations(cfg)

# ---- train both, then evaluate both on the same seeds -------------------------------------
high_gain = OmegaConf.merge(cfg, {"env": {"high_gain": True}})
results = {}
for method in METHODS:
    checkpoint = train(cfg, method, rows, meta, out_dir / method)
    results[method] = evaluate_checkpoint(cfg, checkpoint, progress=cfg.progress)
    if OmegaConf.select(cfg, "eval.high_gain", default=False):  # ALOHA: a stiffer controller
        results[f"{method}_high_gain"] = evaluate_checkpoint(
            high_gain, checkpoint, progress=cfg.progress
        )

# ---- report ------------------------------------------------------------------------------
write_report(out_dir, OmegaConf.to_container(cfg, resolve=True), results)
print((out_dir / "report.md").read_text())
