"""Stage II's denoising UNet ε_θ over VAE latents, conditioned on the fused
conditions C through cross-attention (paper, Method, "Frame Prediction").
The PyTorch mirror of `crate/src/model/stage2/unet.rs`; the module tree is the weight names.

Input: the noisy latent z_t concatenated with the last observed frame's
latent z_n (the paper starts generation from z_n; the concatenation lets the
network see it at every step), the timestep, and C (b, n_c, cond_width).
With `box_maps` = 2, two more input channels: the gripper boxes of the last
frame and of the frame to draw (the actions A_n and Â_{n+1}), each painted
at latent resolution as the fraction of a latent cell it covers
(`box_map`). The cross-attention tokens carry the same action, but as a map
it sits where the gripper has to be drawn, which is what lets the action
steer the frame (docs/RESULTS.md, "steering").
Two resolutions (S and S/2 for 16x16 latents): residual blocks with
GroupNorm and a timestep embedding, and at the lower resolution and the
middle, transformer blocks (self-attention, cross-attention to C, MLP).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from train.config import JsonConfig
from train.model.layers import LN_EPS, Attention, Mlp

GN_EPS = 1e-5


@dataclass
class UnetConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage2::unet::UnetConfig`)."""

    latent_channels: int = 4
    concat_last: bool = True  # z_n concatenated to the input
    box_maps: int = 0  # 0, or 2: the last and the next action's boxes as input maps
    channels: int = 64  # at full latent resolution; twice that at half
    cond_width: int = 128
    heads: int = 4
    groups: int = 8
    time_dim: int = 256

    def validate(self) -> "UnetConfig":
        c = self.channels
        if c % self.groups or (2 * c) % self.heads:
            raise ValueError(f"channels {c} must be divisible by groups {self.groups} and 2c by heads {self.heads}")
        if self.box_maps not in (0, 2):
            raise ValueError(f"box_maps is 0 or 2, not {self.box_maps}")
        return self


def box_map(action: torch.Tensor, size: int, n_boxes: int = 2) -> torch.Tensor:
    """Action vectors (b, ACTION_DIM) -> (b, size, size): for each latent cell
    the largest fraction of it that a present box (presence > 0.5) covers.
    Zeros where the action is unknown (an all-zero vector)."""
    b = action.shape[0]
    boxes = action[:, : 4 * n_boxes].reshape(b, n_boxes, 4).clamp(0.0, 1.0)
    present = action[:, 4 * n_boxes: 5 * n_boxes] > 0.5
    edges = torch.arange(size + 1, dtype=torch.float32) / size
    lo, hi = edges[:-1], edges[1:]

    def cover(a0, a1):  # (b, n) -> (b, n, size): overlap of [a0, a1] with each cell, in cells
        return ((torch.minimum(a1[..., None], hi) - torch.maximum(a0[..., None], lo)).clamp(min=0.0) * size)

    cx, cy = cover(boxes[..., 0], boxes[..., 2]), cover(boxes[..., 1], boxes[..., 3])
    m = cy[..., :, None] * cx[..., None, :] * present[..., None, None].float()  # (b, n, y, x)
    return m.amax(1)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(b,) timesteps -> (b, dim): [cos(t f_k), sin(t f_k)], f_k = 10000^(-k/(dim/2))."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.cos(), a.sin()], -1)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, time_dim: int, groups: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin, eps=GN_EPS)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.time = nn.Linear(time_dim, cout)
        self.norm2 = nn.GroupNorm(groups, cout, eps=GN_EPS)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x))) + self.time(temb)[:, :, None, None]
        h = self.conv2(F.silu(self.norm2(h)))
        return (x if self.skip is None else self.skip(x)) + h


class CrossAttention(nn.Module):
    """Queries from the latent tokens (`q`), keys and values from C (`kv`)."""

    def __init__(self, width: int, cond_width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(cond_width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        h, d = self.heads, c // self.heads
        q = self.q(x).reshape(b, n, h, d).transpose(1, 2)
        k, v = self.kv(cond).reshape(b, cond.shape[1], 2, h, d).permute(2, 0, 3, 1, 4)
        y = ((q @ k.transpose(-1, -2)) / math.sqrt(d)).softmax(-1) @ v
        return self.out(y.transpose(1, 2).reshape(b, n, c))


class TransformerBlock(nn.Module):
    """On (b, c, h, w): tokens + SelfAttn(LN) + CrossAttn(LN, C) + MLP(LN)."""

    def __init__(self, c: int, cond_width: int, heads: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(c, eps=LN_EPS)
        self.attn = Attention(c, heads)
        self.ln2 = nn.LayerNorm(c, eps=LN_EPS)
        self.cross = CrossAttention(c, cond_width, heads)
        self.ln3 = nn.LayerNorm(c, eps=LN_EPS)
        self.mlp = Mlp(c, 4 * c)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b, c, hh, ww = x.shape
        t = x.flatten(2).transpose(1, 2)  # (b, hw, c)
        t = t + self.attn(self.ln1(t))
        t = t + self.cross(self.ln2(t), cond)
        t = t + self.mlp(self.ln3(t))
        return t.transpose(1, 2).reshape(b, c, hh, ww)


class Unet(nn.Module):
    def __init__(self, cfg: UnetConfig):
        super().__init__()
        self.cfg = cfg.validate()
        c, c2, td, g = cfg.channels, 2 * cfg.channels, cfg.time_dim, cfg.groups
        cin = cfg.latent_channels * (2 if cfg.concat_last else 1) + cfg.box_maps
        self.time_fc1 = nn.Linear(c, td)
        self.time_fc2 = nn.Linear(td, td)
        self.conv_in = nn.Conv2d(cin, c, 3, padding=1)
        self.down0 = ResBlock(c, c, td, g)
        self.downsample = nn.Conv2d(c, c, 3, stride=2, padding=1)
        self.down1 = ResBlock(c, c2, td, g)
        self.down1_attn = TransformerBlock(c2, cfg.cond_width, cfg.heads)
        self.mid1 = ResBlock(c2, c2, td, g)
        self.mid_attn = TransformerBlock(c2, cfg.cond_width, cfg.heads)
        self.mid2 = ResBlock(c2, c2, td, g)
        self.up1 = ResBlock(2 * c2, c2, td, g)
        self.up1_attn = TransformerBlock(c2, cfg.cond_width, cfg.heads)
        self.upsample = nn.Conv2d(c2, c, 3, padding=1)
        self.up0 = ResBlock(2 * c, c, td, g)
        self.norm_out = nn.GroupNorm(g, c, eps=GN_EPS)
        self.conv_out = nn.Conv2d(c, cfg.latent_channels, 3, padding=1)

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
                z_last: torch.Tensor | None = None, maps: torch.Tensor | None = None) -> torch.Tensor:
        """z_t (b, C, S, S), t (b,), cond (b, n_c, cond_width), z_last (b, C, S, S),
        maps (b, box_maps, S, S) -> the prediction (ε or v), (b, C, S, S)."""
        temb = self.time_fc2(F.silu(self.time_fc1(timestep_embedding(t, self.cfg.channels))))
        x = torch.cat([z_t, z_last], 1) if self.cfg.concat_last else z_t
        if self.cfg.box_maps:
            if maps is None or maps.shape[1] != self.cfg.box_maps:
                raise ValueError(f"this UNet takes {self.cfg.box_maps} box maps")
            x = torch.cat([x, maps], 1)
        h0 = self.down0(self.conv_in(x), temb)
        h1 = self.down1_attn(self.down1(self.downsample(h0), temb), cond)
        m = self.mid2(self.mid_attn(self.mid1(h1, temb), cond), temb)
        u1 = self.up1_attn(self.up1(torch.cat([m, h1], 1), temb), cond)
        u0 = self.upsample(F.interpolate(u1, scale_factor=2.0, mode="nearest"))
        u0 = self.up0(torch.cat([u0, h0], 1), temb)
        return self.conv_out(F.silu(self.norm_out(u0)))
