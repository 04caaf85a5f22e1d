"""LIBERO: the TorchRL env against robosuite's own observations, images and initial states."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

pytest.importorskip("libero")

from autospeed_rl.config import make_config  # noqa: E402
from autospeed_rl.data.metaworld_demos import DemoSettings, HumanPace  # noqa: E402
from autospeed_rl.envs.libero import (  # noqa: E402
    LIBERO_10,
    MAX_JOINTS,
    MAX_OBJECTS,
    OBS_DIM,
    PROPRIO_DIM,
    LiberoEnv,
    _task_files,
    libero_contact_distance,
    libero_object_heights,
    libero_stage,
)
from autospeed_rl.makers import env_class  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the microwave task: two objects of interest (the mug, the microwave) and one hinge (its door)
TASK = LIBERO_10[9]
SIZE = (64, 64)


@pytest.fixture(scope="module")
def env():
    env = LiberoEnv(TASK, task_id=9, pixels=True, size=SIZE)
    yield env
    env.close()


@pytest.fixture(scope="module")
def reference():
    """LIBERO's own env of the same task, with robosuite's cameras and observables."""
    from libero.libero.envs.env_wrapper import ControlEnv

    bddl, _ = _task_files("libero_10", TASK)
    reference = ControlEnv(
        bddl_file_name=bddl, camera_heights=SIZE[0], camera_widths=SIZE[1], hard_reset=False
    )
    yield reference
    reference.close()


def test_libero_10_is_the_benchmarks_suite():
    from libero.libero import benchmark

    assert LIBERO_10 == tuple(benchmark.get_benchmark("libero_10")().get_task_names())


def test_specs_truncation_and_success(env):
    check_env_specs(env)
    env.set_seed(0)
    env.max_steps = 3
    try:
        rollout = env.rollout(10, break_when_any_done=True)
    finally:
        env.max_steps = 520
    assert rollout["next", "observation"].shape == (3, OBS_DIM)
    assert rollout["task"].eq(9).all()
    assert rollout["next", "truncated"].squeeze(-1).tolist() == [False, False, True]
    assert rollout["next", "done"].squeeze(-1).tolist() == [False, False, True]
    assert not rollout["next", "success"].any() and rollout["next", "reward"].eq(0).all()

    # the task's goal, set by hand: the mug in the microwave's heating region, its door shut
    import mujoco

    td = env.reset()
    model, data = env.unwrapped.sim.model._model, env.unwrapped.sim.data._data

    def qpos_of(joint):
        return model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)]

    region = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "microwave_1_heating_region")
    mug = qpos_of("white_yellow_mug_1_joint0")
    data.qpos[mug : mug + 3] = data.site_xpos[region] + [0.0, 0.0, 0.01]
    data.qpos[qpos_of("microwave_1_microjoint")] = 0.0
    mujoco.mj_forward(model, data)
    step = env.step(td.set("action", torch.zeros(7)))["next"]
    assert step["success"].item() and step["terminated"].item() and step["done"].item()
    assert step["reward"].item() == 1.0 and not step["truncated"].item()


def test_resets_start_from_the_official_states_in_order(env):
    states = env.init_states
    assert states.shape[0] == 50
    settle = env.settle_steps
    env.settle_steps = 0  # the state as restored, before the physics settles
    try:
        env.set_seed(49)
        for expected in (49, 0):  # the next reset takes the next state, wrapping round
            env.reset()
            state = env.unwrapped.sim.get_state().flatten()
            np.testing.assert_array_equal(state, states[expected])
        env.set_seed(1049)  # an evaluation seed: state 1049 mod 50
        env.reset()
        np.testing.assert_array_equal(env.unwrapped.sim.get_state().flatten(), states[49])
    finally:
        env.settle_steps = settle
    # then it settles: the settle steps of physics, and no step counted
    env.set_seed(49)
    td = env.reset()
    assert env.unwrapped.sim.data.time == pytest.approx(states[49][0] + settle * 0.05)
    assert env._steps == 0 and not td["done"].item()


def test_a_seed_is_one_scene_and_the_callers_generator_is_untouched(env):
    def fixtures(seed):
        env.set_seed(seed)
        return env.reset()["observation"][PROPRIO_DIM + 7 : PROPRIO_DIM + 10]  # the microwave

    np.random.seed(123)
    np.random.uniform()
    caller = np.random.get_state()
    first = fixtures(1000)
    assert torch.equal(fixtures(1050), fixtures(1050))  # state 0 both times, one placement
    assert not torch.equal(first, fixtures(1050))  # state 0 again, its fixtures placed anew
    after = np.random.get_state()
    assert after[0] == caller[0] and after[2:] == caller[2:]
    np.testing.assert_array_equal(after[1], caller[1])


def test_an_episode_does_not_depend_on_the_one_before(env):
    def after(gripper):  # 10 steps with the gripper held at `gripper`, then seed 3's reset
        action = torch.zeros(7)
        action[6] = gripper
        env.set_seed(0)
        td = env.reset()
        for _ in range(10):
            td = env.step(td.set("action", action))["next"]
        env.set_seed(3)
        return env.reset()["observation"]

    # robosuite's soft reset would keep the gripper's command: the fingers would settle
    # elsewhere after an episode that ended closed
    assert torch.equal(after(-1.0), after(1.0))


def test_observation_and_images_match_robosuites(env, reference):
    # compared at the state as restored, where both compute their observations from it
    settle, env.settle_steps = env.settle_steps, 0
    try:
        env.set_seed(7)
        td = env.reset()
    finally:
        env.settle_steps = settle
    reference.reset()  # with fixtures placed as this env's reset placed them
    reference.sim.model.body_pos[:] = env.unwrapped.sim.model.body_pos
    reference.sim.model.body_quat[:] = env.unwrapped.sim.model.body_quat
    theirs = reference.set_init_state(env.init_states[7])
    ours = td["observation"].numpy()

    np.testing.assert_allclose(ours[:PROPRIO_DIM], theirs["robot0_proprio-state"], atol=1e-6)
    np.testing.assert_allclose(
        env.hand(td["observation"]).numpy(), theirs["robot0_eef_pos"], atol=1e-6
    )
    mug = ours[PROPRIO_DIM : PROPRIO_DIM + 7]
    np.testing.assert_allclose(mug[:3], theirs["white_yellow_mug_1_pos"], atol=1e-6)
    xyzw = theirs["white_yellow_mug_1_quat"]  # robosuite's order; the observation's is MuJoCo's
    np.testing.assert_allclose(mug[3:], np.roll(xyzw, 1), atol=1e-6)
    microwave = reference.sim.model.body_name2id("microwave_1_main")
    np.testing.assert_allclose(
        ours[PROPRIO_DIM + 7 : PROPRIO_DIM + 14],
        np.concatenate(
            [reference.sim.data.body_xpos[microwave], reference.sim.data.body_xquat[microwave]]
        ),
        atol=1e-6,
    )
    assert not ours[PROPRIO_DIM + 14 : PROPRIO_DIM + MAX_OBJECTS * 7].any()  # two empty slots
    joints = ours[PROPRIO_DIM + MAX_OBJECTS * 7 :]
    assert len(joints) == MAX_JOINTS
    assert joints[0] == pytest.approx(reference.sim.data.get_joint_qpos("microwave_1_microjoint"))
    assert joints[0] < -1.0 and not joints[1:].any()  # the door starts open

    for camera in ("agentview", "robot0_eye_in_hand"):
        image = td["pixels", camera].permute(1, 2, 0).numpy().astype(float)
        stored = theirs[f"{camera}_image"].astype(float)  # LIBERO's: upside down
        upright, as_stored = np.abs(image - stored[::-1]).mean(), np.abs(image - stored).mean()
        assert upright < 30 and upright < as_stored / 3, (camera, upright, as_stored)


def naive_stage(observations, radius=0.10, lift=0.01):
    observations = np.asarray(observations)
    stages = []
    for t, obs in enumerate(observations):
        hand = obs[28:31]
        near = False
        for k in range(MAX_OBJECTS):
            pose = obs[PROPRIO_DIM + 7 * k : PROPRIO_DIM + 7 * k + 7]
            if not pose[3:].any():
                continue  # an empty slot
            start_height = observations[min(1, len(observations) - 1), PROPRIO_DIM + 7 * k + 2]
            carried = t > 0 and pose[2] - start_height > lift
            if not carried and np.linalg.norm(hand - pose[:3]) < radius:
                near = True
        stages.append(int(near))
    return stages


def stage_episode():
    """40 states of three objects, the hand wandering; the last object lifted from step 5,
    the hand on the second from step 20."""
    rng = np.random.default_rng(0)
    observations = np.zeros((40, OBS_DIM))
    observations[:, 28:31] = rng.uniform(-0.15, 0.15, (40, 3))  # the hand
    for k, height in enumerate((0.0, 0.0, 0.05)):  # three objects, the last lifted from step 5
        slot = PROPRIO_DIM + 7 * k
        observations[:, slot : slot + 3] = rng.uniform(-0.1, 0.1, 3)
        observations[5:, slot + 2] += height
        observations[:, slot + 3] = 1.0  # an identity quaternion
    observations[20:, PROPRIO_DIM + 14 : PROPRIO_DIM + 17] = observations[20:, 28:31]  # on it
    return observations


def test_stage_against_a_loop():
    observations = stage_episode()
    expected = naive_stage(observations)
    assert 0 < sum(expected) < 40
    assert libero_stage(observations).tolist() == expected
    assert libero_stage(torch.as_tensor(observations)).tolist() == expected
    assert LiberoEnv.stage(TASK, torch.as_tensor(observations)).tolist() == expected
    for shape in [(OBS_DIM,), (2, 3, OBS_DIM), (0, OBS_DIM), (3, OBS_DIM - 1)]:
        with pytest.raises(ValueError, match=r"one episode's states \[T, 70\]"):
            libero_stage(np.zeros(shape))


def test_the_operator_stages_each_step_as_the_episode_rule():
    observations = stage_episode()
    for model in ("none", "human"):
        operator = HumanPace(
            DemoSettings((TASK,), 1, model, 0.15),
            np.random.default_rng(0),
            heights=libero_object_heights,
            distance=libero_contact_distance,
        )
        stages = [operator(o, step).stage for step, o in enumerate(observations)]
        assert stages == naive_stage(observations), model
    nothing = np.zeros((1, OBS_DIM))  # no object: no contact anywhere
    assert libero_contact_distance(nothing, np.zeros((1, MAX_OBJECTS), bool)).tolist() == [np.inf]


def test_sampled_initial_states_are_seeded_placements(env):
    def objects(seed):
        env.set_seed(seed)
        return env.reset()["observation"][PROPRIO_DIM : PROPRIO_DIM + 3 * 7].clone()

    official = objects(0)
    env.initial_states = "sampled"
    try:
        first = objects(0)
        assert torch.equal(first, objects(0))  # one seed, one placement
        assert not torch.equal(first, objects(1))
        assert not torch.allclose(first, official, atol=1e-3)  # not the official state 0
    finally:
        env.initial_states = "official"
    assert torch.equal(objects(0), official)


def test_bad_names_are_refused_before_a_scene_is_built():
    with pytest.raises(ValueError, match="is not a task of libero_10; its tasks are"):
        LiberoEnv("put_the_mug_somewhere")
    with pytest.raises(ValueError, match="is not a LIBERO suite"):
        LiberoEnv(TASK, suite="libero_11")
    with pytest.raises(ValueError, match="max_steps must be at least 1"):
        LiberoEnv(TASK, max_steps=0)
    with pytest.raises(ValueError, match="settle_steps must be at least 0"):
        LiberoEnv(TASK, settle_steps=-1)
    with pytest.raises(ValueError, match=r"initial_states must be one of \('official', 'samp"):
        LiberoEnv(TASK, initial_states="random")


def test_config_names_the_env():
    cfg = make_config(
        ROOT / "recipes/configs/metaworld_quick.yaml", ["env.name=libero", "data.source=imported"]
    )
    assert env_class(cfg) is LiberoEnv


def test_steps_count_the_control_steps_since_the_reset(env):
    env.set_seed(0)
    env.max_steps = 520
    rollout = env.rollout(3)
    assert rollout.shape[0] == 3 and env.steps == 3
    env.reset()
    assert env.steps == 0  # the settle steps are not counted


def test_the_expert_puts_both_objects_in_the_basket():
    from autospeed_rl.data.libero_experts import LIBERO_EXPERT_TASKS, LiberoExpert

    assert LIBERO_10[7] in LIBERO_EXPERT_TASKS
    env = LiberoEnv(LIBERO_10[7], task_id=7, max_steps=320)
    try:
        env.set_seed(49)  # an official state no plan was tuned on (docs/libero.md)
        rollout = env.rollout(320, LiberoExpert(env))
        assert rollout["next", "success"][-1].item()
        # LIBERO's own goal, read from the scene: both objects in the basket's region
        problem = env.unwrapped
        assert all(problem._eval_predicate(goal) for goal in problem.parsed_problem["goal_state"])
        assert rollout.shape[0] < 320
    finally:
        env.close()
    # the evaluation's expert reference plays the same episode
    from autospeed_rl.eval import evaluate_expert

    cfg = make_config(
        ROOT / "recipes/configs/libero_10.yaml",
        [f"env.tasks=[{LIBERO_10[7]}]", "eval.seed=49", "eval.episodes=1", "eval.max_steps=320"],
    )
    meta = {"tasks": [LIBERO_10[7]], "obs_dim": OBS_DIM, "fps": LiberoEnv.fps}
    (episode,) = evaluate_expert(cfg, meta, progress=False)[LIBERO_10[7]]
    assert (episode.seed, episode.success, episode.steps) == (49, True, rollout.shape[0])
    no_expert = {**meta, "tasks": [LIBERO_10[9]]}
    assert evaluate_expert(cfg, no_expert, progress=False) is None


def test_a_task_without_an_expert_is_refused(env):
    from autospeed_rl.data.libero_experts import LiberoExpert

    with pytest.raises(ValueError, match=r"no scripted expert .*\[0, 2, 4, 6, 7\]"):
        LiberoExpert(env)
