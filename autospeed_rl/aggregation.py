r"""The functional core of Nonlinear Temporal Aggregation: one control step over stored chunks.

:class:`~autospeed_rl.transforms.NonlinearTemporalAggregation` keeps the chunks and clocks
of each env and calls :func:`aggregate_step` once per control step.
"""

from __future__ import annotations

import functools

import torch

from autospeed_rl.retiming import cosine_basis

__all__ = ["aggregate_step"]

# Fractional indices within this of a chunk's ends still count as covered (float rounding).
_INDEX_SLACK = 1e-6


def aggregate_step(
    coefficients: torch.Tensor,
    ratios: torch.Tensor,
    elapsed: torch.Tensor,
    *,
    decay: float,
    oldest: int = 0,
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
        oldest: the slot of the oldest chunk, the same for every env: the slots
            ``oldest, ..., K - 1, 0, ..., oldest - 1`` are in issue order (a ring buffer
            whose cursor is ``oldest``). Defaults to 0.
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
    covers = (index - half).abs_() <= half + _INDEX_SLACK
    # ACT's exp(-m i): i is a rank in issue order, which on a ring is the cumulative count
    # of covering slots plus, for the slots written after the wrap (before ``oldest``),
    # the count over all slots; the offset common to every slot cancels in the softmax.
    count = covers.cumsum(-1, dtype=elapsed.dtype)
    rank = torch.addcmul(count, count[..., -1:], _wrapped(slots, oldest, count.dtype, count.device))
    # a softmax is the normalised exp(-m i) whatever m (no underflow of every weight);
    # envs without a covering chunk get NaN from it, and 0 from nan_to_num
    weights = torch.where(covers, rank * -decay, -torch.inf).softmax(-1).nan_to_num_(0.0)
    covered = covers.any(-1)
    speed = torch.linalg.vecdot(weights, ratios)
    if speed_limits is not None:
        speed = torch.minimum(torch.maximum(speed, speed_limits[0]), speed_limits[1])

    index = index.clamp_(0, horizon - 1)  # uncovered slots have zero weight: keep them finite
    # sum_c w_c B(k_c) C_c as one [N, 1, K H] x [N, K H, D] product
    basis = cosine_basis(index.unsqueeze(-1), horizon).mul_(weights[..., None, None])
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


@functools.lru_cache(maxsize=256)
def _wrapped(slots: int, oldest: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[K]`` 1 for the slots before ``oldest`` (written after the ring wrapped), else 0."""
    with torch.inference_mode(False), torch.no_grad():
        return (torch.arange(slots) < oldest).to(device=device, dtype=dtype)
