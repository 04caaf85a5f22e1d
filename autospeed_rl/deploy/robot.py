"""A robot as the runner sees it: observe, command, a control rate; and the loop that drives it."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from autospeed_rl.deploy.runner import ChunkRunner

__all__ = ["EnvRobot", "LoopReport", "Robot", "control_loop", "runner_policy"]


@runtime_checkable
class Robot(Protocol):
    """What a control loop needs of a robot.

    ``observe()`` returns the policy's inputs (``{"observation": joints_and_poses, ...}``,
    plain arrays without a batch dimension); ``command(action)`` sends one action ``[D]`` and
    returns at once; ``control_rate`` is the loop's rate in Hz (the demonstrations'
    ``fps``). A driver is wrapped in a dozen lines (the README's example wraps a LeRobot
    robot's ``get_observation`` / ``send_action``).
    """

    control_rate: float

    def observe(self) -> Mapping[str, Any]: ...

    def command(self, action: np.ndarray) -> None: ...


class EnvRobot:
    """A TorchRL env (one of the simulators, unbatched) as a :class:`Robot`: ``command``
    steps it. ``done`` and ``success`` say how the episode went.

    Examples:
        >>> from autospeed_rl.envs import PointMassEnv
        >>> robot = EnvRobot(PointMassEnv(2), control_rate=50.0)
        >>> robot.reset(seed=0)
        >>> robot.command(np.zeros(2, dtype=np.float32)); robot.steps
        1
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        control_rate: float | None = None,
        observation_keys: tuple[NestedKey, ...] | None = None,
        action_key: NestedKey = "action",
        success_key: NestedKey = "success",
    ) -> None:
        if env.batch_size:
            raise ValueError(f"EnvRobot takes an unbatched env, got {tuple(env.batch_size)}.")
        rate = getattr(env, "fps", None) if control_rate is None else control_rate
        if rate is None:
            raise ValueError(f"{type(env).__name__} has no fps: pass control_rate.")
        self.env, self.control_rate = env, float(rate)
        self.observation_keys = observation_keys
        self.action_key, self.success_key = action_key, success_key
        self._td: TensorDictBase | None = None

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.env.set_seed(int(seed))
        self._td = self.env.reset()
        self.steps, self.done, self.success = 0, False, False

    def observe(self) -> dict:
        if self._td is None:
            raise RuntimeError("EnvRobot: reset() it first.")
        keys = self.observation_keys or list(self.env.observation_spec.keys(True, True))
        return {key: self._td.get(key).numpy() for key in keys}

    def command(self, action: np.ndarray) -> None:
        if self._td is None:
            raise RuntimeError("EnvRobot: reset() it first.")
        td = self._td.set(self.action_key, torch.as_tensor(action))
        td = self.env.step(td).get("next")
        self.steps += 1
        self.success |= bool(td.get(self.success_key, torch.zeros(())).any())
        self.done = bool(td.get("done").any())
        self._td = td


@dataclass
class LoopReport:
    """What a :func:`control_loop` run did: its periods, those whose work overran the
    period (the loop then starts the next one at once), and the time ``act`` took."""

    periods: int
    overruns: int
    act_seconds: list[float]


def control_loop(
    robot: Robot,
    runner: ChunkRunner,
    periods: int,
    *,
    until: Callable[[], bool] | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopReport:
    """Runs ``runner`` on ``robot`` at ``robot.control_rate`` on the wall clock, for
    ``periods`` periods or until ``until()`` is true: each period observes, acts, commands,
    then sleeps to the next period's start. Build the runner with ``latency=None`` (a
    worker thread) so that prediction does not hold up the loop. The runner is reset first.
    """
    period = 1.0 / robot.control_rate
    runner.reset()
    report = LoopReport(0, 0, [])
    deadline = clock()
    for _ in range(periods):
        if until is not None and until():
            break
        start = clock()
        action = runner.act(robot.observe())
        report.act_seconds.append(clock() - start)
        robot.command(np.asarray(action))
        report.periods += 1
        deadline += period
        left = deadline - clock()
        if left > 0:
            sleep(left)
        else:  # late: the next period starts now, not in a burst to catch up
            report.overruns += 1
            deadline = clock()
    return report


def runner_policy(
    runner: ChunkRunner, *, action_key: NestedKey = "action", init_key: NestedKey = "is_init"
) -> Callable[[TensorDictBase], TensorDictBase]:
    """``runner`` as a TorchRL policy of the base env (no execution transform: the runner
    executes), for ``env.rollout`` and :func:`~autospeed_rl.eval.evaluate`: it reads the
    runner's inputs, writes ``action_key``, and resets the runner where ``init_key``
    (:class:`~torchrl.envs.InitTracker`) marks an episode's first step."""

    def policy(tensordict: TensorDictBase) -> TensorDictBase:
        init = tensordict.get(init_key, default=None)
        if init is None:
            raise KeyError(
                f"runner_policy: no {init_key!r} entry; wrap the env in "
                "TransformedEnv(env, InitTracker()) so that episodes can be told apart."
            )
        if bool(init.any()):
            runner.reset()
        inputs = {key: tensordict.get(key) for key in runner.in_keys}
        return tensordict.set(action_key, runner.act(inputs))

    return policy
