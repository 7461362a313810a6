"""Stage II's autoencoder (encoder E, decoder D; paper, Method, "Frame
Prediction": the LDM runs in the latent space of a VAE). The PyTorch mirror
of `crate/src/model/stage2/vae.rs`; the module tree is the weight names.

64x64 RGB in [0, 1] -> 16x16 x `latent_channels` latents (two stride-2
convolutions) and back (two nearest-neighbour upsamplings; or, with
`dec_channels[2] = 0`, one, then the last convolution draws 2x2 pixels per
half-resolution cell: 12 channels rearranged to 3 at full resolution, a
pixel shuffle, so no convolution runs at full resolution, the student's
decoder). Residual blocks
are conv-SiLU-conv with no normalization (as TAESD, so the decoder is cheap
enough to decode a preview at every denoising step). The encoder outputs a
mean and a log-variance (a KL-regularized VAE); latents are multiplied by
`scaling_factor` (measured on the train split so they have unit variance)
before diffusion.

With `composite` (the student's decoder, docs/RESULTS.md), the decoded
frame is laid over the last observed frame through a per-pixel mask, as
video predictors composite the previous frame (Finn et al. 2016, CDNA):
out = last + m * (y - last), m = sigmoid(conv3x3([y - last, |y - last|])
+ the decoder's own mask logit, pixel-shuffled beside its colours). The
decoder also reads the latents' change z - z_last (its first convolution
takes both), which says where something moved. What did not move is
copied from the last frame, so the small decoder's blur stays on what
did. Without a last frame (reconstructions, the VAE's own training) the
change is taken as zero and the decoder returns y.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from train.config import JsonConfig


@dataclass
class VaeConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage2::vae::VaeConfig`)."""

    image_size: int = 64
    latent_channels: int = 4
    enc_channels: list = field(default_factory=lambda: [32, 64, 64])
    dec_channels: list = field(default_factory=lambda: [64, 64, 32])
    scaling_factor: float = 1.0
    composite: bool = False  # the decoder composites over the last observed frame (written only when true)

    def to_json(self) -> str:
        d = asdict(self)
        if not d["composite"]:
            del d["composite"]
        return json.dumps(d, sort_keys=True)

    def validate(self) -> "VaeConfig":
        if len(self.enc_channels) != 3 or len(self.dec_channels) != 3:
            raise ValueError("enc_channels and dec_channels need three widths (full, 1/2 and 1/4 resolution)")
        if min(self.enc_channels) < 1 or min(self.dec_channels[:2]) < 1 or self.dec_channels[2] < 0:
            raise ValueError("channel widths must be positive (dec_channels[2] = 0: no full-resolution stage)")
        if self.image_size % 4:
            raise ValueError(f"image_size {self.image_size} is not a multiple of 4")
        if not self.scaling_factor > 0:
            raise ValueError("scaling_factor must be positive")
        if self.composite and self.dec_channels[2] != 0:
            raise ValueError("composite needs the pixel-shuffle decoder (dec_channels[2] = 0)")
        return self

    @property
    def latent_size(self) -> int:
        return self.image_size // 4


def conv(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1)


class ResBlock(nn.Module):
    """x + conv2(silu(conv1(silu(x))))."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = conv(c, c)
        self.conv2 = conv(c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.silu(self.conv1(F.silu(x))))


class Encoder(nn.Module):
    def __init__(self, cfg: VaeConfig):
        super().__init__()
        c0, c1, c2 = cfg.enc_channels
        self.conv_in = conv(3, c0)
        self.block0 = ResBlock(c0)
        self.down1 = conv(c0, c1, 2)
        self.block1 = ResBlock(c1)
        self.down2 = conv(c1, c2, 2)
        self.block2 = ResBlock(c2)
        self.conv_out = conv(c2, 2 * cfg.latent_channels)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(b, 3, S, S) in [0, 1] -> mean, logvar (b, C, S/4, S/4)."""
        h = self.block0(self.conv_in(x * 2.0 - 1.0))
        h = self.block1(self.down1(F.silu(h)))
        h = self.block2(self.down2(F.silu(h)))
        mean, logvar = self.conv_out(F.silu(h)).chunk(2, 1)
        return mean, logvar.clamp(-30.0, 20.0)


class Decoder(nn.Module):
    def __init__(self, cfg: VaeConfig):
        super().__init__()
        c0, c1, c2 = cfg.dec_channels
        # a composite decoder reads [z, z - z_last]
        self.conv_in = conv(cfg.latent_channels * (2 if cfg.composite else 1), c0)
        self.block0 = ResBlock(c0)
        self.up1 = conv(c0, c1)
        self.block1 = ResBlock(c1)
        self.shuffle = c2 == 0
        self.composite = cfg.composite
        if self.composite:  # 12 colours + 4 mask logits, pixel-shuffled
            self.conv_out = conv(c1, 16)
            self.mask = conv(6, 1)
        elif self.shuffle:
            self.conv_out = conv(c1, 12)
        else:
            self.up2 = conv(c1, c2)
            self.block2 = ResBlock(c2)
            self.conv_out = conv(c2, 3)

    def draw(self, z: torch.Tensor, dz: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(b, C, S/4, S/4) unscaled latents -> the frame (b, 3, S, S) in [0, 1]
        and, for a composite decoder, its mask logits (b, 1, S, S); `dz` the
        latents' change since the last frame (a composite decoder's input;
        None: zero)."""
        if self.composite:
            z = torch.cat([z, torch.zeros_like(z) if dz is None else dz], 1)
        h = self.block0(self.conv_in(z))
        h = self.block1(self.up1(F.interpolate(F.silu(h), scale_factor=2.0, mode="nearest")))
        if self.composite:
            o = F.pixel_shuffle(self.conv_out(F.silu(h)), 2)
            return (o[:, :3].clamp(-1.0, 1.0) + 1.0) * 0.5, o[:, 3:]
        if self.shuffle:
            y = F.pixel_shuffle(self.conv_out(F.silu(h)), 2)
        else:
            h = self.block2(self.up2(F.interpolate(F.silu(h), scale_factor=2.0, mode="nearest")))
            y = self.conv_out(F.silu(h))
        return (y.clamp(-1.0, 1.0) + 1.0) * 0.5, None

    def lay_over(self, y: torch.Tensor, logit: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """The composite: last + m * (y - last)."""
        d = y - last
        return last + torch.sigmoid(self.mask(torch.cat([d, d.abs()], 1)) + logit) * d

    def forward(self, z: torch.Tensor, last: torch.Tensor | None = None,
                z_last: torch.Tensor | None = None) -> torch.Tensor:
        """(b, C, S/4, S/4) -> (b, 3, S, S) in [0, 1]; a composite decoder lays
        it over `last` (b, 3, S, S) in [0, 1], the frame whose (unscaled)
        latents are `z_last`, when given."""
        if self.composite and last is not None and z_last is not None:
            y, logit = self.draw(z, z - z_last)
            return self.lay_over(y, logit, last)
        return self.draw(z)[0]


class Vae(nn.Module):
    def __init__(self, cfg: VaeConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Scaled latent means (the deterministic encoding used for diffusion)."""
        return self.encoder(x)[0] * self.cfg.scaling_factor

    def decode(self, z: torch.Tensor, last: torch.Tensor | None = None,
               z_last: torch.Tensor | None = None) -> torch.Tensor:
        """Images from scaled latents; a composite decoder lays them over
        `last` (the frame before, whose scaled latents are `z_last`), when
        both are given."""
        sf = self.cfg.scaling_factor
        return self.decoder(z / sf, last, None if z_last is None else z_last / sf)
