"""make_chunk_policy: a state chunk policy with a regression, diffusion or flow-matching head."""

from __future__ import annotations

from autospeed_rl.modules.chunk_policy import ChunkPolicy
from autospeed_rl.modules.denoisers import DiTDenoiser, MLPDenoiser
from autospeed_rl.modules.generative_heads import DiffusionHead, FlowMatchingHead

__all__ = ["make_chunk_policy"]

HEADS = ("mlp", "diffusion", "flow")
DENOISERS = ("dit", "mlp")


def make_chunk_policy(
    obs_dim: int,
    action_dim: int,
    horizon: int,
    *,
    head: str = "mlp",
    num_steps: int = 10,
    task_count: int = 0,
    denoiser: str = "dit",
    train_steps: int = 100,
    schedule: str = "cosine",
    dit_width: int = 128,
    dit_depth: int = 2,
    **policy_kwargs,
) -> ChunkPolicy:
    """Builds a :class:`ChunkPolicy` (reads ``"observation"``, writes ``("vla_action", "chunk")``).

    Args:
        obs_dim, action_dim, horizon: sizes of the state, the action and the chunk.

    Keyword Args:
        head: ``"mlp"`` (regression, BAKU's MLP head), ``"diffusion"`` (BAKU-DiT style:
            :class:`DiffusionHead`) or ``"flow"`` (BAKU-Flow style: :class:`FlowMatchingHead`).
        num_steps: sampling steps of a generative head (DDIM or Euler).
        task_count: tasks of a multi-task policy (0: single task).
        denoiser: ``"dit"`` (:class:`DiTDenoiser`) or ``"mlp"`` (:class:`MLPDenoiser`).
        train_steps, schedule: the diffusion schedule (``T`` and ``"cosine"``/``"linear"``).
        dit_width, dit_depth: the DiT's size.
        **policy_kwargs: forwarded to :class:`ChunkPolicy` (``hidden``, ``feature_dim``,
            ``obs_loc``, ``obs_scale``, keys, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = make_chunk_policy(10, 4, 8, head="flow", num_steps=5)
        >>> td = policy(TensorDict({"observation": torch.randn(3, 10)}, [3]))
        >>> td["vla_action", "chunk"].shape
        torch.Size([3, 8, 4])
    """
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}.")
    if denoiser not in DENOISERS:
        raise ValueError(f"denoiser must be one of {DENOISERS}, got {denoiser!r}.")
    feature_dim = policy_kwargs.get("feature_dim", 256)
    action_head = None
    if head != "mlp":
        if denoiser == "dit":
            network = DiTDenoiser(
                horizon, action_dim, feature_dim, width=dit_width, depth=dit_depth
            )
        else:
            network = MLPDenoiser(horizon, action_dim, feature_dim)
        if head == "diffusion":
            action_head = DiffusionHead(
                network,
                horizon,
                action_dim,
                train_steps=train_steps,
                schedule=schedule,
                sample_steps=num_steps,
            )
        else:
            action_head = FlowMatchingHead(network, horizon, action_dim, sample_steps=num_steps)
    return ChunkPolicy(
        obs_dim, action_dim, horizon, head=action_head, task_count=task_count, **policy_kwargs
    )
