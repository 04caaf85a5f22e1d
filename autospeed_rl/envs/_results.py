"""The entries a reset or a step of the simulators returns, where success is an observation."""

from __future__ import annotations

import torch
from tensordict import TensorDict


def step_result(
    observation: torch.Tensor,
    task_id: int,
    images: dict,
    *,
    reward: float | None = None,
    success: bool = False,
    terminated: bool = False,
    truncated: bool = False,
) -> TensorDict:
    """``observation``, ``task`` ``[1]``, ``success``, ``done`` (terminated or truncated),
    ``terminated`` and ``truncated`` (``[1]`` bool), ``reward`` ``[1]`` unless None (a
    reset's), and the cameras' ``images`` (``{}`` or ``{"pixels": {...}}``)."""
    entries = {
        "observation": observation,
        "task": torch.tensor([task_id]),
        "done": torch.tensor([terminated or truncated]),
        "terminated": torch.tensor([terminated]),
        "truncated": torch.tensor([truncated]),
        "success": torch.tensor([success]),
        **images,
    }
    if reward is not None:
        entries["reward"] = torch.tensor([float(reward)])
    return TensorDict(entries, batch_size=[])
