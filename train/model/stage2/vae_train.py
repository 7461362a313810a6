"""Train Stage II's VAE (E, D) on dataset frames.

    python -m train.model.stage2.vae_train --config base [--steps N]   # -> assets/vae.safetensors
    python -m train.model.stage2.vae_train --config smoke               # seconds, for tests

Loss: L1 + MSE on pixels plus a small KL term (weight `--kl`, 1e-6 as in
latent diffusion's KL-f autoencoders, so the latent stays close to a VAE's
without blurring), plus `--grad` times the L1 distance between the image
gradients (|∂x|, |∂y| differences) of reconstruction and frame: pixel losses
alone settle on blurred edges, which caps how sharp Stage II's frames can be
(see train.eval.vae_sharpness). `--init RUN_DIR` starts from another run's
checkpoint weights (a fresh optimizer and schedule), to fine-tune.
`--decoder-only` keeps the encoder (and so the latent space Stage II was
trained in, and the scaling factor) frozen and trains the decoder alone;
`--adv W` adds a patch discriminator (`PatchDisc`, ~18 px receptive field)
and its hinge loss, the decoder's adversarial term weighted by W times the
adaptive weight of taming-transformers' VQGAN (the ratio of the gradient
norms of the reconstruction and adversarial losses at the decoder's last
layer), which makes the decoder draw detail the pixel losses average away.
With `--init` a run's discriminator comes along (`disc.pt`; a fresh
optimizer), so a second round can raise W without training a new one.
Resumable checkpoints and loss.csv in --out (default
$EGOPM_CACHE/runs/vae-<config>). At the end the latent scaling factor
(1 / std of the latent means on train frames) is written into the config,
and reconstruction PSNR/SSIM on the --eval-split frames are printed and
saved as eval.json.

`--config hd` is the 128x128 autoencoder (8x downsampling: 16x16 x 16
latents, so the UNet costs what it costs at 64x64 with 4x). Being fully
convolutional, it trains on `--crop` x `--crop` crops of the frames (on the
latent grid), which costs what a 64x64 frame costs; it is evaluated on
whole frames. `--data` may name several datasets (the two domains): each
batch draws from them equally, every dataset's frames capped at
`--max-frames` (spread over its episodes) so they fit in memory, and the
evaluation reports each beside their mean.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train import ROOT, cache_dir, ddp
from train.data import Dataset, default_data
from train.eval.metrics import psnr, ssim
from train.io.weights import save_weights
from train.model.stage2.vae import Vae, VaeConfig
from train.runs import add_run_args, log, seeded_run

RUN_PRESETS = {
    # name: (config, steps, batch)
    "base": (VaeConfig(), 6000, 32),
    "smoke": (VaeConfig(enc_channels=[8, 12, 12], dec_channels=[12, 8, 8]), 30, 8),
    # 16 latent channels: with 8 (a 24x compression) the val reconstruction stopped at 25.8 dB after 2,000 steps
    "hd": (VaeConfig(image_size=128, latent_channels=16, enc_channels=[16, 32, 64, 64],
                     dec_channels=[64, 64, 32, 0]), 3000, 32),
    # hd with twice the width at the latent resolution (1.17M parameters; a step costs 1.25x hd's): hd's
    # reconstructions are smeared at 26.5 dB (docs/RESULTS.md), the teacher's decoder can afford more
    "hd-wide": (VaeConfig(image_size=128, latent_channels=16, enc_channels=[16, 32, 64, 128],
                          dec_channels=[128, 96, 32, 0]), 9000, 24),
    # the hd autoencoder's shape (three downsamplings, 8 latent channels) at 64x64, for the committed subset
    "hd-smoke": (VaeConfig(image_size=64, latent_channels=8, enc_channels=[4, 8, 8, 8],
                           dec_channels=[8, 8, 4, 0]), 30, 8),
}


class PatchDisc(torch.nn.Module):
    """A small PatchGAN discriminator: one logit per ~18x18 patch of a
    (b, 3, 64, 64) frame in [0, 1]. Training only (never exported)."""

    def __init__(self, width: int = 32):
        super().__init__()
        c = torch.nn.Conv2d
        self.net = torch.nn.Sequential(
            c(3, width, 4, 2, 1), torch.nn.LeakyReLU(0.2),
            c(width, 2 * width, 4, 2, 1), torch.nn.GroupNorm(8, 2 * width), torch.nn.LeakyReLU(0.2),
            c(2 * width, 2 * width, 3, 1, 1), torch.nn.GroupNorm(8, 2 * width), torch.nn.LeakyReLU(0.2),
            c(2 * width, 1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x * 2 - 1)


def adaptive_weight(rec: torch.Tensor, gen: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """VQGAN's λ: |∇_last rec| / |∇_last gen| (detached, clamped)."""
    # under torchrun: the gradients of the global batch's losses (the ranks' mean)
    g_rec = ddp.mean(torch.autograd.grad(rec, last, retain_graph=True)[0])
    g_gen = ddp.mean(torch.autograd.grad(gen, last, retain_graph=True)[0])
    return (g_rec.norm() / (g_gen.norm() + 1e-4)).clamp(0.0, 1e4).detach()


class Adversary:
    """The discriminator's side of a decoder's training with `--adv W`: a
    `PatchDisc` with its own Adam, its hinge loss, and the decoder's term
    W · λ · (−D(y)) with λ the `adaptive_weight` at the decoder's last layer.
    Saved as `disc.pt` beside the run's checkpoint at the same steps, so a
    resumed run picks up the same discriminator; `init` (a `disc.pt` of
    another run) starts a new run from that one's."""

    def __init__(self, weight: float, lr: float, out: Path, step: int, init: Path | None = None, log=log):
        self.weight = weight
        self.disc = PatchDisc()
        self.opt = torch.optim.Adam(self.disc.parameters(), lr=lr, betas=(0.5, 0.9))
        self.side = out / "disc.pt"
        if step and self.side.exists():
            st = torch.load(self.side, weights_only=False)
            if st["step"] != step:
                raise SystemExit(f"{self.side} is at step {st['step']}, the checkpoint at {step}: start a new --out")
            self.disc.load_state_dict(st["disc"])
            self.opt.load_state_dict(st["opt"])
        elif step:
            raise SystemExit(f"{out} has a checkpoint at step {step} but no disc.pt: start a new --out")
        elif init is not None:
            if not init.exists():
                raise SystemExit(f"no discriminator at {init}")
            self.disc.load_state_dict(torch.load(init, weights_only=False)["disc"])
            log(f"discriminator from {init}")
        ddp.broadcast_parameters(self.disc)

    def generator_term(self, y: torch.Tensor, rec: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, float, float]:
        """The decoder's adversarial term for frames `y` beside the
        reconstruction loss `rec` -> (term, −D(y), λ)."""
        for q in self.disc.parameters():
            q.requires_grad_(False)
        gen = -self.disc(y).mean()
        lam = adaptive_weight(rec, gen, last)
        for q in self.disc.parameters():
            q.requires_grad_(True)
        return self.weight * lam * gen, gen.item(), lam.item()

    def step(self, x: torch.Tensor, y: torch.Tensor) -> float:
        """One discriminator step: real frames `x` against decoded `y` -> its hinge loss
        (the ranks' mean). Call it after the decoder's step (whose backward reads these weights)."""
        d_loss = F.relu(1 - self.disc(x)).mean() + F.relu(1 + self.disc(y.detach())).mean()
        self.opt.zero_grad(set_to_none=True)
        d_loss.backward()
        ddp.average_gradients(self.disc.parameters())
        self.opt.step()
        return ddp.mean(d_loss).item()

    def maybe_save(self, step: int, every: int, done: bool) -> None:
        if ddp.is_main() and (step % every == 0 or done):
            tmp = self.side.with_suffix(".pt.tmp")
            torch.save({"disc": self.disc.state_dict(), "opt": self.opt.state_dict(), "step": step}, tmp)
            tmp.replace(self.side)


def load_frames(ds: Dataset, split: str, size: int, limit: int | None = None) -> np.ndarray:
    """Every frame of a split at `size` (with `limit`: at most that many,
    every k-th frame of each shard, k the same for all)."""
    shards = ds.shards(split)
    k = 1
    if limit:
        total = sum(ds.manifest["shards"][i]["frames"] for i in shards)
        k = max(1, -(-total // limit))
    return np.concatenate([ds.load_shard(i)[f"rgb_{size}"][::k] for i in shards])


def crops(frames: np.ndarray, idx: np.ndarray, size: int | None, grid: int, rng: np.random.Generator) -> torch.Tensor:
    """Frames `idx` as images, each cut to a random size x size crop whose
    corner lies on the latent grid (None: whole frames)."""
    x = images(frames, idx)
    if size is None or size >= x.shape[-1]:
        return x
    cells = (x.shape[-1] - size) // grid + 1
    oy, ox = rng.integers(0, cells, (2, len(idx))) * grid
    return torch.stack([x[r, :, y:y + size, c:c + size] for r, (y, c) in enumerate(zip(oy, ox))])


def images(frames: np.ndarray, idx) -> torch.Tensor:
    return torch.from_numpy(frames[idx]).permute(0, 3, 1, 2).float() / 255.0


def gradient_l1(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean |∇y - ∇x| over horizontal and vertical finite differences."""
    dx = lambda a: a[..., :, 1:] - a[..., :, :-1]
    dy = lambda a: a[..., 1:, :] - a[..., :-1, :]
    return 0.5 * ((dx(y) - dx(x)).abs().mean() + (dy(y) - dy(x)).abs().mean())


@torch.no_grad()
def evaluate(model: Vae, frames: np.ndarray, limit: int | None = None) -> dict:
    model.eval()
    n = len(frames) if limit is None else min(limit, len(frames))
    ps, ss = [], []
    for s in range(0, n, 256):
        x = images(frames, np.arange(s, min(s + 256, n)))
        y = model.decode(model.encode(x))
        ps.append(psnr(y, x))
        ss.append(ssim(y, x))
    model.train()
    return {"frames": n, "psnr": float(torch.cat(ps).mean()), "ssim": float(torch.cat(ss).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="base", choices=sorted(RUN_PRESETS))
    p.add_argument("--data", type=Path, nargs="+", default=None,
                   help="the dataset, or several (the domains): batches draw from each equally")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many train frames of each dataset")
    p.add_argument("--crop", type=int, default=None, help="train on crops of this edge (module doc)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="test")
    add_run_args(p, ckpt_every=200)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--kl", type=float, default=1e-6)
    p.add_argument("--grad", type=float, default=0.0, help="weight of the image-gradient L1 term")
    p.add_argument("--init", type=Path, default=None, help="a run directory whose checkpoint weights to start from")
    p.add_argument("--decoder-only", action="store_true", help="freeze the encoder (needs --init): the latent space stays")
    p.add_argument("--adv", type=float, default=0.0, help="weight of the patch-discriminator term (module doc)")
    a = p.parse_args(argv)
    if a.decoder_only and a.init is None:
        raise SystemExit("--decoder-only fine-tunes a trained VAE's decoder: give --init RUN_DIR")
    torch.set_num_threads(a.threads)
    ddp.init()
    cfg, steps, bsz = RUN_PRESETS[a.config]
    steps, bsz = a.steps or steps, a.batch or bsz
    data = a.data or [default_data()]
    out = a.out or cache_dir() / "runs" / f"vae-{a.config}"
    export = a.export or (ROOT / "assets/vae.safetensors" if a.config == "base" else out / "vae.safetensors")
    if a.crop is not None and (a.crop % (1 << cfg.levels) or not 0 < a.crop <= cfg.image_size):
        raise SystemExit(f"--crop {a.crop} must be a multiple of {1 << cfg.levels} up to {cfg.image_size}")
    domains = []  # (name, train frames, eval frames)
    for d in data:
        ds = Dataset(d)
        name = ds.manifest.get("domain", d.name)
        domains.append((name, load_frames(ds, a.train_split, cfg.image_size, a.max_frames),
                        load_frames(ds, a.eval_split, cfg.image_size)))
        log(f"data {d} ({name}): {len(domains[-1][1])} {a.train_split} frames, {len(domains[-1][2])} "
            f"{a.eval_split} frames")
    torch.manual_seed(a.seed)
    model = Vae(cfg)
    run_args = {"steps": steps, "batch": bsz, "lr": a.lr, "kl": a.kl, "seed": a.seed,
                "data": str(data[0]) if len(data) == 1 else [str(d) for d in data]}
    for k in ("grad", "adv", "decoder_only", "max_frames", "crop"):
        if getattr(a, k):
            run_args[k] = getattr(a, k)
    if a.init is not None:
        st = torch.load(a.init / "checkpoint.pt", weights_only=False)
        if st["config"] != cfg.to_json():
            raise SystemExit(f"{a.init} holds a VAE with another config; --init needs the same --config")
        model.load_state_dict(st["model"])
        run_args["init"] = f"{a.init} @ step {st['step']}"
    if a.decoder_only:
        for q in model.encoder.parameters():
            q.requires_grad_(False)
    params = [q for q in model.parameters() if q.requires_grad]
    cols = ["step", "loss", "rec", "kl", *(["gen", "disc", "lambda"] if a.adv else []), "lr"]
    run, rng = seeded_run(out, model, params, a.seed, steps=steps, lr=a.lr,
                          config_json=cfg.to_json(), run_args=run_args, columns=cols,
                          weight_decay=0.0, betas=(0.9, 0.99), warmup=steps // 50, log=log)
    adv = None
    if a.adv:  # --init's discriminator too, where it has one
        init = a.init / "disc.pt" if a.init is not None and (a.init / "disc.pt").exists() else None
        adv = Adversary(a.adv, a.lr, out, run.step, init, log)
    log(f"vae-{a.config}: {sum(x.numel() for x in params) / 1e6:.2f}M trained parameters"
        f"{' (decoder only)' if a.decoder_only else ''}, {steps} steps of {bsz}")
    ema = None
    while not run.done:  # the global batch drawn, this rank's rows kept
        which = rng.integers(0, len(domains), bsz)  # the batch's domains, then a frame of each
        idx = [rng.integers(0, len(domains[k][1])) for k in which]
        x = ddp.shard(torch.cat([crops(domains[k][1], np.array([i]), a.crop, 1 << cfg.levels, rng)
                                 for k, i in zip(which, idx)]))
        mean, logvar = model.encoder(x)
        z = mean + ddp.shard(ddp.randn_like(mean, bsz)) * (0.5 * logvar).exp()
        y = model.decoder(z)
        rec = (y - x).abs().mean() + ((y - x) ** 2).mean()
        if a.grad:
            rec = rec + a.grad * gradient_l1(y, x)
        kl = 0.5 * (mean ** 2 + logvar.exp() - 1 - logvar).sum((1, 2, 3)).mean()
        loss = rec + a.kl * kl
        extra = []
        if adv is not None:
            term, gen, lam = adv.generator_term(y, rec, model.decoder.conv_out.weight)
            loss = loss + term
        lr = run.update(loss)
        if adv is not None:
            extra = [f"{gen:.4f}", f"{adv.step(x, y):.4f}", f"{lam:.4f}"]
        v = ddp.mean(loss).item()
        ema = v if ema is None else 0.95 * ema + 0.05 * v
        run.record(f"{v:.5f}", f"{rec.item():.5f}", f"{kl.item():.2f}", *extra, f"{lr:.6f}")
        if run.step % 20 == 0 or run.done:
            run.progress(f"loss {ema:.4f} kl {kl.item():.0f}" + (f" disc {extra[1]} λ {extra[2]}" if extra else "")
                         + f" lr {lr:.2e}")
        run.maybe_save(a.ckpt_every)
        if adv is not None:
            adv.maybe_save(run.step, a.ckpt_every, run.done)
    run.close()
    if not run.main:
        return 0
    model.eval()
    with torch.no_grad():  # unit-variance latents for diffusion
        zs = []
        for _, train, _ in domains:
            idx = np.random.default_rng(0).integers(0, len(train), min(2048 // len(domains), len(train)))
            zs += [model.encoder(images(train, idx[s:s + 128]))[0] for s in range(0, len(idx), 128)]
    cfg = VaeConfig.from_dict({**json.loads(cfg.to_json()), "scaling_factor": float(1.0 / torch.cat(zs).std())})
    model.cfg = cfg
    save_weights(export, model, "vae", cfg.to_json())
    per = {name: evaluate(model, test) for name, _, test in domains}
    res = {"frames": sum(r["frames"] for r in per.values()),
           **{k: float(np.mean([r[k] for r in per.values()])) for k in ("psnr", "ssim")},
           **({"domains": per} if len(per) > 1 else {})}
    res["scaling_factor"], res["split"] = cfg.scaling_factor, a.eval_split
    (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
    log(f"exported {export}; {a.eval_split} reconstruction over {res['frames']} frames: PSNR {res['psnr']:.2f} dB, "
        f"SSIM {res['ssim']:.4f}; scaling factor {cfg.scaling_factor:.4f}"
        + "".join(f"; {n} {r['psnr']:.2f} dB" for n, r in res.get("domains", {}).items()))
    return 0


if __name__ == "__main__":
    sys.exit(ddp.run(main))
