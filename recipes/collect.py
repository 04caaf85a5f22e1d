"""Collect demonstrations from the scripted experts (Meta-World or ALOHA) to disk.

    python recipes/collect.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

Writes ``data.dir`` (by default ``<out_dir>/data``): the replay buffer of steps and its
meta.json. A rerun with the same settings reuses what is there.
"""

from autospeed_rl.config import load_config
from autospeed_rl.makers import make_demonstrations

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
if cfg.data.source == "imported":
    raise SystemExit("data.source=imported: nothing to collect (see recipes/import_data.py).")

# ---- collect -----------------------------------------------------------------------------
rows, meta = make_demonstrations(cfg)
print(
    f"{cfg.data.dir}: {meta['episodes']} demonstrations, {meta['steps']} steps "
    f"(mean length {meta['mean_episode_length']:.1f}), "
    f"{meta['successes']}/{meta['attempts']} expert attempts succeeded"
)
