"""How often ALOHA's scripted expert succeeds, on a range of placement seeds.

    python recipes/aloha_expert_success.py --task insertion --pace human --seeds 1000 1100
    python recipes/aloha_expert_success.py --task insertion --pace human --align-gain 0
    python recipes/aloha_expert_success.py --task insertion --pace human --grasp-lift 0.01

Each seed is one attempt of the collector (`record_episode`: the expert in the end-effector
model, its joint targets executed in the joint-space `AlohaEnv` in lockstep), at the pace,
insertion alignment and grasp height given; printed: the successes, the seeds that failed and
the time. `--align-gain 0` is ACT's open-loop expert, `--grasp-lift 0` ACT's grasps. The
collections draw their paces from the same seeds, so this is the success rate a collection on
that seed range sees.
"""

import argparse
import time

from autospeed_rl.data.aloha_demos import AlohaDemoSettings, record_episode
from autospeed_rl.envs.aloha import ALOHA_TASKS

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--task", choices=ALOHA_TASKS, default="insertion")
parser.add_argument("--pace", choices=("none", "human"), default="human")
parser.add_argument("--seeds", type=int, nargs=2, default=(1000, 1100), help="[first, last)")
parser.add_argument("--align-gain", type=float, default=AlohaDemoSettings.align_gain)
parser.add_argument("--grasp-lift", type=float, default=AlohaDemoSettings.grasp_lift, help="m")
args = parser.parse_args()

settings = AlohaDemoSettings(
    (args.task,), pace_model=args.pace, align_gain=args.align_gain, grasp_lift=args.grasp_lift
)
seeds = range(*args.seeds)
start = time.perf_counter()
failed = [seed for seed in seeds if record_episode(args.task, seed, settings) is None]

print(
    f"{args.task}, pace {args.pace}, align_gain {args.align_gain}, grasp_lift {args.grasp_lift}: "
    f"{len(seeds) - len(failed)} of {len(seeds)} seeds {args.seeds[0]}-{args.seeds[1] - 1} "
    f"succeeded ({time.perf_counter() - start:.0f} s)"
)
print(f"failed: {failed}")
