r"""The functional core of Nonlinear Temporal Aggregation: one control step over stored chunks.

:class:`~autospeed_rl.transforms.NonlinearTemporalAggregation` keeps the chunks and clocks
of each env and calls :func:`aggregate_step` once per control step.
"""

from __future__ import annotations

import functools

import torch

from autospeed_rl.retiming import interpolation_matrix, path_interpolation_matrix

__all__ = ["aggregate_step"]

# Fractional indices within this of a chunk's ends still count as covered (float rounding).
_INDEX_SLACK = 1e-6


def aggregate_step(
    chunks: torch.Tensor,
    ratios: torch.Tensor,
    elapsed: torch.Tensor,
    *,
    decay: float,
    oldest: int = 0,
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

    Both are linear in the chunks: the step builds the weight of every stored sample
    (:func:`~autospeed_rl.retiming.interpolation_matrix` and
    :func:`~autospeed_rl.retiming.path_interpolation_matrix` at ``k_c``, times ``w_c``) and
    contracts them with the chunks in one product.

    Args:
        chunks: ``[N, K, H, D]`` the stored chunks (any finite values in empty slots).
        ratios: ``[N, K]`` each chunk's ratio.
        elapsed: ``[N, K]`` progress since each chunk was issued; ``-inf``: no chunk.

    Keyword Args:
        decay: ACT's ``m`` in ``exp(-m i)``.
        oldest: the slot of the oldest chunk, the same for every env: the slots
            ``oldest, ..., K - 1, 0, ..., oldest - 1`` are in issue order (a ring buffer
            whose cursor is ``oldest``). Defaults to 0.
        is_delta: ``[D]`` bool, the delta dims (None: none, which skips their work).
        speed_limits: ``([N], [N])`` the lowest and highest executed speed of each env.

    All floating inputs share one dtype (NTA uses float64).

    Returns:
        ``action`` ``[N, D]``, ``speed`` ``[N]`` (the executed ratio ``rho``) and ``covered``
        ``[N]`` (False where no chunk covers the step: ``action`` and ``speed`` are 0 there).

    Examples:
        >>> import torch
        >>> chunks = torch.arange(4.0, dtype=torch.float64).reshape(1, 1, 4, 1)  # one chunk
        >>> elapsed = torch.tensor([[3.0]], dtype=torch.float64)  # issued 3 progress ago
        >>> ratios = torch.tensor([[2.0]], dtype=torch.float64)  # at speed 2: k = 1.5
        >>> action, speed, covered = aggregate_step(chunks, ratios, elapsed, decay=0.01)
        >>> action.round(decimals=6), speed, covered
        (tensor([[1.5000]], dtype=torch.float64), tensor([2.], dtype=torch.float64), tensor([True]))
    """
    # Written for few tensor ops: at one env this runs every control step, and each op's
    # dispatch costs more than its arithmetic.
    num, slots, horizon, dims = chunks.shape
    unclamped = elapsed / ratios
    # the index clamped to the chunk (with slack for rounding) equals it where the chunk
    # covers the step, and keeps empty slots (-inf) finite where the basis is evaluated
    index = unclamped.clamp(-_INDEX_SLACK, horizon - 1 + _INDEX_SLACK)
    covers = index == unclamped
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
        speed = speed.clamp(speed_limits[0], speed_limits[1])

    # w_c B(k_c) D: the weight of every stored sample in the absolute action, [N, K, H]
    sample_weights = interpolation_matrix(index, horizon).mul_(weights.unsqueeze(-1))
    samples = chunks.reshape(num, slots * horizon, dims)
    if is_delta is None:  # the caller knows: is_delta.any() would sync every step
        return (sample_weights.view(num, 1, -1) @ samples).squeeze(-2), speed, covered

    step = speed.unsqueeze(-1) / ratios
    end = index + step
    path_weights = weights * (covers & (end <= horizon + _INDEX_SLACK))  # on their path
    path_weights = path_weights / path_weights.sum(-1, keepdim=True).clamp_min(
        torch.finfo(weights.dtype).tiny
    )
    # X_c(end) - X_c(k_c) = (P(end) - P(k_c)) C_c, weighted into every sample's weight
    ends = torch.stack([index, end.clamp_(max=horizon)], dim=-1)  # [N, K, 2]
    at = path_interpolation_matrix(ends, horizon)  # [N, K, 2, H]
    increment_weights = (at[..., 1, :] - at[..., 0, :]).mul_(path_weights.unsqueeze(-1))
    both = torch.stack([sample_weights, increment_weights], dim=1).view(num, 2, -1) @ samples
    return torch.where(is_delta, both[:, 1], both[:, 0]), speed, covered


@functools.lru_cache(maxsize=256)
def _wrapped(slots: int, oldest: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[K]`` 1 for the slots before ``oldest`` (written after the ring wrapped), else 0."""
    with torch.inference_mode(False), torch.no_grad():
        return (torch.arange(slots) < oldest).to(device=device, dtype=dtype)
