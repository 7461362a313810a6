"""How much of a one-step frame's error lies where nothing moved: the
diagnosis behind the composite decoder (train/model/stage2/vae.py, docs/RESULTS.md).

    python -m train.eval.composite_oracle --student-stage2 F [--student-stage1 F] [--windows 256]

On random test windows (t = 2 from t = 0, 1 on the true boxes: one
teacher-forced step, as the decoder's training sees them), each model's one
x0 step is decoded and scored by PSNR against the true next frame as drawn
and laid over the last observed frame through a mask: the truth's (pixels
whose colour changed by more than 4/255: an upper bound no decoder can
know), a threshold on |y - last|, and a threshold on the latents' change
|z - z_last| (nearest-upsampled, as is and dilated by 4 pixels). A
composite decoder's row is its own composite.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train import ROOT
from train.data import Dataset, default_data
from train.io.weights import load_module
from train.model.clip import ClipConfig
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split
from train.model.stage2 import StageTwo, StageTwoConfig
from train.model.stage2.data import conditions, latents
from train.model.stage2.vae_train import images, load_frames
from train.model.tokenizer import load as load_tokenizer


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return 10 * torch.log10(1 / ((a - b) ** 2).mean((1, 2, 3)).clamp(min=1e-10))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, default=ROOT / "assets/stage1.safetensors", help="the teacher's Stage I")
    p.add_argument("--stage2", type=Path, default=ROOT / "assets/stage2.safetensors", help="the teacher's Stage II")
    p.add_argument("--student-stage1", type=Path, default=None, help="the student's Stage I (f32; default the teacher's)")
    p.add_argument("--student-stage2", type=Path, action="append", default=[],
                   help="a student Stage II (f32), NAME=F or F; repeatable")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    tok = load_tokenizer()
    t1, t1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    s1 = load_module(StageOne, StageOneConfig, a.student_stage1, "stage1")[0] if a.student_stage1 else t1
    t2, t2_sha = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    models = [("teacher", t1, t2)]
    for spec in map(str, a.student_stage2):
        name, _, path = spec.rpartition("=")
        models.append((name or Path(path).stem, s1, load_module(StageTwo, StageTwoConfig, Path(path), "stage2")[0]))
    ds = Dataset(a.data or default_data())
    sp = Split(ds, a.split, t1.vision, t1.cfg, tok, t1_sha, log=lambda m: None)
    frames = load_frames(ds, a.split, models[0][2].vae.cfg.image_size)
    z_all = latents(ds, a.split, t2.vae, f"stage2:{t2_sha}")  # the students' encoder is the teacher's
    clip_cfg = ClipConfig.from_dict(json.loads(models[0][2].cfg.to_json())["clip"])
    rng = np.random.default_rng(a.seed)
    rows: dict[str, list] = {}
    add = lambda k, v: rows.setdefault(k, []).append(v)
    with torch.no_grad():
        for start in range(0, a.windows, 64):
            b = min(64, a.windows - start)
            W = sp.windows[sp.sample(rng, b)]
            second = np.zeros(b, dtype=bool)
            noise = torch.randn(b, *z_all.shape[1:], generator=torch.Generator().manual_seed(a.seed + start))
            for name, m1, m2 in models:
                c, fl, fn, maps = conditions(m1, m2, sp, W, second, tok, clip_cfg)
                z_last = z_all[fl].float()
                (t_one,) = m2.scheduler.set_timesteps(1)
                t = torch.full((b,), t_one)
                z = m2.unet(m2.scheduler.add_noise(z_last, noise, t), t, c, z_last, maps)
                last, true = images(frames, fl.numpy()), images(frames, fn.numpy())
                y = m2.vae.decode(z)  # as drawn (a composite decoder's own frame before the composite)
                if name == "teacher":
                    add("copy the last frame", psnr(last, true))
                    add("pixels that changed (> 4/255), share", ((true - last).abs().amax(1) > 4 / 255).float().mean((1, 2)))
                add(f"{name}: as drawn", psnr(y, true))
                if m2.vae.cfg.composite:
                    add(f"{name}: its composite", psnr(m2.vae.decode(z, last, z_last), true))
                moved = ((true - last).abs().amax(1, keepdim=True) > 4 / 255).float()
                over = lambda mask: psnr(mask * y + (1 - mask) * last, true)
                add(f"{name}: over the last frame, the truth's mask", over(moved))
                for tau in (8, 16, 32):
                    add(f"{name}: over it where |y - last| > {tau}/255", over(((y - last).abs().amax(1, keepdim=True) > tau / 255).float()))
                dz = F.interpolate((z - z_last).abs().amax(1, keepdim=True), scale_factor=4.0, mode="nearest")
                for tz in (0.2, 0.4, 0.8):
                    mz = (dz > tz).float()
                    add(f"{name}: over it where |z - z_last| > {tz}", over(mz))
                    add(f"{name}: … > {tz}, dilated 4 px", over(F.max_pool2d(mz, 9, 1, 4)))
    print(f"{a.windows} {a.split} windows (t = 2, one teacher-forced step), PSNR dB over the whole frame")
    for k, v in rows.items():
        print(f"{k:60s} {torch.cat(v).mean().item():7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
