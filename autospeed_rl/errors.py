r"""How a policy scores the candidates: the masked chunk errors and the scorer protocol.

Selection (:mod:`autospeed_rl.objectives.selection`) needs each candidate's error ``E_m``;
what ``E_m`` is depends on the policy: a regression policy compares its one predicted chunk
with every candidate (:func:`chunk_errors`), a generative head the noise or velocity it
predicts for each candidate under one draw, ACT its prior chunk. So each policy makes its own
:class:`CandidateScorer` for a batch (``policy.candidate_scorer(tensordict, error_space=...,
delta_dims=...)``), running what the candidates share once, and
:class:`~autospeed_rl.objectives.AutoSpeedLoss` keeps the cost, the selection, the stages and
the ratio head. This module sits below both: the policies and the loss import it, never each
other.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch

from autospeed_rl.retiming import dims_mask

__all__ = ["ERROR_SPACES", "CandidateScorer", "RegressionScorer", "chunk_errors"]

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
        ``[*B, M]`` in the promoted dtype of ``prediction`` and ``candidates``,
        differentiable in ``prediction``. Under :func:`torch.autocast` too: a bf16 or fp16
        prediction is compared with fp32 candidates in fp32, the selection's precision.
    """
    if error_space not in ERROR_SPACES:
        raise ValueError(f"error_space must be one of {ERROR_SPACES}, got {error_space!r}.")
    one_for_all = candidates.shape[:-3] + candidates.shape[-2:]
    if candidates.dim() < 3 or prediction.shape not in (one_for_all, candidates.shape):
        raise ValueError(
            f"the prediction {tuple(prediction.shape)} must be [*B, H, D] or [*B, M, H, D] "
            f"for candidates [*B, M, H, D] = {tuple(candidates.shape)}."
        )
    if pad is not None and pad.shape != candidates.shape[:-1]:
        raise ValueError(
            f"the candidates' pad mask must be shaped {tuple(candidates.shape[:-1])}, got "
            f"{tuple(pad.shape)}."
        )
    if prediction.shape == one_for_all:
        prediction = prediction.unsqueeze(-3)
    with torch.autocast(prediction.device.type, enabled=False):  # its products stay in fp32
        return _masked_errors(prediction, candidates, pad, ratios, delta_dims, error_space)


def _masked_errors(prediction, candidates, pad, ratios, delta_dims, error_space):
    """:func:`chunk_errors` of a prediction ``[*B, 1 or M, H, D]``, its shapes checked."""
    # One broadcast subtraction makes every candidate's error [*B, M, H, D], and each error
    # space is a linear map of it. Out of autograd (selection) it is squared in place: one
    # buffer of this size per call, not one per operation.
    dtype = torch.promote_types(prediction.dtype, candidates.dtype)
    error = prediction.to(dtype) - candidates.to(dtype)
    is_delta = None
    if error_space != "action" and delta_dims:
        is_delta = dims_mask(delta_dims, error.shape[-1], device=error.device)
    if error_space == "path" and is_delta is not None:
        error = torch.where(is_delta, error.cumsum(dim=-2), error)
    squared = error.square() if error.requires_grad else error.square_()
    steps, dims = squared.shape[-2:]
    # Each step's sum over the dims as a matrix-vector product, which CPUs vectorise where a
    # reduction over the short innermost dim (or a product with two columns) they do not:
    # over all dims, or over the absolute and the delta dims apart, the unit space dividing
    # the delta ones by r^2 ((e / r)^2).
    if error_space == "unit" and is_delta is not None:
        if ratios is None:
            raise ValueError('error_space="unit" needs the ratios.')
        r = torch.as_tensor(ratios, dtype=squared.dtype, device=squared.device)
        if r.shape[-1:] != candidates.shape[-3:-2] or not (r > 0).all():
            raise ValueError(
                f"the ratios must be {candidates.shape[-3]} positive values per sample, got "
                f"{r.tolist()}."
            )
        delta = squared @ is_delta.to(squared.dtype)
        absolute = squared @ (~is_delta).to(squared.dtype)
        per_step = absolute + delta / r.square().unsqueeze(-1)
    else:
        per_step = squared @ squared.new_ones(dims)
    if pad is None:
        return per_step.sum(dim=-1) / (steps * dims)
    valid_steps = steps - pad.sum(dim=-1, dtype=squared.dtype)
    # masked_fill, not a product with the valid steps: a padded step's sum may be inf, or
    # NaN (an overflowing square times a zero weight), and must still count as 0
    return per_step.masked_fill(pad, 0.0).sum(dim=-1) / (valid_steps.clamp_min(1) * dims)


class CandidateScorer(Protocol):
    """What a policy's scorer of one batch offers the loss.

    Attributes:
        averages: whether :meth:`errors` trains the policy (the ``"average"`` stage); False
            for a policy that trains on one target at a time (ACT's CVAE).
    """

    averages: bool

    def errors(
        self, candidates: torch.Tensor, pad: torch.Tensor | None, ratios: torch.Tensor
    ) -> torch.Tensor:
        """``E_m`` ``[*B, M]`` of candidates ``[*B, M, H, D]`` (pad ``[*B, M, H]``) at
        ``ratios`` ``[M]``, differentiable in the policy's parameters."""
        ...

    def loss(
        self, target: torch.Tensor, pad: torch.Tensor | None, ratio: torch.Tensor
    ) -> torch.Tensor:
        """``[*B]``: the policy's training loss on one target ``[*B, H, D]`` (pad ``[*B, H]``,
        ``ratio`` ``[*B]``)."""
        ...


class RegressionScorer:
    """The scorer of a policy that predicts one chunk ``[*B, H, D]``.

    :meth:`errors` compares it with every candidate in ``error_space`` (selection only);
    :meth:`loss` is the plain MSE to the target in action space, whatever ``error_space`` (so
    that one ratio is plain behaviour cloning in every space).
    """

    averages = True

    def __init__(
        self,
        prediction: torch.Tensor,
        *,
        error_space: str = "action",
        delta_dims: Sequence[int] | None = None,
        chunk_key: object = "chunk",
    ) -> None:
        self.prediction, self.error_space, self.delta_dims = prediction, error_space, delta_dims
        self.chunk_key = chunk_key

    def errors(self, candidates, pad, ratios):
        expected = candidates.shape[:-3] + candidates.shape[-2:]
        if self.prediction.shape != expected:
            raise ValueError(
                f"the policy's chunk {self.chunk_key!r} is shaped "
                f"{tuple(self.prediction.shape)} but the candidates are "
                f"{tuple(candidates.shape)}: expected [*B, H, D] = {tuple(expected)}."
            )
        return chunk_errors(
            self.prediction,
            candidates,
            pad,
            ratios=ratios,
            delta_dims=self.delta_dims,
            error_space=self.error_space,
        )

    def loss(self, target, pad, ratio):
        return chunk_errors(
            self.prediction,
            target.unsqueeze(-3),
            None if pad is None else pad.unsqueeze(-2),
            ratios=ratio.unsqueeze(-1),
            delta_dims=self.delta_dims,
            error_space="action",
        ).squeeze(-1)
