r"""ScoreCache: each dataset row's candidate errors, reused for a number of optimisation steps.

A generative head scores the ``M`` candidates of a sample by denoising each of them: ``M``
denoiser passes per sample and step, when training needs one. A row's errors change
slowly with the weights, and a row is sampled again only every ``N / B`` steps or so
(``N`` rows, batches of ``B``), so :class:`~autospeed_rl.objectives.AutoSpeedLoss` with a
cache scores a sampled row only when its stored errors are ``every`` or more steps old (or
were never computed), and selects from the stored errors otherwise, with the paper's
criterion (:func:`~autospeed_rl.objectives.composite_cost`,
:func:`~autospeed_rl.objectives.select_candidates`). A row is then scored once per
``every + N / B`` steps (``every`` steps fresh, then ``N / B`` on average until it is next
sampled), so in the steady state a fraction ``f = 1 / (1 + every B / N)`` of each batch is
scored and the step costs about ``1 + (M - 1) f`` single-target passes' worth of denoising
instead of ``M``.

When a row is scored again, the candidate its old errors selected is compared with the one
its new errors select: ``agreed / compared`` over the run is how often a selection up to
``every`` steps stale is the one the per-step rule makes.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ScoreCache"]


class ScoreCache(nn.Module):
    """Stored candidate errors ``[N, M]`` of the rows of a replay buffer.

    Args:
        num_rows: ``N``, the rows of the replay buffer (its sample's ``"index"`` entry
            names them).
        num_candidates: ``M``.
        every: a row's errors are scored again once they are this many steps old; None:
            never (errors stored once and kept: an oracle's, ``autospeed.scorer=oracle``).

    The state (the errors, when they were scored, the step, the agreement counts) is
    run-time state in non-persistent buffers: it follows ``.to(device)``, and a resumed run
    starts with an empty cache (every row is scored when it is next sampled).

    Examples:
        >>> cache = ScoreCache(4, 2, every=10)
        >>> rows = torch.tensor([0, 3])
        >>> cache.tick(); cache.stale(rows)
        tensor([True, True])
        >>> cache.store(rows, torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
        >>> cache.tick(); cache.stale(rows), cache.errors[3]
        (tensor([False, False]), tensor([3., 4.]))
    """

    def __init__(self, num_rows: int, num_candidates: int, *, every: int | None) -> None:
        super().__init__()
        for name, value in (("num_rows", num_rows), ("num_candidates", num_candidates)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"ScoreCache: {name} must be an integer >= 1, got {value!r}.")
        if every is not None and (isinstance(every, bool) or int(every) != every or every < 1):
            raise ValueError(f"ScoreCache: every must be an integer >= 1 or None, got {every!r}.")
        self.every = None if every is None else int(every)
        buffers = {
            "errors": torch.zeros(int(num_rows), int(num_candidates)),
            # the step each row was scored at; -1: never
            "scored_at": torch.full((int(num_rows),), -1, dtype=torch.int64),
            "step": torch.zeros((), dtype=torch.int64),
            "agreed": torch.zeros((), dtype=torch.int64),
            "compared": torch.zeros((), dtype=torch.int64),
        }
        for name, value in buffers.items():
            self.register_buffer(name, value, persistent=False)

    @property
    def num_rows(self) -> int:
        return self.errors.shape[0]

    def tick(self) -> None:
        """Counts one optimisation step (the loss calls it once per forward)."""
        self.step += 1

    def check_rows(self, rows: torch.Tensor) -> None:
        if rows.is_floating_point() or rows.dtype == torch.bool or rows.dim() != 1:
            raise ValueError(
                f"ScoreCache: the rows must be integer indices [B], got {rows.dtype} shaped "
                f"{tuple(rows.shape)}."
            )
        if len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= self.num_rows):
            raise ValueError(
                f"ScoreCache: the rows must lie in [0, {self.num_rows}) (the buffer it was made "
                f"for), got {int(rows.min())}..{int(rows.max())}."
            )

    def stale(self, rows: torch.Tensor) -> torch.Tensor:
        """``[B]`` bool: the rows never scored, or scored ``every`` or more steps ago."""
        scored_at = self.scored_at[rows]
        if self.every is None:
            return scored_at < 0
        return (scored_at < 0) | (self.step - scored_at >= self.every)

    def scored(self, rows: torch.Tensor) -> torch.Tensor:
        """``[B]`` bool: the rows that hold errors."""
        return self.scored_at[rows] >= 0

    def store(self, rows: torch.Tensor, errors: torch.Tensor) -> None:
        """Stores ``errors`` ``[B, M]`` of ``rows`` ``[B]`` as scored now."""
        self.errors[rows] = errors.detach().to(self.errors.dtype)
        self.scored_at[rows] = self.step

    def count(self, agreed: torch.Tensor, compared: torch.Tensor) -> None:
        """Adds to the agreement counts (selections from stale errors against fresh ones)."""
        self.agreed += agreed
        self.compared += compared

    def extra_repr(self) -> str:
        return (
            f"num_rows={self.num_rows}, num_candidates={self.errors.shape[1]}, every={self.every}"
        )
