"""Meta-World: the env, human-paced demonstrations on disk, the training buffer."""

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from launch import run_script
from omegaconf import OmegaConf
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

pytest.importorskip("metaworld")

ROOT = Path(__file__).resolve().parents[1]

from autospeed_rl.data import DemoSettings, HumanPace, collect_metaworld, load_demonstrations  # noqa: E402
from autospeed_rl.data.metaworld_demos import PaceStep, ScriptedExpert  # noqa: E402
from autospeed_rl.data.scripted import attempt_seed  # noqa: E402
from autospeed_rl.data.storage import reuse_collection  # noqa: E402
from autospeed_rl.envs.metaworld import MetaWorldEnv, contact_stage, lifted  # noqa: E402
from autospeed_rl.launch import forkserver  # noqa: E402
from autospeed_rl.makers import make_eval_env, make_training_buffer  # noqa: E402
from autospeed_rl.spec import SpeedSpec  # noqa: E402


def test_env_specs_seeds_and_task_id():
    env = MetaWorldEnv("drawer-close-v3", task_id=3)
    check_env_specs(env)
    other = MetaWorldEnv("drawer-close-v3", task_id=3)

    def first_observation(e, seed):
        e.set_seed(seed)
        return e.reset()["observation"]

    seven = first_observation(env, 7)
    torch.testing.assert_close(first_observation(other, 7), seven)  # another instance
    assert not torch.allclose(first_observation(env, 8), seven)
    assert env.reset()["task"].item() == 3
    assert env.reset()["observation"].dtype == torch.float32


def test_the_simulation_is_the_one_gymnasium_make_gives():
    """The env wraps what ``gymnasium.make("Meta-World/MT1", ...)`` makes, wrapper for
    wrapper, and it plays the same episodes: the goals, the resets, the steps, the limit."""
    import gymnasium
    from gymnasium.utils import seeding
    from metaworld.wrappers import RandomTaskSelectWrapper

    ours = MetaWorldEnv("push-v3", max_steps=30, benchmark_seed=3)._env
    made = gymnasium.make(
        "Meta-World/MT1", env_name="push-v3", seed=3, max_episode_steps=30,
        terminate_on_success=False, disable_env_checker=True,
    )  # fmt: skip

    def layers(wrapper):
        here = [(type(wrapper).__name__, getattr(wrapper, "_max_episode_steps", None))]
        return here + (layers(wrapper.env) if hasattr(wrapper, "env") else [])

    def seeded(env, seed):  # what MetaWorldEnv.set_seed does
        wrapper = env
        while hasattr(wrapper, "env"):
            if isinstance(wrapper, RandomTaskSelectWrapper):
                wrapper.np_random, _ = seeding.np_random(seed)
            wrapper = wrapper.env
        env.unwrapped.seed(seed)

    assert layers(ours) == layers(made)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(30, 4))
    for seed in (0, 1):  # each reset draws one of the benchmark's goals
        seeded(ours, seed)
        seeded(made, seed)
        np.testing.assert_array_equal(ours.reset()[0], made.reset()[0])
        for action in actions:
            (obs, reward, terminated, truncated, info), expected = (
                ours.step(action),
                made.step(action),
            )
            np.testing.assert_array_equal(obs, expected[0])
            assert (reward, terminated, truncated) == expected[1:4]
            assert info["success"] == expected[4]["success"]
        assert truncated  # the limit, 30 steps
    with pytest.raises(ValueError, match=r"task: 'push-v9' is not a Meta-World v3 task"):
        MetaWorldEnv("push-v9")


@pytest.mark.parametrize("end_on_success", [True, False])
def test_success_ends_the_episode_when_asked(end_on_success):
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv("reach-v3", end_on_success=end_on_success, max_steps=200)
    expert = ENV_POLICY_MAP["reach-v3"]()

    def policy(td):
        action = np.clip(expert.get_action(td["observation"].double().numpy()), -1, 1)
        return td.set("action", torch.as_tensor(action, dtype=torch.float32))

    env.set_seed(0)
    rollout = env.rollout(200, policy, break_when_any_done=True)
    success = rollout["next", "success"][:, 0]
    assert success.any()
    first = int(success.nonzero()[0, 0])
    if end_on_success:
        assert len(rollout) == first + 1 and rollout["next", "terminated"][-1].item()
    else:
        assert len(rollout) == 200 and rollout["next", "truncated"][-1].item()
        assert not rollout["next", "terminated"].any()


@pytest.mark.slow
def test_parallel_env():
    # forkserver: each worker unpickles its env's factory as under spawn, from a server that
    # imported torch once (the project's own, autospeed_rl.launch.forkserver)
    forkserver()
    env = ParallelEnv(2, functools.partial(MetaWorldEnv, "reach-v3"), mp_start_method="forkserver")
    try:
        check_env_specs(env)
        assert env.rollout(5)["next", "observation"].shape == (2, 5, 39)
    finally:
        env.close()


def observation_at(hand, obj, goal):
    obs = np.zeros(39)
    obs[0:3], obs[4:7], obs[36:39] = hand, obj, goal
    return obs


def test_human_pace_models():
    far = observation_at([0, 0, 0], [1, 0, 0], [0, 1, 0])
    touching = observation_at([0, 0, 0], [0.01, 0, 0], [0, 1, 0])
    halfway = observation_at([0, 0, 0], [0.06, 0, 0], [0, 1, 0])
    contact = HumanPace(DemoSettings(("reach-v3",), 1, "contact", 0.4), np.random.default_rng(0))
    for step in range(0, 300, 7):
        operator = contact(touching, step)
        assert (operator.pace, operator.stage, operator.pause) == (pytest.approx(0.4), 1, False)
        operator = contact(far, step)
        assert 0.4 + 0.6 * 0.8 - 1e-9 <= operator.pace <= 1.0 and operator.stage == 0
        operator = contact(halfway, step)  # half-way between the radii, times [0.8, 1]
        pace = operator.pace
        assert 0.4 + 0.6 * 0.5 * 0.8 - 1e-9 <= pace <= 0.4 + 0.6 * 0.5 + 1e-9
        assert operator.stage == 1
    random_pace = HumanPace(DemoSettings(("reach-v3",), 1, "random", 0.3), np.random.default_rng(1))
    paces = [random_pace(far, step).pace for step in range(300)]
    assert min(paces) >= 0.3 and max(paces) <= 1.0 and np.std(paces) > 0.05
    assert max(abs(a - b) for a, b in zip(paces, paces[1:], strict=False)) < 0.05  # smooth
    none = HumanPace(DemoSettings(("reach-v3",), 1), np.random.default_rng(2))
    assert none(touching, 0) == PaceStep(1.0, 1, False)
    stages = contact_stage(np.stack([far, touching, halfway]))  # the object at one height
    assert stages.tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match="pace_model"):
        DemoSettings(("reach-v3",), 1, "sloppy", 0.5)
    with pytest.raises(ValueError, match="pace_min"):
        DemoSettings(("reach-v3",), 1, "random", 0.0)


def test_human_pace_cruise_slowdown_pauses_and_corrections():
    settings = DemoSettings(("reach-v3",), 1, "human", 0.15)
    far = observation_at([0.0, 0.6, 0.2], [0.3, 0.6, 0.0], [0.3, 0.8, 0.2])
    near = observation_at([0.0, 0.6, 0.2], [0.0, 0.6, 0.21], [0.3, 0.8, 0.2])  # within 2 cm
    halfway = observation_at([0.0, 0.6, 0.2], [0.0, 0.6, 0.26], [0.3, 0.8, 0.2])  # c = 0.5
    cruises = []
    for seed in range(40):
        human = HumanPace(settings, np.random.default_rng(seed))
        cruises.append(human.cruise)
        for step in range(100):
            # free motion: steady around the episode's cruise pace, no pause, no drift
            operator = human(far, step)
            assert operator.stage == 0 and not operator.pause
            assert operator.drift == (0.0, 0.0, 0.0)
            assert 0.9 * human.cruise - 1e-9 <= operator.pace <= 1.1 * human.cruise + 1e-9
    assert 0.35 <= min(cruises) and max(cruises) <= 0.55 and np.std(cruises) > 0.03
    # near contact: pace_min times a jitter in [0.5, 1.5], pauses of 2 to 6 steps, drifts
    human = HumanPace(settings, np.random.default_rng(0))
    steps = [human(near, step) for step in range(4000)]
    moving = [o for o in steps if not o.pause]
    assert all(o.stage == 1 for o in steps) and all(o.pace == 0 for o in steps if o.pause)
    paces = np.array([o.pace for o in moving])
    assert paces.min() >= 0.075 - 1e-9 and paces.max() <= 0.225 + 1e-9
    assert paces.mean() == pytest.approx(0.15, rel=0.05) and paces.std() > 0.03
    runs, run = [], 0
    for o in steps:
        if o.pause:
            run += 1
        elif run:
            runs, run = [*runs, run], 0
    # 2 to 6 steps each; one may follow another at once (a longer run, rarely)
    assert min(runs) == 2 and np.mean([2 <= n <= 6 for n in runs]) > 0.9
    assert set(range(2, 7)) <= set(runs)
    # a pause starts with probability pause_rate at each moving step (binomial: 3 sigma)
    expected = settings.pause_rate * len(moving)
    starts = len(runs) + sum(n > 6 for n in runs)
    assert abs(starts - expected) < 3 * np.sqrt(expected) + 1
    drifts = [o.drift for o in moving if o.drift != (0.0, 0.0, 0.0)]
    expected = settings.correction_rate * len(moving)
    assert abs(len(drifts) - expected) < 3 * np.sqrt(expected) + 1
    np.testing.assert_allclose(np.linalg.norm(drifts, axis=-1), settings.correction)
    # half-way in: the mean of the cruise and the contact pace
    human = HumanPace(settings, np.random.default_rng(1))
    paces = [o.pace for o in (human(halfway, step) for step in range(3000)) if not o.pause]
    expected = 0.5 * human.cruise * (0.9 + 0.2 * 0.5) + 0.5 * 0.15
    assert np.mean(paces) == pytest.approx(expected, rel=0.08)
    # an episode is a pure function of its seed
    again = HumanPace(settings, np.random.default_rng(0))
    assert [again(near, step) for step in range(4000)] == steps
    with pytest.raises(ValueError, match="cruise_range"):
        DemoSettings(("reach-v3",), 1, "human", 0.5, cruise_range=(0.35, 0.55))


def test_the_config_sets_the_human_operator():
    from autospeed_rl.config import make_config

    quick = ROOT / "recipes" / "configs" / "metaworld_quick.yaml"
    near = observation_at([0.0, 0.6, 0.2], [0.0, 0.6, 0.21], [0.3, 0.8, 0.2])
    # the schema's defaults are the settings' own
    default = DemoSettings.from_config(make_config(quick))
    assert default == DemoSettings(default.tasks, 20, "human", 0.15, seed=0, max_steps=500)
    # a calm operator: no jitter, no pause, no drift near contact, only the slow-down
    overrides = [
        "data.human.jitter_range=[1.0,1.0]",
        "data.human.pause_rate=0.0",
        "data.human.correction_rate=0.0",
        "data.human.cruise_range=[0.4,0.5]",
        "data.human.gripper_rate=0.5",
    ]
    calm = DemoSettings.from_config(make_config(quick, overrides))
    assert (calm.jitter_range, calm.pause_rate, calm.correction_rate) == ((1.0, 1.0), 0.0, 0.0)
    assert (calm.cruise_range, calm.gripper_rate) == ((0.4, 0.5), 0.5)
    human = HumanPace(calm, np.random.default_rng(0))
    assert 0.4 <= human.cruise <= 0.5
    steps = [human(near, step) for step in range(2000)]
    assert all(o.pace == pytest.approx(0.15) and not o.pause for o in steps)
    assert all(o.drift == (0.0, 0.0, 0.0) for o in steps)
    assert calm.to_dict()["jitter_range"] == [1.0, 1.0]  # recorded in meta.json


def test_a_carried_object_marks_no_contact():
    # the hand grasps an object 5 cm away at rest (z = 0.02; the reset state at step 0 is
    # stale, z = 0), lifts it by 3 cm and carries it to the goal: near contact at the
    # grasp, free while carrying, near again at the goal
    goal = [0.5, 0.0, 0.05]
    path = [([0.0, 0.0, 0.07], [0.0, 0.0, 0.0])]  # step 0: stale object height
    path += [([0.0, 0.0, 0.07], [0.0, 0.0, 0.02])] * 2  # resting, hand 5 cm above it
    path += [([0.0, 0.0, 0.025], [0.0, 0.0, 0.025])]  # 0.5 cm up: not carried yet
    path += [([x, 0.0, 0.05], [x, 0.0, 0.05]) for x in (0.0, 0.2, 0.42)]  # carried
    path += [([0.3, 0.0, 0.07], [0.0, 0.0, 0.02])]  # set down (back at rest), hand away
    observations = np.stack([observation_at(hand, obj, goal) for hand, obj in path])
    expected_carried = [False, False, False, False, True, True, True, False]
    assert lifted(observations).tolist() == expected_carried
    # contact: hand within 10 cm of the goal, or of the object where it is not carried
    hand, obj = observations[:, 0:3], observations[:, 4:7]
    to_goal = np.linalg.norm(hand - np.array(goal), axis=1)
    to_object = np.linalg.norm(hand - obj, axis=1)
    naive = [
        int(g < 0.1 or (not c and o < 0.1))
        for g, o, c in zip(to_goal, to_object, expected_carried, strict=True)
    ]
    assert naive == [1, 1, 1, 1, 0, 0, 1, 0]
    assert contact_stage(observations).tolist() == naive
    assert contact_stage(torch.as_tensor(observations)).tolist() == naive
    # the operator stages its steps the same way, one at a time
    for model in ("none", "contact", "human"):
        operator = HumanPace(
            DemoSettings(("pick-place-v3",), 1, model, 0.15), np.random.default_rng(0)
        )
        stages = [operator(o, step).stage for step, o in enumerate(observations)]
        assert stages == naive, model
    with pytest.raises(ValueError, match="lift_height"):
        DemoSettings(("reach-v3",), 1, lift_height=0.0)


def test_pick_place_carry_is_free_motion(tmp_path):
    # a real demonstration: the puck carried through the air is transport, not contact
    settings = DemoSettings(("pick-place-v3",), 1, "human", 0.15, seed=1)
    rows, _ = load_demonstrations(collect_metaworld(settings, tmp_path / "data", progress=False))
    observation = rows["observation"].double().numpy()
    carried = lifted(observation)
    near_object = np.linalg.norm(observation[:, 0:3] - observation[:, 4:7], axis=1) < 0.1
    far_from_goal = np.linalg.norm(observation[:, 0:3] - observation[:, 36:39], axis=1) >= 0.1
    carry = carried & near_object & far_from_goal
    assert carry.sum() >= 20  # the hand holds the puck for a stretch away from the goal
    assert (rows["stage"].numpy()[carry] == 0).all()
    assert (rows["stage"].numpy()[~carried & near_object] == 1).all()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    settings = DemoSettings(("reach-v3", "drawer-close-v3"), 2, "human", 0.15)
    out = tmp_path_factory.mktemp("demos") / "data"
    return settings, collect_metaworld(settings, out, progress=False)


def test_collected_demonstrations(demos):
    settings, out = demos
    rows, meta = load_demonstrations(out)
    assert meta["episodes"] == 4 and meta["successes"] == 4 and meta["attempts"] >= 4
    assert set(meta["counts"]) == {"reach-v3", "drawer-close-v3"}
    assert meta["action_kinds"] == ["delta", "delta", "delta", "absolute"]
    assert meta["settings"]["pace_model"] == "human" and meta["steps"] == rows.shape[0]
    episodes = rows["episode"]
    assert episodes.unique().tolist() == [0, 1, 2, 3]
    for e in range(4):
        mask = episodes == e
        steps = rows["step"][mask]
        assert steps.tolist() == list(range(len(steps)))
        done = rows["next", "done"][mask][:, 0]
        assert done[-1] and not done[:-1].any()
        assert rows["next", "success"][mask][-1].item()  # only successful demonstrations
    assert (
        rows["task"][:, 0][episodes < 2].eq(0).all()
        and rows["task"][:, 0][episodes >= 2].eq(1).all()
    )
    # the arm is slowed by the recorded pace (plus a drift near contact), the gripper is not;
    # it holds still in a pause
    pause, free = rows["pause"], rows["stage"] == 0
    assert (rows["action"][free][:, :3].abs() <= rows["pace"][free][:, None] + 1e-6).all()
    assert (rows["action"][pause][:, :3] == 0).all() and pause.any()
    assert (rows["pace"][pause] == 0).all() and rows["stage"].unique().tolist() == [0, 1]
    assert rows["pace"][~pause].max() <= 0.55 * 1.3 + 1e-6
    # each row's stage is the one of the observation its action was taken at
    for e in range(4):
        mask = episodes == e
        recomputed = contact_stage(rows["observation"][mask].double().numpy())
        np.testing.assert_array_equal(rows["stage"][mask].numpy(), recomputed)


def test_rerun_reuses_and_changed_settings_rewrite(demos):
    settings, out = demos
    stamp = (out / "meta.json").stat().st_mtime_ns
    assert collect_metaworld(settings, out, progress=False) == out
    assert (out / "meta.json").stat().st_mtime_ns == stamp
    # a collection written before jitter_range existed records none: it was made with the
    # jitter of [0.5, 1.5] that was fixed then, and is reused for those settings only
    written = (out / "meta.json").read_text()
    meta = json.loads(written)
    del meta["settings"]["jitter_range"]
    (out / "meta.json").write_text(json.dumps(meta))
    try:
        stamp = (out / "meta.json").stat().st_mtime_ns
        assert settings.jitter_range == (0.5, 1.5)
        assert collect_metaworld(settings, out, progress=False) == out
        assert (out / "meta.json").stat().st_mtime_ns == stamp
        calm = dataclasses.replace(settings, jitter_range=(1.0, 1.0))
        with pytest.warns(UserWarning, match=r"jitter_range \[0.5, 1.5\] -> \[1.0, 1.0\]"):
            assert not reuse_collection(
                out, "metaworld", calm.to_dict(), unrecorded=calm.UNRECORDED
            )
    finally:
        (out / "meta.json").write_text(written)
    with pytest.raises(ValueError, match="no scripted expert"):
        collect_metaworld(DemoSettings(("not-a-task-v3",), 1), out.parent / "bad", progress=False)
    assert not (out.parent / "bad").exists()
    assert not list(out.parent.glob(".*-*"))  # nothing half-written


def test_training_buffer_windows_stop_at_episode_ends(demos):
    _, out = demos
    rows, meta = load_demonstrations(out)
    spec = SpeedSpec.from_meta(meta, ratios=[0.8, 1.0, 1.5], horizon=8)
    buffer = make_training_buffer(rows, spec, batch_size=64)
    sample = buffer.sample()
    assert sample["autospeed", "candidates"].shape == (64, 3, 8, 4)
    # the last step of each episode has a one-step window: only its first action is valid
    windows = buffer.storage[:]
    last = rows["next", "done"][:, 0]
    assert (~windows["action_is_pad"][last]).sum(-1).eq(1).all()
    torch.testing.assert_close(windows["vla_action", "chunk"][last][:, 0], rows["action"][last])
    meta_on_disk = json.loads((out / "meta.json").read_text())
    assert meta_on_disk["delta_dims"] == [0, 1, 2]


def test_oversampled_collection_records_the_finer_rate(tmp_path):
    base = DemoSettings(("reach-v3",), 1, "none", 1.0)
    rows, meta = load_demonstrations(collect_metaworld(base, tmp_path / "x1", progress=False))
    fine = DemoSettings(("reach-v3",), 1, "none", 1.0, oversample=2)
    rows2, meta2 = load_demonstrations(collect_metaworld(fine, tmp_path / "x2", progress=False))
    assert meta2["fps"] == 160 and meta2["steps"] == 2 * meta["steps"]
    # the hand's displacement over each recorded step is kept, split over two steps
    pairs = rows2["action"][:, :3].reshape(-1, 2, 3).sum(1)
    torch.testing.assert_close(pairs, rows["action"][:, :3], atol=1e-5, rtol=0)
    cfg = OmegaConf.create(
        {
            "env": {"name": "metaworld"},
            "eval": {"max_steps": 10},
            "model": {"image": {"cameras": []}},
        }
    )
    with pytest.raises(ValueError, match=r"at 80 Hz but the demonstrations recorded .* 160"):
        make_eval_env(cfg, meta2, 0)


def test_the_expert_reference_runs_the_evaluation_seeds_at_full_speed():
    from autospeed_rl.config import make_config
    from autospeed_rl.data.metaworld_demos import ScriptedExpert
    from autospeed_rl.eval import eval_seeds, evaluate_expert

    config = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "metaworld_quick.yaml"
    cfg = make_config(config, ["eval.seed=7", "eval.episodes=2", "eval.max_steps=200"])
    meta = {"tasks": ["reach-v3", "drawer-close-v3"], "obs_dim": 39, "fps": 80}
    results = evaluate_expert(cfg, meta, progress=False)
    for task_id, task in enumerate(meta["tasks"]):
        assert (
            [r.seed for r in results[task]]
            == eval_seeds(cfg, task_id)
            == [
                7 + 1000 * task_id,
                8 + 1000 * task_id,
            ]
        )
        for r in results[task]:
            # a hand-written loop of the clipped expert from the same seed
            env = MetaWorldEnv(task, task_id=task_id, max_steps=200)
            env.set_seed(r.seed)
            td, steps, expert = env.reset(), 0, ScriptedExpert(task)
            while not td.get("success", torch.zeros(1, dtype=torch.bool)).item():
                action = np.clip(
                    expert.policy.get_action(td["observation"].double().numpy()), -1, 1
                )
                td = env.step(td.set("action", torch.as_tensor(action).float()))["next"]
                steps += 1
            assert r.success and r.steps_to_success == steps
            assert len(r.speed_trace) == len(r.stage_trace) == r.steps
            assert 0 < max(r.speed_trace) < 0.02  # the mocap moves <= 1 cm per step
    no_simulator = OmegaConf.merge(cfg, {"env": {"name": "none"}})
    assert evaluate_expert(no_simulator, meta, progress=False) is None


def test_a_pixel_policy_sees_its_cameras_and_the_expert_renders_none(monkeypatch):
    import autospeed_rl.eval as evaluation
    from autospeed_rl.config import make_config
    from autospeed_rl.eval import evaluate_expert

    config = (
        Path(__file__).resolve().parents[1] / "recipes" / "configs" / "metaworld_pixels_cpu.yaml"
    )
    cfg = make_config(config, ["eval.episodes=1", "eval.max_steps=5"])
    meta = {"tasks": ["reach-v3"], "obs_dim": 39, "fps": 80, "render_quality": "fast",
            "cameras": {"corner2": [12, 16]}}  # fmt: skip
    env, _ = make_eval_env(cfg, meta, 0)
    assert env.reset()["pixels", "corner2"].shape == (3, 12, 16)
    env, _ = make_eval_env(cfg, meta, 0, cameras=False)
    assert "pixels" not in env.reset().keys()

    observed = []  # what the expert's episodes observed, read from the real env

    def make_env(*args, **kwargs):
        env, probes = make_eval_env(*args, **kwargs)
        observed.append(set(env.reset().keys()))
        return env, probes

    monkeypatch.setattr(evaluation, "make_eval_env", make_env)
    results = evaluate_expert(cfg, meta, progress=False)
    assert len(results["reach-v3"]) == 1
    assert observed and all("pixels" not in keys and "observation" in keys for keys in observed)


def test_the_human_gripper_lags_the_expert_at_the_pace(tmp_path):
    from autospeed_rl.data.metaworld_demos import ScriptedExpert

    settings = DemoSettings(("push-v3",), 1, "human", 0.15)
    rows, _ = load_demonstrations(collect_metaworld(settings, tmp_path / "push", progress=False))
    expert = ScriptedExpert("push-v3")
    commands = [expert.action(o)[3] for o in rows["observation"].double().numpy()]
    executed, pace = rows["action"][:, 3].double().numpy(), rows["pace"].double().numpy()
    gripper = commands[0]
    for t in range(len(rows)):
        if t:
            gripper = gripper + settings.gripper_rate * pace[t] * (commands[t] - gripper)
        assert executed[t] == pytest.approx(gripper, abs=1e-6)
    assert len(set(np.round(commands, 3))) > 1  # the expert did close the gripper


def test_expert_success_script_counts_the_collections_attempts():
    script = ROOT / "recipes" / "metaworld_expert_success.py"
    config = ROOT / "recipes" / "configs" / "metaworld_mt50.yaml"
    result = run_script(
        script,
        "--config",
        str(config),
        "--attempts",
        "3",
        "env.tasks=[reach-v3]",
        "data.pace_model=none",
        "data.pace_min=1.0",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    # the expert's own rollouts from the collection's first three seeds, step by step
    env, expert = MetaWorldEnv("reach-v3", max_steps=500), ScriptedExpert("reach-v3")
    lengths = []
    for attempt in range(3):
        env.set_seed(attempt_seed(0, 0, attempt))
        rollout = env.rollout(500, expert)
        if rollout["next", "success"][-1].item():
            lengths.append(rollout.shape[0])
    env.close()
    assert lengths, "reach-v3's expert succeeds from these seeds"
    line = next(line for line in result.stdout.splitlines() if line.startswith("reach-v3"))
    assert line.split()[1:4] == [str(len(lengths)), "of", "3"]
    assert line.split()[5] == f"{sum(lengths) / len(lengths):.0f}"
    assert "(a collection would stop): none" in result.stdout
