"""SpeedCandidates: the M retimed supervision targets of AutoSpeed, as a replay-buffer transform."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY
from torchrl.envs.transforms import Transform

from autospeed_rl._masks import read_mask
from autospeed_rl.keys import (
    CANDIDATE_RATIOS_KEY,
    CANDIDATES_IS_PAD_KEY,
    CANDIDATES_KEY,
    FEASIBLE_KEY,
)
from autospeed_rl.retiming import (
    check_finite,
    check_ratios,
    dims_mask,
    retime,
    unit_ratio_index,
    window_length,
)
from autospeed_rl.spec import SpeedSpec

__all__ = ["OUT_OF_BOUNDS", "SpeedCandidates", "candidate_is_pad", "candidate_feasible"]

#: What a candidate outside the action bounds is (:class:`SpeedCandidates`' ``out_of_bounds``).
OUT_OF_BOUNDS = ("infeasible", "allow")

# Sample times i * r that land on the last valid step up to float rounding are valid.
_TIME_SLACK = 1e-6


class SpeedCandidates(Transform):
    r"""Turns a window of future actions into ``M`` chunks retimed at the given speed ratios.

    AutoSpeed supervises a chunk policy with a *set* of targets: the demonstrated
    future replayed at speed ratios ``r_1..r_M`` (``r > 1`` faster, ``r < 1``
    slower). The loss then trains on the candidate of lowest composite cost. This
    transform builds that set from the future window that torchrl's
    :class:`~torchrl.envs.transforms.ActionChunkTransform` gathers (``H0`` actions
    and their pad mask), by DCT retiming (:func:`autospeed_rl.retiming.retime`):

    .. math::

        \tilde A^{(m)} = B(i\, r_m)\, \mathrm{DCT}(A), \quad i = 0..H-1,

    with delta dimensions retimed as a path (integrated, resampled, differenced).

    Padding. Steps the window flags as padded (past the end of the episode) are
    first filled: absolute dims hold the last valid action, delta dims are zero
    motion, so whatever the padding held cannot leak into the candidates. A
    candidate step is then padded when it needs data past the window's last
    valid step ``L - 1``: for absolute dims when its sample time ``i r`` exceeds
    ``L - 1``, for delta dims when the increment it covers, ``[i r, (i + 1) r]``,
    ends past the valid path ``[0, L]``.

    Feasibility. A candidate is infeasible when a valid step leaves
    ``[action_low, action_high]`` (beyond float rounding) or moves more than
    ``max_step_change`` in one step (consecutive differences for absolute
    dims, the delta itself for delta dims). The loss never selects an
    infeasible candidate; the one whose ratio is closest to 1 is always
    feasible. Pass ``inf`` bounds for dims that should not be checked (a
    gripper that toggles between its limits overshoots them a little when
    interpolated at fractional times). With ``out_of_bounds="allow"`` the bounds
    make no candidate infeasible, as they make no target of the constant speed-up
    infeasible: for an env that clips its actions (Meta-World's), a candidate past
    them is executed at the bound, and a policy may then ask for more speed than
    the demonstration could be replayed at exactly (``max_step_change`` still
    decides feasibility).

    Shapes: ``in_key`` ``[*B, H0, D]`` and ``pad_key`` ``[*B, H0]`` in;
    ``out_key`` ``[*B, M, H, D]``, ``candidates_pad_key`` ``[*B, M, H]``,
    ``feasible_key`` ``[*B, M]`` and ``ratios_key`` ``[*B, M]`` (the ratio of each
    candidate, which :class:`~autospeed_rl.objectives.AutoSpeedLoss` checks against its
    own) out. ``*B`` is any batch shape (for instance
    ``[B, T]`` after ``ActionChunkTransform`` on ``[B, T]`` slices).

    Composition. Append it after ``ActionChunkTransform(transform.window_length)``
    on a :class:`~torchrl.data.TensorDictReplayBuffer` (``extend`` stores raw
    steps, ``sample`` yields candidates), inside a
    :class:`~torchrl.envs.transforms.Compose`, or call it on a TensorDict. Like
    ``ActionChunkTransform`` it is a data transform: attached to an env, every
    env-facing hook is a no-op.

    Args:
        ratios: ``M`` distinct positive speed ratios (stored as a buffer).
        horizon: the candidate length ``H``.

    Keyword Args:
        in_key: the window. Defaults to ``("vla_action", "chunk")``.
        pad_key: the window's pad mask (True = padded); absent from the
            input means all steps valid. Defaults to ``"action_is_pad"``.
        out_key: the candidates. Defaults to ``("autospeed", "candidates")``.
        candidates_pad_key: the candidates' pad mask. Defaults to
            ``("autospeed", "candidates_is_pad")``.
        feasible_key: the feasibility mask. Defaults to ``("autospeed", "feasible")``.
        ratios_key: the candidates' ratios. Defaults to ``("autospeed", "candidate_ratios")``.
        delta_dims: indices of the action dims that command displacements.
        action_low, action_high: scalar or ``[D]`` action bounds (None: unbounded).
        max_step_change: scalar or ``[D]`` bound on the per-step motion (None: unbounded).
        out_of_bounds: what a candidate outside the action bounds is: ``"infeasible"``
            (never selected; the default) or ``"allow"`` (a candidate like any other, for
            an env that clips its actions). One of :data:`OUT_OF_BOUNDS`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.transforms import ActionChunkTransform, Compose
        >>> candidates = SpeedCandidates([1.0, 2.0], horizon=3)
        >>> candidates.window_length
        5
        >>> t = Compose(ActionChunkTransform(candidates.window_length), candidates)
        >>> td = TensorDict({"action": torch.arange(6.0).view(1, 6, 1)}, batch_size=[1, 6])
        >>> td = t(td)
        >>> step0 = td["autospeed", "candidates"][0, 0, :, :, 0]  # step 0: r=1, then r=2
        >>> step0.round(decimals=3).abs()  # abs: a value within rounding of 0 may be -0.
        tensor([[0., 1., 2.],
                [0., 2., 4.]])
        >>> td["autospeed", "candidates_is_pad"][0, 3]  # step 3: steps 3..5 are left
        tensor([[False, False, False],
                [False, False,  True]])
    """

    @classmethod
    def from_spec(cls, spec: SpeedSpec, **kwargs) -> SpeedCandidates:
        """The transform of a :class:`~autospeed_rl.spec.SpeedSpec`: its ratios, horizon and
        delta dims, and its action bounds on the delta dims.

        Delta dims move further per step in a faster candidate, so their bounds decide
        feasibility. Absolute dims are left unbounded: their candidates resample the
        demonstrated positions, and the interpolant's overshoot of a toggled gripper
        (Meta-World's, say, which the env clips) must not make a candidate infeasible.
        """
        low = [v if d in spec.delta_dims else -math.inf for d, v in enumerate(spec.action_low)]
        high = [v if d in spec.delta_dims else math.inf for d, v in enumerate(spec.action_high)]
        return cls(
            spec.ratios,
            spec.horizon,
            delta_dims=spec.delta_dims,
            action_low=low,
            action_high=high,
            **kwargs,
        )

    def __init__(
        self,
        ratios: Sequence[float] | torch.Tensor,
        horizon: int,
        *,
        in_key: NestedKey = ACTION_CHUNK_KEY,
        pad_key: NestedKey = ACTION_IS_PAD_KEY,
        out_key: NestedKey = CANDIDATES_KEY,
        candidates_pad_key: NestedKey = CANDIDATES_IS_PAD_KEY,
        feasible_key: NestedKey = FEASIBLE_KEY,
        ratios_key: NestedKey = CANDIDATE_RATIOS_KEY,
        delta_dims: Sequence[int] | None = None,
        action_low: float | Sequence[float] | torch.Tensor | None = None,
        action_high: float | Sequence[float] | torch.Tensor | None = None,
        max_step_change: float | Sequence[float] | torch.Tensor | None = None,
        out_of_bounds: str = "infeasible",
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if out_of_bounds not in OUT_OF_BOUNDS:
            raise ValueError(
                f"out_of_bounds must be one of {OUT_OF_BOUNDS}, got {out_of_bounds!r}."
            )
        self.out_of_bounds = out_of_bounds
        ratio_values = check_ratios(ratios)
        self._ratio_values = ratio_values
        self.horizon = int(horizon)
        self.delta_dims = None if delta_dims is None else [int(d) for d in delta_dims]
        # The action dim is only known at call time: with delta dims, assume mixed actions
        # (a delta arm with an absolute gripper) and ask for the longer of the two windows.
        kinds = (False, True) if self.delta_dims else (False,)
        self._window_length = max(window_length(self.horizon, ratio_values, delta=k) for k in kinds)
        self._pad_key = pad_key
        self._candidates_pad_key = candidates_pad_key
        self._feasible_key = feasible_key
        self._ratios_key = ratios_key
        self.register_buffer("ratios", torch.tensor(ratio_values))
        for name, value in (
            ("action_low", action_low),
            ("action_high", action_high),
            ("max_step_change", max_step_change),
        ):
            tensor = None if value is None else torch.as_tensor(value).float()
            if tensor is not None and tensor.isnan().any():
                raise ValueError(f"{name} must not be NaN, got {tensor.tolist()}.")
            self.register_buffer(name, tensor)
        if self.max_step_change is not None and not (self.max_step_change > 0).all():
            raise ValueError(f"max_step_change must be > 0, got {self.max_step_change.tolist()}.")
        if self.action_low is not None and self.action_high is not None:
            if not (self.action_low <= self.action_high).all():
                raise ValueError(
                    f"action_low must be <= action_high, got {self.action_low.tolist()} and "
                    f"{self.action_high.tolist()}."
                )
        if 1.0 not in ratio_values and len(ratio_values) > 1:  # one ratio: nothing to select
            warnings.warn(
                f"the ratios {list(ratio_values)} hold no 1.0: the candidate closest to 1 "
                f"({ratio_values[unit_ratio_index(ratio_values)]}) stands in for the "
                "demonstration and is kept feasible even outside the bounds.",
                stacklevel=2,
            )

    @property
    def in_key(self) -> NestedKey:
        return self.in_keys[0]

    @property
    def out_key(self) -> NestedKey:
        return self.out_keys[0]

    @property
    def pad_key(self) -> NestedKey:
        return self._pad_key

    @property
    def candidates_pad_key(self) -> NestedKey:
        return self._candidates_pad_key

    @property
    def feasible_key(self) -> NestedKey:
        return self._feasible_key

    @property
    def ratios_key(self) -> NestedKey:
        return self._ratios_key

    @property
    def window_length(self) -> int:
        """The window ``H0`` to build upstream (``ActionChunkTransform(window_length)``).

        With delta dims it is the longer of the absolute and delta lengths, which
        covers mixed actions (a delta arm with an absolute gripper).
        """
        return self._window_length

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(self.in_key, default=None)
        if window is None:
            raise KeyError(f"{type(self).__name__}: the window {self.in_key!r} is missing.")
        if not window.is_floating_point() or window.dim() < 2:
            raise ValueError(
                f"{type(self).__name__}: {self.in_key!r} must be a float tensor shaped "
                f"[*B, H0, D], got {tuple(window.shape)} of dtype {window.dtype}."
            )
        pad = read_mask(
            tensordict,
            self.pad_key,
            window.shape[:-1],
            fill=False,
            owner=f"{type(self).__name__} (window {tuple(window.shape)})",
            device=window.device,
        )
        if (pad[..., 1:] < pad[..., :-1]).any() or pad[..., 0].any():
            raise ValueError(
                f"{type(self).__name__}: {self.pad_key!r} must mark a suffix of each window "
                "(the steps past the episode end) and never its first step."
            )
        is_delta = dims_mask(self.delta_dims, window.shape[-1], device=window.device)
        check_finite(window, repr(self.in_key), ignore=pad.unsqueeze(-1))

        # Fill padded steps so the interpolant never sees what the padding held.
        valid_len = (~pad).sum(-1)
        last_valid = window.take_along_dim((valid_len - 1)[..., None, None], dim=-2)
        filled = torch.where(pad.unsqueeze(-1), torch.where(is_delta, 0.0, last_valid), window)
        candidates = retime(filled, self._ratio_values, self.horizon, delta_dims=self.delta_dims)

        ratios = self.ratios.to(window.device, torch.float64)
        candidates_pad = candidate_is_pad(valid_len, ratios, self.horizon, is_delta)
        bounds = {"low": self.action_low, "high": self.action_high}
        if self.out_of_bounds == "allow":
            bounds = {}
        feasible = candidate_feasible(
            candidates,
            candidates_pad,
            is_delta,
            max_step_change=self.max_step_change,
            **bounds,
        )
        feasible[..., unit_ratio_index(self._ratio_values)] = True
        tensordict.set(self.out_key, candidates)
        tensordict.set(self.candidates_pad_key, candidates_pad)
        tensordict.set(self.feasible_key, feasible)
        tensordict.set(self.ratios_key, self.ratios.expand(*feasible.shape))
        return tensordict

    # A data transform: on an env every hook leaves the data alone (as ActionChunkTransform).
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        return input_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        return output_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(ratios={list(self._ratio_values)}, horizon={self.horizon}, "
            f"window_length={self.window_length}, delta_dims={self.delta_dims})"
        )


def candidate_is_pad(
    valid_len: torch.Tensor, ratios: torch.Tensor, horizon: int, is_delta: torch.Tensor
) -> torch.Tensor:
    """Which candidate steps need window data past the last valid step.

    Args:
        valid_len: ``[*B]`` number of valid window steps ``L``.
        ratios: ``[M]`` speed ratios.
        horizon: ``H``.
        is_delta: ``[D]`` bool, which dims are delta dims.

    Returns:
        ``[*B, M, H]`` bool: absolute dims need ``i r <= L - 1``, delta dims
        ``(i + 1) r <= L``; a step is padded when a dim kind present fails.
    """
    steps = torch.arange(horizon, dtype=torch.float64, device=valid_len.device)
    length = valid_len.to(torch.float64)[..., None, None]
    pad = torch.zeros(
        (*valid_len.shape, ratios.numel(), horizon), dtype=torch.bool, device=valid_len.device
    )
    if (~is_delta).any():
        pad |= steps * ratios[:, None] > length - 1 + _TIME_SLACK
    if is_delta.any():
        pad |= (steps + 1) * ratios[:, None] > length + _TIME_SLACK
    return pad


def candidate_feasible(
    candidates: torch.Tensor,
    candidates_pad: torch.Tensor,
    is_delta: torch.Tensor,
    *,
    low: torch.Tensor | None = None,
    high: torch.Tensor | None = None,
    max_step_change: torch.Tensor | None = None,
) -> torch.Tensor:
    """Whether every valid step of each candidate respects the bounds and the step limit.

    Args:
        candidates: ``[*B, M, H, D]``.
        candidates_pad: ``[*B, M, H]`` (True = padded, not checked).
        is_delta: ``[D]`` bool.

    Keyword Args:
        low, high: scalar or ``[D]`` bounds, checked up to a few ulps of float rounding.
        max_step_change: scalar or ``[D]``: bound on ``|a_i - a_{i-1}|`` for absolute
            dims and on ``|a_i|`` for delta dims.

    Returns:
        ``[*B, M]`` bool.
    """
    valid = ~candidates_pad.unsqueeze(-1)
    ok = torch.ones(candidates.shape[:-2], dtype=torch.bool, device=candidates.device)
    eps = 8 * torch.finfo(candidates.dtype).eps
    for bound, outside in ((low, torch.lt), (high, torch.gt)):
        if bound is not None:
            bound = bound.to(candidates)
            slack = eps * bound.abs().clamp_min(1.0)
            sign = -1.0 if outside is torch.lt else 1.0
            ok &= ~(outside(candidates, bound + sign * slack) & valid).any(dim=(-2, -1))
    if max_step_change is not None:
        limit = max_step_change.to(candidates)
        change = torch.cat(
            [torch.zeros_like(candidates[..., :1, :]), candidates.diff(dim=-2)], dim=-2
        )
        change = torch.where(is_delta, candidates, change).abs()
        ok &= ~((change > limit * (1 + eps)) & valid).any(dim=(-2, -1))
    return ok
