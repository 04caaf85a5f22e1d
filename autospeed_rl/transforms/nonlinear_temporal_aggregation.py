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

from autospeed_rl.keys import PROGRESS_KEY, RATIO_KEY
from autospeed_rl.retiming import (
    check_finite,
    cosine_basis,
    dct_matrix,
    delta_dims_of,
    dims_mask,
)

__all__ = ["NonlinearTemporalAggregation", "aggregate_step"]

# Fractional indices within this of a chunk's ends still count as covered (float rounding).
_INDEX_SLACK = 1e-6


def aggregate_step(
    coefficients: torch.Tensor,
    ratios: torch.Tensor,
    elapsed: torch.Tensor,
    *,
    decay: float,
    order: torch.Tensor | tuple[torch.Tensor, torch.Tensor] | None = None,
    path_coefficients: torch.Tensor | None = None,
    is_delta: torch.Tensor | None = None,
    speed_limits: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""One control step of NTA over ``K`` stored chunks of ``N`` independent envs.

    Chunk ``c`` was issued at progress ``tau_c`` with ratio
    ``r_c``; ``elapsed = tau_s - tau_c`` (``-inf`` for an empty slot). It contributes at the
    fractional index ``k_c = elapsed / r_c`` when ``0 <= k_c <= H - 1``, with weight
    ``exp(-decay * i_c)``, ``i_c`` its rank among the contributing chunks, oldest first
    (ACT's weighting). Absolute dims execute the weighted mean of ``C_c(k_c)``, the DCT
    interpolant of the chunk at ``k_c``; the executed speed is the weighted mean ratio
    ``rho`` (clamped to ``speed_limits`` when given); delta dims execute the weighted mean of
    the path increments ``X_c(k_c + rho / r_c) - X_c(k_c)`` of the chunks whose increment
    stays on their path (``k_c + rho / r_c <= H``), ``X_c`` being the DCT interpolant of
    ``[0, cumsum(C_c)]``. A ``rho`` below the chunks' ratios executes them slower than they
    were predicted: each covers less of its path per step.

    Args:
        coefficients: ``[N, K, H, D]`` DCT-II coefficients of each chunk along time
            (``dct_matrix(H) @ chunk``).
        ratios: ``[N, K]`` each chunk's ratio.
        elapsed: ``[N, K]`` progress since each chunk was issued; ``-inf``: no chunk.

    Keyword Args:
        decay: ACT's ``m`` in ``exp(-m i)``.
        order: ``[K]`` the slots oldest first, the same for every env (a ring with one
            cursor), or ``(order, order.argsort())``. Defaults to ``0..K-1``: the slots
            are in issue order.
        path_coefficients: ``[N, K, H + 1, D]`` DCT-II coefficients of each chunk's path
            ``[0, cumsum(chunk)]`` (needed with delta dims).
        is_delta: ``[D]`` bool, the delta dims.
        speed_limits: ``([N], [N])`` the lowest and highest executed speed of each env.

    All floating inputs share one dtype (NTA uses float64).

    Returns:
        ``action`` ``[N, D]``, ``speed`` ``[N]`` (the executed ratio ``rho``) and ``covered``
        ``[N]`` (False where no chunk covers the step: ``action`` and ``speed`` are 0 there).
    """
    # Written for few tensor ops: at one env this runs every control step, and each op's
    # dispatch costs more than its arithmetic.
    num, slots, horizon, dims = coefficients.shape
    half = (horizon - 1) / 2
    index = elapsed / ratios
    covers = (index - half).abs() <= half + _INDEX_SLACK
    # rank = how many covering chunks are older, for the covering ones (the others get
    # weight 0 whatever their rank)
    if order is None:
        rank = covers.cumsum(-1, dtype=elapsed.dtype) - 1
    else:
        order, inverse = order if isinstance(order, tuple) else (order, order.argsort())
        rank = covers.index_select(-1, order).cumsum(-1, dtype=elapsed.dtype) - 1
        rank = rank.index_select(-1, inverse)
    weights = covers * torch.exp(-decay * rank)
    total = weights.sum(-1, keepdim=True)
    covered = total[..., 0] > 0
    weights = weights / total.clamp_min(torch.finfo(weights.dtype).tiny)
    speed = (weights * ratios).sum(-1)
    if speed_limits is not None:
        speed = torch.minimum(torch.maximum(speed, speed_limits[0]), speed_limits[1])

    index = index.clamp(0, horizon - 1)  # uncovered slots have zero weight: keep them in range
    # sum_c w_c B(k_c) C_c as one [N, 1, K H] x [N, K H, D] product
    basis = cosine_basis(index.unsqueeze(-1), horizon) * weights[..., None, None]
    action = (
        basis.view(num, 1, slots * horizon) @ coefficients.reshape(num, slots * horizon, dims)
    ).squeeze(-2)
    if is_delta is None or not is_delta.any():
        return action, speed, covered

    step = speed.unsqueeze(-1) / ratios
    on_path = covers * (index + step <= horizon + _INDEX_SLACK)
    path_weights = on_path * weights
    path_weights = path_weights / path_weights.sum(-1, keepdim=True).clamp_min(
        torch.finfo(weights.dtype).tiny
    )
    ends = torch.stack([index, (index + step).clamp(max=horizon)], dim=-1)  # [N, K, 2]
    points = cosine_basis(ends, horizon + 1) @ path_coefficients  # [N, K, 2, D]
    increments = points[..., 1, :] - points[..., 0, :]
    moved = (path_weights.unsqueeze(-1) * increments).sum(-2)
    return torch.where(is_delta, moved, action), speed, covered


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

    A policy may skip steps (query every ``q`` steps): a step whose input has no chunk, or
    still holds the chunk (and ratio) stored last, value for value (torchrl's rollouts carry
    action entries over into the next step), stores nothing new and keeps aggregating the
    stored ones. A step that no stored chunk covers holds: absolute dims repeat the last
    executed action, delta dims command no motion, and the clock stops. A chunk of the wrong
    shape, a non-finite chunk, a ratio that is NaN, inf or ``<= 0``, a missing ratio, or no
    new chunk for an env with nothing stored raise an error naming the key; nothing is
    executed then.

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
        progress_key: defaults to ``("autospeed", "progress")``; None: not observed.
        action_key: the base env's action. Defaults to ``"action"``.
        ratio_range: the bounds of the ratio spec (what ``rand_action`` draws). Defaults
            to ``(0.25, 4.0)``.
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
        >>> td = env.step(td.exclude("vla_action", "autospeed"))  # no new chunk: k = 2 / 2 = 1
        >>> td["next", "executed_action"]
        tensor([0.1000, 0.1000])
    """

    @classmethod
    def from_meta(cls, meta: dict, horizon: int, **kwargs) -> NonlinearTemporalAggregation:
        """The transform for a dataset's ``meta.json``: its ``action_kinds`` give the delta dims."""
        return cls(horizon, delta_dims=delta_dims_of(meta["action_kinds"]), **kwargs)

    def __init__(
        self,
        horizon: int,
        *,
        decay: float = 0.01,
        window: int | None = None,
        delta_dims: Sequence[int] | None = None,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        ratio_key: NestedKey | None = RATIO_KEY,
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
        if not 0 < ratio_range[0] < ratio_range[1]:
            raise ValueError(f"ratio_range must satisfy 0 < low < high, got {ratio_range}.")
        if max_speed_change is not None and not max_speed_change > 0:
            raise ValueError(f"max_speed_change must be > 0 or None, got {max_speed_change}.")
        in_keys_inv = [chunk_key] + ([ratio_key] if ratio_key is not None else [])
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=in_keys_inv, out_keys_inv=[action_key]
        )
        self.horizon, self.decay, self.window = int(horizon), float(decay), window
        self.delta_dims = None if delta_dims is None else [int(d) for d in delta_dims]
        self.chunk_key, self.ratio_key = chunk_key, ratio_key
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
        raise RuntimeError(
            f"{type(self).__name__} executes chunks in an env (TransformedEnv); it has no "
            "replay-buffer (forward) use."
        )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        chunk = tensordict.get(self.chunk_key, default=None)
        ratio = None
        if chunk is not None:
            ratio = self._read_ratio(tensordict, batch_shape)
            self._check_chunk(chunk, batch_shape)
        history = self._history_for(batch_shape, chunk)
        if chunk is None:
            fresh = torch.zeros_like(history.has_last)
        else:
            chunk = chunk.reshape(-1, self.horizon, chunk.shape[-1]).to(torch.float64)
            ratio = torch.ones_like(history.progress) if ratio is None else ratio
            fresh = history.fresh(chunk, ratio)
        all_fresh = bool(fresh.all())
        if not all_fresh and (~fresh & ~history.any_stored() & ~history.has_last).any():
            raise KeyError(
                f"{type(self).__name__}: no new chunk {self.chunk_key!r} came for an env that "
                "has nothing stored to execute (every episode starts with a chunk)."
            )
        history.store(chunk, ratio, fresh, all_fresh=all_fresh)

        action, speed, covered = aggregate_step(
            history.coefficients,
            history.ratios,
            history.progress.unsqueeze(-1) - history.starts,
            decay=self.decay,
            order=history.order(),
            path_coefficients=history.path_coefficients,
            is_delta=history.is_delta if history.path_coefficients is not None else None,
            speed_limits=history.speed_limits(self.max_speed_change),
        )
        history.advance(action, speed, covered)
        tensordict.set(
            self.action_key, history.last.to(history.action_dtype).reshape(*batch_shape, -1)
        )
        return tensordict

    # ---- internals ---------------------------------------------------------------------
    def _read_ratio(
        self, tensordict: TensorDictBase, batch_shape: torch.Size
    ) -> torch.Tensor | None:
        if self.ratio_key is None:
            return None
        ratio = tensordict.get(self.ratio_key, default=None)
        if ratio is None:
            raise KeyError(
                f"{type(self).__name__}: a chunk came without its ratio {self.ratio_key!r}."
            )
        if ratio.shape not in (batch_shape, (*batch_shape, 1)):
            raise ValueError(
                f"{type(self).__name__}: {self.ratio_key!r} must be shaped "
                f"{(*batch_shape, 1)}, got {tuple(ratio.shape)}."
            )
        ratio = ratio.reshape(-1).to(torch.float64)
        low, high = (float(x) for x in ratio.aminmax())
        if not (low > 0 and high < math.inf):  # NaN fails both
            raise ValueError(
                f"{type(self).__name__}: {self.ratio_key!r} must be finite and > 0, got "
                f"{ratio.tolist()}."
            )
        return ratio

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
    :func:`aggregate_step` rank chunks by a cumulative sum. Kept in float64 (it is small):
    with every ratio 1 the interpolant then returns the chunks' own float32 actions to the
    last bit, as ACT's loop does.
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
        self.is_delta, self.action_dtype = is_delta, action_dtype
        self.coefficients = torch.zeros(num, window, horizon, dims, dtype=f64, device=device)
        self.path_coefficients = (
            torch.zeros(num, window, horizon + 1, dims, dtype=f64, device=device)
            if is_delta.any()
            else None
        )
        self.ratios = torch.ones(num, window, dtype=f64, device=device)
        self.starts = torch.full((num, window), math.inf, dtype=f64, device=device)
        self.cursor = 0
        # oldest-first slot order for each cursor position, built on first use
        self._orders: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.progress = torch.zeros(num, dtype=f64, device=device)
        self.last = torch.zeros(num, dims, dtype=f64, device=device)
        self.speed = torch.zeros(num, dtype=f64, device=device)  # the last executed speed
        self.has_last = torch.zeros(num, dtype=torch.bool, device=device)
        # The newest chunk and ratio of each env, to recognise them when a rollout carries
        # them over (NaN: none yet). Kept across resets, so that a chunk from before a reset
        # never opens the next episode.
        self.newest = torch.zeros(num, horizon, dims, dtype=f64, device=device)
        self.newest_ratio = torch.full((num,), math.nan, dtype=f64, device=device)

    def any_stored(self) -> torch.Tensor:
        return (self.starts < math.inf).any(-1)

    def clear(self, rows: torch.Tensor) -> None:
        self.starts[rows] = math.inf
        self.progress[rows] = 0.0
        self.has_last[rows] = False

    def fresh(self, chunk: torch.Tensor, ratio: torch.Tensor) -> torch.Tensor:
        """``[N]``: which envs got a chunk that is not the one they stored last.

        torchrl's rollouts carry action entries over into the next step's input, so a
        policy that skips a step leaves its previous chunk in place: equal value for value
        (and ratio), it is the same chunk, not a new one.
        """
        same = (chunk == self.newest).flatten(1).all(-1) & (ratio == self.newest_ratio)
        return ~same

    def store(
        self,
        chunk: torch.Tensor | None,
        ratio: torch.Tensor | None,
        fresh: torch.Tensor,
        *,
        all_fresh: bool,
    ) -> None:
        """Fills this step's slot: the new chunk of the ``fresh`` envs, empty for the others."""
        slot = self.cursor
        self.cursor = (slot + 1) % self.window
        if not all_fresh and not fresh.any():
            self.starts[:, slot] = math.inf
            return
        device = chunk.device
        self.coefficients[:, slot] = dct_matrix(self.horizon, device=device) @ chunk
        if self.path_coefficients is not None:
            path = torch.cat([torch.zeros_like(chunk[:, :1]), chunk.cumsum(dim=-2)], dim=-2)
            operator = dct_matrix(self.horizon + 1, device=device)
            self.path_coefficients[:, slot] = operator @ path
        self.ratios[:, slot] = ratio
        if all_fresh:  # the usual case, without the masking
            self.starts[:, slot] = self.progress
            self.newest, self.newest_ratio = chunk, ratio
        else:
            self.starts[:, slot] = torch.where(fresh, self.progress, math.inf)
            self.newest = torch.where(fresh[:, None, None], chunk, self.newest)
            self.newest_ratio = torch.where(fresh, ratio, self.newest_ratio)

    def speed_limits(self, change: float | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``([N], [N])``: the last executed speed ``-+ change`` (unbounded before a step)."""
        if change is None:
            return None
        unbounded = torch.full_like(self.speed, math.inf)
        low = torch.where(self.has_last, self.speed - change, -unbounded)
        return low, torch.where(self.has_last, self.speed + change, unbounded)

    def order(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``[K]`` slot indices oldest first (the cursor's slot is the oldest), and inverse."""
        order = self._orders.get(self.cursor)
        if order is None:
            order = torch.arange(self.window, device=self.progress.device)
            order = (order + self.cursor) % self.window
            order = self._orders[self.cursor] = (order, order.argsort())
        return order

    def advance(self, action: torch.Tensor, speed: torch.Tensor, covered: torch.Tensor) -> None:
        """Executes a step: uncovered envs hold (absolute dims) or stay still (delta dims)."""
        if covered.all():  # the usual case, without the masking
            self.last, self.speed = action, speed
            self.progress += speed
        else:
            held = torch.where(self.is_delta, 0.0, self.last)
            self.last = torch.where(covered.unsqueeze(-1), action, held)
            self.speed = torch.where(covered, speed, self.speed)
            self.progress += torch.where(covered, speed, 0.0)
        self.has_last.fill_(True)
