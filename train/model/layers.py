"""Transformer building blocks shared by the encoders and the autoregressive
model; the PyTorch mirror of `crate/src/model/layers.rs` (same names, same math).

Pre-LayerNorm blocks: x + Attn(LN(x)), then x + MLP(LN(x)); the MLP uses SiLU
(candle's GELU is far slower on these CPUs, and SiLU trains as well at this
size). LayerNorm eps is 1e-5 on both sides.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

LN_EPS = 1e-5


class Attention(nn.Module):
    """Multi-head self-attention: `qkv` projects to queries, keys and values,
    `out` back to the width."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, causal: bool = False, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """`key_mask` (b, t) bool: True where a position is no query's key
        (the prompt's padding, `StageOneConfig.mask_prompt_pad`)."""
        b, t, c = x.shape
        h, d = self.heads, c // self.heads
        q, k, v = self.qkv(x).reshape(b, t, 3, h, d).permute(2, 0, 3, 1, 4)  # 3 x (b, h, t, d)
        att = (q @ k.transpose(-1, -2)) / math.sqrt(d)  # (b, h, t, t)
        if causal:
            mask = torch.ones(t, t, dtype=torch.bool, device=x.device).triu(1)
            att = att.masked_fill(mask, float("-inf"))
        if key_mask is not None:
            att = att.masked_fill(key_mask[:, None, None, :], float("-inf"))
        y = att.softmax(-1) @ v  # (b, h, t, d)
        return self.out(y.transpose(1, 2).reshape(b, t, c))


class Mlp(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(x)))


class Block(nn.Module):
    """One pre-LN transformer block."""

    def __init__(self, width: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(width, eps=LN_EPS)
        self.attn = Attention(width, heads)
        self.ln2 = nn.LayerNorm(width, eps=LN_EPS)
        self.mlp = Mlp(width, mlp_ratio * width)

    def forward(self, x: torch.Tensor, causal: bool = False, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), causal, key_mask)
        return x + self.mlp(self.ln2(x))
