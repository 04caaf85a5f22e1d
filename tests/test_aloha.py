"""ALOHA: the joint-position env, the scripted experts, human-paced demonstrations on disk."""

from pathlib import Path

import numpy as np
import pytest
import torch
from launch import run_script
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs, step_mdp

pytest.importorskip("gym_aloha")

ROOT = Path(__file__).resolve().parents[1]

from autospeed_rl.config import make_config  # noqa: E402
from autospeed_rl.data import load_demonstrations  # noqa: E402
from autospeed_rl.data.aloha_demos import (  # noqa: E402
    ALIGN_FROM_SEGMENT,
    SCHEDULES,
    SUCCESS_HOLD,
    AlohaDemoSettings,
    AlohaExpertPolicy,
    ScriptedExpert,
    collect_aloha,
    record_episode,
)
from autospeed_rl.envs.aloha import (  # noqa: E402
    ALOHA_TASKS,
    OBS_DIM,
    AlohaEnv,
    aloha_stage,
    sample_object_poses,
)

ARM = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
# The arm joints' ranges, as bimanual_viperx_*.xml declare them (waist to wrist rotate).
ARM_RANGE = [
    (-3.14158, 3.14158),
    (-1.85005, 1.25664),
    (-1.76278, 1.6057),
    (-3.14158, 3.14158),
    (-1.8675, 2.23402),
    (-3.14158, 3.14158),
]


def contact_pairs(physics) -> set[tuple[str, str]]:
    """The names of the geoms in contact, each pair in both orders."""
    pairs = set()
    for contact in physics.data.contact[: physics.data.ncon]:
        a = physics.model.id2name(contact.geom1, "geom")
        b = physics.model.id2name(contact.geom2, "geom")
        pairs |= {(a, b), (b, a)}
    return pairs


def replay(env, seed, actions):
    """Steps ``actions`` ``[T, 14]`` from the placement of ``seed``; the stacked steps."""
    env.set_seed(seed)
    td = env.reset()
    steps = []
    for action in actions:
        td["action"] = action
        td = env.step(td)
        steps.append(td.clone())
        if td["next", "done"].item():
            break
        td = step_mdp(td)
    return torch.stack(steps)


@pytest.mark.parametrize("task", ALOHA_TASKS)
@pytest.mark.parametrize("high_gain", [False, True])
def test_env_specs(task, high_gain):
    env = AlohaEnv(task, high_gain=high_gain, task_id=2)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (OBS_DIM,) and td["observation"].dtype == torch.float32
    assert td["task"].item() == 2 and "pixels" not in td.keys()
    low, high = env.action_spec.space.low, env.action_spec.space.high
    for arm in (slice(0, 6), slice(7, 13)):
        torch.testing.assert_close(low[arm], torch.tensor([r[0] for r in ARM_RANGE]))
        torch.testing.assert_close(high[arm], torch.tensor([r[1] for r in ARM_RANGE]))
    assert low[[6, 13]].tolist() == [0, 0] and high[[6, 13]].tolist() == [1, 1]


def test_serial_env():
    env = SerialEnv(2, lambda: AlohaEnv("insertion", max_steps=3))
    try:
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout["next", "observation"].shape == (2, 3, OBS_DIM)
        assert rollout["next", "truncated"][:, -1].all()
    finally:
        env.close()


@pytest.mark.parametrize("task", ALOHA_TASKS)
def test_seeded_placements(task):
    env, other = AlohaEnv(task), AlohaEnv(task)

    def objects(e, seed):
        e.set_seed(seed)
        return e.reset()["observation"][34:48]

    seven = objects(env, 7)
    torch.testing.assert_close(objects(other, 7), seven)
    assert not torch.allclose(objects(env, 8), seven)
    # ACT's ranges: the cube (or the peg) right of centre, the socket left of it
    lows = {"transfer_cube": (0.0, 0.4), "insertion": (0.1, 0.4)}[task]
    highs = {"transfer_cube": (0.2, 0.6), "insertion": (0.2, 0.6)}[task]
    for seed in range(10):
        pose = objects(env, seed)
        assert lows[0] <= pose[0] <= highs[0] and lows[1] <= pose[1] <= highs[1]
        if task == "insertion":
            assert -0.2 <= pose[7] <= -0.1 and 0.4 <= pose[8] <= 0.6
        else:
            assert (pose[7:] == 0).all()


@pytest.mark.parametrize("task", ALOHA_TASKS)
def test_scripted_expert_succeeds(task):
    settings = AlohaDemoSettings((task,))
    env = AlohaEnv(task)  # terminates at success
    for seed in range(3):
        demo = record_episode(task, seed, settings)
        assert demo is not None
        first = int(demo["next", "success"][:, 0].nonzero()[0, 0])
        assert len(demo) == first + 1 + SUCCESS_HOLD
        steps = replay(env, seed, demo["action"])
        assert len(steps) == first + 1 and steps["next", "terminated"][-1].item()
        assert steps["next", "reward"][-1].item() == 4
        # the reward definition, checked on the contacts at success
        pairs = contact_pairs(env.physics)
        final = steps["next", "observation"][-1]
        if task == "transfer_cube":
            assert ("red_box", "vx300s_left/10_left_gripper_finger") in pairs
            assert ("red_box", "table") not in pairs
            assert final[36] > 0.05  # the cube is off the table (its centre rests at 0.02)
        else:
            assert ("red_peg", "pin") in pairs
        # the recorded observations are the replay's
        torch.testing.assert_close(demo["observation"][: first + 1], steps["observation"])


def ramp_error(high_gain: bool) -> float:
    """Mean |q - target| of the arm joints over the last half of a 0.5 s ramp of 1 rad/s."""
    env = AlohaEnv("transfer_cube", high_gain=high_gain, end_on_success=False)
    env.set_seed(0)
    td = env.reset()
    assert td["tracking_error"].abs().max() == 0  # the servos start on their targets
    start, errors = td["observation"][:14].clone(), []
    direction = torch.ones(14)
    direction[[2, 9]] = -1  # the elbows start 0.45 rad below their upper limit
    for step in range(25):
        target = start + direction * 1.0 * 0.02 * (step + 1)
        td["action"] = target
        td = env.step(td)
        q = td["next", "observation"][:14]
        assert torch.isfinite(q).all()
        # the env's own reading of the lag is the action minus the positions reached
        torch.testing.assert_close(td["next", "tracking_error"], target - q)
        if step >= 12:
            errors.append((q - target)[ARM].abs().mean())
            torch.testing.assert_close(env.tracking(td["next", "tracking_error"]), errors[-1])
        td = td["next"]
    return float(torch.stack(errors).mean())


def test_high_gain_tracks_a_ramp_better():
    default, stiff = ramp_error(False), ramp_error(True)
    assert stiff < 0.5 * default, (default, stiff)
    assert default > 0.01  # the default servos do lag (by about 0.02 rad)


def test_the_evaluation_probes_trace_the_servos_lag_on_aloha_only():
    from autospeed_rl.envs.metaworld import MetaWorldEnv
    from autospeed_rl.eval import run_episode
    from autospeed_rl.makers import episode_probes

    assert "tracking_fn" not in episode_probes(MetaWorldEnv, "reach-v3")
    commanded = []

    def ramp(td):  # every joint 0.02 rad a step past where it is
        commanded.append(td["observation"][:14] + 0.02)
        return td.set("action", commanded[-1])

    env = AlohaEnv("transfer_cube", end_on_success=False)
    result = run_episode(env, ramp, 0, max_steps=4, **episode_probes(AlohaEnv, "transfer_cube"))
    env.set_seed(0)
    td, reached, rewards = env.reset(), [], []
    for action in commanded:  # the same episode again: the positions each step reached
        td = env.step(td.set("action", action))["next"]
        reached.append(td["observation"][:14])
        rewards.append(td["reward"].item())
    lag = [(a - q)[ARM].abs().mean().item() for a, q in zip(commanded, reached, strict=True)]
    assert result.tracking_trace == pytest.approx(lag, abs=1e-6)
    assert min(lag) > 0
    assert result.reward_trace == rewards


def test_demonstrations_round_trip(tmp_path):
    settings = AlohaDemoSettings(("transfer_cube",), num_demos=2, seed=3)
    out = collect_aloha(settings, tmp_path / "demos", progress=False)
    rows, meta = load_demonstrations(out)
    assert meta["source"] == "aloha" and meta["fps"] == 50 and meta["episodes"] == 2
    assert meta["counts"]["transfer_cube"]["successes"] == 2 == meta["successes"]
    assert meta["action_kinds"] == ["absolute"] * 14
    assert meta["action_low"][:6] == pytest.approx([r[0] for r in ARM_RANGE])
    assert meta["action_high"][7:13] == pytest.approx([r[1] for r in ARM_RANGE])
    assert rows["observation"].shape[-1] == OBS_DIM and rows["action"].shape[-1] == 14
    done = rows["next", "done"][:, 0]
    ends = done.nonzero()[:, 0]
    assert done.sum() == 2 and ends[-1] == len(rows) - 1
    for episode, (start, end) in enumerate(zip([0, ends[0] + 1], ends, strict=True)):
        chunk = rows[int(start) : int(end) + 1]
        assert (chunk["episode"] == episode).all()
        assert chunk["step"].tolist() == list(range(len(chunk)))
        assert (chunk["seed"] == chunk["seed"][0]).all()
        assert chunk["next", "success"][-1].item()
    # the first episode's actions, replayed from its seed, succeed again
    first = rows[: int(ends[0]) + 1]
    steps = replay(AlohaEnv("transfer_cube"), int(first["seed"][0]), first["action"])
    assert steps["next", "success"][-1].item()
    # equal settings reuse the data
    stamp = (out / "meta.json").stat().st_mtime_ns
    assert collect_aloha(settings, out, progress=False) == out
    assert (out / "meta.json").stat().st_mtime_ns == stamp


def test_human_pace_stretches_contact_segments():
    task = "transfer_cube"
    bounds, contact = SCHEDULES[task]
    nominal = np.diff(bounds)
    human = AlohaDemoSettings((task,), pace_model="human")
    slow = record_episode(task, 0, human)
    fast = record_episode(task, 0, AlohaDemoSettings((task,)))
    assert slow is not None and fast is not None
    assert len(slow) > 1.3 * len(fast)
    assert (fast["pace"] == 1).all() and (fast["segment"].diff() >= 0).all()
    # the steps each complete segment lasted, against its full-speed duration
    segments = slow["segment"]
    stretch = {}
    for k in range(int(segments[-1])):  # the last segment is cut at success
        steps = int((segments == k).sum())
        stretch[k] = steps / nominal[k]
        assert slow["pace"][segments == k].unique().tolist() == pytest.approx(
            [nominal[k] / steps], rel=0.1
        )
        assert (slow["stage"][segments == k] == int(contact[k])).all()
    contact_stretch = [s for k, s in stretch.items() if contact[k]]
    free_stretch = [s for k, s in stretch.items() if not contact[k]]
    assert min(contact_stretch) > max(free_stretch)
    assert all(1 / 0.6 - 0.1 <= s <= 1 / 0.3 + 0.1 for s in contact_stretch)
    assert all(1 - 0.1 <= s <= 1 / 0.7 + 0.1 for s in free_stretch)


def test_peg_offset_is_the_distance_from_the_socket_axis():
    from scipy.spatial.transform import Rotation

    from autospeed_rl.data.aloha_demos import _peg_offset

    rng = np.random.default_rng(0)
    for _ in range(5):
        rotation = Rotation.random(random_state=rng)
        x, y, z, w = rotation.as_quat()  # scipy's order; MuJoCo's is wxyz
        objects = np.zeros(14)  # the peg, then the socket: xyz + wxyz each
        objects[0:3], objects[7:10] = rng.normal(size=3), rng.normal(size=3)
        objects[10:14] = [w, x, y, z]
        axis = rotation.apply([1.0, 0.0, 0.0])
        offset = _peg_offset(objects)
        # perpendicular to the axis, and what is left of the centres' difference off it
        assert abs(offset @ axis) < 1e-12
        np.testing.assert_allclose(
            np.cross(objects[0:3] - objects[7:10] - offset, axis), 0, atol=1e-12
        )


def test_insertion_expert_aligns_the_peg_from_the_meeting_on():
    open_loop = AlohaDemoSettings(("insertion",), align_gain=0.0)
    closed = record_episode("insertion", 0, AlohaDemoSettings(("insertion",)))
    ref = record_episode("insertion", 0, open_loop)
    assert closed is not None and ref is not None
    start = int((ref["segment"] == ALIGN_FROM_SEGMENT).nonzero()[0, 0])
    # the same actions before the alignment starts, the right arm's moved from then on
    torch.testing.assert_close(closed["action"][:start], ref["action"][:start], rtol=0, atol=0)
    later = min(len(closed), len(ref))
    moved = (closed["action"][start:later] - ref["action"][start:later]).abs()
    # the peg's arm (the socket's moves only as far as the peg's contacts push it)
    assert moved[:, 7:13].max() > 1e-3 and moved[:, 7:13].max() > 10 * moved[:, :6].max()
    # the transfer cube's expert has no peg: the gain changes nothing
    cube = [
        record_episode("transfer_cube", 0, AlohaDemoSettings(("transfer_cube",), align_gain=g))
        for g in (0.0, 0.05)
    ]
    torch.testing.assert_close(cube[0]["action"], cube[1]["action"], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"align_gain must lie in \[0, 1\], got -0.1"):
        AlohaDemoSettings(("insertion",), align_gain=-0.1)


@pytest.mark.parametrize("task", ALOHA_TASKS)
def test_grasp_lift_raises_the_grasps_and_nothing_else(task):
    start = np.array([0.0, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0])
    objects = sample_object_poses(task, np.random.default_rng(0))
    paces = np.ones(len(SCHEDULES[task][1]))
    act = ScriptedExpert(task, objects, start, start, paces)
    lifted = ScriptedExpert(task, objects, start, start, paces, grasp_lift=0.01)
    # ACT's grasps: 1.5 cm below the cube's centre (right arm), 3 cm below the peg's and
    # the socket's (both arms), from the end of the descent to the end of the closing
    grasps = {
        "transfer_cube": {"right": (130, 170)},
        "insertion": {"left": (170, 220), "right": (170, 220)},
    }
    for side in ("left", "right"):
        ours, theirs = getattr(lifted, side), getattr(act, side)
        assert ours.keys() == theirs.keys()
        for time in ours:
            expected = theirs[time].copy()
            if time in grasps[task].get(side, ()):
                expected[2] += 0.01
            np.testing.assert_array_equal(ours[time], expected)
    for bad in (-0.01, 0.05, float("nan")):
        with pytest.raises(ValueError, match=r"grasp_lift must lie in \[0, 0.03\] \(m\), got"):
            AlohaDemoSettings((task,), grasp_lift=bad)
    with pytest.raises(ValueError, match=r"grasp_lift must lie in \[0, 0.03\]"):
        AlohaExpertPolicy(task, grasp_lift=-0.01)


def test_a_lifted_insertion_grasp_closes_its_fingers_clear_of_the_table():
    heights = {}
    for lift in (0.0, 0.01):
        rows = record_episode("insertion", 0, AlohaDemoSettings(("insertion",), grasp_lift=lift))
        assert rows is not None  # both succeed
        closing = rows["segment"] == 2  # "close": the arms still, the grippers closing
        # the pinch points' height while closing (observation 28:34, both grippers)
        heights[lift] = rows["observation"][closing][:, [30, 33]].mean().item()
    assert heights[0.01] - heights[0.0] == pytest.approx(0.01, abs=2e-3)


def test_the_reference_expert_grasps_as_the_collection_did():
    from autospeed_rl.eval import _make_player

    cfg = make_config(ROOT / "recipes" / "configs" / "aloha_insertion.yaml", [])
    lifted = {"settings": AlohaDemoSettings(("insertion",), grasp_lift=0.01).to_dict()}
    act = {"settings": AlohaDemoSettings(("insertion",)).to_dict()}
    # a collection written before grasp_lift existed records none (imported data no settings)
    older = {"settings": {k: v for k, v in act["settings"].items() if k != "grasp_lift"}}
    for meta, lift in ((lifted, 0.01), (act, 0.0), (older, 0.0), ({}, 0.0)):
        policy_for, _ = _make_player(cfg, meta, ("expert",))
        assert policy_for("insertion", None).settings.grasp_lift == lift  # it reads no env
    # what older collections were made with is one value for every reader: not writable
    with pytest.raises(TypeError, match="does not support item assignment"):
        AlohaDemoSettings.UNRECORDED["grasp_lift"] = 0.01


@pytest.mark.slow
@pytest.mark.parametrize("task", ALOHA_TASKS)
def test_the_expert_policy_is_the_collectors_expert_at_full_speed(task):
    from torchrl.envs import InitTracker, TransformedEnv

    seed = 3
    rows = record_episode(task, seed, AlohaDemoSettings((task,)))  # pace "none"
    success = int(rows["next", "success"].reshape(-1).nonzero()[0, 0])
    env = TransformedEnv(AlohaEnv(task, max_steps=500), InitTracker())
    policy = AlohaExpertPolicy(task)
    # planned from the observation's float32 poses where the collector plans from float64
    # ones: through the contacts the rounding grows, to a few 1e-4 rad (transfer cube) or,
    # once insertion's alignment closes the loop on it, to 1e-2 rad and a step sooner or later
    aligned = int((rows["segment"] == ALIGN_FROM_SEGMENT).nonzero()[0, 0])
    compared = len(rows) if task == "transfer_cube" else aligned
    for _ in range(2 if task == "transfer_cube" else 1):  # each episode planned afresh
        env.set_seed(seed)
        rollout = env.rollout(500, policy)  # the env ends at success
        assert bool(rollout["next", "success"][-1]) and abs(len(rollout) - success - 1) <= 1
        steps = min(compared, len(rollout))
        torch.testing.assert_close(
            rollout["action"][:steps], rows["action"][:steps], rtol=0, atol=1e-3
        )
    with pytest.raises(KeyError, match="needs 'is_init'.*InitTracker"):
        policy(env.base_env.reset())
    with pytest.raises(RuntimeError, match="first step of a rollout must have is_init True"):
        AlohaExpertPolicy(task)(env.reset().set("is_init", torch.zeros(1, dtype=torch.bool)))
    with pytest.raises(ValueError, match=r"unbatched env, got batch_size \(2,\)"):
        policy(torch.stack([env.reset(), env.reset()]))
    with pytest.raises(ValueError, match="unknown ALOHA task 'cube'"):
        AlohaExpertPolicy("cube")


def test_expert_clock():
    start = np.array([0.0, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0])
    paces = np.full(len(SCHEDULES["insertion"][1]), 0.5)
    objects = np.array([0.15, 0.5, 0.02, 1, 0, 0, 0, -0.15, 0.5, 0.02, 1, 0, 0, 0])
    expert = ScriptedExpert("insertion", objects, start, start, paces)
    assert expert.length == 800  # every segment twice as long
    # at full speed the right gripper is above the peg at step 120; at half pace at step 240
    np.testing.assert_allclose(expert(240)[8:11], objects[:3] + [0, 0, 0.08])
    assert expert(240)[15] == 1.0  # open


def observation(left=(-0.3, 0.5, 0.3), right=(0.3, 0.5, 0.3), a=(0.1, 0.5, 0.02), b=None):
    obs = torch.zeros(OBS_DIM)
    obs[28:31], obs[31:34], obs[34:37] = torch.tensor(left), torch.tensor(right), torch.tensor(a)
    if b is not None:
        obs[41:44] = torch.tensor(b)
    return obs


def test_stage():
    cube = (0.1, 0.5, 0.02)
    lifted = (0.0, 0.5, 0.25)
    states = torch.stack(
        [
            observation(a=cube),  # both grippers far: free
            observation(right=(0.1, 0.5, 0.05), a=cube),  # grasping: contact
            observation(right=(0.0, 0.5, 0.26), a=lifted),  # carrying: free
            observation(left=(-0.03, 0.5, 0.25), right=(0.0, 0.5, 0.26), a=lifted),  # hand-over
        ]
    )
    assert aloha_stage("transfer_cube", states).tolist() == [0, 1, 0, 1]
    peg, socket = (0.15, 0.5, 0.02), (-0.15, 0.5, 0.02)
    states = torch.stack(
        [
            observation(a=peg, b=socket),
            observation(left=(-0.15, 0.5, 0.05), a=peg, b=socket),
            observation(a=(0.15, 0.5, 0.15), b=(-0.15, 0.5, 0.15)),  # lifted, 0.3 m apart
            observation(a=(0.05, 0.5, 0.15), b=(-0.05, 0.5, 0.15)),  # being inserted
        ]
    )
    assert aloha_stage("insertion", states).tolist() == [0, 1, 0, 1]


def test_settings_from_config():
    overrides = ["data.num_demos=4", "data.pace_min=0.2", "data.max_steps=450", "seed=5"]
    cfg = make_config(ROOT / "recipes/configs/aloha_insertion.yaml", overrides)
    settings = AlohaDemoSettings.from_config(cfg)
    # the committed insertion config raises the grasps by 1 cm
    expected = AlohaDemoSettings(
        ("insertion",), 4, "human", 0.2, seed=5, max_steps=450, grasp_lift=0.01
    )
    assert settings == expected
    lifted = make_config(ROOT / "recipes/configs/aloha_insertion.yaml", ["data.grasp_lift=0.02"])
    assert AlohaDemoSettings.from_config(lifted).grasp_lift == 0.02


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown ALOHA task"):
        AlohaEnv("pick_place")
    with pytest.raises(ValueError, match="unknown ALOHA task"):
        aloha_stage("pick_place", torch.zeros(OBS_DIM))
    with pytest.raises(ValueError, match="unknown ALOHA tasks"):
        AlohaDemoSettings(("transfer_cube", "pick_place"))
    with pytest.raises(ValueError, match="pace_model"):
        AlohaDemoSettings(("insertion",), pace_model="contact")
    with pytest.raises(ValueError, match="slower"):
        AlohaDemoSettings(("insertion",), pace_min=0.8)


def test_expert_success_script_counts_the_seeds_that_succeed():
    script = ROOT / "recipes" / "aloha_expert_success.py"
    result = run_script(script, "--task", "transfer_cube", "--pace", "none", "--seeds", "0", "2")
    assert result.returncode == 0, result.stderr[-3000:]
    # seeds 0 and 1 succeed (test_scripted_expert_succeeds)
    assert "2 of 2 seeds 0-1 succeeded" in result.stdout and "failed: []" in result.stdout
