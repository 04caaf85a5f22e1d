"""The methods of ``methods`` on the same demonstrations, seeds and evaluation episodes.

    python recipes/compare.py --config recipes/configs/metaworld_quick.yaml \
        ['methods=[vanilla,autospeed,constant]'] [key=value ...]

Collects (or reuses) the demonstrations, trains each method of ``methods`` (default vanilla,
ratios [1.0], executed with ACT's temporal ensembling, and AutoSpeed, executed with NTA;
``constant``: the demonstrations retimed at ``constant.ratio``, executed as vanilla;
``demospeedup``: ``recipes/demospeedup.py``, a proxy's entropy downsampling the
demonstrations, then vanilla training on them) with ``recipes/train.py`` (the same script,
config and overrides, ``method=`` set for each),
evaluates each on the same episode seeds, and the scripted expert at full speed on them too
(Meta-World's, ALOHA's on ACT's schedule): the reference of how fast the task can be done.
Every method is paired against vanilla. Each evaluation is kept beside what it evaluated
(:mod:`autospeed_rl.kept_evaluation`), so a second run trains and evaluates only what
changed. Writes into ``out_dir``: results.json,
episodes.json, report.md, ratio_traces.png, hand_speed.png and sr_len.png. Prints the report.
``eval.high_gain=true`` (ALOHA) evaluates each once more with the stiffer position
controller (``env.high_gain``) and reports that too.
"""

import sys
from pathlib import Path

from omegaconf import OmegaConf

from autospeed_rl.config import load_config
from autospeed_rl.kept_evaluation import checkpoint_episodes, controller_configs, expert_episodes
from autospeed_rl.launch import run_script
from autospeed_rl.makers import env_class, episode_probes, make_demonstrations, reward_levels
from autospeed_rl.report import demonstration_stage_speed, wrap_prose, write_report

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
out_dir = Path(cfg.out_dir)

# ---- data --------------------------------------------------------------------------------
rows, meta = make_demonstrations(cfg)
hand_fn = episode_probes(env_class(cfg), meta["tasks"][0])["hand_fn"]
demonstrations = demonstration_stage_speed(rows, meta["tasks"], hand_fn)

# ---- train each method with train.py, then evaluate each on the same seeds ----------------
train_py = Path(__file__).with_name("train.py")
demospeedup_py = Path(__file__).with_name("demospeedup.py")
controllers = controller_configs(cfg)  # eval.high_gain (ALOHA): the stiffer one too
results = {}
for method in cfg.methods:
    script = demospeedup_py if method == "demospeedup" else train_py  # it trains twice
    run_script(script, *sys.argv[1:], f"method={method}", check=True)
    checkpoint = out_dir / method / "checkpoint.pt"
    for suffix, eval_cfg in controllers.items():
        results[f"{method}{suffix}"] = checkpoint_episodes(
            eval_cfg, checkpoint, progress=cfg.progress
        )

# ---- the limit: the scripted expert at full speed on the same seeds -----------------------
for suffix, eval_cfg in controllers.items():
    if expert := expert_episodes(eval_cfg, meta, cfg.data.dir, out_dir, progress=cfg.progress):
        results[f"expert{suffix}"] = expert

# ---- report ------------------------------------------------------------------------------
config = OmegaConf.to_container(cfg, resolve=True)
write_report(
    out_dir, config, results, demonstrations=demonstrations, reward_levels=reward_levels(cfg)
)
print(wrap_prose((out_dir / "report.md").read_text()))
