r"""The functional core of AutoSpeed's multi-target selection.

Per sample, each of the ``M`` candidates gets an error ``E_m`` (:func:`chunk_errors`), a
composite cost ``J_m = E_m / (w + log(H r_m))`` (:func:`composite_cost`) that trades
prediction error against the horizon the candidate covers, and the policy trains on
``m* = argmin_m J_m`` over the feasible candidates (:func:`select_candidates`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from autospeed_rl.retiming import check_ratios, dims_mask, unit_ratio_index
from autospeed_rl.spec import check_cost_denominator

__all__ = ["ERROR_SPACES", "chunk_errors", "composite_cost", "select_candidates"]

#: How delta dims are compared (absolute dims are compared as they are in every space).
ERROR_SPACES = ("action", "unit", "path")


def chunk_errors(
    prediction: torch.Tensor,
    candidates: torch.Tensor,
    pad: torch.Tensor | None = None,
    *,
    ratios: Sequence[float] | torch.Tensor | None = None,
    delta_dims: Sequence[int] | None = None,
    error_space: str = "action",
) -> torch.Tensor:
    r"""Mean squared error of one predicted chunk against each candidate, over valid steps.

    ``E_m = sum_{i valid, d} e_{m,i,d}^2 / (n_m D)`` with ``n_m`` the number of valid
    (non-padded) steps of candidate ``m`` (at least 1, so a candidate with no valid step
    has ``E_m = 0``: callers should treat it as infeasible). Padded steps never count,
    whatever finite values they hold; they must be a suffix of each candidate (as
    :class:`~autospeed_rl.transforms.SpeedCandidates` makes them) for ``"path"``.
    ``e`` depends on ``error_space`` for the delta dims:

    - ``"action"``: ``e = prediction - candidate`` (the paper's raw MSE);
    - ``"unit"``: ``e / r_m`` on delta dims, the error at unit speed: a candidate at
      speed ``r`` has deltas about ``r`` times larger, so raw MSE grows with ``r`` and
      its argmin leans slow;
    - ``"path"``: ``cumsum_i(e)`` on delta dims, the error of the position reached.

    Args:
        prediction: ``[*B, H, D]`` (one prediction against every candidate) or
            ``[*B, M, H, D]`` (one per candidate, as a generative head's denoiser makes).
        candidates: ``[*B, M, H, D]``.
        pad: ``[*B, M, H]`` bool, True = padded; None = all valid.

    Keyword Args:
        ratios: the ratio of each candidate (needed by ``"unit"``): ``M`` values, or a
            tensor ``[*B, M]`` when each sample's candidates have their own (the selected
            candidate of each sample, say).
        delta_dims: indices of the delta dims (``"unit"`` and ``"path"`` act on them).
        error_space: one of :data:`ERROR_SPACES`.

    Returns:
        ``[*B, M]`` in the dtype of ``prediction``, differentiable in ``prediction``.
    """
    if error_space not in ERROR_SPACES:
        raise ValueError(f"error_space must be one of {ERROR_SPACES}, got {error_space!r}.")
    one_for_all = candidates.shape[:-3] + candidates.shape[-2:]
    if candidates.dim() < 3 or prediction.shape not in (one_for_all, candidates.shape):
        raise ValueError(
            f"the prediction {tuple(prediction.shape)} must be [*B, H, D] or [*B, M, H, D] "
            f"for candidates [*B, M, H, D] = {tuple(candidates.shape)}."
        )
    # The error spaces are linear maps applied to both sides, so that one fused mse_loss
    # pass computes every candidate's squared error: the loss runs it on [*B, M, H, D].
    if prediction.shape == one_for_all:
        prediction = prediction.unsqueeze(-3)
    if error_space == "action" or not delta_dims:
        error_space = "action"  # absolute dims are compared as they are in every space
    else:
        is_delta = dims_mask(delta_dims, prediction.shape[-1], device=prediction.device)
    if error_space == "unit":
        if ratios is None:
            raise ValueError('error_space="unit" needs the ratios.')
        r = torch.as_tensor(ratios, dtype=prediction.dtype, device=prediction.device)
        if r.shape[-1:] != candidates.shape[-3:-2] or not (r > 0).all():
            raise ValueError(
                f"the ratios must be {candidates.shape[-3]} positive values per sample, got "
                f"{r.tolist()}."
            )
        scale = torch.where(is_delta, 1.0 / r[..., None, None], 1.0)
        prediction, candidates = prediction * scale, candidates * scale
    elif error_space == "path":
        prediction = torch.where(is_delta, prediction.cumsum(dim=-2), prediction)
        candidates = torch.where(is_delta, candidates.cumsum(dim=-2), candidates)
    squared = F.mse_loss(prediction.expand_as(candidates), candidates, reduction="none").sum(dim=-1)
    dims = candidates.shape[-1]
    if pad is None:
        return squared.mean(dim=-1) / dims
    if pad.shape != candidates.shape[:-1]:
        raise ValueError(
            f"the candidates' pad mask must be shaped {tuple(candidates.shape[:-1])}, got "
            f"{tuple(pad.shape)}."
        )
    valid_steps = pad.shape[-1] - pad.sum(dim=-1, dtype=squared.dtype)
    masked = torch.where(pad, torch.zeros((), dtype=squared.dtype), squared)
    return masked.sum(dim=-1) / (valid_steps.clamp_min(1) * dims)


def composite_cost(
    errors: torch.Tensor, ratios: Sequence[float] | torch.Tensor, horizon: int, w: float
) -> torch.Tensor:
    r"""The composite cost ``J_m = E_m / (w + log(H r_m))``.

    A candidate that covers a longer horizon ``H r`` divides its error by more, so a fast
    candidate wins wherever its future is about as predictable as a slow one's. Smaller
    ``w`` makes the division matter more: a more aggressive style.

    Args:
        errors: ``[..., M]``.
        ratios: the ``M`` ratios.
        horizon: ``H``.
        w: the style constant.

    Returns:
        ``[..., M]``, the dtype of ``errors``.

    Raises:
        ValueError: ``w + log(H r_min) <= 0`` (the cost would flip sign or divide by zero),
            or ``errors.shape[-1] != M``.

    Examples:
        >>> import torch
        >>> composite_cost(torch.tensor([1.0, 1.0]), [1.0, 2.0], horizon=8, w=0.0)
        tensor([0.4809, 0.3607])
    """
    ratios = check_ratios(ratios)
    check_cost_denominator(ratios, horizon, w)
    if errors.shape[-1:] != (len(ratios),):
        raise ValueError(
            f"errors must end with the {len(ratios)} candidates of the ratio set, got "
            f"{tuple(errors.shape)}."
        )
    r = torch.tensor(ratios, dtype=torch.float64, device=errors.device)
    return errors / (w + torch.log(horizon * r)).to(errors.dtype)


def select_candidates(
    cost: torch.Tensor,
    feasible: torch.Tensor | None = None,
    *,
    ratios: Sequence[float] | torch.Tensor | None = None,
) -> torch.Tensor:
    """The index of the cheapest feasible candidate, ``[...]`` long.

    A row with no feasible candidate selects the ratio closest to 1 (the demonstration's
    own speed), which needs ``ratios``. The choice carries no gradient.

    Args:
        cost: ``[..., M]``.
        feasible: ``[..., M]`` bool; None = all feasible.

    Keyword Args:
        ratios: the ``M`` ratios, for rows with no feasible candidate.

    Examples:
        >>> import torch
        >>> cost = torch.tensor([[3.0, 1.0, 2.0], [3.0, 1.0, 2.0]])
        >>> feasible = torch.tensor([[True, False, True], [False, False, False]])
        >>> select_candidates(cost, feasible, ratios=[0.8, 1.5, 1.1])
        tensor([2, 2])
    """
    cost = cost.detach()
    if feasible is None:
        return cost.argmin(dim=-1)
    if feasible.shape != cost.shape:
        raise ValueError(
            f"feasible must be shaped like the cost {tuple(cost.shape)}, "
            f"got {tuple(feasible.shape)}."
        )
    index = cost.masked_fill(~feasible, math.inf).argmin(dim=-1)
    none_feasible = ~feasible.any(dim=-1)
    if none_feasible.any():
        if ratios is None:
            raise ValueError(
                "a row has no feasible candidate: pass the ratios so that the one closest "
                "to 1 is selected."
            )
        index = torch.where(none_feasible, unit_ratio_index(ratios), index)
    return index
