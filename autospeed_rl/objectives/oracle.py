r"""CandidateOracle: each candidate's predictability, measured by a model that fits them all.

AutoSpeed selects, per sample, the candidate of lowest ``J_m = E_m / (w + log(H r_m))``
(:func:`~autospeed_rl.objectives.composite_cost`), the errors ``E_m`` being the policy's own.
A policy that predicts one chunk fits best the candidate it selected, so its errors favour
whatever it selected before: the selection can settle where it began rather than where the
future is predictable. An oracle has no such pull: one output chunk per candidate, each trained
on its own candidate (the mean of their errors, every candidate alike),

.. math::

    \min_\theta \; \frac{1}{M} \sum_m E\big(f_\theta(o)_m, c_m\big),

so its error on candidate ``m``, on demonstrations it was not trained on, is how predictable
that speed of the future is from the observation. ``recipes/predictability.py`` reads it by
stage; ``autospeed.scorer=oracle`` selects from it (cross-fitted over the demonstrations, see
:func:`~autospeed_rl.makers.oracle_errors`) instead of from the policy's errors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from autospeed_rl.errors import chunk_errors
from autospeed_rl.keys import CANDIDATES_IS_PAD_KEY, CANDIDATES_KEY

__all__ = ["CandidateOracle", "episode_moving_average", "fit_oracle", "oracle_candidate_errors"]


class CandidateOracle(nn.Module):
    """An MLP from the normalised observation and the task's one-hot to ``M`` chunks.

    Args:
        loc, scale: ``[obs_dim]``, the observation's normalisation.
        num_tasks: the one-hot's width.
        num_candidates, horizon, action_dim: ``M``, ``H``, ``D`` of the output
            ``[B, M, H, D]``.
        hidden: the hidden layers' widths (GELU between).

    Examples:
        >>> import torch
        >>> oracle = CandidateOracle(torch.zeros(5), torch.ones(5), 2, 3, 4, 2, [16])
        >>> oracle(torch.zeros(7, 5), torch.zeros(7, dtype=torch.long)).shape
        torch.Size([7, 3, 4, 2])
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        num_tasks: int,
        num_candidates: int,
        horizon: int,
        action_dim: int,
        hidden: Sequence[int],
    ) -> None:
        super().__init__()
        self.register_buffer("loc", loc.detach().clone().float())
        self.register_buffer("scale", scale.detach().clone().float())
        self.num_tasks = int(num_tasks)
        self.shape = (int(num_candidates), int(horizon), int(action_dim))
        layers, width = [], loc.shape[-1] + self.num_tasks
        for cells in hidden:
            layers += [nn.Linear(width, cells), nn.GELU()]
            width = cells
        self.net = nn.Sequential(*layers, nn.Linear(width, num_candidates * horizon * action_dim))

    def forward(self, observation: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        one_hot = F.one_hot(task.reshape(-1), self.num_tasks).to(observation.dtype)
        features = torch.cat([(observation - self.loc) / self.scale, one_hot], dim=-1)
        return self.net(features).view(-1, *self.shape)


def oracle_candidate_errors(
    oracle: CandidateOracle,
    batch: TensorDictBase,
    *,
    ratios: Sequence[float] | torch.Tensor,
    delta_dims: Sequence[int],
    error_space: str,
) -> torch.Tensor:
    """``[B, M]``: each candidate of ``batch`` against the oracle's own chunk for it
    (:func:`~autospeed_rl.errors.chunk_errors` in ``error_space``)."""
    return chunk_errors(
        oracle(batch["observation"], batch["task"]),
        batch[CANDIDATES_KEY],
        batch.get(CANDIDATES_IS_PAD_KEY, None),
        ratios=ratios,
        delta_dims=delta_dims,
        error_space=error_space,
    )


def fit_oracle(
    oracle: CandidateOracle,
    sample: Callable[[], TensorDictBase],
    *,
    steps: int,
    lr: float,
    ratios: Sequence[float] | torch.Tensor,
    delta_dims: Sequence[int],
    error_space: str,
    log: Callable[[int, float], None] | None = None,
    log_every: int = 100,
) -> None:
    """Trains ``oracle`` for ``steps`` AdamW steps at ``lr`` on batches drawn by ``sample()``
    (a replay buffer's, candidates included), on the mean of its candidates' errors;
    ``log(step, loss)`` is called every ``log_every`` steps and at the last.

    Raises:
        ValueError: the loss is not finite (nothing is logged past it).
    """
    optimizer = torch.optim.AdamW(oracle.parameters(), lr=lr)
    for step in range(steps):
        errors = oracle_candidate_errors(
            oracle, sample(), ratios=ratios, delta_dims=delta_dims, error_space=error_space
        )
        loss = errors.mean()
        if not torch.isfinite(loss):
            raise ValueError(f"the oracle's loss is not finite at step {step}: {loss.item()}.")
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if log is not None and (step % log_every == 0 or step == steps - 1):
            log(step, loss.item())


def episode_moving_average(
    values: torch.Tensor,
    episode: torch.Tensor,
    half_window: int,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Each row's mean over the rows of its own episode within ``half_window`` steps of it:
    ``y_t = \sum_{s \in W_t} w_s x_s / \sum_{s \in W_t} w_s`` with ``W_t = [t - k, t + k]``
    cut at the episode's ends (``k = half_window``; ``w = 1`` without ``weights``), and
    ``y_t = x_t`` where a window's weights sum to 0.

    Per-row selections from an oracle's errors change speed from one step to the next as
    often as the errors' noise says; averaged over a window, they change where the stage
    does.

    Args:
        values: ``[N, ...]``, the rows in step order within each episode.
        episode: ``[N]``, each row's episode; an episode's rows must be contiguous.
        half_window: ``k >= 0``; 0 returns ``values`` unchanged.
        weights: ``values``' shape, ``>= 0`` (bool is read as 0 / 1): e.g. whether a
            candidate has any valid step, so that a placeholder error does not enter its
            neighbours' means. None: all 1.

    Raises:
        ValueError: ``k < 0``, or an episode's rows are not contiguous.

    Examples:
        >>> import torch
        >>> values, episode = torch.tensor([1.0, 3.0, 5.0, 10.0]), torch.tensor([0, 0, 0, 1])
        >>> episode_moving_average(values, episode, 1)
        tensor([ 2.,  3.,  4., 10.])
    """
    if isinstance(half_window, bool) or int(half_window) != half_window or half_window < 0:
        raise ValueError(f"half_window must be an integer >= 0, got {half_window!r}.")
    episode = episode.reshape(-1)
    if episode.shape[0] != values.shape[0]:
        raise ValueError(
            f"episode {tuple(episode.shape)} must name each of the {values.shape[0]} rows."
        )
    if half_window == 0:
        return values
    starts = torch.cat([torch.tensor([True], device=episode.device), episode[1:] != episode[:-1]])
    if starts.sum() != episode.unique().numel():
        raise ValueError("each episode's rows must be contiguous (as demonstrations are stored).")
    if weights is None:
        weights = torch.ones_like(values)
    if weights.shape != values.shape:
        raise ValueError(
            f"weights {tuple(weights.shape)} must be shaped as values {tuple(values.shape)}."
        )
    weights = weights.to(device=values.device, dtype=values.dtype)
    if not ((weights >= 0) & weights.isfinite()).all():
        raise ValueError("weights must be finite and >= 0.")
    out = torch.empty_like(values)
    bounds = [*starts.nonzero().reshape(-1).tolist(), len(episode)]
    for first, end in zip(bounds[:-1], bounds[1:], strict=False):
        x, w = values[first:end], weights[first:end]
        t = torch.arange(end - first, device=values.device)
        lo, hi = (t - half_window).clamp(min=0), (t + half_window + 1).clamp(max=end - first)
        kept = torch.where(w > 0, x, torch.zeros_like(x))  # a weight of 0 drops inf or NaN too
        mass, weighted = _window_sum(w, lo, hi), _window_sum(w * kept, lo, hi)
        out[first:end] = torch.where(mass > 0, weighted / mass.clamp(min=1e-12), x)
    return out


def _window_sum(values: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Row ``t``'s sum of ``values[lo[t]:hi[t]]``, by differences of a running sum."""
    total = torch.cat([torch.zeros_like(values[:1]), values.cumsum(0)])
    return total[hi] - total[lo]
