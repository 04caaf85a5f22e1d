"""Reading optional boolean masks from a tensordict, with their shape checked."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def read_mask(
    tensordict: TensorDictBase,
    key: NestedKey,
    shape: torch.Size,
    *,
    fill: bool,
    owner: str,
    device: torch.device | None = None,
) -> torch.Tensor:
    """The bool mask at ``key``, or one filled with ``fill`` when the entry is absent.

    Raises:
        ValueError: naming ``owner`` and ``key`` when the entry is not shaped ``shape``.
    """
    mask = tensordict.get(key, default=None)
    if mask is None:
        return torch.full(shape, fill, dtype=torch.bool, device=device)
    if mask.shape != shape:
        raise ValueError(
            f"{owner}: {key!r} must be shaped {tuple(shape)}, got {tuple(mask.shape)}."
        )
    return mask.bool()
