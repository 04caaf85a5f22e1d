"""Camera observations of the simulators, against each simulator's own renderer."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

pytest.importorskip("mujoco")


def test_metaworld_images_are_metaworlds_own_renderings():
    pytest.importorskip("metaworld")
    from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

    from autospeed_rl.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv("reach-v3", pixels=True, camera=["corner2", "topview"])
    check_env_specs(env)
    rollout = env.rollout(4)
    images = rollout["next", "pixels", "corner2"]
    assert images.shape == (4, 3, 84, 84) and images.dtype == torch.uint8
    assert (images[0] != images[-1]).any()  # the arm moved
    simulation = env.unwrapped
    for camera in ("corner2", "topview"):
        reference = MujocoRenderer(
            simulation.model, simulation.data, width=84, height=84, camera_name=camera
        ).render("rgb_array")  # [h, w, 3], the state after the last step
        ours = rollout["next", "pixels", camera][-1].permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(ours, reference)
    env.close()


def test_aloha_images_are_dm_controls_renderings_at_the_chosen_size():
    pytest.importorskip("gym_aloha")
    from autospeed_rl.envs.aloha import AlohaEnv

    env = AlohaEnv("insertion", pixels=True, camera=["top", "left_wrist"], size=(96, 128))
    check_env_specs(env)
    td = env.reset()
    for camera in ("top", "left_wrist"):
        image = td["pixels", camera]
        assert image.shape == (3, 96, 128)
        reference = env.physics.render(height=96, width=128, camera_id=camera)
        np.testing.assert_array_equal(image.permute(1, 2, 0).numpy(), reference)
    env.close()


def test_bad_cameras_and_sizes_are_named():
    pytest.importorskip("gym_aloha")
    from autospeed_rl.envs.aloha import AlohaEnv

    with pytest.raises(ValueError, match=r"no camera \['nope'\] in the model; its cameras: .*top"):
        AlohaEnv("transfer_cube", pixels=True, camera="nope")
    with pytest.raises(ValueError, match=r"offscreen buffer \(480, 640\), got \(1000, 640\)"):
        AlohaEnv("transfer_cube", pixels=True, size=(1000, 640))
    with pytest.raises(
        ValueError, match=r"cameras must be distinct camera names, got \[.top., .top.\]"
    ):
        AlohaEnv("transfer_cube", pixels=True, camera=["top", "top"])


@pytest.mark.skipif("DISPLAY" in os.environ, reason="a display makes GLFW work")
def test_no_working_gl_backend_says_what_to_set():
    pytest.importorskip("gym_aloha")
    code = (
        "from autospeed_rl.envs.aloha import AlohaEnv\n"
        "AlohaEnv('transfer_cube', pixels=True, size=(48, 64))\n"
    )
    env = {**os.environ, "MUJOCO_GL": "glfw"}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode != 0
    assert "could not make an offscreen OpenGL context (MUJOCO_GL='glfw')" in result.stderr
    assert "set MUJOCO_GL=egl" in result.stderr
