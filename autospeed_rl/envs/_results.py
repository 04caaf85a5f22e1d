"""What the simulators' resets and steps return, where success is an observation: the done
spec and the entries."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite


def done_spec() -> Composite:
    """``done``, ``terminated`` and ``truncated``, each ``[1]`` bool (an unbatched env's)."""
    flag = Categorical(2, shape=(1,), dtype=torch.bool)
    return Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())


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
