"""The cost of cameras: rendering per image size and quality, training per image encoder.

    MUJOCO_GL=egl python benchmarks/vision.py [--steps 100] [--train-steps 20]

Rendering: for Meta-World (reach-v3, camera corner2; random actions) and ALOHA (transfer
cube, camera top; holding the start pose), an env without pixels and one with pixels at
each size and render quality (``full``, ``fast``) are stepped ``--steps`` times; printed:
the steps per second of each, and the frames per second that rendering alone allows,
``1 / (t_pixels - t_state)`` per step.

Training: one AutoSpeed optimisation step (the MLP head, 8 ratios, AdamW) of a policy that
sees one 84 x 84 camera through each encoder (``conv``, ``resnet18``), at batch 64, timed
over ``--train-steps`` steps after 3 untimed ones; printed: steps per second.
"""

import argparse
import os
import time

import torch

SIZES = [(84, 84), (128, 128), (240, 320), (480, 640)]
QUALITIES = ["full", "fast"]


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


def training_steps_per_second(encoder: str, steps: int, *, batch: int = 64) -> float:
    """AutoSpeed optimisation steps per second of a policy seeing one 84 x 84 camera."""
    from tensordict import TensorDict

    from autospeed_rl.modules import CameraEncoder, RatioHead, make_chunk_policy
    from autospeed_rl.objectives import AutoSpeedLoss
    from autospeed_rl.spec import DEFAULT_RATIOS

    torch.manual_seed(0)
    horizon, action_dim, ratios = 16, 4, list(DEFAULT_RATIOS)
    camera = CameraEncoder({"corner2": (84, 84)}, backbone=encoder, shift=4)
    policy = make_chunk_policy(39, action_dim, horizon, camera_encoder=camera)
    loss = AutoSpeedLoss(
        policy, RatioHead(policy.feature_dim, ratios), ratios=ratios, horizon=horizon
    )
    optimizer = torch.optim.AdamW(loss.parameters(), lr=3e-4)
    data = TensorDict(
        {
            "observation": torch.randn(batch, 39),
            ("pixels", "corner2"): torch.randint(0, 256, (batch, 3, 84, 84), dtype=torch.uint8),
            ("autospeed", "candidates"): torch.randn(batch, len(ratios), horizon, action_dim),
        },
        [batch],
    )
    for step in range(3 + steps):
        if step == 3:
            start = time.perf_counter()
        terms = loss(data)
        optimizer.zero_grad()
        sum(v for k, v in terms.items() if k.startswith("loss_")).backward()
        optimizer.step()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--train-steps", type=int, default=20)
    args = parser.parse_args()
    print(f"torch threads {torch.get_num_threads()}")
    for encoder in ("conv", "resnet18"):
        rate = training_steps_per_second(encoder, args.train_steps)
        print(f"training, {encoder} encoder, batch 64, 84 x 84: {rate:6.2f} steps/s")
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
        for quality in QUALITIES:
            for size in SIZES:
                env = make(pixels=True, size=size, render_quality=quality)
                pixels = steps_per_second(env, args.steps, act)
                env.close()
                render = 1.0 / max(1.0 / pixels - 1.0 / state, 1e-9)
                print(
                    f"  {quality} {size[0]:3d} x {size[1]:3d}: {pixels:8.1f} steps/s with "
                    f"pixels, rendering alone {render:8.1f} frames/s"
                )


if __name__ == "__main__":
    main()
