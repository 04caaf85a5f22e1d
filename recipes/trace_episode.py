"""One evaluation episode of a trained run, step by step: where a failed episode goes wrong.

    python recipes/trace_episode.py --config recipes/configs/libero_10.yaml method=vanilla \
        [--task 0] [--episode 0] [--every 50] [key=value ...]

Plays the ``--episode``-th evaluation episode of task ``--task`` (the seed ``evaluate.py``
gives it, :func:`~autospeed_rl.eval.eval_seeds`) with ``<out_dir>/<method>/checkpoint.pt``,
executed as the evaluation executes it (TE or NTA, :func:`~autospeed_rl.makers.make_execution`),
and prints every ``--every`` steps (the traces :func:`~autospeed_rl.eval.episode_result`
keeps, and more): the hand's position after the step and how far it moved in it, the
stage (0 free motion, 1 near contact), the first action of the chunk the policy predicted at
that step and, for a policy with a ratio head, the ratio it asked for. Then whether and when
the episode succeeded.
"""

import argparse
import json
from pathlib import Path

import numpy as np
from torchrl.data.vla import ACTION_CHUNK_KEY
from torchrl.envs import TransformedEnv

from autospeed_rl.checkpoint import load_checkpoint
from autospeed_rl.config import make_config
from autospeed_rl.eval import episode_result, eval_seeds, play_episode, playable
from autospeed_rl.makers import make_eval_env, make_execution

# ---- config ----------------------------------------------------------------------------
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--config", required=True, help="an omegaconf YAML file")
parser.add_argument("--task", type=int, default=0, help="the task's index in env.tasks")
parser.add_argument("--episode", type=int, default=0, help="which of the task's eval seeds")
parser.add_argument("--every", type=int, default=50, help="print every this many steps")
parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
args = parser.parse_args()
cfg = make_config(args.config, args.overrides)
checkpoint = Path(cfg.out_dir) / cfg.method / "checkpoint.pt"
meta = json.loads((Path(cfg.data.dir) / "meta.json").read_text())
seeds = eval_seeds(cfg, args.task)
if not 0 <= args.episode < len(seeds):
    raise SystemExit(
        f"--episode must lie in [0, {len(seeds)}) (eval.episodes), got {args.episode}."
    )

# ---- the run, its execution and the env, as the evaluation builds them --------------------
playable(cfg, checkpoint)  # complete, and of this config's horizon
run = load_checkpoint(checkpoint)
env, probes = make_eval_env(cfg, meta, args.task, cameras=True)
env = TransformedEnv(env, make_execution(cfg, run.method, run.spec))

# ---- play it, and read it as the evaluation does -----------------------------------------
seed = seeds[args.episode]
rollout = play_episode(env, run.actor(cfg.execution), seed, max_steps=cfg.eval.max_steps)
result = episode_result(rollout, seed, **probes)
hand = probes["hand_fn"](rollout["next"]).numpy()
first_action = rollout[ACTION_CHUNK_KEY][:, 0].numpy()
print(f"{meta['tasks'][args.task]}, eval seed {seed}, {cfg.method}")
np.set_printoptions(precision=3, suppress=True)
for t in range(0, result.steps, args.every):
    asked = f"  ratio {result.head_ratio_trace[t]:.2f}" if result.head_ratio_trace else ""
    print(f"step {t + 1:5d}  hand {hand[t]}  moved {result.speed_trace[t]:.4f}  stage "
          f"{result.stage_trace[t]}  chunk's first action {first_action[t]}{asked}")  # fmt: skip
done = f"success at step {result.steps_to_success}" if result.success else "no success"
print(f"{done} ({result.steps} steps)")
