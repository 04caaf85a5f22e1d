"""The robot runtime: late chunks, holds, the worker thread, and the runner as the env's loop."""

import math
import threading

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import InitTracker, TransformedEnv

from autospeed_rl.deploy import (
    ChunkRunner,
    EnvRobot,
    Robot,
    SimulatedLatency,
    ThreadedPredictor,
    control_loop,
    runner_policy,
)
from autospeed_rl.envs import PointMassEnv
from autospeed_rl.keys import RATIO_KEY
from autospeed_rl.transforms import NonlinearTemporalAggregation, TemporalEnsemble

H, D = 6, 2
CHUNK = ("vla_action", "chunk")


def random_actor(ratio=None, seed=0, horizon=H):
    """An actor whose chunk is a fixed random function of the observation (so that a chunk
    can be recomputed from the observation it was predicted from), with a ratio if given."""
    gen = torch.Generator().manual_seed(seed)
    mix = torch.randn(2 * D, horizon * D, generator=gen)

    def chunk_of(observation):
        return torch.tanh(observation @ mix).view(*observation.shape[:-1], horizon, D)

    out_keys = [CHUNK]
    if ratio is None:
        return TensorDictModule(chunk_of, in_keys=["observation"], out_keys=out_keys), chunk_of

    def with_ratio(observation):
        return chunk_of(observation), torch.full((*observation.shape[:-1], 1), float(ratio))

    module = TensorDictModule(with_ratio, in_keys=["observation"], out_keys=[CHUNK, RATIO_KEY])
    return module, chunk_of


def act_loop_with_arrivals(observations, chunk_of, latency, decay, *, asynchronous):
    """ACT's all_time_actions loop (every ratio 1), for chunks that arrive late: the chunk
    predicted from the observation of step ``t`` is indexed by ``t`` (it covers steps
    ``t .. t + H - 1``) but only stored at its arrival; a step covered by nothing stored, or
    (synchronously) spent waiting, repeats the last action. The prediction schedule written
    out: one prediction in flight, started at the first step it is free (the episode's
    first arrives at once), arriving ``ceil(latency)`` steps later. Returns the actions."""
    delay = math.ceil(latency)
    steps = len(observations)
    stored = []  # (arrival step, observation step, chunk)
    actions, last, clock = [], None, 0
    in_flight = None  # (arrival, clock at its observation, chunk)
    for s in range(steps):
        arrived = False
        if s == 0:
            stored.append((0, 0, chunk_of(observations[0])))
            arrived = True
        else:
            if in_flight is not None and in_flight[0] <= s:
                stored.append(in_flight)
                in_flight, arrived = None, True
            if in_flight is None:
                in_flight = (s + delay, clock, chunk_of(observations[s]))
                if in_flight[0] <= s:
                    stored.append(in_flight)
                    in_flight, arrived = None, True
        if not asynchronous and not arrived:
            actions.append(last)
            continue
        covering = [(c, clock - t0) for _, t0, c in stored if 0 <= clock - t0 <= H - 1]
        if not covering:
            actions.append(last)
            continue
        weights = np.exp(-decay * np.arange(len(covering)))  # i = 0 the oldest arrival
        mixed = sum(w * c[k].numpy() for w, (c, k) in zip(weights, covering, strict=True))
        last = mixed / weights.sum()
        actions.append(last)
        clock += 1
    return np.stack(actions)


@pytest.mark.parametrize("latency", [0.0, 1.0, 2.5, 4.0])
@pytest.mark.parametrize("asynchronous", [True, False])
def test_late_chunks_execute_as_acts_loop_indexed_by_their_observation(latency, asynchronous):
    actor, chunk_of = random_actor()
    observations = torch.randn(30, 2 * D, generator=torch.Generator().manual_seed(1))
    runner = ChunkRunner(
        actor, lambda: TemporalEnsemble(H, decay=0.05),
        predictor=SimulatedLatency(latency), asynchronous=asynchronous,
    )  # fmt: skip
    got = np.stack([runner.act(o.numpy()) for o in observations])
    expected = act_loop_with_arrivals(
        observations, chunk_of, latency, 0.05, asynchronous=asynchronous
    )
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    # latency 0 asks every step; otherwise one prediction is in flight at a time
    assert runner.predictions == 1 + math.ceil(29 / max(1, math.ceil(latency)))


@pytest.mark.parametrize("delta", [False, True])
def test_a_late_nta_chunk_executes_as_if_stored_when_it_was_observed(delta):
    """Two chunks at one ratio r: the second stored at its observation (A) or d steps later
    with that observation's clock (B). The clock advances by r either way, so from B's
    arrival on the two execute the same actions, the first d of the second's steps skipped."""
    ratio, observed, delay = 1.7, 2, 3
    first, second = (
        torch.randn(1, H, D, generator=torch.Generator().manual_seed(s)) for s in (3, 5)
    )
    nta = {
        name: NonlinearTemporalAggregation(H, delta_dims=[0] if delta else None, decay=0.1)
        for name in "AB"
    }
    r = torch.full((1, 1), ratio)
    for name in "AB":
        nta[name].execute(first, r)
    for _ in range(1, observed):
        for name in "AB":
            nta[name].execute(None)
    clock = nta["B"].progress
    nta["A"].execute(second, r)
    for _ in range(delay - 1):
        nta["A"].execute(None)
        nta["B"].execute(None)
    nta["B"].execute(None)  # B executes the first chunk alone one step more
    arrived_a = nta["A"].execute(None)
    arrived_b = nta["B"].execute(second, r, issued_at=clock)
    torch.testing.assert_close(arrived_b, arrived_a)
    for _ in range(3):
        torch.testing.assert_close(nta["B"].execute(None), nta["A"].execute(None))


def test_a_prediction_that_outlasts_the_chunks_holds_warns_and_never_extrapolates():
    actor, chunk_of = random_actor()
    runner = ChunkRunner(actor, lambda: TemporalEnsemble(H, decay=0.0),
                         predictor=SimulatedLatency(H + 3))  # fmt: skip
    observations = torch.randn(H + 6, 2 * D, generator=torch.Generator().manual_seed(2))
    with pytest.warns(UserWarning, match="no stored chunk covered the step"):
        actions = [runner.act(o) for o in observations]
    first, second = chunk_of(observations[0]), chunk_of(observations[1])
    # the first chunk to its end, then its last action held until the second arrives at
    # period H + 4, predicted at the clock 1 and so already at its last step; then held again
    for s in range(H):
        torch.testing.assert_close(actions[s], first[s], rtol=1e-5, atol=1e-6)
    for s in range(H, H + 4):
        torch.testing.assert_close(actions[s], first[H - 1], rtol=1e-5, atol=1e-6)
    for s in (H + 4, H + 5):
        torch.testing.assert_close(actions[s], second[H - 1], rtol=1e-5, atol=1e-6)
    assert runner.held == 5
    # delta dims command no motion while they hold
    nta = NonlinearTemporalAggregation(2, delta_dims=[1])
    nta.execute(torch.ones(1, 2, 2), torch.ones(1, 1))
    nta.execute(None)
    clock = nta.progress.clone()
    torch.testing.assert_close(nta.execute(None), torch.tensor([[1.0, 0.0]]))
    assert torch.equal(nta.progress, clock)  # the clock stopped
    torch.testing.assert_close(nta.hold(), torch.tensor([[1.0, 0.0]]))


def test_the_worker_thread_leaves_the_loop_running_while_it_predicts():
    release, started = threading.Event(), threading.Event()
    _, chunk_of = random_actor()
    calls = []

    def slow(observation):  # the second prediction waits until the test releases it
        calls.append(observation)
        if len(calls) == 2:
            started.set()
            assert release.wait(10)
        return chunk_of(observation)

    actor = TensorDictModule(slow, in_keys=["observation"], out_keys=[CHUNK])
    runner = ChunkRunner(actor, lambda: TemporalEnsemble(H, decay=0.0),
                         predictor=ThreadedPredictor())  # fmt: skip
    observations = torch.randn(5, 2 * D, generator=torch.Generator().manual_seed(5))
    try:
        runner.act(observations[0])  # the first chunk is waited for
        runner.act(observations[1])  # starts the second prediction, which blocks
        assert started.wait(10)
        first = chunk_of(observations[0])
        for s in (2, 3):  # the loop goes on with the first chunk meanwhile
            torch.testing.assert_close(runner.act(observations[s]), first[s])
        release.set()
        assert runner.predictor.finished(10)  # done: it arrives at the next period
        action = runner.act(observations[4])
        second = chunk_of(observations[1])  # predicted at step 1: its step 3 now
        torch.testing.assert_close(action, (first[4] + second[3]) / 2, rtol=1e-5, atol=1e-6)
    finally:
        release.set()
        runner.close()


def test_at_latency_zero_the_runner_is_the_env_transform():
    """The same actor, once inside TransformedEnv(env, NTA) and once through the runner on
    the bare env: the same executed actions, step for step, over two episodes (the runner
    reset by InitTracker between them)."""
    actor, _ = random_actor(ratio=1.5)
    spec_nta = lambda: NonlinearTemporalAggregation(H, ratio_range=(1.0, 2.0))  # noqa: E731
    inside = TransformedEnv(PointMassEnv(D, max_steps=15), spec_nta())
    runner = ChunkRunner(actor, spec_nta)
    outside = TransformedEnv(PointMassEnv(D, max_steps=15), InitTracker())
    for seed in (0, 1):
        inside.set_seed(seed)
        expected = inside.rollout(15, actor)["next", "executed_action"]
        outside.set_seed(seed)
        got = outside.rollout(15, runner_policy(runner))["next", "executed_action"]
        torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_bad_input_is_named():
    actor, _ = random_actor(ratio=1.0)
    runner = ChunkRunner(actor, lambda: NonlinearTemporalAggregation(H))
    with pytest.raises(KeyError, match="lacks the policy's input.*'observation'"):
        runner.act({"state": np.zeros(2 * D)})
    nta = NonlinearTemporalAggregation(H)
    chunk = torch.zeros(1, H, D)
    with pytest.raises(KeyError, match="nothing is stored"):
        nta.execute(None)
    with pytest.raises(KeyError, match="nothing has been executed"):
        nta.hold()
    with pytest.raises(KeyError, match="without its ratio"):
        nta.execute(chunk)
    with pytest.raises(ValueError, match="issued_at must be finite and at most the clock now"):
        nta.execute(chunk, torch.ones(1, 1), issued_at=torch.full((1, 1), 3.0))
    with pytest.raises(ValueError, match="ratio must lie in ratio_range"):
        nta.execute(chunk, torch.full((1, 1), math.nan))
    with pytest.raises(ValueError, match="reads no ratio"):
        TemporalEnsemble(H).execute(chunk, torch.ones(1, 1))
    with pytest.raises(ValueError, match="latency must be finite and >= 0"):
        SimulatedLatency(-1.0)


def test_the_control_loop_keeps_its_period_and_counts_overruns():
    """On a fake clock: each period sleeps what is left of it; a period whose act runs
    long is an overrun, and the next one starts at once."""
    now = [0.0]
    durations = iter([0.002, 0.05, 0.002, 0.002])  # act's cost per period; the second overruns

    actor, _ = random_actor()
    runner = ChunkRunner(actor, lambda: TemporalEnsemble(H, decay=0.0))
    real_act = runner.act

    def timed_act(observation):
        now[0] += next(durations)
        return real_act(observation)

    runner.act = timed_act
    robot = EnvRobot(PointMassEnv(D), control_rate=50.0, observation_keys=("observation",))
    assert isinstance(robot, Robot)
    robot.reset(seed=0)
    slept = []

    def sleep(seconds):
        slept.append(seconds)
        now[0] += seconds

    report = control_loop(robot, runner, 4, clock=lambda: now[0], sleep=sleep)
    assert report.periods == 4 and report.overruns == 1 and robot.steps == 4
    np.testing.assert_allclose(slept, [0.018, 0.018, 0.018], atol=1e-9)
    np.testing.assert_allclose(report.act_seconds, [0.002, 0.05, 0.002, 0.002], atol=1e-9)


def test_ensembling_with_delta_dims_executes_the_same_and_holds_without_motion():
    """ACT's ensembling (vanilla's execution) told which dims are deltas: every covered step
    as before, and a step no chunk covers commands no motion on them instead of repeating
    the last displacement (a synchronous robot loop's wait)."""
    chunks = torch.randn(8, 1, H, D, generator=torch.Generator().manual_seed(6))
    plain, delta = TemporalEnsemble(H), TemporalEnsemble(H, delta_dims=[0])
    for chunk in chunks:
        torch.testing.assert_close(delta.execute(chunk), plain.execute(chunk))
    for _ in range(H - 1):  # the last chunk's remaining steps
        torch.testing.assert_close(delta.execute(None), plain.execute(None))
    last = plain.execute(None)  # nothing covers this step: both hold
    held = delta.execute(None)
    assert held[0, 0] == 0 and held[0, 1] == last[0, 1]


def test_the_worker_reads_the_observation_as_it_was_and_in_the_models_dtype():
    """A driver that reuses its observation buffer while the worker predicts, and hands in
    numpy's default float64 to a float32 model."""
    release = threading.Event()
    linear = torch.nn.Linear(2 * D, H * D)
    seen = []

    def forward(observation):
        if seen:  # the second prediction waits while the loop rewrites the buffer
            assert release.wait(10)
        seen.append(observation.clone())
        return linear(observation).view(-1, H, D)

    actor = TensorDictModule(forward, in_keys=["observation"], out_keys=[CHUNK])
    actor.linear = linear  # the actor's parameters give the model's dtype
    runner = ChunkRunner(actor, lambda: TemporalEnsemble(H), predictor=ThreadedPredictor())
    buffer = np.arange(2 * D, dtype=np.float64)
    try:
        assert runner.act(buffer).dtype == np.float32
        runner.act(buffer)  # the second prediction starts from this buffer's values
        buffer[:] = -1.0
        release.set()
        assert runner.predictor.finished(10)
        runner.act(buffer)
    finally:
        release.set()
        runner.close()
    assert seen[1].dtype == torch.float32
    torch.testing.assert_close(seen[1][0], torch.arange(2.0 * D))


def test_a_late_chunk_that_arrives_past_its_end_is_counted_as_a_hold():
    """A first chunk at ratio 4, the next at ratio 1, three periods late: by its arrival the
    first has moved the clock 12 steps of demonstration past the second's issue, beyond
    its H - 1 = 3: it arrives past its end, covers nothing, and its period holds."""
    _, chunk_of = random_actor(horizon=4)

    def forward(observation):
        fast = observation[..., :1] > 0  # the first observation is positive, the rest not
        return chunk_of(observation), torch.where(fast, 4.0, 1.0)

    actor = TensorDictModule(forward, in_keys=["observation"], out_keys=[CHUNK, RATIO_KEY])
    runner = ChunkRunner(
        actor, lambda: NonlinearTemporalAggregation(4, ratio_range=(1.0, 4.0)),
        predictor=SimulatedLatency(3.0),
    )  # fmt: skip
    observations = -torch.rand(8, 2 * D, generator=torch.Generator().manual_seed(7))
    observations[0] = 1.0
    with pytest.warns(UserWarning, match="no stored chunk covered the step"):
        for observation in observations:
            runner.act(observation)
    # periods 0-3 run the first chunk; the second arrives at 4 past its end (held), 5 and
    # 6 wait for the third (held), which arrives at 7 at its step 0
    assert runner.held == 3
