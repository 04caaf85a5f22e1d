"""Checkpoints: the policy, its ratio head and the speed spec, and what resumes the run.

One file per run, ``torch.save`` of plain tensors, numbers, strings, lists and dicts, so that
``torch.load(weights_only=True)`` reads it (nothing is unpickled). It holds:

- ``policy`` and ``ratio_head`` (None for vanilla): the modules' ``state_dict``;
- ``spec``: the :class:`~autospeed_rl.spec.SpeedSpec` (``to_dict``) both were trained with;
- ``config`` (the resolved recipe config), ``meta`` (the dataset's meta.json), ``method``;
- ``step`` and, to resume, ``optimizer``, ``schedule``, the torch ``rng`` state, for a run
  on CUDA its GPU's ``cuda_rng`` state, and with ``autospeed.scorer=oracle`` the
  ``oracle_errors`` ``[N, M]`` its selection reads (each None otherwise), and the
  ``grad_scaler``'s state (``{}`` unless ``train.precision=fp16`` scales the loss).

Every tensor is stored on the CPU, whatever device trained the run: the file loads on any
machine, and ``load_state_dict`` puts the values back on the modules' devices.

The loss is not stored: it holds no state of its own beyond what the policy, the ratio head,
the spec and the oracle's errors already say.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torch import nn

from autospeed_rl.config import config_of
from autospeed_rl.makers import make_policy
from autospeed_rl.spec import SpeedSpec

__all__ = ["Checkpoint", "load_checkpoint", "read_checkpoint", "save_checkpoint"]


@dataclass
class Checkpoint:
    """A loaded checkpoint: the modules rebuilt and their weights in place.

    Attributes:
        policy: the chunk policy, in eval mode.
        ratio_head: its ratio head (None for vanilla).
        spec: the speed spec both were trained with.
        method: ``"vanilla"`` or ``"autospeed"``.
        config: the recipe config of the run (a checked omegaconf ``DictConfig``).
        meta: the dataset's meta.json.
        state: everything the file holds (``step``, the optimiser's state, ...).
    """

    policy: nn.Module
    ratio_head: nn.Module | None
    spec: SpeedSpec
    method: str
    config: DictConfig
    meta: dict
    state: dict

    def actor(self, execution: DictConfig | None = None) -> nn.Module:
        """What plays: the policy, followed by its ratio head (read by ``execution``'s
        ``ratio_rule`` and ``ratio_quantile``; None: the run's own), in eval mode."""
        if self.ratio_head is None:
            return self.policy
        execution = self.config.execution if execution is None else execution
        self.ratio_head.set_rule(execution.ratio_rule, execution.ratio_quantile)
        return TensorDictSequential(self.policy, self.ratio_head).eval()


def save_checkpoint(
    path: str | Path,
    *,
    policy: nn.Module,
    ratio_head: nn.Module | None,
    spec: SpeedSpec,
    method: str,
    config: dict,
    meta: dict,
    step: int,
    optimizer: torch.optim.Optimizer,
    schedule,
    device: torch.device,
    oracle_errors: torch.Tensor | None = None,
    grad_scaler: torch.amp.GradScaler | None = None,
) -> None:
    """Writes the checkpoint atomically: a temporary file renamed over the old one.

    ``device`` is the one the run trains on (its CUDA generator's state is kept to resume);
    ``oracle_errors`` ``[N, M]`` (``autospeed.scorer=oracle``) are what a resumed run selects
    from, so that it goes on with the errors it began with; ``grad_scaler``'s state (``{}``
    unless it scales: ``train.precision=fp16``) lets a resumed run go on at its scale."""
    path = Path(path)
    state = {
        "policy": policy.state_dict(),
        "ratio_head": None if ratio_head is None else ratio_head.state_dict(),
        "spec": spec.to_dict(),
        "method": method,
        "config": config,
        "meta": meta,
        "step": step,
        "optimizer": optimizer.state_dict(),
        "schedule": schedule.state_dict(),
        "rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
        "oracle_errors": oracle_errors,
        "grad_scaler": None if grad_scaler is None else grad_scaler.state_dict(),
    }
    partial = path.with_suffix(".tmp")
    torch.save(_on_cpu(state), partial)
    partial.replace(path)


def _on_cpu(value):
    """``value`` (nested dicts, lists and tuples) with every tensor copied to the CPU."""
    if torch.is_tensor(value):
        return value.cpu()
    if isinstance(value, dict):
        return {key: _on_cpu(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_on_cpu(item) for item in value)
    return value


def read_checkpoint(path: str | Path) -> dict:
    """The file's contents (``torch.load(weights_only=True)``), checked to be a checkpoint."""
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises several kinds for a file it cannot read
        raise ValueError(
            f"{path}: not a readable checkpoint ({type(error).__name__}: {error})"[:500]
        ) from None
    keys = ("policy", "ratio_head", "spec", "config", "meta", "method")
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise ValueError(
            f"{path} is not a checkpoint of this version (it lacks {missing}): retrain it."
        )
    return state


def load_checkpoint(path: str | Path) -> Checkpoint:
    """The trained policy and ratio head of ``path``, built from the run's config and spec."""
    state = read_checkpoint(path)
    spec = SpeedSpec.from_dict(state["spec"])
    config = config_of(state["config"])
    policy, ratio_head = make_policy(config, state["meta"], spec)
    policy.load_state_dict(state["policy"])
    if ratio_head is not None:
        ratio_head.load_state_dict(state["ratio_head"])
    policy.eval()
    return Checkpoint(policy, ratio_head, spec, state["method"], config, state["meta"], state)
