"""The student's encoder: E_student(v) against E_teacher(v), the scaled
latent means (mean squared error), on frames of the train split, with no
convolution at the first resolutions (`--enc-channels 0 0 A B`: the
frame's 4x4 pixel blocks rearranged into channels, train/model/stage2/vae.py),
so that reading an input frame costs a fraction of the teacher's encoder.
The latent space stays the teacher's: the teacher's decoder and Stage II
read the student's latents unchanged. The exported VAE file holds the
student's encoder with the teacher's decoder; `assemble --encoder F` puts
it into a distilled Stage II. At the end, the val split's reconstruction
PSNR through the teacher's decoder with each encoder is printed (and
written to the run's eval.json).

    python -m train.distill encoder --vae TEACHER_VAE --enc-channels 0 0 16 48 [--out DIR]
"""

from __future__ import annotations

import json

import numpy as np
import torch
from torch.nn import functional as F

from train.data import Dataset
from train.distill.common import add_common_args, finish, prepare, runs_dir
from train.io.weights import load_module
from train.model.stage2.vae import Vae, VaeConfig
from train.model.stage2.vae_train import images, load_frames
from train.runs import log, seeded_run

ENCODER = [0, 0, 16, 48]  # for the 128x128 autoencoder: 4x4 blocks in, two convolved resolutions


def add_args(p) -> None:
    add_common_args(p)
    p.add_argument("--enc-channels", type=int, nargs="+", default=ENCODER,
                   help="the student's widths, full resolution first (leading 0s: unshuffled resolutions)")
    p.add_argument("--max-frames", type=int, default=40000, help="train frames to learn from (every k-th of each shard)")
    p.add_argument("--eval-split", default="val")
    p.add_argument("--eval-frames", type=int, default=600)


@torch.no_grad()
def reconstruction_psnr(enc: Vae, dec: Vae, frames: np.ndarray) -> float:
    """Mean PSNR of dec.decode(enc.encode(v)) against v."""
    ps = []
    for s in range(0, len(frames), 128):
        x = images(frames, np.arange(s, min(s + 128, len(frames))))
        y = dec.decode(enc.encode(x)).clamp(0, 1)
        ps.append(10 * torch.log10(1 / ((y - x) ** 2).mean((1, 2, 3)).clamp_min(1e-10)))
    return float(torch.cat(ps).mean())


def run(a) -> int:
    prepare(a, 3000, 32, 1e-3)
    teacher, _ = load_module(Vae, VaeConfig, a.vae, "vae")
    teacher.eval()
    try:
        cfg = VaeConfig.from_dict({**json.loads(teacher.cfg.to_json()), "enc_channels": a.enc_channels})
    except ValueError as e:
        raise SystemExit(f"--enc-channels {a.enc_channels}: {e}")
    if cfg.levels != teacher.cfg.levels:
        raise SystemExit(f"--enc-channels lists {len(a.enc_channels)} widths; the teacher's latents need "
                         f"{teacher.cfg.levels + 1}")
    model = Vae(cfg)
    model.decoder.load_state_dict(teacher.decoder.state_dict())
    for p in [*teacher.parameters(), *model.decoder.parameters()]:
        p.requires_grad_(False)
    ds = Dataset(a.data)
    frames = load_frames(ds, a.train_split, cfg.image_size, a.max_frames)
    val = load_frames(ds, a.eval_split, cfg.image_size, a.eval_frames) if list(ds.shards(a.eval_split)) else []
    out = a.out or runs_dir("encoder", a.smoke)
    params = list(model.encoder.parameters())
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": str(a.vae),
                "max_frames": a.max_frames}
    run, rng = seeded_run(out, model, params, a.seed, steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=["step", "loss", "lr"], weight_decay=0.0, betas=(0.9, 0.99),
                          log=log)
    log(f"student encoder {cfg.enc_channels} (teacher {teacher.cfg.enc_channels}): "
        f"{sum(x.numel() for x in params) / 1e6:.3f}M parameters, {len(frames)} frames, {a.steps} steps of {a.batch}")
    while not run.done:
        x = images(frames, rng.integers(0, len(frames), a.batch))
        if rng.random() < 0.5:  # mirrored batches: twice the distinct inputs for the same frames
            x = x.flip(-1)
        with torch.no_grad():
            target = teacher.encode(x)
        loss = F.mse_loss(model.encode(x), target)
        run.train_step(loss, smoothing=0.95, every=20, ckpt_every=a.ckpt_every)
    code = finish(run, model, a.export or out / "vae.safetensors", "vae", cfg.to_json(), log)
    if run.main and len(val):
        res = {"split": a.eval_split, "frames": len(val), "psnr_student": reconstruction_psnr(model.eval(), teacher, val),
               "psnr_teacher": reconstruction_psnr(teacher, teacher, val)}
        (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
        log(f"{a.eval_split} ({len(val)} frames): reconstruction PSNR {res['psnr_student']:.2f} dB with the student's "
            f"encoder, {res['psnr_teacher']:.2f} with the teacher's")
    return code
