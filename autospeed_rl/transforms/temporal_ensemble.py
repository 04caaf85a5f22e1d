"""TemporalEnsemble: ACT's temporal ensembling, the baseline that NTA generalises."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_KEY

from autospeed_rl.transforms.nonlinear_temporal_aggregation import NonlinearTemporalAggregation

__all__ = ["TemporalEnsemble"]


class TemporalEnsemble(NonlinearTemporalAggregation):
    r"""ACT's temporal ensembling as an env transform.

    The policy is queried every step with a chunk ``[*B, H, D]``; step ``s`` executes

    .. math::

        a_s = \frac{\sum_i e^{-m i} C_{c_i}[s - s_{c_i}]}{\sum_i e^{-m i}},

    over the stored chunks ``c_i`` that still cover ``s`` (``0 <= s - s_c <= H - 1``),
    ``i = 0`` the oldest, as ACT's ``all_time_actions`` loop does. It is
    :class:`NonlinearTemporalAggregation` with every ratio 1: the fractional indices are
    integers and the DCT interpolant returns the chunk's own actions, so the two
    transforms share one implementation and one env contract (specs, partial resets,
    skipped steps, errors). Only the chunk replaces the base action in the input spec: no
    ratio is read and no progress is observed. A history of ``H`` chunks suffices.
    ``delta_dims`` changes nothing a covered step executes (at integer indices a delta
    dim's path increment is its action), only what a step that no chunk covers does: a
    delta dim then commands no motion instead of repeating its last step (what a robot's
    loop needs while it waits for a late chunk, :class:`~autospeed_rl.deploy.ChunkRunner`).

    Args:
        horizon: the chunk length ``H``.

    Keyword Args:
        decay: ACT's ``m``. Defaults to 0.01.
        delta_dims: indices of the action dims that command displacements.
        chunk_key: defaults to ``("vla_action", "chunk")``.
        action_key: the base env's action. Defaults to ``"action"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from autospeed_rl.envs import PointMassEnv
        >>> env = TransformedEnv(PointMassEnv(1), TemporalEnsemble(horizon=3, decay=0.0))
        >>> td = env.reset()
        >>> for s in range(3):  # chunk s predicts s, s + 1, s + 2 for the next three steps
        ...     td["vla_action", "chunk"] = (1 + s + torch.arange(3.0)).view(3, 1) / 10
        ...     td = env.step(td)
        ...     print(round(td["next", "executed_action"].item(), 3))
        0.1
        0.2
        0.3
    """

    def __init__(
        self,
        horizon: int,
        *,
        decay: float = 0.01,
        delta_dims: Sequence[int] | None = None,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
    ) -> None:
        super().__init__(
            horizon,
            decay=decay,
            window=horizon,
            delta_dims=delta_dims,
            chunk_key=chunk_key,
            ratio_key=None,
            progress_key=None,
            action_key=action_key,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(horizon={self.horizon}, decay={self.decay}, "
            f"delta_dims={self.delta_dims})"
        )
