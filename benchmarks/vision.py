"""Camera rendering speed of the simulators: frames per second per camera and image size.

    MUJOCO_GL=egl python benchmarks/vision.py [--steps 100]

For Meta-World (reach-v3, camera corner2; random actions) and ALOHA (transfer cube, camera
top; holding the start pose), an env without pixels and one with pixels at each size are
stepped ``--steps`` times; printed: the steps per second of each, and the frames per second
that rendering alone allows, ``1 / (t_pixels - t_state)`` per step.
"""

import argparse
import os
import time

import torch

SIZES = [(84, 84), (128, 128), (240, 320), (480, 640)]


def steps_per_second(env, steps: int, act, *, warmup: int = 5) -> float:
    """Steps per second over ``steps`` steps, after ``warmup`` untimed ones."""
    env.set_seed(0)
    td = env.reset()
    for step in range(warmup + steps):
        if step == warmup:
            start = time.perf_counter()
        td = env.step(act(env, td))
        if td["next", "done"].item():
            td = env.reset()
        else:
            td = td["next"]
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from autospeed_rl.envs.aloha import AlohaEnv
    from autospeed_rl.envs.metaworld import MetaWorldEnv

    simulators = {  # name: (make, act)
        "metaworld reach-v3 corner2": (
            lambda **kw: MetaWorldEnv("reach-v3", camera="corner2", **kw),
            lambda env, td: td.set("action", env.action_spec.rand()),
        ),
        "aloha transfer_cube top": (  # random joint targets make the simulation diverge
            lambda **kw: AlohaEnv("transfer_cube", camera="top", end_on_success=False, **kw),
            lambda env, td: td.set("action", td["observation"][:14]),
        ),
    }
    print(f"steps={args.steps} MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    for name, (make, act) in simulators.items():
        state = steps_per_second(make(), args.steps, act)
        print(f"{name}: state only {state:8.1f} steps/s")
        for size in SIZES:
            env = make(pixels=True, size=size)
            pixels = steps_per_second(env, args.steps, act)
            env.close()
            render = 1.0 / max(1.0 / pixels - 1.0 / state, 1e-9)
            print(
                f"  {size[0]:3d} x {size[1]:3d}: {pixels:8.1f} steps/s with pixels, "
                f"rendering alone {render:8.1f} frames/s"
            )


if __name__ == "__main__":
    main()
