"""When a predicted chunk arrives: after a simulated latency, or when a worker thread is done.

A :class:`~autospeed_rl.deploy.ChunkRunner` starts a prediction from the observation of a
control tick and asks, at each later tick, whether it has arrived. Both predictors hold at
most one prediction in flight (a policy forward is the expensive thing a robot's computer
does; two at once would each take longer).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

__all__ = ["SimulatedLatency", "ThreadedPredictor"]


class SimulatedLatency:
    """A prediction that takes ``latency`` control periods, counted in ticks, not seconds.

    For the simulators, deterministically: the forward runs when the prediction is started,
    and its result arrives at the first control tick at or after ``start + latency``
    (``start + ceil(latency)``), whatever the wall clock says. ``latency=0`` arrives at the
    tick it started on: the simulation's own loop, where the world waits for the policy.

    Args:
        latency: the prediction's duration in control periods, finite and >= 0.

    Examples:
        >>> slow = SimulatedLatency(2.5)
        >>> slow.start(lambda: "chunk", tick=0)
        >>> [slow.arrived(tick) for tick in (1, 2, 3)], slow.busy
        ([None, None, 'chunk'], False)
    """

    def __init__(self, latency: float) -> None:
        if not (math.isfinite(latency) and latency >= 0):
            raise ValueError(f"latency must be finite and >= 0 control periods, got {latency}.")
        self.latency = float(latency)
        self._result: Any = None
        self._arrives: int | None = None

    @property
    def busy(self) -> bool:
        """Whether a prediction is in flight."""
        return self._arrives is not None

    def start(self, predict: Callable[[], Any], *, tick: int) -> None:
        """Starts ``predict()`` at control tick ``tick``."""
        if self.busy:
            raise RuntimeError("SimulatedLatency: a prediction is already in flight.")
        self._result = predict()
        self._arrives = tick + math.ceil(self.latency)

    def arrived(self, tick: int) -> Any:
        """The prediction's result if it has arrived by tick ``tick`` (then no longer in
        flight), else None."""
        if self._arrives is None or tick < self._arrives:
            return None
        result, self._result, self._arrives = self._result, None, None
        return result

    def wait(self) -> Any:
        """The prediction in flight, at once (an episode's first chunk, which the robot
        waits for at rest)."""
        if self._arrives is None:
            raise RuntimeError("SimulatedLatency: no prediction is in flight.")
        result, self._result, self._arrives = self._result, None, None
        return result

    def discard(self) -> None:
        """Drops the prediction in flight (an episode's end)."""
        self._result, self._arrives = None, None

    def close(self) -> None:
        self.discard()


class ThreadedPredictor:
    """A prediction that runs in a worker thread, on the wall clock: for a robot.

    torch releases the GIL inside its operators, so the forward runs beside the control loop
    in the same process, with the loaded model shared and nothing copied. The result
    arrives at the first control tick after the thread is done.

    Examples:
        >>> worker = ThreadedPredictor()
        >>> worker.start(lambda: "chunk", tick=0)
        >>> worker.wait()
        'chunk'
        >>> worker.close()
    """

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-predictor")
        self._future: Future | None = None

    @property
    def busy(self) -> bool:
        return self._future is not None

    def start(self, predict: Callable[[], Any], *, tick: int) -> None:
        if self.busy:
            raise RuntimeError("ThreadedPredictor: a prediction is already in flight.")
        self._future = self._pool.submit(predict)

    def arrived(self, tick: int) -> Any:
        if self._future is None or not self._future.done():
            return None
        future, self._future = self._future, None
        return future.result()  # a prediction's error is raised here, in the control loop

    def wait(self) -> Any:
        if self._future is None:
            raise RuntimeError("ThreadedPredictor: no prediction is in flight.")
        future, self._future = self._future, None
        return future.result()

    def finished(self, timeout: float | None = None) -> bool:
        """Waits up to ``timeout`` seconds (None: as long as it takes) for the prediction in
        flight to be done, without taking it; whether it is (True with none in flight)."""
        if self._future is None:
            return True
        try:
            self._future.exception(timeout)
        except TimeoutError:
            return False
        return True

    def discard(self) -> None:
        """Drops the prediction in flight: the thread finishes it, and nothing reads it."""
        self._future = None

    def close(self) -> None:
        """Waits for the prediction in flight, drops it, and stops the thread."""
        self.discard()
        self._pool.shutdown(wait=True)
