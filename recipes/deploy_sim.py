"""Trained runs under prediction latency: the simulator goes on while a chunk is predicted.

    python recipes/deploy_sim.py --config recipes/configs/metaworld_quick.yaml \
        ['deploy.latencies=[0.0,2.5]'] ['deploy.modes=[async,sync]'] [key=value ...]

On a robot the world does not wait for the policy. Each method of ``methods`` (its
``<out_dir>/<method>/checkpoint.pt``, trained by ``train.py`` or ``compare.py``) is driven
by a :class:`~autospeed_rl.deploy.ChunkRunner` whose predictions take each of
``deploy.latencies`` control periods (simulated, deterministic), asynchronously (the
stored chunks go on executing) and synchronously (the robot holds while it waits), on the
evaluation seeds of ``eval``. Latency 0 is the simulators' own loop: one row per method.
Each row is paired with its method's latency-0 row by seed (SR difference, Len ratio).

Writes ``<out_dir>/deploy.json`` (every row's summary and pairing) and ``deploy.md`` (the
table), and prints the table.
"""

import json
from pathlib import Path

from omegaconf import OmegaConf

from autospeed_rl.config import load_config
from autospeed_rl.eval import compare, evaluate_runner, playable
from autospeed_rl.report import method_summary

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
out_dir = Path(cfg.out_dir)
controller = " (high gain)" if cfg.env.name == "aloha" and cfg.env.high_gain else ""
latencies = sorted(float(v) for v in cfg.deploy.latencies)
if latencies[0] != 0.0:
    latencies.insert(0, 0.0)  # the pairing's reference
checkpoints = {method: out_dir / method / "checkpoint.pt" for method in cfg.methods}
missing = [str(path) for path in checkpoints.values() if not path.exists()]
if missing:
    raise SystemExit(f"no trained run at {missing}: train it first (recipes/train.py).")
for checkpoint in checkpoints.values():
    try:
        playable(cfg, checkpoint)
    except ValueError as error:  # an incomplete run, or another horizon
        raise SystemExit(str(error)) from None

# ---- each method, latency and mode --------------------------------------------------------
rows = []
for method, checkpoint in checkpoints.items():
    reference = None
    for latency in latencies:
        modes = ["async"] if latency == 0 else list(cfg.deploy.modes)  # at 0 they coincide
        for mode in modes:
            results = evaluate_runner(
                cfg, checkpoint, latency=latency, asynchronous=mode == "async",
                progress=cfg.progress,
            )  # fmt: skip
            episodes = [r for task_results in results.values() for r in task_results]
            reference = episodes if latency == 0 else reference
            rows.append({
                "method": method, "latency": latency, "mode": "-" if latency == 0 else mode,
                **method_summary(results), "paired": compare(reference, episodes),
            })  # fmt: skip
            print(f"{method} latency {latency:g} {rows[-1]['mode']}: SR {rows[-1]['sr']:.2f}")

# ---- the table -----------------------------------------------------------------------------
lines = [
    f"Prediction latency{controller}: each row against its method's latency 0, paired by seed.",
    "",
    "| method | latency (periods) | mode | SR | Len | SR - latency 0's | Len ratio to latency 0 |",
    "|---|---|---|---|---|---|---|",
]
for row in rows:
    low, high = row["sr_ci"]
    paired = row["paired"]
    diff_low, diff_high = paired["sr_diff_ci"]
    ratio_low, ratio_high = paired["len_ratio_ci"]
    lines.append(
        f"| {row['method']} | {row['latency']:g} | {row['mode']} | {row['sr']:.2f} "
        f"[{low:.2f}, {high:.2f}] | {row['len']:.1f} | {paired['sr_diff']:+.2f} "
        f"[{diff_low:+.2f}, {diff_high:+.2f}] | {paired['len_ratio']:.3f} "
        f"[{ratio_low:.3f}, {ratio_high:.3f}] |"
    )
table = "\n".join(lines) + "\n"
sections = ("deploy", "eval", "env", "execution")
config = {key: OmegaConf.to_container(cfg[key], resolve=True) for key in sections}
json_text = json.dumps({"config": config, "rows": rows}, indent=1)
for name, text in (("deploy.json", json_text), ("deploy.md", table)):
    partial = out_dir / f"{name}.partial"  # never a half-written file
    partial.write_text(text)
    partial.replace(out_dir / name)
print(table)
