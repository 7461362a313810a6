"""Stage II's autoencoder (encoder E, decoder D; paper, Method, "Frame
Prediction": the LDM runs in the latent space of a VAE). The PyTorch mirror
of `crate/src/model/stage2/vae.rs`; the module tree is the weight names.

S x S RGB in [0, 1] -> S/2^L x S/2^L x `latent_channels` latents, L the
number of 2x downsamplings (`enc_channels` lists L + 1 widths, full
resolution first: three widths for 64x64 -> 16x16, four for 128x128 ->
16x16; leading widths of 0, k of them, skip those resolutions: the frame's
2^k x 2^k pixel blocks are rearranged into channels, a pixel unshuffle, and
the first convolution runs at 1/2^k resolution, the student's encoder; the
others are stride-2 convolutions), and back through L nearest-neighbour upsamplings (`dec_channels`,
L + 1 widths from the latent resolution up; with a last width of 0, L - 1
upsamplings, then the last convolution draws 2x2 pixels per half-resolution
cell: 12 channels rearranged to 3 at full resolution, a pixel shuffle, so
no convolution runs at full resolution). Residual blocks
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
        n = len(self.enc_channels)
        if n < 3 or n > 5 or len(self.dec_channels) != n:
            raise ValueError("enc_channels and dec_channels need the same number of widths, 3 to 5 (one per "
                             "resolution: 2 to 4 downsamplings)")
        k = self.unshuffled
        if (min(self.enc_channels[k:]) < 1 or min(self.enc_channels) < 0 or min(self.dec_channels[:-1]) < 1
                or self.dec_channels[-1] < 0):
            raise ValueError("channel widths must be positive (a last decoder width of 0: no full-resolution stage; "
                             "leading encoder widths of 0: no convolution at those resolutions, the last positive)")
        if self.image_size % (1 << self.levels):
            raise ValueError(f"image_size {self.image_size} is not a multiple of {1 << self.levels}")
        if not self.scaling_factor > 0:
            raise ValueError("scaling_factor must be positive")
        if self.composite and self.dec_channels[-1] != 0:
            raise ValueError("composite needs the pixel-shuffle decoder (a last decoder width of 0)")
        return self

    @property
    def levels(self) -> int:
        """The number of 2x downsamplings between the frame and its latents."""
        return len(self.enc_channels) - 1

    @property
    def unshuffled(self) -> int:
        """The encoder's leading resolutions without a convolution (its widths of 0)."""
        k = 0
        while k < len(self.enc_channels) - 1 and self.enc_channels[k] == 0:
            k += 1
        return k

    @property
    def latent_size(self) -> int:
        return self.image_size >> self.levels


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
        c = cfg.enc_channels
        self.levels = cfg.levels
        self.first = k = cfg.unshuffled  # conv_in and block{k} at 1/2^k resolution
        self.conv_in = conv(3 << (2 * k), c[k])
        setattr(self, f"block{k}", ResBlock(c[k]))
        for i in range(k + 1, len(c)):  # down{k+1}, block{k+1}, ...
            setattr(self, f"down{i}", conv(c[i - 1], c[i], 2))
            setattr(self, f"block{i}", ResBlock(c[i]))
        self.conv_out = conv(c[-1], 2 * cfg.latent_channels)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(b, 3, S, S) in [0, 1] -> mean, logvar (b, C, S/2^L, S/2^L)."""
        x = x * 2.0 - 1.0
        if self.first:
            x = F.pixel_unshuffle(x, 1 << self.first)
        h = getattr(self, f"block{self.first}")(self.conv_in(x))
        for i in range(self.first + 1, self.levels + 1):
            h = getattr(self, f"block{i}")(getattr(self, f"down{i}")(F.silu(h)))
        mean, logvar = self.conv_out(F.silu(h)).chunk(2, 1)
        return mean, logvar.clamp(-30.0, 20.0)


class Decoder(nn.Module):
    def __init__(self, cfg: VaeConfig):
        super().__init__()
        c = cfg.dec_channels
        # a composite decoder reads [z, z - z_last]
        self.conv_in = conv(cfg.latent_channels * (2 if cfg.composite else 1), c[0])
        self.block0 = ResBlock(c[0])
        self.shuffle = c[-1] == 0
        self.ups = cfg.levels - 1 if self.shuffle else cfg.levels  # upsampled stages: up1, block1, ...
        for i in range(1, self.ups + 1):
            setattr(self, f"up{i}", conv(c[i - 1], c[i]))
            setattr(self, f"block{i}", ResBlock(c[i]))
        self.composite = cfg.composite
        top = c[self.ups]
        if self.composite:  # 12 colours + 4 mask logits, pixel-shuffled
            self.conv_out = conv(top, 16)
            self.mask = conv(6, 1)
        elif self.shuffle:
            self.conv_out = conv(top, 12)
        else:
            self.conv_out = conv(top, 3)

    def draw(self, z: torch.Tensor, dz: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(b, C, S/2^L, S/2^L) unscaled latents -> the frame (b, 3, S, S) in [0, 1]
        and, for a composite decoder, its mask logits (b, 1, S, S); `dz` the
        latents' change since the last frame (a composite decoder's input;
        None: zero)."""
        if self.composite:
            z = torch.cat([z, torch.zeros_like(z) if dz is None else dz], 1)
        h = self.block0(self.conv_in(z))
        for i in range(1, self.ups + 1):
            up = F.interpolate(F.silu(h), scale_factor=2.0, mode="nearest")
            h = getattr(self, f"block{i}")(getattr(self, f"up{i}")(up))
        if self.composite:
            o = F.pixel_shuffle(self.conv_out(F.silu(h)), 2)
            return (o[:, :3].clamp(-1.0, 1.0) + 1.0) * 0.5, o[:, 3:]
        y = self.conv_out(F.silu(h))
        if self.shuffle:
            y = F.pixel_shuffle(y, 2)
        return (y.clamp(-1.0, 1.0) + 1.0) * 0.5, None

    def lay_over(self, y: torch.Tensor, logit: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """The composite: last + m * (y - last)."""
        d = y - last
        return last + torch.sigmoid(self.mask(torch.cat([d, d.abs()], 1)) + logit) * d

    def forward(self, z: torch.Tensor, last: torch.Tensor | None = None,
                z_last: torch.Tensor | None = None) -> torch.Tensor:
        """(b, C, S/2^L, S/2^L) -> (b, 3, S, S) in [0, 1]; a composite decoder lays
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
