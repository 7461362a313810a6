"""Block-wise causal cross-attention (CCA), Stage II's condition fusion
(paper, Method, "Action-Enhanced Frame Prediction"). The PyTorch mirror of
`crate/src/model/stage2/cca.rs`.

The queries are Stage I's action embeddings, one per time step; the keys and
values are the visual (or text) tokens, in blocks of one time step each. The
paper: "CCA constrains each query to attend only to key-value pairs from the
same or later time steps". Implemented as written: the query of time step i
sees the token blocks of time steps j >= i, and none before. (For i = n, the
last observed state, that is its own frame only; the query of t = 1 sees
every frame.) `block_mask` is that rule; the tests pin it.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def block_mask(q_time: torch.Tensor, kv_time: torch.Tensor) -> torch.Tensor:
    """(n_q,), (n_kv,) time-step indices -> (n_q, n_kv) bool, True = may attend
    (the key's time step is the same as or later than the query's)."""
    return kv_time[None, :] >= q_time[:, None]


class CausalCrossAttention(nn.Module):
    """Multi-head cross-attention: `q` from the queries, `kv` from the
    tokens, `out` back to the width, under the block mask."""

    def __init__(self, width: int, kv_width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(kv_width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, queries: torch.Tensor, tokens: torch.Tensor, q_time: torch.Tensor,
                kv_time: torch.Tensor) -> torch.Tensor:
        """queries (b, n_q, width), tokens (b, n_kv, kv_width) -> (b, n_q, width).
        A query whose mask is empty (no token at its time or later) gets 0
        from the attention (then `out`'s bias)."""
        b, nq, c = queries.shape
        h, d = self.heads, c // self.heads
        q = self.q(queries).reshape(b, nq, h, d).transpose(1, 2)  # (b, h, nq, d)
        k, v = self.kv(tokens).reshape(b, tokens.shape[1], 2, h, d).permute(2, 0, 3, 1, 4)
        att = (q @ k.transpose(-1, -2)) / math.sqrt(d)
        allowed = block_mask(q_time, kv_time)
        att = att.masked_fill(~allowed, float("-inf"))
        w = torch.nan_to_num(att.softmax(-1), nan=0.0)  # all-masked rows -> 0
        y = (w @ v).transpose(1, 2).reshape(b, nq, c)
        return self.out(y)
