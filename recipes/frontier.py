"""The speed frontier: vanilla, the constant speed-up, DemoSpeedup and AutoSpeed's sweeps.

    python recipes/frontier.py --config recipes/configs/metaworld_quick.yaml [key=value ...]

For each training seed of ``frontier.seeds`` (the seed draws the demonstrations and the
training; the evaluation seeds stay ``eval.seed``'s), collects (or reuses) the
demonstrations, trains each point of :func:`~autospeed_rl.frontier.frontier_points` with
``recipes/train.py`` (``recipes/demospeedup.py`` for DemoSpeedup) on them with the same
config and budget, evaluates each on the same episodes, and the scripted expert at full
speed too (``eval.high_gain=true``: each once more under ALOHA's stiffer controller). The
points: vanilla; ``constant`` at each of ``frontier.constant_ratios``; DemoSpeedup
(``frontier.demospeedup``); AutoSpeed as configured, at each style constant of
``frontier.w``, at each ratio set of ``frontier.ratio_sets`` and under each of
``frontier.variants`` (other settings of AutoSpeed's own). Imported data
(``data.source=imported``) is the same for every seed, which then draws the weights only.

Nothing is done twice: a finished run is left as it is (``train.py`` resumes it), and each
run's evaluation is kept beside its checkpoint (``eval_episodes[_high_gain].json``,
:mod:`autospeed_rl.kept_evaluation`) and reused while the checkpoint's bytes and the
evaluation's settings (``eval``, ``env``, ``execution``) are the same. So a sweep can
grow, or seeds be added, and only the new runs train.

Writes ``<out_dir>/frontier/``: ``seed<N>/`` (its ``data/``, one folder per point, and the
seed's compare report: results.json, report.md, plots) and, over the seeds,
``frontier.json``, ``frontier.md`` (SR with Wilson intervals, Len, Len ratio, paired counts
against vanilla, and whether any peer dominates AutoSpeed) and ``frontier.png`` (SR against
Len ratio). Prints frontier.md.
"""

import sys
from pathlib import Path

from omegaconf import OmegaConf

from autospeed_rl.config import load_config
from autospeed_rl.frontier import frontier_points, write_frontier
from autospeed_rl.kept_evaluation import checkpoint_episodes, controller_configs, expert_episodes
from autospeed_rl.launch import run_script
from autospeed_rl.makers import env_class, episode_probes, make_demonstrations, reward_levels
from autospeed_rl.report import demonstration_stage_speed, wrap_prose, write_report

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
frontier_dir = Path(cfg.out_dir) / "frontier"
try:
    points = frontier_points(cfg)  # each AutoSpeed point checked before anything runs
except ValueError as error:
    raise SystemExit(str(error)) from None
scripts = {"demospeedup": Path(__file__).with_name("demospeedup.py")}
train_py = Path(__file__).with_name("train.py")


# ---- each training seed: data, the runs, their evaluations, the seed's report --------------
summaries = []
for seed in cfg.frontier.seeds:
    seed_dir = frontier_dir / f"seed{seed}"
    # a scripted source collects each seed's own demonstrations; imported ones are the data
    data_dir = Path(cfg.data.dir) if cfg.data.source == "imported" else seed_dir / "data"
    seed_cfg = OmegaConf.merge(cfg, {"seed": seed, "data": {"dir": str(data_dir)}})
    rows, meta = make_demonstrations(seed_cfg)
    hand_fn = episode_probes(env_class(cfg), meta["tasks"][0])["hand_fn"]

    results = {}
    for point in points:
        run_dir = seed_dir / point.name
        run_script(scripts.get(point.method, train_py), *sys.argv[1:], f"seed={seed}",
                   f"data.dir={data_dir}", f"out_dir={run_dir}", f"method={point.method}",
                   *point.overrides, check=True)  # fmt: skip
        checkpoint = run_dir / point.method / "checkpoint.pt"
        for suffix, eval_cfg in controller_configs(seed_cfg).items():
            results[f"{point.name}{suffix}"] = checkpoint_episodes(
                eval_cfg, checkpoint, progress=cfg.progress
            )

    # the limit: the scripted expert at full speed on the same episodes
    for suffix, eval_cfg in controller_configs(seed_cfg).items():
        expert = expert_episodes(eval_cfg, meta, data_dir, seed_dir, progress=cfg.progress)
        if expert:
            results[f"expert{suffix}"] = expert

    config = OmegaConf.to_container(seed_cfg, resolve=True)
    summaries.append(
        write_report(
            seed_dir, config, results,
            demonstrations=demonstration_stage_speed(rows, meta["tasks"], hand_fn),
            reward_levels=reward_levels(cfg),
        )
    )  # fmt: skip

# ---- over the seeds: the frontier ----------------------------------------------------------
write_frontier(frontier_dir, summaries, points, controllers=tuple(controller_configs(cfg)))
print(wrap_prose((frontier_dir / "frontier.md").read_text()))
