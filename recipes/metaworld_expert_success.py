"""How often Meta-World's scripted experts succeed at a config's pace, task by task.

    python recipes/metaworld_expert_success.py --config recipes/configs/metaworld_mt50.yaml
    python recipes/metaworld_expert_success.py --config recipes/configs/metaworld_mt50.yaml \
        --attempts 20 data.pace_model=none data.pace_min=1.0

Each task's first ``--attempts`` attempts of the config's collection (the same seeds and
operators, ``attempt_seed``), recorded as the collector records them (``record_episode``);
printed, one line per task: the successes, the mean steps of the successful ones and the
time, then the tasks below ``1 / MAX_ATTEMPTS_PER_DEMO``, whose collection would stop (it
allows that many attempts per demonstration asked for). A collection draws the same
attempts first, so this is the success rate it sees.
"""

import argparse
import dataclasses
import time

from autospeed_rl.config import make_config
from autospeed_rl.data.metaworld_demos import DemoSettings, ScriptedExpert, record_episode
from autospeed_rl.data.scripted import MAX_ATTEMPTS_PER_DEMO, attempt_seed
from autospeed_rl.envs.metaworld import MetaWorldEnv

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--config", required=True)
parser.add_argument("--attempts", type=int, default=10, help="per task")
parser.add_argument("overrides", nargs="*", help="key=value config overrides")
args = parser.parse_args()
cfg = make_config(args.config, args.overrides)
if cfg.data.source != "metaworld":
    raise SystemExit(f"data.source must be metaworld, got {cfg.data.source!r}.")
if args.attempts < 1:
    raise SystemExit(f"--attempts must be at least 1, got {args.attempts}.")
# no cameras: frames do not change the physics, and cost more than it
settings = dataclasses.replace(DemoSettings.from_config(cfg), cameras=())

rates = {}
print(f"pace {settings.pace_model} (pace_min {settings.pace_min}), {args.attempts} attempts a task")
for task_id, task in enumerate(settings.tasks):
    start = time.perf_counter()
    expert = ScriptedExpert(task)
    env = MetaWorldEnv(task, task_id=task_id, max_steps=settings.max_steps)
    lengths = []
    try:
        for attempt in range(args.attempts):
            seed = attempt_seed(settings.seed, task_id, attempt)
            episode = record_episode(env, expert, settings, seed)
            if episode is not None:
                lengths.append(episode.shape[0])
    finally:
        env.close()
    rates[task] = len(lengths) / args.attempts
    mean = f"{sum(lengths) / len(lengths):.0f}" if lengths else "-"
    print(
        f"{task:32s} {len(lengths):3d} of {args.attempts}  steps {mean:>4s}  "
        f"({time.perf_counter() - start:.0f} s)",
        flush=True,
    )

short = {task: rate for task, rate in rates.items() if rate < 1 / MAX_ATTEMPTS_PER_DEMO}
print(f"mean success {sum(rates.values()) / len(rates):.2f} over {len(rates)} tasks")
print(f"below 1/{MAX_ATTEMPTS_PER_DEMO} (a collection would stop): {short or 'none'}")
