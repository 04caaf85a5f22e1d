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
from autospeed_rl.retiming import check_finite, cosine_basis, dct_matrix, dims_mask

__all__ = ["NonlinearTemporalAggregation", "aggregate_step"]

# Fractional indices within this of a chunk's ends still count as covered (float rounding).
_INDEX_SLACK = 1e-6


def aggregate_step(
    coefficients: torch.Tensor,
    ratios: torch.Tensor,
    elapsed: torch.Tensor,
    order: torch.Tensor,
    stored: torch.Tensor,
    *,
    decay: float,
    path_coefficients: torch.Tensor | None = None,
    is_delta: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""One control step of NTA over ``K`` stored chunks of ``N`` independent envs.

    Chunk ``c`` was issued at progress ``tau_c`` with ratio ``r_c``; ``elapsed = tau_s - tau_c``.
    It contributes at the fractional index ``k_c = elapsed / r_c`` when
    ``0 <= k_c <= H - 1``, with weight ``exp(-decay * i_c)``, ``i_c`` its rank among the
    contributing chunks, oldest first (ACT's weighting). Absolute dims execute the
    weighted mean of ``C_c(k_c)``, the DCT interpolant of the chunk at ``k_c``; the
    executed speed is the weighted mean ratio ``rho``; delta dims execute the weighted
    mean of the path increments ``X_c(k_c + rho / r_c) - X_c(k_c)`` of the chunks whose
    increment stays on their path (``k_c + rho / r_c <= H``), ``X_c`` being the DCT
    interpolant of ``[0, cumsum(C_c)]``.

    Args:
        coefficients: ``[N, K, H, D]`` DCT-II coefficients of each chunk along time
            (``dct_matrix(H) @ chunk``).
        ratios: ``[N, K]`` each chunk's ratio.
        elapsed: ``[N, K]`` progress since each chunk was issued.
        order: ``[N, K]`` issue order (larger is newer).
        stored: ``[N, K]`` bool, which slots hold a chunk.

    Keyword Args:
        decay: ACT's ``m`` in ``exp(-m i)``.
        path_coefficients: ``[N, K, H + 1, D]`` DCT-II coefficients of each chunk's path
            ``[0, cumsum(chunk)]`` (needed with delta dims).
        is_delta: ``[D]`` bool, the delta dims.

    Returns:
        ``action`` ``[N, D]``, ``speed`` ``[N]`` (the executed ratio ``rho``) and ``covered``
        ``[N]`` (False where no chunk covers the step: ``action`` and ``speed`` are 0 there).
    """
    horizon = coefficients.shape[-2]
    index = elapsed / ratios
    covers = stored & (index >= -_INDEX_SLACK) & (index <= horizon - 1 + _INDEX_SLACK)
    older = covers.unsqueeze(-2) & (order.unsqueeze(-2) < order.unsqueeze(-1))  # [N, K, K]
    weights = torch.where(covers, torch.exp(-decay * older.sum(-1, dtype=elapsed.dtype)), 0.0)
    total = weights.sum(-1, keepdim=True)
    covered = total.squeeze(-1) > 0
    weights = weights / total.clamp_min(torch.finfo(weights.dtype).tiny)
    speed = (weights * ratios).sum(-1)

    index = index.clamp(0, horizon - 1)  # uncovered slots have zero weight: keep them in range
    basis = cosine_basis(index.unsqueeze(-1), horizon).to(coefficients.dtype)  # [N, K, 1, H]
    values = (basis @ coefficients).squeeze(-2)  # [N, K, D]
    action = (weights.unsqueeze(-1).to(values.dtype) * values).sum(-2)
    if is_delta is None or not is_delta.any():
        return action, speed, covered

    step = speed.unsqueeze(-1) / ratios
    on_path = covers & (index + step <= horizon + _INDEX_SLACK)
    path_weights = torch.where(on_path, weights, 0.0)
    path_weights = path_weights / path_weights.sum(-1, keepdim=True).clamp_min(
        torch.finfo(weights.dtype).tiny
    )
    ends = torch.stack([index, (index + step).clamp(max=horizon)], dim=-1)  # [N, K, 2]
    path_basis = cosine_basis(ends, horizon + 1).to(path_coefficients.dtype)
    points = path_basis @ path_coefficients  # [N, K, 2, D]
    increments = points[..., 1, :] - points[..., 0, :]
    moved = (path_weights.unsqueeze(-1).to(increments.dtype) * increments).sum(-2)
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
    - the history is a ring of ``window`` chunks per env, cleared on reset for the envs
      being reset only (partial resets of batched envs); it works on any batch shape, under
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
        window: the most stored chunks per env (the ring size). Defaults to ``4 H``: every
            chunk that still covers the step is kept unless ratios differ from the executed
            speed by more than a factor 4.
        delta_dims: indices of the action dims that command displacements.
        chunk_key: defaults to ``("vla_action", "chunk")``.
        ratio_key: defaults to ``("autospeed", "ratio")``; None: every chunk at ratio 1.
        progress_key: defaults to ``("autospeed", "progress")``; None: not observed.
        action_key: the base env's action. Defaults to ``"action"``.
        ratio_range: the bounds of the ratio spec (what ``rand_action`` draws). Defaults
            to ``(0.25, 4.0)``.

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
        in_keys_inv = [chunk_key] + ([ratio_key] if ratio_key is not None else [])
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=in_keys_inv, out_keys_inv=[action_key]
        )
        self.horizon, self.decay, self.window = int(horizon), float(decay), window
        self.delta_dims = None if delta_dims is None else [int(d) for d in delta_dims]
        self.chunk_key, self.ratio_key = chunk_key, ratio_key
        self.progress_key, self.action_key = progress_key, action_key
        self.ratio_range = (float(ratio_range[0]), float(ratio_range[1]))
        self._state: dict[str, torch.Tensor] | None = None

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
        if self._state is not None:
            if tensordict is None or self.parent is None:
                reset = torch.ones(self._state["batch_shape"], dtype=torch.bool)
            else:
                reset = _get_reset(self.parent.reset_keys[0], tensordict)
            rows = reset.reshape(-1).to(self._state["progress"].device)
            self._state["stored"][rows] = False
            self._state["progress"][rows] = 0.0
            self._state["has_last"][rows] = False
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
        ratio = None if chunk is None else self._read_ratio(tensordict, batch_shape)
        if chunk is not None:
            self._check_chunk(chunk, batch_shape)
        state = self._state_for(batch_shape, chunk)
        if chunk is None:
            fresh = torch.zeros_like(state["has_newest"])
        else:
            chunk = chunk.reshape(-1, self.horizon, chunk.shape[-1]).to(torch.float64)
            ratio = torch.ones_like(state["progress"]) if ratio is None else ratio
            fresh = self._fresh(state, chunk, ratio)
        if (~fresh & ~state["stored"].any(-1) & ~state["has_last"]).any():
            raise KeyError(
                f"{type(self).__name__}: no new chunk {self.chunk_key!r} came for an env that "
                "has nothing stored to execute (every episode starts with a chunk)."
            )
        if fresh.any():
            self._store(state, chunk, ratio, fresh)

        action, speed, covered = aggregate_step(
            state["coefficients"],
            state["ratios"],
            state["progress"].unsqueeze(-1) - state["starts"],
            state["order"],
            state["stored"],
            decay=self.decay,
            path_coefficients=state.get("path_coefficients"),
            is_delta=state["is_delta"],
        )
        held = torch.where(state["is_delta"], 0.0, state["last"])
        action = torch.where(covered.unsqueeze(-1), action, held)
        state["progress"] += torch.where(covered, speed, 0.0)
        state["last"], state["has_last"] = action, torch.ones_like(state["has_last"])
        spec_dtype = state["dtype"]
        tensordict.set(self.action_key, action.to(spec_dtype).reshape(*batch_shape, -1))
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
                f"{type(self).__name__}: {self.ratio_key!r} must be shaped {(*batch_shape, 1)}, "
                f"got {tuple(ratio.shape)}."
            )
        if not (torch.isfinite(ratio).all() and (ratio > 0).all()):
            raise ValueError(
                f"{type(self).__name__}: {self.ratio_key!r} must be finite and > 0, got "
                f"{ratio.flatten().tolist()}."
            )
        return ratio.reshape(-1).to(torch.float64)

    def _check_chunk(self, chunk: torch.Tensor, batch_shape: torch.Size) -> None:
        dims = self._action_dims(chunk)
        expected = (*batch_shape, self.horizon, dims)
        if chunk.shape != expected:
            raise ValueError(
                f"{type(self).__name__}: {self.chunk_key!r} must be shaped [*B, H, D] = "
                f"{expected}, got {tuple(chunk.shape)}."
            )
        check_finite(chunk, repr(self.chunk_key))

    def _action_dims(self, chunk: torch.Tensor) -> int:
        if self._state is not None:
            return self._state["last"].shape[-1]
        if self.parent is not None:
            return self.parent.full_action_spec[self.action_key].shape[-1]
        return chunk.shape[-1]

    def _state_for(self, batch_shape: torch.Size, chunk: torch.Tensor | None) -> dict:
        if self._state is not None:
            if self._state["batch_shape"] != batch_shape:
                raise ValueError(
                    f"{type(self).__name__}: the batch shape changed from "
                    f"{tuple(self._state['batch_shape'])} to {tuple(batch_shape)}."
                )
            return self._state
        if chunk is None:
            raise KeyError(
                f"{type(self).__name__}: the chunk {self.chunk_key!r} is missing and nothing is "
                "stored to execute (every episode starts with a chunk)."
            )
        num, dims, device = batch_shape.numel(), chunk.shape[-1], chunk.device
        # The history is kept in float64 (it is small): with every ratio 1 the interpolant
        # then returns the chunks' own float32 actions to the last bit, as ACT's loop does.
        dtype = torch.float64
        spec_dtype = (
            self.parent.full_action_spec[self.action_key].dtype
            if self.parent is not None
            else chunk.dtype
        )
        shape = (num, self.window)
        is_delta = dims_mask(self.delta_dims, dims, device=device)
        self._state = {
            "batch_shape": batch_shape,
            "dtype": spec_dtype,
            "is_delta": is_delta,
            "coefficients": torch.zeros(*shape, self.horizon, dims, dtype=dtype, device=device),
            "ratios": torch.ones(shape, dtype=torch.float64, device=device),
            "starts": torch.zeros(shape, dtype=torch.float64, device=device),
            "order": torch.zeros(shape, dtype=torch.int64, device=device),
            "stored": torch.zeros(shape, dtype=torch.bool, device=device),
            "cursor": torch.zeros(num, dtype=torch.int64, device=device),
            "issued": torch.zeros(num, dtype=torch.int64, device=device),
            "progress": torch.zeros(num, dtype=torch.float64, device=device),
            "last": torch.zeros(num, dims, dtype=dtype, device=device),
            "has_last": torch.zeros(num, dtype=torch.bool, device=device),
            # the newest chunk of each env, to recognise it when a rollout carries it over;
            # kept across resets so a pre-reset chunk never opens the next episode
            "newest": torch.zeros(num, self.horizon, dims, dtype=dtype, device=device),
            "newest_ratio": torch.zeros(num, dtype=torch.float64, device=device),
            "has_newest": torch.zeros(num, dtype=torch.bool, device=device),
        }
        if is_delta.any():
            self._state["path_coefficients"] = torch.zeros(
                *shape, self.horizon + 1, dims, dtype=dtype, device=device
            )
        return self._state

    @staticmethod
    def _fresh(state: dict, chunk: torch.Tensor, ratio: torch.Tensor) -> torch.Tensor:
        """``[N]``: which envs got a chunk that is not the one they stored last.

        torchrl's rollouts carry action entries over into the next step's input, so a
        policy that skips a step leaves its previous chunk in place: equal value for value
        (and ratio), it is the same chunk, not a new one.
        """
        same = (chunk == state["newest"]).flatten(1).all(-1) & (ratio == state["newest_ratio"])
        return ~(state["has_newest"] & same)

    def _store(
        self, state: dict, chunk: torch.Tensor, ratio: torch.Tensor, rows: torch.Tensor
    ) -> None:
        """Writes the new chunks of the envs ``rows`` into their ring slots (oldest first out)."""
        rows = rows.nonzero().squeeze(-1)
        chunk, ratio, slot = chunk[rows], ratio[rows], state["cursor"][rows]
        operator = dct_matrix(self.horizon, dtype=chunk.dtype, device=chunk.device)
        state["coefficients"][rows, slot] = operator @ chunk
        if "path_coefficients" in state:
            path = torch.cat([torch.zeros_like(chunk[:, :1]), chunk.cumsum(dim=-2)], dim=-2)
            path_operator = dct_matrix(self.horizon + 1, dtype=chunk.dtype, device=chunk.device)
            state["path_coefficients"][rows, slot] = path_operator @ path
        state["ratios"][rows, slot] = ratio
        state["starts"][rows, slot] = state["progress"][rows]
        state["order"][rows, slot] = state["issued"][rows]
        state["stored"][rows, slot] = True
        state["newest"][rows], state["newest_ratio"][rows] = chunk, ratio
        state["has_newest"][rows] = True
        state["issued"][rows] += 1
        state["cursor"][rows] = (slot + 1) % self.window

    def _progress(self, batch_shape: torch.Size) -> torch.Tensor:
        if self._state is None:
            return torch.zeros(*batch_shape, 1)
        return self._state["progress"].to(torch.float32).reshape(*batch_shape, 1)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(horizon={self.horizon}, decay={self.decay}, "
            f"window={self.window}, delta_dims={self.delta_dims})"
        )
