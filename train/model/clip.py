"""Stage I vision encoder Φ_V and text encoder ψ: a small CLIP trained here
(paper, Method, "Vision Encoder"; the paper freezes a pretrained CLIP, we
train a small one of the same design on our frames and sentences). The
PyTorch mirror of `crate/src/model/clip.rs`: the module tree is the weight names.

- `VisionEncoder`: 64x64 RGB in [0, 1] -> patches (8x8) -> linear patch
  embedding + a class token + learned positions -> pre-LN transformer ->
  `ln_post`. Its tokens feed Stage I's projection F; its class token,
  projected by `proj`, is the image embedding.
- `TextEncoder`: ids ([BOS] text [EOS] [PAD]...) -> token + position
  embeddings -> causal pre-LN transformer -> `ln_final`; the feature at
  [EOS], projected by `proj`, is the text embedding ψ(T).
- `Clip`: both, plus `logit_scale`; `score` is the cosine similarity, our
  CLIP-score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from train.config import JsonConfig
from train.model.layers import LN_EPS, Block


@dataclass
class ClipConfig(JsonConfig):
    """One config schema for both sides (`egopm::model::clip::ClipConfig`)."""

    image_size: int = 64  # frame edge in pixels
    patch_size: int = 8  # patch edge; image_size must be a multiple
    vision_width: int = 128
    vision_layers: int = 4
    vision_heads: int = 4
    text_width: int = 128
    text_layers: int = 3
    text_heads: int = 4
    max_text_len: int = 24  # [BOS] + up to 22 text tokens + [EOS]
    vocab_size: int = 494  # the tokenizer's
    embed_dim: int = 128  # joint image-text space
    mlp_ratio: int = 4
    bos_id: int = 1
    eos_id: int = 2
    pad_id: int = 0

    def validate(self) -> "ClipConfig":
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for w, h, what in [(self.vision_width, self.vision_heads, "vision"), (self.text_width, self.text_heads, "text")]:
            if w % h:
                raise ValueError(f"{what} width {w} is not divisible by {h} heads")
        if self.max_text_len < 3:
            raise ValueError("max_text_len must leave room for [BOS], a token and [EOS]")
        return self

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


PRESETS = {
    # the small config of the parity fixtures and the CI smoke run
    "tiny": ClipConfig(patch_size=16, vision_width=32, vision_layers=2, vision_heads=2, text_width=32,
                       text_layers=2, text_heads=2, max_text_len=16, embed_dim=24, mlp_ratio=2),
    # the trained encoder
    "base": ClipConfig(),
}


def patchify(images: torch.Tensor, p: int) -> torch.Tensor:
    """(b, 3, H, W) -> (b, (H/p)(W/p), 3 p p), patches in row-major order."""
    b, c, h, w = images.shape
    x = images.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)  # (b, gh, gw, c, p, p)
    return x.reshape(b, (h // p) * (w // p), c * p * p)


class VisionEncoder(nn.Module):
    def __init__(self, cfg: ClipConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.vision_width
        self.patch_embed = nn.Linear(3 * cfg.patch_size**2, w)
        self.cls = nn.Parameter(torch.randn(w) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(cfg.n_patches + 1, w) * 0.02)
        self.blocks = nn.ModuleList(Block(w, cfg.vision_heads, cfg.mlp_ratio) for _ in range(cfg.vision_layers))
        self.ln_post = nn.LayerNorm(w, eps=LN_EPS)
        self.proj = nn.Linear(w, cfg.embed_dim, bias=False)

    def tokens(self, images: torch.Tensor) -> torch.Tensor:
        """(b, 3, S, S) in [0, 1] -> (b, 1 + patches, vision_width); token 0 is the class token."""
        x = self.patch_embed(patchify(images * 2.0 - 1.0, self.cfg.patch_size))  # (b, n, w)
        cls = self.cls.expand(x.shape[0], 1, -1)
        x = torch.cat([cls, x], 1) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.ln_post(x)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(b, 3, S, S) in [0, 1] -> (b, embed_dim) image embedding (not normalized)."""
        return self.proj(self.tokens(images)[:, 0])


class TextEncoder(nn.Module):
    def __init__(self, cfg: ClipConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.text_width
        self.token_embed = nn.Embedding(cfg.vocab_size, w)
        self.pos_embed = nn.Parameter(torch.randn(cfg.max_text_len, w) * 0.01)
        self.blocks = nn.ModuleList(Block(w, cfg.text_heads, cfg.mlp_ratio) for _ in range(cfg.text_layers))
        self.ln_final = nn.LayerNorm(w, eps=LN_EPS)
        self.proj = nn.Linear(w, cfg.embed_dim, bias=False)

    def tokens(self, ids: torch.Tensor) -> torch.Tensor:
        """(b, t) ids -> (b, t, text_width), causal."""
        x = self.token_embed(ids) + self.pos_embed[: ids.shape[1]]
        for blk in self.blocks:
            x = blk(x, causal=True)
        return self.ln_final(x)

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """(b, t) ids, each row holding one [EOS] -> (b, embed_dim) at the [EOS] position."""
        eos = (ids == self.cfg.eos_id).int().argmax(1)  # (b,)
        x = self.tokens(ids)
        return self.proj(x[torch.arange(ids.shape[0]), eos])


class Clip(nn.Module):
    def __init__(self, cfg: ClipConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.vision = VisionEncoder(cfg)
        self.text = TextEncoder(cfg)
        self.logit_scale = nn.Parameter(torch.tensor([math.log(1 / 0.07)]))

    def score(self, images: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """(b_i, b_t) cosine similarities: the CLIP-score."""
        a = F.normalize(self.vision(images), dim=-1)
        b = F.normalize(self.text(ids), dim=-1)
        return a @ b.T

    def loss(self, images: torch.Tensor, ids: torch.Tensor, same: torch.Tensor | None = None) -> torch.Tensor:
        """Symmetric InfoNCE. `same[i, j]` marks pairs whose texts are equal, so
        duplicates in the batch are not pushed apart (targets spread over them)."""
        return self.loss_of(self.vision(images), self.text(ids), same)

    def loss_of(self, image_embeds: torch.Tensor, text_embeds: torch.Tensor,
                same: torch.Tensor | None = None) -> torch.Tensor:
        """`loss` from the embeddings (b, embed_dim) of both towers (under
        torchrun: every rank's, gathered)."""
        a = F.normalize(image_embeds, dim=-1)
        logits = (a @ F.normalize(text_embeds, dim=-1).T) * self.logit_scale.exp().clamp(max=100.0)
        b = logits.shape[0]
        target = torch.eye(b) if same is None else same.float()
        target = target / target.sum(1, keepdim=True)
        li = -(target * logits.log_softmax(1)).sum(1).mean()
        lt = -(target.T / target.T.sum(1, keepdim=True) * logits.T.log_softmax(1)).sum(1).mean()
        return 0.5 * (li + lt)


def text_ids(tok, texts: list[str], cfg: ClipConfig) -> torch.Tensor:
    """[BOS] ids [EOS] [PAD]..., cut to max_text_len (the [EOS] is kept)."""
    from train.model.tokenizer import encode_text

    rows = []
    for t in texts:
        ids = encode_text(tok, t)[: cfg.max_text_len - 2]
        row = [cfg.bos_id, *ids, cfg.eos_id]
        rows.append(row + [cfg.pad_id] * (cfg.max_text_len - len(row)))
    return torch.tensor(rows, dtype=torch.long)
