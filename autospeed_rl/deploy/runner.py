"""ChunkRunner: a trained chunk policy in a robot's control loop, one action per period."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla import ACTION_CHUNK_KEY

from autospeed_rl.checkpoint import load_checkpoint
from autospeed_rl.deploy.predictors import SimulatedLatency, ThreadedPredictor
from autospeed_rl.keys import RATIO_KEY
from autospeed_rl.makers import make_execution
from autospeed_rl.transforms import NonlinearTemporalAggregation

__all__ = ["ChunkRunner"]


class ChunkRunner:
    r"""Runs a trained chunk policy in a robot's control loop: ``act(observation) -> action``.

    A robot's loop runs at a fixed rate and calls :meth:`act` once per control period ``s``
    with the latest observation. The runner executes the stored chunks with the run's own
    execution rule (NTA for AutoSpeed, ACT's temporal ensembling otherwise: the transform of
    :func:`~autospeed_rl.makers.make_execution`, called through
    :meth:`~autospeed_rl.transforms.NonlinearTemporalAggregation.execute`) and starts a new
    prediction whenever none is in flight, from that period's observation. A prediction
    started at period ``s_o``, when the progress clock read ``\tau_o``, arrives some periods
    later and is stored with the clock ``\tau_o``: its step ``k`` covers demonstration time
    ``\tau_o + k r``, so the steps executed while it was predicted are skipped, not replayed.

    - **asynchronous** (the default): the stored chunks go on executing while the next one is
      predicted. When the prediction takes longer than they cover, the robot holds (the last
      target for absolute dims, no motion for delta dims, the clock stopped), the runner
      counts the period in :attr:`held` and warns once an episode: it never extrapolates
      past a chunk's end.
    - **synchronous**: the loop waits for each prediction and the world does not: every
      period while one is in flight holds, and the period it arrives executes the stored
      chunks from the clock (the new one from about its step 1: its observation was taken
      before the last executed step). With a latency of at most one period the two modes
      are the same; at 0 both are the simulators' own loop.

    An episode's first chunk is waited for (the robot is at rest until it has one). Inputs
    are plain: ``observation`` is a mapping from the policy's input keys (``"observation"``,
    ``"task"``, the cameras) to arrays or tensors without a batch dimension, or one array for
    the ``"observation"`` alone; the action comes back as the observation's kind (a numpy
    array for numpy input, else a tensor), ``[D]``.

    Args:
        actor: the policy (and its ratio head): reads the observation entries, writes
            ``chunk_key`` ``[1, H, D]`` (and ``ratio_key`` ``[1, 1]`` when the execution reads
            ratios).
        execution: makes the execution transform, one per episode.

    Keyword Args:
        predictor: when predictions arrive: :class:`SimulatedLatency` (control periods,
            deterministic; the default, latency 0) or :class:`ThreadedPredictor` (the wall
            clock, for a robot).
        asynchronous: execute while predicting (True) or wait (False).
        chunk_key, ratio_key: the actor's outputs.
        device: where the actor runs; observations are moved there and actions back.

    Examples:
        >>> import numpy as np
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from autospeed_rl.transforms import TemporalEnsemble
        >>> ramp = torch.arange(4.0).view(1, 4, 1)
        >>> actor = TensorDictModule(lambda obs: obs.unsqueeze(-2) + ramp,  # chunk: obs + k
        ...                          in_keys=["observation"], out_keys=[("vla_action", "chunk")])
        >>> late = ChunkRunner(actor, lambda: TemporalEnsemble(4, decay=0.0),
        ...                    predictor=SimulatedLatency(2.0))
        >>> [round(late.act(np.array([10.0 * s])).item(), 6) + 0.0 for s in range(6)]
        [0.0, 1.0, 2.0, 7.5, 13.0, 32.0]
        >>> late.predictions, late.held
        (4, 0)

    The observation at period ``s`` is ``10 s`` and its chunk ``10 s + k``. The chunk asked
    for at period 1 arrives at period 3, two steps into its own time: its step 2 (12) is
    averaged with the first chunk's step 3, and period 4 executes its step 3 alone; the one
    asked for at period 3 arrives at 5 and executes its step 2 (32).
    """

    def __init__(
        self,
        actor: nn.Module,
        execution: Callable[[], NonlinearTemporalAggregation],
        *,
        predictor: SimulatedLatency | ThreadedPredictor | None = None,
        asynchronous: bool = True,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        ratio_key: NestedKey = RATIO_KEY,
        device: torch.device | str = "cpu",
    ) -> None:
        self.actor = actor
        self.make_execution = execution
        self.predictor = SimulatedLatency(0.0) if predictor is None else predictor
        self.asynchronous = bool(asynchronous)
        self.chunk_key, self.ratio_key = chunk_key, ratio_key
        self.device = torch.device(device)
        self.in_keys = list(actor.in_keys)
        parameter = next(iter(actor.parameters()), None)
        self._dtype = torch.get_default_dtype() if parameter is None else parameter.dtype
        self.reset()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        *,
        latency: float | None = 0.0,
        asynchronous: bool = True,
        execution: DictConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> ChunkRunner:
        """The runner of a checkpoint written by ``recipes/train.py``, from that file alone:
        its policy, ratio head, speed spec and normalisation, and its config's execution
        rule (``execution``: another config's ``execution`` section instead).

        ``latency``: the prediction's duration in control periods, simulated
        (:class:`SimulatedLatency`); None: predict in a worker thread on the wall clock
        (:class:`ThreadedPredictor`), for a robot.
        """
        run = load_checkpoint(path)
        cfg = run.config
        if execution is not None:
            cfg = cfg.copy()
            cfg.execution = execution
        actor = run.actor(cfg.execution).to(device)
        predictor = ThreadedPredictor() if latency is None else SimulatedLatency(latency)
        return cls(
            actor,
            functools.partial(make_execution, cfg, run.method, run.spec),
            predictor=predictor,
            asynchronous=asynchronous,
            device=device,
        )

    # ---- the loop's two calls --------------------------------------------------------------
    def reset(self) -> None:
        """Starts an episode: no chunk stored, none in flight, the clock at 0."""
        self.predictor.discard()
        self.execution = self.make_execution()
        self.reads_ratio = self.execution.ratio_key is not None
        self.tick = 0
        self.predictions = 0  # predictions started this episode
        self.held = 0  # periods that held because no stored chunk covered them
        self.blocked = 0  # periods that held waiting for a prediction (synchronous)
        self._warned = False

    def act(self, observation: Mapping | np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """The action ``[D]`` of this control period, from its observation."""
        inputs, as_numpy = self._inputs(observation)
        # the clock when the observation was taken, before this period's step
        clock = self.execution.progress
        if self.tick == 0:  # the first chunk: the robot waits for it at rest
            self._start(inputs, torch.zeros(1, 1, dtype=torch.float64))
            action = self._store(self.predictor.wait())
        else:
            arrived = self.predictor.arrived(self.tick)
            if not self.predictor.busy:
                self._start(inputs, clock)
                if arrived is None:  # a prediction that takes no time arrives at once
                    arrived = self.predictor.arrived(self.tick)
            if arrived is not None:
                action = self._executed(self._store(arrived), clock)
            elif self.asynchronous:
                action = self._executed(self.execution.execute(None), clock)
            else:
                action = self._block()
        self.tick += 1
        action = action[0].detach().cpu()
        return action.numpy() if as_numpy else action

    def close(self) -> None:
        """Stops the predictor's worker, if it has one."""
        self.predictor.close()

    # ---- internals -------------------------------------------------------------------------
    def _inputs(self, observation) -> tuple[TensorDict, bool]:
        """The actor's input ``[1]`` from a mapping of unbatched entries (or one array: the
        ``observation`` entry), and whether the caller speaks numpy."""
        if not isinstance(observation, Mapping):
            observation = {self.in_keys[0]: observation}
        missing = [key for key in self.in_keys if key not in observation]
        if missing:
            raise KeyError(
                f"ChunkRunner: the observation lacks the policy's input(s) {missing} (it "
                f"reads {self.in_keys}; got {list(observation)})."
            )
        as_numpy = isinstance(observation[self.in_keys[0]], np.ndarray)
        entries = {}
        for key in self.in_keys:
            # a copy: the caller may reuse its buffer while a worker thread reads this one
            value = torch.as_tensor(observation[key]).to(self.device, copy=True)
            if value.is_floating_point():  # float64 numpy in, the model's dtype
                value = value.to(self._dtype)
            entries[key] = value.unsqueeze(0)
        return TensorDict(entries, batch_size=[1], device=self.device), as_numpy

    def _predict(self, inputs: TensorDict, issued_at: torch.Tensor) -> tuple:
        """``(chunk, ratio or None, issued_at)``: the actor's chunk for ``inputs``, on the CPU,
        with the clock of their observation."""
        with torch.no_grad():
            out = self.actor(inputs)
        ratio = out.get(self.ratio_key).cpu() if self.reads_ratio else None
        return out.get(self.chunk_key).cpu(), ratio, issued_at

    def _start(self, inputs: TensorDict, clock: torch.Tensor) -> None:
        self.predictor.start(functools.partial(self._predict, inputs, clock), tick=self.tick)
        self.predictions += 1

    def _store(self, prediction: tuple) -> torch.Tensor:
        chunk, ratio, issued_at = prediction
        return self.execution.execute(chunk, ratio, issued_at=issued_at)

    def _executed(self, action: torch.Tensor, clock: torch.Tensor) -> torch.Tensor:
        """``action``, counted in :attr:`held` (and warned of, once an episode) when no
        stored chunk covered its period: the clock did not move."""
        if torch.equal(clock, self.execution.progress):
            self.held += 1
            if not self._warned:
                warnings.warn(
                    f"ChunkRunner: at period {self.tick} no stored chunk covered the step (the "
                    "prediction in flight outlasted them, or arrived past its end); the robot "
                    "holds until one does (ChunkRunner.held counts such periods).",
                    stacklevel=3,
                )
                self._warned = True
        return action

    def _block(self) -> torch.Tensor:
        self.blocked += 1
        return self.execution.hold()
