"""Temporal oversampling of a demonstration by DCT interpolation.

The paper oversamples its real demonstrations 2x: a policy that learns to slow down below
the demonstrated speed then still has fine-grained actions to train on, rather than the
interpolant of two recorded steps. Oversampling by an integer ``k`` turns an episode of
``L`` steps of period ``dt`` into ``k L`` steps of period ``dt / k``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from autospeed_rl.data._columns import episode_columns
from autospeed_rl.retiming import check_finite, dims_mask, resample

__all__ = ["oversample"]


def oversample(
    episode: TensorDict,
    factor: int,
    *,
    delta_dims: Sequence[int] | None = None,
    action_key: str = "action",
) -> TensorDict:
    r"""One episode ``[L]`` sampled ``factor`` times as finely: ``[factor * L]``.

    New step ``k`` starts at original time :math:`t_k = k / f`. With :math:`x(t)` the DCT
    interpolant of a recorded signal (:func:`~autospeed_rl.retiming.resample`, exact at
    integer ``t``):

    - floating-point entries (observations, absolute action dims) take
      :math:`x(\min(t_k, L - 1))`: the last ``f - 1`` new steps hold the last recorded
      value, which keeps every sample inside the recorded interval (no extrapolation);
    - delta action dims (``delta_dims`` of ``action_key``) command a displacement per
      step, so their path :math:`P(j) = \sum_{i<j} a_i` (``L + 1`` points) is
      interpolated and differenced: :math:`a'_k = P(t_k + 1/f) - P(t_k)`. The new
      displacements sum to the recorded ones over every original step;
    - integer and bool entries (task, stage, episode id) repeat each step's value over its
      ``f`` new steps, except ``"step"``, which is renumbered ``0 .. f L - 1``. Camera
      frames (uint8) are repeated too: new step ``k`` shows the frame of recorded step
      :math:`\lfloor k / f \rfloor`, the latest one taken by then (an interpolated image
      would be a blend of two, which no camera sees);
    - ``("next", *)`` entries must be bool flags (done, success, ...): an original step's
      flag is set on the last of its new steps, since the event happens at its end.

    Args:
        episode: one episode's rows ``[L]``, time on the batch dim.
        factor: the integer ``f >= 1``.

    Keyword Args:
        delta_dims: the delta dims of ``episode[action_key]``.
        action_key: the actions' entry. Defaults to ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> episode = TensorDict(
        ...     {"action": torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]),
        ...      ("next", "done"): torch.tensor([[False], [False], [True]])},
        ...     batch_size=[3],
        ... )
        >>> fine = oversample(episode, 2, delta_dims=[1])
        >>> # absolute: the recorded values at even steps
        >>> torch.allclose(fine["action"][::2, 0], episode["action"][:, 0], atol=1e-6)
        True
        >>> fine["action"][-2:, 0]  # ... and the last one held
        tensor([2., 2.])
        >>> fine["action"][:, 1].reshape(3, 2).sum(-1)  # delta: each move split in two
        tensor([1., 1., 1.])
        >>> fine["next", "done"][:, 0].tolist()
        [False, False, False, False, False, True]
    """
    if int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be an integer >= 1, got {factor}.")
    if episode.batch_dims != 1 or episode.shape[0] < 1:
        raise ValueError(f"episode must be shaped [L >= 1], got {tuple(episode.shape)}.")
    factor, length = int(factor), episode.shape[0]
    if factor == 1:
        return episode.clone()
    new_length = factor * length
    times = torch.arange(new_length, dtype=torch.float64) / factor
    held = times.clamp(max=length - 1)
    last_of_step = torch.arange(new_length) % factor == factor - 1
    origin = torch.arange(new_length) // factor
    out = TensorDict({}, batch_size=[new_length])
    for kind, key, value in episode_columns(episode, action_key=action_key, operation="oversample"):
        if kind == "flag":
            flags = torch.zeros((new_length, *value.shape[1:]), dtype=torch.bool)
            flags[last_of_step] = value
            out.set(key, flags)
        elif kind == "step":
            out.set(key, torch.arange(new_length, dtype=value.dtype))
        elif not value.is_floating_point():
            out.set(key, value[origin])
        else:
            check_finite(value, repr(key))
            flat = value.reshape(length, -1).double()
            fine = resample(flat, held)
            if kind == "action" and delta_dims:
                delta = dims_mask(delta_dims, flat.shape[-1])
                path = torch.cat([flat.new_zeros(1, flat.shape[-1]), flat.cumsum(0)])
                moves = resample(path, times + 1 / factor) - resample(path, times)
                fine = torch.where(delta, moves, fine)
            out.set(key, fine.to(value.dtype).reshape(new_length, *value.shape[1:]))
    return out
