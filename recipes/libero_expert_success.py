"""How often the scripted LIBERO-10 experts succeed, task by task, on official initial states.

    python recipes/libero_expert_success.py
    python recipes/libero_expert_success.py --tasks 0 7 --states 30 50 --max-steps 520

Each task with an expert (``LIBERO_EXPERT_TASKS``) is run once from each official initial
state in ``[--states start, stop)`` (``LiberoEnv`` seed = the state's index), at full speed,
up to ``--max-steps`` steps. Printed, one line per task: the successes, the mean steps of the
successful episodes, the states that failed and the time.
"""

import argparse
import time

from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS, LiberoExpert
from autospeed_rl.envs.libero import LIBERO_10, LiberoEnv

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument(
    "--tasks", type=int, nargs="+", help="LIBERO-10 task ids (default: all with an expert)"
)
parser.add_argument("--states", type=int, nargs=2, default=(0, 50), metavar=("START", "STOP"))
parser.add_argument("--max-steps", type=int, default=520)
args = parser.parse_args()
tasks = args.tasks or [LIBERO_10.index(task) for task in LIBERO_EXPERT_TASKS]
start, stop = args.states
if not 0 <= start < stop <= 50:
    raise SystemExit(f"--states must satisfy 0 <= START < STOP <= 50, got {start} {stop}.")

print(f"official initial states {start}-{stop - 1}, full speed, up to {args.max_steps} steps")
for task_id in tasks:
    began = time.perf_counter()
    env = LiberoEnv(LIBERO_10[task_id], task_id=task_id, max_steps=args.max_steps)
    expert = LiberoExpert(env)
    lengths, failed = [], []
    try:
        for state in range(start, stop):
            env.set_seed(state)
            episode = env.rollout(args.max_steps, expert)
            if episode["next", "success"][-1].item():
                lengths.append(episode.shape[0])
            else:
                failed.append(state)
    finally:
        env.close()
    mean = f"{sum(lengths) / len(lengths):.0f}" if lengths else "-"
    print(
        f"task {task_id}: {len(lengths)} of {stop - start}  steps {mean:>4s}  failed {failed}  "
        f"({time.perf_counter() - began:.0f} s)",
        flush=True,
    )
