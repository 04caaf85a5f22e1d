"""What ChunkRunner.act costs a robot's loop apart from the model's forward, p50 and p99.

    python benchmarks/act_overhead.py [--calls 3000] [--horizon 16 32] [--dims 4 14]

For each size (make demo's H = 16, D = 4 with its three delta dims; Transfer Cube's H = 32,
D = 14), an actor whose forward is a table lookup (so the figure is the runner's own cost:
the observation's conversion, the prediction's bookkeeping, NTA's step and the action's
conversion), B = 1, numpy in and out, in three loops:

- ``sync, latency 0``: a new chunk every call (the simulators' loop, NTA's most work);
- ``async, latency 2.5``: a new chunk every third call, the others execute the stored ones;
- ``thread``: the worker thread on the wall clock, a new chunk whenever the last is done;
- ``NTA's step alone``: ``NonlinearTemporalAggregation.execute`` with a new chunk every call,
  no runner: the part of ``act`` that is the execution rule itself (the env transform's);
- ``thread, MLP forward in flight``: the same with an actor that runs a real forward (an MLP
  of ``--mlp-width`` units, a few milliseconds) in the worker, beside the loop's calls: what
  the thread costs the loop (the GIL, the cores) while the model predicts;
- ``thread at R Hz`` (both actors): the worker-thread loops called once every control period
  of ``--rate`` Hz (``--paced-calls`` calls), as a robot's loop calls ``act``, where the
  back-to-back loops above call it again at once, into the worker's start.

Printed, after a warm-up of 200 calls: p50 and p99 of the wall time of one ``act`` call in
milliseconds, and of the same less the actor's call where the loop runs it (the synchronous
and simulated loops; the worker thread's forward is not in ``act``): issue 45's floor is
p99 <= 1 ms apart from the forward.
"""

import argparse
import time
import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictModule

from autospeed_rl.deploy import ChunkRunner, SimulatedLatency, ThreadedPredictor
from autospeed_rl.keys import RATIO_KEY
from autospeed_rl.transforms import NonlinearTemporalAggregation


def lookup_actor(horizon: int, dims: int, obs_dim: int) -> TensorDictModule:
    """A chunk and a ratio read from a table by the observation's first value: no model."""
    chunks = 0.5 * torch.rand(64, horizon, dims)
    ratios = 1.0 + torch.rand(64, 1)

    def forward(observation):
        i = int(observation[0, 0].item() * 1000) % 64
        return chunks[i].unsqueeze(0), ratios[i].unsqueeze(0)

    return TensorDictModule(
        forward, in_keys=["observation"], out_keys=[("vla_action", "chunk"), RATIO_KEY]
    )


def mlp_actor(horizon: int, dims: int, obs_dim: int, width: int) -> TensorDictModule:
    """A chunk from a four-layer MLP (a forward of a few milliseconds), at ratio 1.5."""
    mlp = torch.nn.Sequential(
        torch.nn.Linear(obs_dim, width), torch.nn.ReLU(),
        torch.nn.Linear(width, width), torch.nn.ReLU(),
        torch.nn.Linear(width, width), torch.nn.ReLU(),
        torch.nn.Linear(width, horizon * dims), torch.nn.Tanh(),
    ).eval()  # fmt: skip

    def forward(observation):
        chunk = mlp(observation).view(-1, horizon, dims)
        return chunk, torch.full((observation.shape[0], 1), 1.5)

    return TensorDictModule(
        forward, in_keys=["observation"], out_keys=[("vla_action", "chunk"), RATIO_KEY]
    )


class TimedActor(torch.nn.Module):
    """``actor``, with the seconds its calls took summed in ``spent``."""

    def __init__(self, actor: torch.nn.Module) -> None:
        super().__init__()
        self.actor, self.spent = actor, 0.0
        self.in_keys, self.out_keys = actor.in_keys, actor.out_keys

    def forward(self, tensordict):
        start = time.perf_counter()
        out = self.actor(tensordict)
        self.spent += time.perf_counter() - start
        return out


def time_calls(
    runner: ChunkRunner, observations: np.ndarray, warmup: int, period: float | None = None
) -> tuple:
    """``act``'s seconds per call, and the same less the actor's call made inside it: back to
    back, or once every ``period`` seconds as a robot's loop calls it."""
    times, apart = [], []
    due = time.perf_counter()
    for step, observation in enumerate(observations):
        if period is not None:  # wait for the period's start
            due += period
            while time.perf_counter() < due:
                time.sleep(max(0.0, due - time.perf_counter() - 2e-4))
        spent = runner.actor.spent
        start = time.perf_counter()
        runner.act(observation)
        elapsed = time.perf_counter() - start
        if step >= warmup:
            times.append(elapsed)
            apart.append(elapsed - (runner.actor.spent - spent))
    return np.array(times), np.array(apart)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--horizon", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--dims", type=int, nargs="+", default=[4, 14])
    parser.add_argument("--mlp-width", type=int, default=2048)
    parser.add_argument("--rate", type=float, default=50.0, help="the paced loops' control Hz")
    parser.add_argument("--paced-calls", type=int, default=1000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    # act is called back to back, faster than any control rate, so a real forward outlasts
    # the stored chunks and the runner holds: expected here, not worth a warning
    warnings.filterwarnings("ignore", message="ChunkRunner: at period")
    print(f"calls={args.calls} torch_threads={torch.get_num_threads()}")
    print("| H | D | loop | act p50 (ms) | act p99 | less the forward: p50 | p99 | max |")
    print("|---|---|---|---|---|---|---|---|")
    warmup = 200
    for horizon, dims in zip(args.horizon, args.dims, strict=True):
        obs_dim = 2 * dims
        delta = [0, 1, 2] if dims == 4 else None  # make demo's xyz deltas

        def execution(horizon=horizon, delta=delta):
            return NonlinearTemporalAggregation(horizon, delta_dims=delta, ratio_range=(1.0, 2.0))

        observations = np.random.default_rng(0).random((args.calls + warmup, obs_dim))
        observations = observations.astype(np.float32)
        lookup = lookup_actor(horizon, dims, obs_dim)
        mlp = mlp_actor(horizon, dims, obs_dim, args.mlp_width)
        loops = {
            "sync, latency 0": (lookup, dict(predictor=SimulatedLatency(0.0), asynchronous=False)),
            "async, latency 2.5": (lookup, dict(predictor=SimulatedLatency(2.5))),
            "thread": (lookup, dict(predictor=ThreadedPredictor())),
            "thread, MLP forward in flight": (mlp, dict(predictor=ThreadedPredictor())),
            f"thread at {args.rate:g} Hz": (lookup, dict(predictor=ThreadedPredictor())),
            f"thread at {args.rate:g} Hz, MLP forward in flight": (
                mlp,
                dict(predictor=ThreadedPredictor()),
            ),
        }
        nta, chunk, ratio = execution(), 0.5 * torch.rand(1, horizon, dims), torch.ones(1, 1)
        steps = []
        for step in range(args.calls + warmup):
            start = time.perf_counter()
            nta.execute(chunk, ratio)
            if step >= warmup:
                steps.append(time.perf_counter() - start)
        s50, s99, top = np.percentile(steps, [50, 99, 100]) * 1e3
        print(f"| {horizon} | {dims} | NTA's step alone | {s50:.3f} | {s99:.3f} | | | {top:.3f} |")
        for name, (actor, options) in loops.items():
            runner = ChunkRunner(TimedActor(actor), execution, **options)
            paced = " Hz" in name
            calls = observations[: args.paced_calls + warmup] if paced else observations
            seconds, apart = time_calls(runner, calls, warmup, 1 / args.rate if paced else None)
            runner.close()
            if isinstance(runner.predictor, ThreadedPredictor):
                apart = seconds  # the forward ran in the worker, not in act
            p50, p99 = np.percentile(seconds, [50, 99]) * 1e3
            a50, a99, top = np.percentile(apart, [50, 99, 100]) * 1e3
            print(
                f"| {horizon} | {dims} | {name} | {p50:.3f} | {p99:.3f} | {a50:.3f} | "
                f"{a99:.3f} | {top:.3f} |"
            )


if __name__ == "__main__":
    main()
