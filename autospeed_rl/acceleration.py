"""Training with torch's own accelerations: compiled modules and mixed precision.

``train.compile`` compiles, in place, the submodules of a policy that compute on plain
tensors (its ``compile_targets``): the state encoder, trunk and regression head of a
:class:`~autospeed_rl.modules.ChunkPolicy`, a generative head's denoiser (the candidate
scoring runs it on ``B x M`` chunks), a camera encoder's backbone, and ACT's transformer
layers. What reads or writes a tensordict, selects or retimes stays eager: it is cheap, and
its Python would break the graphs. Each target's ``forward`` is replaced by a compiled
version of itself (the module is not wrapped in an ``OptimizedModule``), so the parameters
keep their names and checkpoints are the same either way.

``train.precision`` runs the loss's forward under :func:`torch.autocast`: ``bf16`` on a CPU
or GPU, ``fp16`` on a GPU with a gradient scaler. The weights, the optimiser, the retimed
candidates and the composite cost stay in fp32: autocast lowers the matrix products, and
:func:`~autospeed_rl.errors.chunk_errors` computes the candidate errors in fp32 from the
lower-precision prediction (autocast off for its own products).
``benchmarks/train_step.py`` measures what each option gains and how often bf16 changes
the selection.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

__all__ = ["PRECISIONS", "autocast", "compile_policy", "grad_scaler"]

#: ``train.precision``'s choices.
PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def compile_policy(policy: nn.Module, **options) -> list[str]:
    """Compiles, in place, each submodule named by ``policy.compile_targets``.

    Each one's bound ``forward`` becomes ``torch.compile(forward, **options)`` (for example
    ``backend="aot_eager"``). Not :meth:`torch.nn.Module.compile`: it compiles the module's
    call wrapper, whose frames Dynamo skips for torch's own modules (a
    :class:`~torch.nn.TransformerDecoderLayer` would run eager). Returns the names
    compiled, in order.

    Raises:
        ValueError: the policy names no ``compile_targets``, or names a submodule it lacks.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from autospeed_rl.modules import ChunkPolicy
        >>> policy = ChunkPolicy(obs_dim=5, action_dim=2, horizon=4, hidden=8, feature_dim=8)
        >>> compile_policy(policy, backend="eager")
        ['encoder', 'trunk', 'head']
        >>> policy(TensorDict({"observation": torch.randn(3, 5)}, [3]))["vla_action", "chunk"].shape
        torch.Size([3, 4, 2])
    """
    names = getattr(policy, "compile_targets", None)
    if not names:
        raise ValueError(
            f"train.compile: {type(policy).__name__} names no compile_targets (the submodules "
            "that compute on plain tensors)."
        )
    for name in names:
        try:
            module = policy.get_submodule(name)
        except AttributeError:
            raise ValueError(
                f"train.compile: {type(policy).__name__}.compile_targets names {name!r}, which "
                "it does not have."
            ) from None
        module.forward = torch.compile(module.forward, **options)
    return list(names)


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The context the loss's forward runs in for ``train.precision=precision`` on ``device``.

    ``fp32``: none. ``bf16``: :func:`torch.autocast` to bfloat16. ``fp16``: to float16, on a
    GPU only (on a CPU float16 products are neither fast nor covered by a gradient scaler).

    Raises:
        ValueError: an unknown ``precision``, or ``fp16`` on a device that is not a GPU.
    """
    _check(precision, device)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=_DTYPES[precision])


def grad_scaler(precision: str, device: torch.device) -> torch.amp.GradScaler:
    """The gradient scaler of ``precision``: scaling under ``fp16`` (whose small gradients
    would underflow), a pass-through otherwise (``scale``, ``step`` and ``update`` then do
    what the plain ``backward`` and ``optimizer.step()`` do)."""
    _check(precision, device)
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")


def _check(precision: str, device: torch.device) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"train.precision must be one of {PRECISIONS}, got {precision!r}.")
    if precision == "fp16" and device.type != "cuda":
        raise ValueError(
            f"train.precision=fp16 needs a GPU (training on {device.type}): use bf16 or fp32."
        )
