r"""The functional core of AutoSpeed's multi-target selection.

Per sample, each of the ``M`` candidates gets an error ``E_m`` (the policy scores them, see
:mod:`autospeed_rl.errors`), a
composite cost ``J_m = E_m / (w + log(H r_m))`` (:func:`composite_cost`) that trades
prediction error against the horizon the candidate covers, and the policy trains on
``m* = argmin_m J_m`` over the feasible candidates (:func:`select_candidates`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from autospeed_rl.retiming import check_ratios, unit_ratio_index
from autospeed_rl.spec import check_cost_denominator

__all__ = ["composite_cost", "select_candidates"]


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
