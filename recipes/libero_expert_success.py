"""How often the scripted LIBERO-10 experts succeed, task by task.

    python recipes/libero_expert_success.py
    python recipes/libero_expert_success.py --tasks 0 7 --states 30 50 --max-steps 520
    python recipes/libero_expert_success.py --config recipes/configs/libero_10.yaml --attempts 10

Without ``--config``: each task with an expert (``LIBERO_EXPERT_TASKS``) once from each
official initial state in ``[--states start, stop)`` (``LiberoEnv`` seed = the state's
index), at full speed, up to ``--max-steps`` steps. With ``--config`` (and key=value
overrides): the config's tasks as its collection records them (``collect_libero``: the
first ``--attempts`` attempt seeds of each task, placements drawn from the BDDL regions, the
config's pace, up to ``data.max_steps``), so this is the success rate the collection sees.
Printed, one line per task: the successes, the mean steps of the successful episodes, the
failed states or attempts and the time.
"""

import argparse
import dataclasses
import time

from autospeed_rl.config import make_config
from autospeed_rl.data import DemoSettings
from autospeed_rl.data.libero_demos import record_libero_episode
from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS, LiberoExpert
from autospeed_rl.data.scripted import attempt_seed
from autospeed_rl.envs.libero import LIBERO_10, LiberoEnv

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument(
    "--tasks", type=int, nargs="+", help="LIBERO-10 task ids (default: all with an expert)"
)
parser.add_argument("--states", type=int, nargs=2, default=(0, 50), metavar=("START", "STOP"))
parser.add_argument("--max-steps", type=int, default=520)
parser.add_argument("--config", help="record as this config's collection does")
parser.add_argument("--attempts", type=int, default=10, help="per task, with --config")
parser.add_argument("overrides", nargs="*", help="key=value config overrides, with --config")
args = parser.parse_args()

if args.config:
    cfg = make_config(args.config, args.overrides)
    if cfg.data.source != "libero":
        raise SystemExit(f"data.source must be libero, got {cfg.data.source!r}.")
    if args.attempts < 1:
        raise SystemExit(f"--attempts must be at least 1, got {args.attempts}.")
    # no cameras: frames do not change the physics, and cost more than it
    settings = dataclasses.replace(DemoSettings.from_config(cfg), cameras=())
    tasks = [LIBERO_10.index(task) for task in settings.tasks]
    episodes = range(args.attempts)
    print(
        f"pace {settings.pace_model} (pace_min {settings.pace_min}), sampled placements, "
        f"{args.attempts} attempts a task, up to {settings.max_steps} steps"
    )
else:
    if args.overrides:
        raise SystemExit(f"overrides {args.overrides} need --config.")
    settings = None
    tasks = args.tasks or [LIBERO_10.index(task) for task in LIBERO_EXPERT_TASKS]
    start, stop = args.states
    if not 0 <= start < stop <= 50:
        raise SystemExit(f"--states must satisfy 0 <= START < STOP <= 50, got {start} {stop}.")
    episodes = range(start, stop)
    print(f"official initial states {start}-{stop - 1}, full speed, up to {args.max_steps} steps")

for index, task_id in enumerate(tasks):
    began = time.perf_counter()
    if settings is None:
        env = LiberoEnv(LIBERO_10[task_id], task_id=task_id, max_steps=args.max_steps)
    else:
        env = LiberoEnv(
            LIBERO_10[task_id],
            task_id=index,
            max_steps=settings.max_steps,
            initial_states="sampled",
        )
    expert = LiberoExpert(env)
    lengths, failed = [], []
    try:
        for episode in episodes:
            if settings is None:
                env.set_seed(episode)
                rollout = env.rollout(args.max_steps, expert)
                steps = rollout.shape[0] if rollout["next", "success"][-1].item() else None
            else:
                seed = attempt_seed(settings.seed, index, episode)
                rows = record_libero_episode(env, expert, settings, seed)
                steps = None if rows is None else rows.shape[0]
            if steps is None:
                failed.append(episode)
            else:
                lengths.append(steps)
    finally:
        env.close()
    mean = f"{sum(lengths) / len(lengths):.0f}" if lengths else "-"
    print(
        f"task {task_id}: {len(lengths)} of {len(episodes)}  steps {mean:>4s}  failed {failed}  "
        f"({time.perf_counter() - began:.0f} s)",
        flush=True,
    )
