r"""Nonlinear Temporal Aggregation: executing overlapping chunks predicted at different speeds."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_KEY
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

from autospeed_rl.aggregation import aggregate_step
from autospeed_rl.keys import CHUNK_ID_KEY, PROGRESS_KEY, RATIO_KEY
from autospeed_rl.retiming import check_finite, dims_mask
from autospeed_rl.spec import SpeedSpec

__all__ = ["NonlinearTemporalAggregation"]

# The largest chunk number the input spec admits (what ``rand_action`` draws below).
_MAX_CHUNK_ID = 2**62


class NonlinearTemporalAggregation(Transform):
    r"""Executes a stream of action chunks predicted at different speeds, one action per step.

    An AutoSpeed policy emits a chunk ``C_c`` ``[H, D]`` with a ratio ``r_c``: the chunk
    runs the demonstration at speed ``r_c``, so its step ``k`` covers demonstration time
    ``tau_c + k r_c`` where ``tau_c`` is the progress clock when it was issued. NTA keeps the
    recent chunks and, at each control step ``s``:

    .. math::

        k_c = (\tau_s - \tau_c) / r_c, \qquad
        a_s = \sum_c w_c\, C_c(k_c), \qquad
        \rho_s = \sum_c w_c\, r_c, \qquad \tau_{s+1} = \tau_s + \rho_s,

    over the chunks with ``0 <= k_c <= H - 1``, ``w_c`` proportional to
    ``exp(-decay * i_c)`` with ``i_c = 0`` the oldest (ACT's weights), and ``C_c(k)`` the DCT
    interpolant of the chunk at the fractional index ``k`` (the misalignment correction).
    Delta dims aggregate path increments ``X_c(k_c + rho_s / r_c) - X_c(k_c)`` of the
    chunk's cumulative path instead (see :func:`aggregate_step`). With every ratio 1 the
    indices are integers and this is exactly ACT's temporal ensembling
    (:class:`TemporalEnsemble`).

    As an env transform (``TransformedEnv(base_env, NonlinearTemporalAggregation(H))``):

    - the input spec carries ``chunk_key`` ``[*B, H, D]`` (the base action's bounds) and
      ``ratio_key`` ``[*B, 1]`` (``Bounded`` in ``ratio_range``) in place of ``action_key``;
      the inverse pass writes ``action_key`` for the base env;
    - the observation gains ``progress_key`` ``[*B, 1]``: the progress clock of the step
      about to be taken (0 after a reset), for a policy or a plot to read;
    - the history is a ring holding the chunks of the last ``window`` control steps (at
      most ``window`` chunks per env), cleared on reset for the envs being reset only
      (partial resets of batched envs); it works on any batch shape, under
      :class:`~torchrl.envs.SerialEnv` and :class:`~torchrl.envs.ParallelEnv` (outside or
      inside them).

    **New chunks.** A chunk in the input is new, and stored, unless its issue number
    ``chunk_id_key`` ``[*B, 1]`` says otherwise: a policy that issues a chunk every step
    writes no number (or 0), and every chunk it writes is stored, equal values or not. A
    policy that skips steps (queries every ``q`` steps) numbers the chunks it issues from 1
    on: torchrl's rollouts carry action entries over into the next step's input, so a
    skipped step still holds the last chunk with its number, and a chunk whose number is
    the one stored last is not stored again. A step whose input has no chunk stores nothing
    either. Steps that store nothing keep aggregating the stored chunks. The history (the
    chunks, their clocks, the numbers) is run-time state, outside the ``state_dict``, that
    follows ``.to(device)``; ``clone()`` returns a transform with nothing stored.

    A step that no stored chunk covers holds: absolute dims repeat the last
    executed action, delta dims command no motion, and the clock stops. A chunk of the wrong
    shape, a non-finite chunk, a ratio that is NaN, inf or ``<= 0``, a missing ratio, a
    negative or non-integer chunk number, or no new chunk for an env with nothing stored
    raise an error naming the key; nothing is executed then.

    Args:
        horizon: the chunk length ``H``.

    Keyword Args:
        decay: ACT's ``m`` in ``exp(-m i)``. Defaults to 0.01.
        window: how many control steps of chunks are kept (the ring size, so at most
            ``window`` chunks per env). Defaults to ``4 H``: a chunk covers about
            ``H r_c / rho`` steps, so every chunk that still covers the step is kept unless
            ratios differ from the executed speed by more than a factor 4.
        delta_dims: indices of the action dims that command displacements.
        chunk_key: defaults to ``("vla_action", "chunk")``.
        ratio_key: defaults to ``("autospeed", "ratio")``; None: every chunk at ratio 1.
        chunk_id_key: the chunks' issue numbers. Defaults to ``("autospeed", "chunk_id")``;
            None: every chunk in the input is new.
        progress_key: defaults to ``("autospeed", "progress")``; None: not observed.
        action_key: the base env's action. Defaults to ``"action"``.
        ratio_range: the ratios a chunk may come with (the bounds of the ratio spec, what
            ``rand_action`` draws); a chunk outside them is refused. Defaults to
            ``(0.25, 4.0)``.
        max_speed_change: the most the executed speed ``rho`` may change from one control
            step to the next (None: unbounded, the paper's NTA). A ratio head that jumps
            between far-apart ratios then ramps the robot's speed instead of jerking it;
            the first step of an episode is not bounded.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from autospeed_rl.envs import PointMassEnv
        >>> env = TransformedEnv(PointMassEnv(2), NonlinearTemporalAggregation(horizon=8))
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["vla_action", "chunk"] = torch.linspace(0, 0.7, 8).unsqueeze(-1).expand(8, 2)
        >>> td["autospeed", "ratio"] = torch.tensor([2.0])
        >>> td = env.step(td)
        >>> td["next", "executed_action"].abs().round(decimals=4)  # k = 0
        tensor([0., 0.])
        >>> td["next", "autospeed", "progress"]  # the clock ran at the chunk's speed
        tensor([2.])
        >>> td = env.step(td.exclude("vla_action", "autospeed"))  # no chunk: k = 2 / 2 = 1
        >>> td["next", "executed_action"]
        tensor([0.1000, 0.1000])
    """

    @classmethod
    def from_spec(cls, spec: SpeedSpec, **kwargs) -> NonlinearTemporalAggregation:
        """The transform of a :class:`~autospeed_rl.spec.SpeedSpec`: its horizon, delta dims
        and, as ``ratio_range``, its smallest and largest ratio."""
        ratio_range = (min(spec.ratios), max(spec.ratios))
        return cls(spec.horizon, delta_dims=spec.delta_dims, ratio_range=ratio_range, **kwargs)

    def __init__(
        self,
        horizon: int,
        *,
        decay: float = 0.01,
        window: int | None = None,
        delta_dims: Sequence[int] | None = None,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        ratio_key: NestedKey | None = RATIO_KEY,
        chunk_id_key: NestedKey | None = CHUNK_ID_KEY,
        progress_key: NestedKey | None = PROGRESS_KEY,
        action_key: NestedKey = ACTION_KEY,
        ratio_range: tuple[float, float] = (0.25, 4.0),
        max_speed_change: float | None = None,
    ) -> None:
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon}.")
        if not (math.isfinite(decay) and decay >= 0):
            raise ValueError(f"decay must be finite and >= 0, got {decay}.")
        window = 4 * int(horizon) if window is None else int(window)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}.")
        if not 0 < ratio_range[0] <= ratio_range[1] < math.inf:
            raise ValueError(f"ratio_range must satisfy 0 < low <= high < inf, got {ratio_range}.")
        if max_speed_change is not None and not max_speed_change > 0:
            raise ValueError(f"max_speed_change must be > 0 or None, got {max_speed_change}.")
        in_keys_inv = [chunk_key] + [k for k in (ratio_key, chunk_id_key) if k is not None]
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=in_keys_inv, out_keys_inv=[action_key]
        )
        self.horizon, self.decay, self.window = int(horizon), float(decay), window
        self.delta_dims = None if delta_dims is None else [int(d) for d in delta_dims]
        self.chunk_key, self.ratio_key, self.chunk_id_key = chunk_key, ratio_key, chunk_id_key
        self.progress_key, self.action_key = progress_key, action_key
        self.ratio_range = (float(ratio_range[0]), float(ratio_range[1]))
        self.max_speed_change = None if max_speed_change is None else float(max_speed_change)
        self._history: _History | None = None

    # ---- specs -------------------------------------------------------------------------
    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        if self.action_key not in action_spec.keys(True, True):
            raise KeyError(
                f"{type(self).__name__}: the base env has no action {self.action_key!r} "
                f"(its actions: {list(action_spec.keys(True, True))})."
            )
        base = action_spec[self.action_key]
        lead = base.shape[:-1]
        action_spec[self.chunk_key] = base.unsqueeze(-2).expand(*lead, self.horizon, base.shape[-1])
        if self.ratio_key is not None:
            low, high = self.ratio_range
            action_spec[self.ratio_key] = Bounded(
                low, high, shape=(*lead, 1), dtype=base.dtype, device=base.device
            )
        if self.chunk_id_key is not None:
            action_spec[self.chunk_id_key] = Bounded(
                0, _MAX_CHUNK_ID, shape=(*lead, 1), dtype=torch.int64, device=base.device
            )
        del action_spec[self.action_key]
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.progress_key is not None:
            observation_spec[self.progress_key] = Unbounded(
                shape=(*observation_spec.shape, 1), device=observation_spec.device
            )
        return observation_spec

    # ---- env hooks ---------------------------------------------------------------------
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self._history is not None:
            if tensordict is None or self.parent is None:
                reset = torch.ones(self._history.batch_shape, dtype=torch.bool)
            else:
                reset = _get_reset(self.parent.reset_keys[0], tensordict)
            self._history.clear(reset.reshape(-1).to(self._history.progress.device))
        if self.progress_key is not None:
            tensordict_reset.set(self.progress_key, self._progress(tensordict_reset.batch_size))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.progress_key is not None:
            next_tensordict.set(self.progress_key, self._progress(next_tensordict.batch_size))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(self._no_buffer_use)

    @property
    def _no_buffer_use(self) -> str:
        return (
            f"{type(self).__name__} executes chunks in an env (TransformedEnv); it has no "
            "replay-buffer use (neither sample nor extend)."
        )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._history is None:  # once, before anything is stored (not on every step)
            try:  # torchrl's container walks up to an env and refuses anything else
                _ = self.container
            except ValueError:  # a replay buffer's extend: nothing is aggregated nor stored
                raise RuntimeError(self._no_buffer_use) from None
        batch_shape = tensordict.batch_size
        chunk = tensordict.get(self.chunk_key, default=None)
        ratio = chunk_id = None
        if chunk is not None:
            ratio = self._read_ratio(tensordict, batch_shape)
            chunk_id = self._read_chunk_id(tensordict, batch_shape)
            self._check_chunk(chunk, batch_shape)
        history = self._history_for(batch_shape, chunk)
        if chunk is None:
            fresh = torch.zeros_like(history.has_last)
        else:
            chunk = chunk.reshape(-1, self.horizon, chunk.shape[-1])
            fresh = history.fresh(chunk_id)
        tensordict.set(self.action_key, self._execute(history, chunk, ratio, chunk_id, fresh))
        return tensordict

    def execute(
        self,
        chunk: torch.Tensor | None,
        ratio: torch.Tensor | None = None,
        *,
        issued_at: torch.Tensor | None = None,
    ) -> torch.Tensor:
        r"""One control step outside an env: stores ``chunk`` (if any) and returns the action.

        What a robot's loop calls (:class:`~autospeed_rl.deploy.ChunkRunner`), with the rule
        the env transform executes. ``issued_at`` is the progress clock of the observation
        the chunk was predicted from (:attr:`progress` when that observation was taken; None:
        now). A chunk that arrives ``d`` control steps after its observation is stored with
        that clock, so its first ``k_c = (\tau_s - \tau_c) / r_c`` steps, the ones the
        robot executed while it was predicted, are skipped, and it covers nothing once
        ``k_c > H - 1``: a step that no stored chunk covers holds, as in the env, and never
        extrapolates past a chunk's end.

        Args:
            chunk: ``[*B, H, D]``, or None: no new chunk this step.
            ratio: ``[*B, 1]`` (or ``[*B]``), the chunk's ratio; required with a chunk unless
                the transform reads none (``ratio_key=None``, every chunk at ratio 1).
            issued_at: ``[*B, 1]`` (or ``[*B]``): the clock the chunk starts at, at most the
                clock now.

        Returns:
            The action ``[*B, D]`` to execute now (a new tensor).

        Examples:
            >>> import torch
            >>> nta = NonlinearTemporalAggregation(horizon=4, decay=0.0)
            >>> chunk = torch.arange(4.0).view(1, 4, 1)  # one env, actions 0, 1, 2, 3
            >>> nta.execute(chunk, torch.ones(1, 1)).round(decimals=4).abs()  # its step 0
            tensor([[0.]])
            >>> nta.execute(None)  # no new chunk: the stored one's step 1
            tensor([[1.]])
            >>> late = 10 + torch.arange(4.0).view(1, 4, 1)  # predicted at the clock 0
            >>> nta.execute(late, torch.ones(1, 1), issued_at=torch.zeros(1, 1))  # both at k = 2
            tensor([[7.]])
        """
        if chunk is None:
            if self._history is None:
                raise KeyError(
                    f"{type(self).__name__}.execute: no chunk, and nothing is stored to execute "
                    "(every episode starts with a chunk)."
                )
            history = self._history
            empty = torch.zeros_like(history.has_last)
            return self._execute(history, None, None, None, empty).reshape(*history.batch_shape, -1)
        batch_shape = chunk.shape[:-2]
        if self.ratio_key is None:
            if ratio is not None:
                raise ValueError(
                    f"{type(self).__name__}.execute: this transform reads no ratio "
                    "(ratio_key=None: every chunk at ratio 1), got one."
                )
        else:
            if ratio is None:
                raise KeyError(f"{type(self).__name__}.execute: a chunk came without its ratio.")
            ratio = self._checked_ratio(self._per_env(ratio, batch_shape, "ratio"), "ratio")
        self._check_chunk(chunk, batch_shape)
        history = self._history_for(batch_shape, chunk)  # refuses another batch shape
        starts = None
        if issued_at is not None:
            starts = self._checked_issue(issued_at, history, batch_shape)
        chunk = chunk.reshape(-1, self.horizon, chunk.shape[-1])
        action = self._execute(history, chunk, ratio, None, None, starts=starts)
        return action.reshape(*batch_shape, -1)

    def hold(self) -> torch.Tensor:
        """``[*B, D]``: the action that holds the robot where it is, without moving the clock:
        absolute dims repeat the last executed action, delta dims command no motion (what an
        uncovered step executes)."""
        if self._history is None or not self._history.all_have_last:
            raise KeyError(
                f"{type(self).__name__}.hold: nothing has been executed yet, so there is no "
                "action to hold."
            )
        history = self._history
        return history.held().to(history.action_dtype).reshape(*history.batch_shape, -1)

    @property
    def progress(self) -> torch.Tensor | None:
        """``[*B, 1]`` float64: the progress clock of the step about to be taken (None
        before the first chunk)."""
        if self._history is None:
            return None
        return self._history.progress.clone().reshape(*self._history.batch_shape, 1)

    def _execute(
        self,
        history: _History,
        chunk: torch.Tensor | None,
        ratio: torch.Tensor | None,
        chunk_id: torch.Tensor | None,
        fresh: torch.Tensor | None,
        *,
        starts: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Stores the step's chunks and executes the step: ``[N, D]`` in the action dtype."""
        # None: every env got a new chunk (the usual case, checked without a tensor op)
        if fresh is not None and bool(fresh.all()):
            fresh = None
        if fresh is not None and (~fresh & ~history.any_stored() & ~history.has_last).any():
            raise KeyError(
                f"{type(self).__name__}: no new chunk {self.chunk_key!r} came for an env that "
                "has nothing stored to execute (every episode starts with a chunk)."
            )
        history.store(chunk, ratio, chunk_id, fresh, starts=starts)

        action, speed, covered = aggregate_step(
            history.chunks,
            history.ratios,
            history.progress.unsqueeze(-1) - history.starts,
            decay=self.decay,
            oldest=history.cursor,
            is_delta=history.is_delta if history.has_delta else None,
            speed_limits=history.speed_limits(self.max_speed_change),
        )
        history.advance(action, speed, covered)
        return history.last.to(history.action_dtype, copy=True).reshape(*history.batch_shape, -1)

    # ---- internals ---------------------------------------------------------------------
    def _read_per_env(
        self, tensordict: TensorDictBase, key: NestedKey, batch_shape: torch.Size
    ) -> torch.Tensor | None:
        """``[N]``: the entry ``key`` (one value per env, ``[*B]`` or ``[*B, 1]``), or None."""
        value = tensordict.get(key, default=None)
        return None if value is None else self._per_env(value, batch_shape, repr(key))

    def _per_env(self, value: torch.Tensor, batch_shape: torch.Size, name: str) -> torch.Tensor:
        """``[N]``: ``value``, one per env (``[*B]`` or ``[*B, 1]``), or an error naming it."""
        if value.shape not in (batch_shape, (*batch_shape, 1)):
            raise ValueError(
                f"{type(self).__name__}: {name} must be shaped {(*batch_shape, 1)}, got "
                f"{tuple(value.shape)}."
            )
        return value.reshape(-1)

    def _read_ratio(
        self, tensordict: TensorDictBase, batch_shape: torch.Size
    ) -> torch.Tensor | None:
        if self.ratio_key is None:
            return None
        ratio = self._read_per_env(tensordict, self.ratio_key, batch_shape)
        if ratio is None:
            raise KeyError(
                f"{type(self).__name__}: a chunk came without its ratio {self.ratio_key!r}."
            )
        return self._checked_ratio(ratio, repr(self.ratio_key))

    def _checked_ratio(self, ratio: torch.Tensor, name: str) -> torch.Tensor:
        """``ratio`` ``[N]``, checked to lie in ``ratio_range``."""
        values = ratio.tolist()  # one copy: the envs are few, and each tensor op costs more
        # float32 rounding of the range's ends is in range (2.2 is 2.2000000477 in float32)
        lowest, highest = self.ratio_range[0] * (1 - 1e-6), self.ratio_range[1] * (1 + 1e-6)
        if not all(lowest <= value <= highest for value in values):  # NaN fails
            raise ValueError(
                f"{type(self).__name__}: {name} must lie in ratio_range "
                f"{list(self.ratio_range)}, got {values}."
            )
        return ratio

    def _checked_issue(
        self, issued_at: torch.Tensor, history: _History, batch_shape: torch.Size
    ) -> torch.Tensor:
        """``[N]`` float64: ``issued_at`` checked to be finite and at most the clock now."""
        issued = self._per_env(issued_at, batch_shape, "issued_at").to(history.progress)
        # the clock now, in the float32 that :attr:`progress` may have been read back in
        now = history.progress * (1 + 1e-6) + 1e-6
        if not bool(torch.isfinite(issued).all()) or bool((issued > now).any()):
            raise ValueError(
                f"{type(self).__name__}.execute: issued_at must be finite and at most the "
                f"clock now {history.progress.tolist()}, got {issued.tolist()}."
            )
        return torch.minimum(issued, history.progress)

    def _read_chunk_id(
        self, tensordict: TensorDictBase, batch_shape: torch.Size
    ) -> torch.Tensor | None:
        if self.chunk_id_key is None:
            return None
        chunk_id = self._read_per_env(tensordict, self.chunk_id_key, batch_shape)
        if chunk_id is None:
            return None
        if chunk_id.is_floating_point() or chunk_id.is_complex() or (chunk_id < 0).any():
            raise ValueError(
                f"{type(self).__name__}: {self.chunk_id_key!r} must hold integers >= 0 (0: a "
                f"new chunk, unnumbered), got {chunk_id.tolist()} ({chunk_id.dtype})."
            )
        return chunk_id.to(torch.int64)

    def _apply(self, fn, recurse: bool = True):
        if self._history is not None:  # .to(device) and the like reach the history too
            self._history.apply(fn)
        return super()._apply(fn, recurse)

    def clone(self) -> NonlinearTemporalAggregation:
        """A copy with nothing stored: its history starts with its first chunk."""
        copy = super().clone()
        copy._history = None
        return copy

    def _check_chunk(self, chunk: torch.Tensor, batch_shape: torch.Size) -> None:
        if self._history is not None:
            dims = self._history.last.shape[-1]
        elif self.parent is not None:
            dims = self.parent.full_action_spec[self.action_key].shape[-1]
        else:
            dims = chunk.shape[-1]
        expected = (*batch_shape, self.horizon, dims)
        if chunk.shape != expected:
            raise ValueError(
                f"{type(self).__name__}: {self.chunk_key!r} must be shaped [*B, H, D] = "
                f"{expected}, got {tuple(chunk.shape)}."
            )
        check_finite(chunk, repr(self.chunk_key))

    def _history_for(self, batch_shape: torch.Size, chunk: torch.Tensor | None) -> _History:
        if self._history is not None:
            if self._history.batch_shape != batch_shape:
                raise ValueError(
                    f"{type(self).__name__}: the batch shape changed from "
                    f"{tuple(self._history.batch_shape)} to {tuple(batch_shape)}."
                )
            return self._history
        if chunk is None:
            raise KeyError(
                f"{type(self).__name__}: the chunk {self.chunk_key!r} is missing and nothing is "
                "stored to execute (every episode starts with a chunk)."
            )
        action_dtype = (
            self.parent.full_action_spec[self.action_key].dtype
            if self.parent is not None
            else chunk.dtype
        )
        self._history = _History(
            batch_shape,
            self.window,
            self.horizon,
            chunk.shape[-1],
            dims_mask(self.delta_dims, chunk.shape[-1], device=chunk.device),
            action_dtype,
        )
        return self._history

    def _progress(self, batch_shape: torch.Size) -> torch.Tensor:
        if self._history is None:
            return torch.zeros(*batch_shape, 1)
        return self._history.progress.to(torch.float32).reshape(*batch_shape, 1)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(horizon={self.horizon}, decay={self.decay}, "
            f"window={self.window}, delta_dims={self.delta_dims}, "
            f"max_speed_change={self.max_speed_change})"
        )


class _History:
    """The stored chunks of ``N`` envs over the last ``K`` control steps, and their clocks.

    A ring with one cursor for all envs: every control step writes slot ``cursor`` of every
    env, with the env's new chunk or, when it got none, an empty slot (``start = inf``). The
    slots are then in the same chronological order for all envs, which is what lets
    :func:`~autospeed_rl.aggregation.aggregate_step` rank chunks by a cumulative sum. Kept
    in float64 (it is small): with every ratio 1 the interpolant then returns the chunks'
    own float32 actions to the last bit, as ACT's loop does. Run-time state, never a
    checkpoint's: plain attributes that the transform's ``_apply`` converts as a module
    converts its buffers (``.to(device)``, and dtype casts too), not module buffers,
    because a module resolves each buffer read through ``__getattr__`` and a control step
    reads them dozens of times.
    """

    def __init__(
        self,
        batch_shape: torch.Size,
        window: int,
        horizon: int,
        dims: int,
        is_delta: torch.Tensor,
        action_dtype: torch.dtype,
    ) -> None:
        num, device, f64 = batch_shape.numel(), is_delta.device, torch.float64
        self.batch_shape, self.window, self.horizon = batch_shape, window, horizon
        self.action_dtype = action_dtype
        self.has_delta = bool(is_delta.any())
        self.cursor = 0
        self.all_have_last = False  # has_last.all(), kept in Python: no tensor op a step
        self.is_delta = is_delta
        self.chunks = torch.zeros(num, window, horizon, dims, dtype=f64, device=device)
        self.ratios = torch.ones(num, window, dtype=f64, device=device)
        self.starts = torch.full((num, window), math.inf, dtype=f64, device=device)
        self.progress = torch.zeros(num, dtype=f64, device=device)
        self.last = torch.zeros(num, dims, dtype=f64, device=device)
        self.speed = torch.zeros(num, dtype=f64, device=device)  # the last executed speed
        self.has_last = torch.zeros(num, dtype=torch.bool, device=device)
        # The number of each env's newest chunk (0: unnumbered or none yet), to recognise it
        # when a rollout carries it over. Kept across resets, so that a chunk from before a
        # reset never opens the next episode.
        self.newest_id = torch.zeros(num, dtype=torch.int64, device=device)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The history's tensors by name."""
        return {name: value for name, value in vars(self).items() if torch.is_tensor(value)}

    def apply(self, fn) -> None:
        """Replaces every tensor ``t`` by ``fn(t)`` (what ``Module._apply`` does to buffers)."""
        for name, value in self.tensors().items():
            setattr(self, name, fn(value))

    def any_stored(self) -> torch.Tensor:
        return (self.starts < math.inf).any(-1)

    def clear(self, rows: torch.Tensor) -> None:
        self.starts[rows] = math.inf
        self.progress[rows] = 0.0
        self.has_last[rows] = False
        self.all_have_last = False

    def fresh(self, chunk_id: torch.Tensor | None) -> torch.Tensor | None:
        """``[N]``: which envs got a new chunk (unnumbered, or numbered unlike the newest);
        None when the chunks are not numbered: every env did."""
        if chunk_id is None:
            return None
        return (chunk_id == 0) | (chunk_id != self.newest_id)

    def store(
        self,
        chunk: torch.Tensor | None,
        ratio: torch.Tensor | None,
        chunk_id: torch.Tensor | None,
        fresh: torch.Tensor | None,
        *,
        starts: torch.Tensor | None = None,
    ) -> None:
        """Fills this step's slot: the new chunk ``[N, H, D]`` and ratio ``[N]`` (None: 1) of
        the ``fresh`` envs (None: all), empty for the others, starting at the clock
        ``starts`` ``[N]`` (None: now)."""
        slot = self.cursor
        self.cursor = (slot + 1) % self.window
        slot_starts = self.starts.select(1, slot)
        if fresh is not None and not fresh.any():
            slot_starts.fill_(math.inf)
            return
        self.chunks.select(1, slot).copy_(chunk)  # to float64 in the copy
        if ratio is None:
            self.ratios.select(1, slot).fill_(1.0)
        else:
            self.ratios.select(1, slot).copy_(ratio)
        clock = self.progress if starts is None else starts
        if fresh is None:  # the usual case, without the masking
            slot_starts.copy_(clock)
        else:
            slot_starts.copy_(torch.where(fresh, clock, math.inf))
        if chunk_id is not None:
            if fresh is None:
                self.newest_id.copy_(chunk_id)
            else:
                self.newest_id.copy_(torch.where(fresh, chunk_id, self.newest_id))

    def speed_limits(self, change: float | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``([N], [N])``: the last executed speed ``-+ change`` (unbounded before a step)."""
        if change is None:
            return None
        unbounded = torch.full_like(self.speed, math.inf)
        low = torch.where(self.has_last, self.speed - change, -unbounded)
        return low, torch.where(self.has_last, self.speed + change, unbounded)

    def held(self) -> torch.Tensor:
        """``[N, D]``: what a step no chunk covers executes: the last action on absolute
        dims, no motion on delta dims."""
        return torch.where(self.is_delta, 0.0, self.last)

    def advance(self, action: torch.Tensor, speed: torch.Tensor, covered: torch.Tensor) -> None:
        """Executes a step: uncovered envs hold (absolute dims) or stay still (delta dims)."""
        if covered.all():  # the usual case, without the masking
            self.last.copy_(action)
            self.speed.copy_(speed)
            self.progress += speed
        else:
            self.last.copy_(torch.where(covered.unsqueeze(-1), action, self.held()))
            self.speed.copy_(torch.where(covered, speed, self.speed))
            self.progress += torch.where(covered, speed, 0.0)
        if not self.all_have_last:
            self.has_last.fill_(True)
            self.all_have_last = True
