"""Stage II (paper, Method, "Action-Enhanced Frame Prediction"): ψ (the CLIP
text tower), the condition fusion C = [C_V, C_T, C_A] with causal
cross-attention (`fusion`, `cca`), the conditional UNet (`unet`), the VAE
(`vae`) and the noise schedule (`train.diffusion.scheduler`), as one module
whose tree is the weight names. The PyTorch mirror of
`crate/src/model/stage2/mod.rs`; `train` and `vae_train` beside it train it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from train.config import JsonConfig
from train.model.stage2.fusion import ConditionConfig, Conditioner


@dataclass
class StageTwoConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage2::StageTwoConfig`). `clip`
    configures ψ (its text tower's weights are under `text.`)."""

    clip: dict
    vae: dict
    unet: dict
    cond: dict
    scheduler: dict
    steps: int = 8  # default denoising steps
    strength: float = 1.0  # image-to-image strength: start at this fraction of the schedule from noised z_n
    # classifier-free guidance scales (1: none) of the action and the text conditions
    guidance_action: float = 1.0
    guidance_text: float = 1.0

    @property
    def guidance(self) -> dict:
        return {"action": self.guidance_action, "text": self.guidance_text}

    def validate(self) -> "StageTwoConfig":
        self.parsed()
        return self

    def parsed(self):
        from train.model.clip import ClipConfig
        from train.diffusion.scheduler import SchedulerConfig
        from train.model.stage2.unet import UnetConfig
        from train.model.stage2.vae import VaeConfig

        return (ClipConfig.from_dict(self.clip), VaeConfig.from_dict(self.vae), UnetConfig.from_dict(self.unet),
                ConditionConfig.from_dict(self.cond), SchedulerConfig.from_dict(self.scheduler))


class StageTwo(nn.Module):
    def __init__(self, cfg: StageTwoConfig):
        super().__init__()
        from train.model.clip import TextEncoder
        from train.diffusion.scheduler import Scheduler
        from train.model.stage2.unet import Unet
        from train.model.stage2.vae import Vae

        clip, vae, unet, cond, sched = cfg.parsed()
        if unet.cond_width != cond.width or unet.latent_channels != vae.latent_channels:
            raise ValueError("the UNet's cond_width/latent_channels must match the conditioner's width and the VAE's")
        self.cfg = cfg
        self.clip_cfg = clip
        self.text = TextEncoder(clip)
        for p in self.text.parameters():
            p.requires_grad_(False)
        self.cond = Conditioner(cond)
        self.vae = Vae(vae)
        self.unet = Unet(unet)
        self.scheduler = Scheduler(sched)

    @torch.no_grad()
    def sample(self, z_last: torch.Tensor, c: torch.Tensor, noise: torch.Tensor, steps: int, strength: float,
               callback=None, maps: torch.Tensor | None = None, guide=()) -> torch.Tensor:
        """DDIM (or flow's Euler steps) from z_last noised to the first
        scheduled time (the paper's start from the last observed frame; pure
        noise at strength 1 for flow), `callback(i, t, x0, x)` after every
        step with the predicted clean latent and the latent the step
        reached. `guide`: classifier-free guidance, (scale, c_null,
        maps_null) per dropped condition: out = out_c + Σ (scale − 1)(out_c −
        out_null), all passes batched. -> the latent."""
        ts = self.scheduler.set_timesteps(steps, strength)
        b = z_last.shape[0]
        dt = torch.float32 if self.scheduler.flow else torch.long
        x = self.scheduler.add_noise(z_last, noise, torch.full((b,), ts[0], dtype=dt))
        k = 1 + len(guide)
        cs = torch.cat([c, *(g[1] for g in guide)])
        ms = None if maps is None else torch.cat([maps, *(g[2] for g in guide)])
        zl = z_last.repeat(k, 1, 1, 1)
        for i, t in enumerate(ts):
            o = self.unet(x.repeat(k, 1, 1, 1), torch.full((k * b,), t, dtype=dt), cs, zl, ms)
            out = o[:b]
            for j, g in enumerate(guide, 1):
                out = out + (g[0] - 1.0) * (o[:b] - o[j * b:(j + 1) * b])
            x, x0 = self.scheduler.step(out, t, x)
            if callback is not None:
                callback(i, t, x0, x)
        return x

    def box_maps(self, last: torch.Tensor | None, nxt: torch.Tensor, b: int = 1) -> torch.Tensor | None:
        """The UNet's box maps from the last and the next action vectors
        ((b, ACTION_DIM); `last` None where unknown), or None if it takes none."""
        from train.model.stage2.unet import box_map

        cfg = self.unet.cfg
        if not cfg.box_maps:
            return None
        s = self.vae.cfg.latent_size
        m_last = torch.zeros(b, s, s) if last is None else box_map(last, s)
        return torch.stack([m_last, box_map(nxt, s)], 1)
