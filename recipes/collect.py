"""Collect Meta-World demonstrations (scripted experts, optionally human-paced) to disk.

    python recipes/collect.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

Writes ``data.dir`` (by default ``<out_dir>/data``): the replay buffer of steps and its
meta.json. A rerun with the same settings reuses what is there.
"""

import json

from autospeed_rl.config import load_config
from autospeed_rl.data import DemoSettings, collect_metaworld

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
settings = DemoSettings.from_config(cfg)

# ---- collect -----------------------------------------------------------------------------
out = collect_metaworld(settings, cfg.data.dir, progress=cfg.progress)
meta = json.loads((out / "meta.json").read_text())
print(
    f"{out}: {meta['episodes']} demonstrations, {meta['steps']} steps "
    f"(mean length {meta['mean_episode_length']:.1f}), "
    f"{meta['successes']}/{meta['attempts']} expert attempts succeeded"
)
