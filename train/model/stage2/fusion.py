"""Stage II's condition fusion (paper, Method, "Action-Enhanced Frame
Prediction"): C = [C_V, C_T, C_A] for the UNet's cross-attention. The
PyTorch mirror of the conditioner in `crate/src/model/stage2/`; the module tree is the weight
names (under `cond.` in a Stage II file).

    C_V = CCA(SelfAttn(F(Φ_V(V_0..n))))
    C_T = CCA(SelfAttn(F([ψ(T), T_A])))
    C_A = F(A)

Our reading, with time steps 0..n the observed states and n+1 the one to
draw (n = 1 here: two frames in):
- The CCA queries are the Stage I action embeddings of time steps 0..n+1:
  Φ_A(a_t) of the observed states (the `[MASK]` state's is Stage I's [MASK]
  embedding) and the hidden state at Stage I's predicted `<ACT>` for n+1.
- Visual tokens carry the time step of their frame; each query attends to
  the frames of its own or later time steps (`cca.block_mask`, as written),
  so the query of t = n+1 gets no visual token and only `out`'s bias.
- Text tokens: ψ(T) (the prompt's CLIP embedding) has time 0, T_A (Stage I's
  hidden states over the narration of the next action) time n+1; padded
  narration positions are dropped from attention.
- C_A = F_a over the action embeddings of t = 1..n+1 (the paper's
  A_{t:1->n}, with the predicted action last).
- F is one linear layer per source (`vis_proj`, `text_proj`, `narr_proj`,
  `act_proj`, `query_proj`), since the sources differ in width; a learned
  time embedding (`time_embed`) marks each token's time step before the
  self-attention.
- Ablations (paper Table 5), config switches: `causal: false` drops the
  block mask (every query attends to every time step: what "causal" buys);
  `action: false` zeroes the action embeddings (C_A and the CCA queries
  carry no action; the UNet of such a run takes no box maps either).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch
from torch import nn

from train.config import JsonConfig
from train.model.layers import Block
from train.model.stage2.cca import CausalCrossAttention


@dataclass
class ConditionConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage2::ConditionConfig`)."""

    vision_width: int = 128  # Φ_V token width
    text_width: int = 128  # ψ(T) width (the CLIP embed_dim)
    stage1_width: int = 192  # Stage I hidden width (action embeddings, T_A)
    width: int = 128  # C's width (the UNet's cond_width)
    heads: int = 4
    states: int = 2  # observed states 0..n (n + 1 of them)
    # the pooling of Φ_V's grid its vision tokens come at (the teacher Stage I's), written only when not 2
    vision_pool: int = 2
    # the paper's Table 5 ablations (written into a config only when off):
    causal: bool = True  # False: the CCAs without the block mask (every query sees every time step)
    action: bool = True  # False: no action condition (the action embeddings zeroed: C_A and the CCA queries uninformed)

    def to_dict(self) -> dict:
        """The config as written into weight files: the ablation switches only when off."""
        d = asdict(self)
        return {k: v for k, v in d.items()
                if (k not in ("causal", "action") or not v) and (k != "vision_pool" or v != 2)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def validate(self) -> "ConditionConfig":
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by {self.heads} heads")
        if self.states < 1:
            raise ValueError("states must be at least 1")
        return self


class Conditioner(nn.Module):
    def __init__(self, cfg: ConditionConfig):
        super().__init__()
        self.cfg = cfg.validate()
        w = cfg.width
        self.vis_proj = nn.Linear(cfg.vision_width, w)
        self.text_proj = nn.Linear(cfg.text_width, w)
        self.narr_proj = nn.Linear(cfg.stage1_width, w)
        self.act_proj = nn.Linear(cfg.stage1_width, w)
        self.query_proj = nn.Linear(cfg.stage1_width, w)
        self.time_embed = nn.Parameter(torch.randn(cfg.states + 1, w) * 0.02)
        self.vis_attn = Block(w, cfg.heads, 4)
        self.text_attn = Block(w, cfg.heads, 4)
        self.vis_cca = CausalCrossAttention(w, w, cfg.heads)
        self.text_cca = CausalCrossAttention(w, w, cfg.heads)

    def forward(self, vis: torch.Tensor, text: torch.Tensor, narr: torch.Tensor, narr_len: torch.Tensor,
                actions: torch.Tensor) -> torch.Tensor:
        """vis (b, states, K, vision_width) pooled Φ_V tokens ([MASK] frames as
        zeros); text (b, text_width) ψ(T); narr (b, L, stage1_width) T_A with
        narr_len (b,) valid positions (at least 1); actions (b, states + 1,
        stage1_width) the action embeddings of t = 0..n+1.
        -> C (b, 2 (states + 1) + states, width)."""
        b, s, k, _ = vis.shape
        if not self.cfg.action:
            actions = torch.zeros_like(actions)
        te = self.time_embed
        v = self.vis_proj(vis) + te[:s, None, :]  # (b, s, K, w)
        v = self.vis_attn(v.reshape(b, s * k, -1))
        q = self.query_proj(actions)  # (b, s + 1, w)
        q_time = torch.arange(s + 1) if self.cfg.causal else torch.zeros(s + 1, dtype=torch.long)  # t = 0 sees all
        c_v = self.vis_cca(q, v, q_time, torch.arange(s).repeat_interleave(k))
        L = narr.shape[1]
        t_tok = torch.cat([(self.text_proj(text) + te[0])[:, None], self.narr_proj(narr) + te[s]], 1)  # (b, 1 + L, w)
        valid = torch.cat([torch.ones(b, 1, dtype=torch.bool), torch.arange(L)[None] < narr_len[:, None]], 1)
        # padded narration positions: never attended (rows are processed one length at a time)
        outs = []
        for r in range(b):
            n = int(valid[r].sum())
            tt = self.text_attn(t_tok[r:r + 1, :n])
            kv_time = torch.tensor([0] + [s] * (n - 1))
            outs.append(self.text_cca(q[r:r + 1], tt, q_time, kv_time))
        c_t = torch.cat(outs, 0)
        c_a = self.act_proj(actions[:, 1:])
        return torch.cat([c_v, c_t, c_a], 1)
