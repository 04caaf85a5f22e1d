"""TemporalEnsemble and NTA against ACT's loop and against smooth paths, in real torchrl envs."""

import copy
import functools

import numpy as np
import pytest
import torch
from reference import act_temporal_ensemble, paper_retime
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from autospeed_rl.envs import PointMassEnv
from autospeed_rl.launch import forkserver
from autospeed_rl.transforms import NonlinearTemporalAggregation, TemporalEnsemble, aggregate_step

H, D = 8, 3
CHUNK, RATIO, PROGRESS = ("vla_action", "chunk"), ("autospeed", "ratio"), ("autospeed", "progress")
CHUNK_ID = ("autospeed", "chunk_id")


def make_env(transform, *, control="absolute", batch_size=(), max_steps=1000):
    base = PointMassEnv(
        D, control=control, batch_size=batch_size, max_steps=max_steps, end_on_success=False
    )
    return TransformedEnv(base, transform)


def path(t: torch.Tensor) -> torch.Tensor:
    """A smooth demonstration path [..., D] at (fractional) demonstration times t."""
    t = t.to(torch.float64).unsqueeze(-1)
    d = torch.arange(D, dtype=torch.float64)
    return 0.4 * torch.sin(0.05 * t + d) + 0.1 * torch.cos(0.021 * t * (d + 1))


class RandomChunks:
    """A policy emitting random chunks every `every` steps, remembering what it emitted.

    It numbers its chunks (1, 2, ...): the rollout carries the last one, with its number,
    into the steps it skips.
    """

    def __init__(self, batch=(), every=1, ratio=None, seed=0):
        self.batch, self.every, self.ratio = tuple(batch), every, ratio
        self.gen = torch.Generator().manual_seed(seed)
        self.issued, self.step = {}, 0

    def __call__(self, td):
        if self.step % self.every == 0:
            chunk = 0.5 * torch.randn(*self.batch, H, D, generator=self.gen)
            td.set(CHUNK, chunk)
            td.set(CHUNK_ID, torch.full((*self.batch, 1), len(self.issued) + 1))
            if self.ratio is not None:
                td.set(RATIO, torch.full((*self.batch, 1), self.ratio))
            self.issued[self.step] = chunk
        self.step += 1
        return td


def naive_aggregate(chunks, ratios, elapsed, decay, oldest, is_delta):
    """aggregate_step's formula, one env and one chunk at a time, in issue order."""
    slots, horizon, dims = chunks.shape
    order = [(oldest + i) % slots for i in range(slots)]
    covering = [c for c in order if 0 <= elapsed[c] / ratios[c] <= horizon - 1]
    if not covering:
        return np.zeros(dims), 0.0
    weights = np.exp(-decay * np.arange(len(covering)))
    weights /= weights.sum()
    index = {c: elapsed[c] / ratios[c] for c in covering}
    weighted = list(zip(weights, covering, strict=True))
    action = sum(w * paper_retime(chunks[c], [index[c]], 2)[0, 1] for w, c in weighted)
    speed = float(sum(w * ratios[c] for w, c in weighted))
    moved, total = np.zeros(dims), 0.0
    for w, c in weighted:
        end = index[c] + speed / ratios[c]
        if end <= horizon:  # the increment stays on the chunk's path
            path = np.concatenate([np.zeros((1, dims)), np.cumsum(chunks[c], axis=0)])
            at = paper_retime(path, [index[c], end], 2)[:, 1]  # the path at k_c and at end
            moved, total = moved + w * (at[1] - at[0]), total + w
    # no increment on its path: the delta dims command no motion
    return np.where(is_delta, moved / total if total > 0 else 0.0, action), speed


@pytest.mark.parametrize("oldest", [0, 5])
@pytest.mark.parametrize("decay", [0.0, 0.3])
def test_aggregate_step_matches_a_loop_over_the_chunks(oldest, decay):
    gen = torch.Generator().manual_seed(oldest)
    num, slots, dims = 3, 12, 4
    chunks = torch.randn(num, slots, H, dims, generator=gen, dtype=torch.float64)
    ratios = 0.7 + 1.5 * torch.rand(num, slots, generator=gen, dtype=torch.float64)
    elapsed = 12 * torch.rand(num, slots, generator=gen, dtype=torch.float64) - 1
    elapsed[0, ::3] = -torch.inf  # empty slots
    elapsed[2] = -torch.inf  # an env that nothing covers
    is_delta = torch.tensor([True, False, True, False])
    action, speed, covered = aggregate_step(
        chunks, ratios, elapsed, decay=decay, oldest=oldest, is_delta=is_delta
    )
    for n in range(num):
        expected, expected_speed = naive_aggregate(
            chunks[n].numpy(),
            ratios[n].numpy(),
            elapsed[n].numpy(),
            decay,
            oldest,
            is_delta.numpy(),
        )
        np.testing.assert_allclose(action[n].numpy(), expected, atol=1e-10)
        assert speed[n].item() == pytest.approx(expected_speed, abs=1e-12)
    assert covered.tolist() == [True, True, False]


@pytest.mark.parametrize("every", [1, 3, 11])
@pytest.mark.parametrize("decay", [0.0, 0.01, 0.5])
def test_temporal_ensemble_matches_act_loop(every, decay):
    env = make_env(TemporalEnsemble(H, decay=decay), batch_size=[2])
    policy = RandomChunks(batch=[2], every=every)
    rollout = env.rollout(40, policy, break_when_any_done=False)
    executed = rollout["next", "executed_action"]
    for b in range(2):
        issued = {t: c[b].numpy() for t, c in policy.issued.items()}
        expected = act_temporal_ensemble(issued, 40, decay)
        np.testing.assert_allclose(executed[b].numpy(), expected, atol=1e-6)


@pytest.mark.parametrize("decay", [0.0, 0.01, 0.5])
def test_nta_at_unit_ratio_is_act_temporal_ensembling(decay):
    env = make_env(NonlinearTemporalAggregation(H, decay=decay), batch_size=[2])
    policy = RandomChunks(batch=[2], ratio=1.0)
    rollout = env.rollout(30, policy, break_when_any_done=False)
    for b in range(2):
        issued = {t: c[b].numpy() for t, c in policy.issued.items()}
        np.testing.assert_allclose(
            rollout["next", "executed_action"][b].numpy(),
            act_temporal_ensemble(issued, 30, decay),
            atol=1e-6,
        )
    np.testing.assert_allclose(rollout[PROGRESS][0, :, 0].numpy(), np.arange(30), atol=1e-9)


def path_policy(ratio_at, *, delta=False):
    """Reads the progress clock and emits the path from there on at the step's own ratio."""
    step = [0]

    def policy(td):
        tau = td.get(PROGRESS)[..., 0].to(torch.float64)
        r = ratio_at(step[0])
        k = torch.arange(H + 1, dtype=torch.float64)
        points = path(tau.unsqueeze(-1) + k * r)  # [..., H + 1, D]
        chunk = points[..., 1:, :] - points[..., :-1, :] if delta else points[..., :H, :]
        td.set(CHUNK, chunk.float())
        td.set(RATIO, torch.full((*tau.shape, 1), float(r)))
        step[0] += 1
        return td

    return policy


@pytest.mark.parametrize("ratio", [0.6, 1.0, 1.7])
def test_nta_at_constant_ratio_executes_the_path_at_that_speed(ratio):
    env = make_env(NonlinearTemporalAggregation(H))
    rollout = env.rollout(60, path_policy(lambda s: ratio), break_when_any_done=False)
    s = torch.arange(60, dtype=torch.float64)
    np.testing.assert_allclose(rollout[PROGRESS][:, 0].numpy(), (s * ratio).numpy(), atol=1e-4)
    np.testing.assert_allclose(
        rollout["next", "executed_action"].numpy(), path(s * ratio).numpy(), atol=1e-5
    )


def varying_ratio(s):
    return 1.0 + 0.6 * np.sin(0.15 * s)


def test_nta_with_a_varying_ratio_follows_the_path_within_interpolation_error():
    env = make_env(NonlinearTemporalAggregation(H))
    rollout = env.rollout(80, path_policy(varying_ratio), break_when_any_done=False)
    tau = rollout[PROGRESS][:, 0].to(torch.float64)
    error = (rollout["next", "executed_action"].double() - path(tau)).abs().max().item()
    assert error < 1e-3, error  # the path spans +-0.5: the chunks disagree by interpolation only
    speed = tau.diff()
    ratios = torch.tensor([varying_ratio(s) for s in range(80)])
    assert ((speed >= ratios.min() - 1e-6) & (speed <= ratios.max() + 1e-6)).all()
    # a mixture of stale and fresh ratios, not the newest alone
    assert not torch.allclose(speed, ratios[:-1].to(speed), atol=1e-3)


@pytest.mark.parametrize("ratio_at", [lambda s: 1.5, varying_ratio], ids=["constant", "varying"])
def test_nta_delta_dims_follow_the_path_increments(ratio_at):
    transform = NonlinearTemporalAggregation(H, delta_dims=list(range(D)))
    env = make_env(transform, control="delta")
    rollout = env.rollout(60, path_policy(ratio_at, delta=True), break_when_any_done=False)
    tau = torch.cat(
        [rollout[PROGRESS][:, 0], rollout["next", "autospeed", "progress"][-1:, 0]]
    ).double()
    increments = path(tau[1:]) - path(tau[:-1])
    error = (rollout["next", "executed_action"].double() - increments).abs().max().item()
    assert error < (1e-5 if ratio_at(0) == 1.5 else 1e-3), error
    # the position integrates the increments: it lands on the path. With a varying ratio the
    # DCT interpolant flattens near a chunk's end, so increments run a little short: the
    # drift stays within 1% of the distance covered.
    start = rollout["observation"][0, :D].double()
    moved = rollout["next", "observation"][-1, :D].double() - start
    expected = path(tau[-1]) - path(tau[0])
    drift = (moved - expected).abs().max().item()
    assert drift < (1e-5 if ratio_at(0) == 1.5 else 0.01 * expected.abs().max().item()), drift


def test_skipped_steps_keep_aggregating_and_uncovered_steps_hold():
    env = make_env(NonlinearTemporalAggregation(H, decay=0.0), control="absolute")
    policy = RandomChunks(every=12, ratio=2.0)  # a chunk covers (H - 1) * 2 / 2 + 1 = 8 steps
    rollout = env.rollout(24, policy, break_when_any_done=False)
    executed, progress = rollout["next", "executed_action"], rollout[PROGRESS][:, 0]
    first = policy.issued[0]
    for s in range(8):  # k = 2 s / 2 = s: the chunk's own steps
        torch.testing.assert_close(executed[s], first[s], atol=1e-6, rtol=0)
    for s in range(8, 12):  # nothing covers: hold the last action, the clock stops
        torch.testing.assert_close(executed[s], first[H - 1], atol=1e-6, rtol=0)
        assert progress[s].item() == pytest.approx(16.0)
    torch.testing.assert_close(executed[12], policy.issued[12][0], atol=1e-6, rtol=0)


def test_delta_dims_hold_means_no_motion():
    env = make_env(NonlinearTemporalAggregation(H, delta_dims=[0, 1, 2]), control="delta")
    policy = RandomChunks(every=20, ratio=1.0)
    rollout = env.rollout(12, policy, break_when_any_done=False)
    assert (rollout["next", "executed_action"][H:] == 0).all()


def test_partial_reset_clears_only_the_envs_being_reset():
    env = make_env(NonlinearTemporalAggregation(H, decay=0.1), batch_size=[3])
    policy = RandomChunks(batch=[3], ratio=1.0, seed=3)
    td = env.reset()
    executed = []
    for s in range(10):
        if s == 5:
            reset = torch.tensor([False, True, False]).view(3, 1)
            td = env.reset(td.set("_reset", reset))
            assert td[PROGRESS][:, 0].tolist() == [5.0, 0.0, 5.0]
        td = env.step(policy(td))
        executed.append(td["next", "executed_action"])
        td = env._step_mdp(td)
    executed = torch.stack(executed, dim=1)
    for b in (0, 2):  # untouched: the whole history aggregates
        issued = {t: c[b].numpy() for t, c in policy.issued.items()}
        np.testing.assert_allclose(
            executed[b].numpy(), act_temporal_ensemble(issued, 10, 0.1), atol=1e-6
        )
    after_reset = {t - 5: c[1].numpy() for t, c in policy.issued.items() if t >= 5}
    np.testing.assert_allclose(
        executed[1, 5:].numpy(), act_temporal_ensemble(after_reset, 5, 0.1), atol=1e-6
    )


@pytest.mark.parametrize(
    "transform",
    [
        lambda: TemporalEnsemble(H),
        lambda: NonlinearTemporalAggregation(H),
        lambda: NonlinearTemporalAggregation(H, delta_dims=[1], window=5),
    ],
    ids=["ensemble", "nta", "nta-delta"],
)
@pytest.mark.parametrize("batch_size", [(), (4,), (2, 3)])
def test_env_specs(transform, batch_size):
    env = make_env(transform(), batch_size=batch_size)
    check_env_specs(env)
    assert CHUNK in env.full_action_spec.keys(True, True)
    assert "action" not in env.full_action_spec.keys(True, True)
    assert env.full_action_spec[CHUNK].shape == (*batch_size, H, D)
    if isinstance(env.transform, TemporalEnsemble):
        assert RATIO not in env.full_action_spec.keys(True, True)
        assert PROGRESS not in env.observation_spec.keys(True, True)
    else:
        assert env.full_action_spec[RATIO].shape == (*batch_size, 1)
        assert env.observation_spec[PROGRESS].shape == (*batch_size, 1)


def transformed_point_mass():
    return make_env(NonlinearTemporalAggregation(H))


def test_inside_and_outside_serial_env():
    inside = SerialEnv(2, transformed_point_mass)
    check_env_specs(inside)
    outside = TransformedEnv(
        SerialEnv(2, functools.partial(PointMassEnv, D, end_on_success=False)),
        NonlinearTemporalAggregation(H),
    )
    check_env_specs(outside)
    policy = RandomChunks(batch=[2], ratio=1.0, seed=5)
    rollout = outside.rollout(12, policy, break_when_any_done=False)
    for b in range(2):
        issued = {t: c[b].numpy() for t, c in policy.issued.items()}
        np.testing.assert_allclose(
            rollout["next", "executed_action"][b].numpy(),
            act_temporal_ensemble(issued, 12, 0.01),
            atol=1e-6,
        )


@pytest.mark.slow
@pytest.mark.parametrize("where", ["inside", "outside"])
def test_parallel_env(where):
    # forkserver: the workers unpickle what they run, as under spawn, from a server that
    # imported torch once (autospeed_rl.launch.forkserver)
    forkserver()
    if where == "inside":
        env = ParallelEnv(2, transformed_point_mass, mp_start_method="forkserver")
    else:
        base = ParallelEnv(
            2,
            functools.partial(PointMassEnv, D, end_on_success=False),
            mp_start_method="forkserver",
        )
        env = TransformedEnv(base, NonlinearTemporalAggregation(H))
    try:
        check_env_specs(env)
        policy = RandomChunks(batch=[2], ratio=1.3, seed=7)
        rollout = env.rollout(10, policy, break_when_any_done=False)
        progress = rollout[PROGRESS][..., 0]
        torch.testing.assert_close(progress, 1.3 * torch.arange(10.0).expand(2, 10))
    finally:
        env.close()


def bad_step(env, **entries):
    td = env.reset()
    for key, value in entries.items():
        td.set(tuple(key.split("/")), value)
    return env.step(td)


def test_bad_inputs_are_named_and_nothing_is_executed():
    env = make_env(NonlinearTemporalAggregation(H))
    good = {"vla_action/chunk": torch.zeros(H, D), "autospeed/ratio": torch.ones(1)}
    with pytest.raises(KeyError, match="chunk"):
        bad_step(env)
    with pytest.raises(ValueError, match=r"\(8, 3\), got \(7, 3\)"):
        bad_step(env, **{**good, "vla_action/chunk": torch.zeros(H - 1, D)})
    with pytest.raises(ValueError, match=r"\(8, 3\), got \(8, 2\)"):
        bad_step(env, **{**good, "vla_action/chunk": torch.zeros(H, 2)})
    for ratio in (float("nan"), float("inf"), 0.0, -1.0, 100.0, 0.2):  # range (0.25, 4)
        with pytest.raises(ValueError, match=r"ratio.*must lie in ratio_range \[0.25, 4.0\]"):
            bad_step(env, **{**good, "autospeed/ratio": torch.tensor([ratio])})
    with pytest.raises(KeyError, match="ratio"):
        bad_step(env, **{"vla_action/chunk": torch.zeros(H, D)})
    chunk = torch.zeros(H, D)
    chunk[2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"chunk.*nan at index \(2, 1\)"):
        bad_step(env, **{**good, "vla_action/chunk": chunk})

    # a rejected step changes nothing: the next good step runs as the first one
    env.reset()
    td = env.reset().set(CHUNK, torch.full((H, D), 0.3)).set(RATIO, torch.ones(1))
    td = env.step(td)
    torch.testing.assert_close(td["next", "executed_action"], torch.full((D,), 0.3))
    assert td["next", "autospeed", "progress"].item() == 1.0


@pytest.mark.parametrize("delta", [False, True])
def test_a_window_of_one_executes_the_newest_chunks_first_step(delta):
    transform = NonlinearTemporalAggregation(H, window=1, delta_dims=[0, 1, 2] if delta else None)
    env = make_env(transform, control="delta" if delta else "absolute")
    policy = RandomChunks(ratio=1.7, seed=11)
    rollout = env.rollout(12, policy, break_when_any_done=False)
    first_steps = torch.stack([policy.issued[t][0] for t in range(12)])
    torch.testing.assert_close(rollout["next", "executed_action"], first_steps, atol=1e-6, rtol=0)
    torch.testing.assert_close(rollout[PROGRESS][:, 0], 1.7 * torch.arange(12.0))


def test_max_speed_change_ramps_the_executed_speed_as_a_clip_loop_does():
    ratios = [1.0, 3.0, 3.0, 3.0, 0.5, 0.5, 0.5, 2.0, 1.0, 1.0]
    change = 0.4
    transform = NonlinearTemporalAggregation(H, window=1, max_speed_change=change)
    env = make_env(transform)
    step = [0]

    def policy(td):
        td.set(CHUNK, torch.randn(H, D) * 0.1)
        td.set(RATIO, torch.tensor([ratios[step[0]]]))
        step[0] += 1
        return td

    rollout = env.rollout(len(ratios), policy, break_when_any_done=False)
    speed = (rollout["next", "autospeed", "progress"] - rollout[PROGRESS])[:, 0].double()
    expected = [ratios[0]]  # the first step of an episode is not bounded
    for r in ratios[1:]:
        expected.append(min(max(r, expected[-1] - change), expected[-1] + change))
    np.testing.assert_allclose(speed.numpy(), expected, atol=1e-6)
    td = env.reset()  # a reset forgets the last speed: the first step is free again
    step[0] = 1
    td = env.step(policy(td))
    assert td["next", "autospeed", "progress"].item() == pytest.approx(3.0, abs=1e-6)
    with pytest.raises(ValueError, match="max_speed_change"):
        NonlinearTemporalAggregation(H, max_speed_change=0.0)


def test_a_bounded_speed_executes_delta_chunks_slower_along_their_path():
    transform = NonlinearTemporalAggregation(H, delta_dims=list(range(D)), max_speed_change=0.05)
    env = make_env(transform, control="delta")
    rollout = env.rollout(60, path_policy(varying_ratio, delta=True), break_when_any_done=False)
    tau = torch.cat(
        [rollout[PROGRESS][:, 0], rollout["next", "autospeed", "progress"][-1:, 0]]
    ).double()
    speed = tau.diff()
    assert speed.diff().abs().max().item() <= 0.05 + 1e-5  # the clock is observed in float32
    ratios = torch.tensor([varying_ratio(s) for s in range(60)])
    assert (speed - ratios).abs().max().item() > 0.2  # the bound did hold the speed back
    increments = path(tau[1:]) - path(tau[:-1])  # still on the path, at the executed speed
    error = (rollout["next", "executed_action"].double() - increments).abs().max().item()
    assert error < 2e-3, error


@pytest.mark.parametrize("numbered", [False, True])
def test_a_chunk_reissued_by_a_deterministic_policy_is_stored_each_time(numbered):
    # the same values every step (an unchanged observation): each is a new chunk, whether
    # unnumbered or numbered 1, 2, ...; only a carried-over number marks a repeat
    chunk = torch.linspace(-0.5, 0.5, H * D).view(H, D)
    env = make_env(TemporalEnsemble(H, decay=0.1))
    count = iter(range(1, 100))

    def same_chunk(td):
        td.set(CHUNK, chunk.clone())
        return td.set(CHUNK_ID, torch.tensor([next(count)])) if numbered else td

    rollout = env.rollout(12, same_chunk, break_when_any_done=False)
    expected = act_temporal_ensemble(dict.fromkeys(range(12), chunk.numpy()), 12, 0.1)
    np.testing.assert_allclose(rollout["next", "executed_action"].numpy(), expected, atol=1e-6)


def test_bad_chunk_numbers_are_named():
    env = make_env(NonlinearTemporalAggregation(H))
    good = {"vla_action/chunk": torch.zeros(H, D), "autospeed/ratio": torch.ones(1)}
    for bad in (torch.tensor([-1]), torch.tensor([1.0])):
        with pytest.raises(ValueError, match="chunk_id.*integers >= 0"):
            bad_step(env, **good, **{"autospeed/chunk_id": bad})
    with pytest.raises(ValueError, match=r"chunk_id.*\(1,\), got \(2,\)"):
        bad_step(env, **good, **{"autospeed/chunk_id": torch.tensor([1, 2])})


def test_the_history_follows_the_device_and_a_clone_starts_fresh():
    transform = NonlinearTemporalAggregation(H, delta_dims=[0])
    env = make_env(transform, batch_size=[2])
    env.rollout(5, RandomChunks(batch=[2], ratio=1.5, seed=1), break_when_any_done=False)
    history = transform._history.tensors()
    assert history["starts"].shape == (2, 4 * H)
    assert transform.state_dict() == {}  # run-time state, never saved
    before = {name: value.clone() for name, value in history.items()}

    # the clone runs on another batch size, and the original's history stays as it was
    clone = transform.clone()
    assert clone._history is None
    other = make_env(clone, batch_size=[3])
    rollout = other.rollout(4, RandomChunks(batch=[3], ratio=1.0, seed=2))
    assert rollout["next", "executed_action"].shape == (3, 4, D)
    for name, value in transform._history.tensors().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)

    # a copy (as ParallelEnv's workers get) goes on from the same history, on its own
    copied = copy.deepcopy(env)
    for name, value in copied.transform._history.tensors().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)
    copied.step(RandomChunks(batch=[2], ratio=1.5, seed=3)(TensorDict({}, [2])))
    assert not torch.equal(copied.transform._history.progress, before["progress"])
    torch.testing.assert_close(transform._history.progress, before["progress"], rtol=0, atol=0)

    # the module's conversions reach the history as they reach buffers: a dtype cast the
    # floating tensors only, a move or shared memory every tensor
    transform.share_memory()
    assert all(value.is_shared() for value in transform._history.tensors().values())
    transform.half()
    halved = {name: value.dtype for name, value in transform._history.tensors().items()}
    assert halved == {
        name: torch.float16 if value.is_floating_point() else value.dtype
        for name, value in before.items()
    }
    transform.to("meta")
    moved = transform._history.tensors()
    assert set(moved) == set(before) and {v.device.type for v in moved.values()} == {"meta"}
