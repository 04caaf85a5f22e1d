"""Denoisers for generative chunk heads: a DiT over the H action tokens, and a cheaper MLP.

Both map a noisy chunk ``x`` ``[N, H, D]``, a time ``t`` ``[N]`` in ``[0, 1]`` (the
diffusion step over the number of training steps, or the flow time) and the policy's
features ``[N, F]`` to a chunk-shaped output ``[N, H, D]`` (predicted noise or velocity).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torchrl.modules import MLP

__all__ = ["DiTDenoiser", "MLPDenoiser", "TimeEmbedding"]


class TimeEmbedding(nn.Module):
    """Sinusoidal features of ``1000 t`` followed by a two-layer MLP: ``[N]`` -> ``[N, dim]``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        self.register_buffer(
            "frequencies", torch.exp(-math.log(10_000.0) * torch.arange(half) / max(half, 1))
        )
        self.mlp = nn.Sequential(nn.Linear(2 * half, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, time: torch.Tensor) -> torch.Tensor:
        angles = 1000.0 * time.unsqueeze(-1) * self.frequencies
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


class MLPDenoiser(nn.Module):
    """The cheap option: ``MLP([flatten(x), embed(t), features])`` -> ``[N, H, D]``."""

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        cond_dim: int,
        *,
        num_cells: tuple[int, ...] = (512, 512),
        time_dim: int = 64,
    ) -> None:
        super().__init__()
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self.time = TimeEmbedding(time_dim)
        self.mlp = MLP(
            in_features=self.horizon * self.action_dim + time_dim + cond_dim,
            out_features=self.horizon * self.action_dim,
            num_cells=list(num_cells),
            activation_class=nn.SiLU,
        )

    def forward(self, x: torch.Tensor, time: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        inputs = torch.cat([x.flatten(-2), self.time(time), cond], dim=-1)
        return self.mlp(inputs).unflatten(-1, (self.horizon, self.action_dim))


class _DiTBlock(nn.Module):
    """Self-attention and MLP over the tokens, each modulated by the condition (adaLN-Zero)."""

    def __init__(self, width: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attention = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width)
        )
        # Zero-initialised modulation: every block starts as the identity (DiT's adaLN-Zero).
        self.modulation = nn.Linear(width, 6 * width)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, tokens: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = (
            self.modulation(cond).unsqueeze(-2).chunk(6, dim=-1)
        )
        h = self.norm1(tokens) * (1 + scale1) + shift1
        tokens = tokens + gate1 * self.attention(h, h, h, need_weights=False)[0]
        h = self.norm2(tokens) * (1 + scale2) + shift2
        return tokens + gate2 * self.mlp(h)


class DiTDenoiser(nn.Module):
    """A small DiT over the ``H`` action tokens, conditioned on features and time.

    Each action ``x_i`` ``[D]`` becomes a token (a linear embedding plus a learned position);
    the condition ``c = SiLU(embed(t) + W features)`` modulates every block's layer norms
    and residual gates (adaLN-Zero), and a final modulated layer norm and linear map give
    the ``[H, D]`` output.

    Args:
        horizon, action_dim: the chunk shape ``H``, ``D``.
        cond_dim: the feature size ``F``.

    Keyword Args:
        width: the token width. Defaults to 128.
        depth: the number of blocks. Defaults to 2.
        heads: attention heads. Defaults to 4.
        mlp_ratio: the blocks' MLP expansion. Defaults to 4.

    Examples:
        >>> import torch
        >>> denoiser = DiTDenoiser(horizon=16, action_dim=7, cond_dim=32)
        >>> denoiser(torch.randn(5, 16, 7), torch.rand(5), torch.randn(5, 32)).shape
        torch.Size([5, 16, 7])
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        cond_dim: int,
        *,
        width: int = 128,
        depth: int = 2,
        heads: int = 4,
        mlp_ratio: int = 4,
    ) -> None:
        super().__init__()
        self.embed = nn.Linear(action_dim, width)
        self.position = nn.Parameter(0.02 * torch.randn(horizon, width))
        self.time = TimeEmbedding(width)
        self.cond = nn.Linear(cond_dim, width)
        self.blocks = nn.ModuleList(_DiTBlock(width, heads, mlp_ratio) for _ in range(depth))
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, action_dim)
        for layer in (self.final_modulation, self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, time: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = nn.functional.silu(self.time(time) + self.cond(cond))
        tokens = self.embed(x) + self.position
        for block in self.blocks:
            tokens = block(tokens, c)
        shift, scale = self.final_modulation(c).unsqueeze(-2).chunk(2, dim=-1)
        return self.out(self.final_norm(tokens) * (1 + scale) + shift)
