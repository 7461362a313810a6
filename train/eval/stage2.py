"""Stage II on a split, the training side's quick check (the official
figures come from `egopm eval stage2`): on `windows` windows of the split
(half draw t = 2 from t = 0, 1, half t = 3 from t = 1, 2, on Stage I's
teacher-forced conditions: the true frames, boxes and narration), the
frame Stage II samples (its own steps, from z_n noised as at inference;
a composite decoder lays it over the last frame) against the true next
frame, by PSNR over the whole frame and over the pixels that move (the
true frame's pixels moving by more than 8/255 from the last one, dilated
by one pixel: `egopm eval stage2`'s changed region without the boxes),
beside copying the last frame.

    python -m train.eval.stage2 --stage1 F --stage2 F [--decoder VAE] [--split val] [--windows 256] [--json OUT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from train.data import Dataset, default_data
from train.eval.metrics import psnr
from train.io.weights import load_module, load_weights
from train.model.clip import ClipConfig
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split
from train.model.stage2 import StageTwo, StageTwoConfig
from train.model.stage2.data import conditions, latents
from train.model.stage2.vae_train import images, load_frames
from train.model.tokenizer import load as load_tokenizer


@torch.no_grad()
def evaluate(s1: StageOne, s2: StageTwo, sp: Split, frames: np.ndarray, z_all: torch.Tensor, tok, windows: int,
             steps: int | None = None, seed: int = 0, batch: int = 32) -> dict:
    """PSNR of `windows` windows of `sp` (a fixed sample by `seed`), as the module doc says."""
    clip_cfg = ClipConfig.from_dict(json.loads(s2.cfg.to_json())["clip"])
    steps = steps or s2.cfg.steps
    rng = np.random.default_rng(seed)
    n = min(windows, len(sp.windows))
    idx = np.sort(rng.permutation(len(sp.windows))[:n])
    g = torch.Generator().manual_seed(seed)
    drawn, copied, moved, moved_copy = [], [], [], []
    for s in range(0, n, batch):
        W = sp.windows[idx[s:s + batch]]
        second = np.arange(s, s + len(W)) % 2 == 1
        (c, maps), fl, fn, guide = conditions(s1, s2, sp, W, second, tok, clip_cfg, guide=s2.cfg.guidance)
        z_last = z_all[fl].float()
        noise = torch.randn(z_last.shape, generator=g)
        z = s2.sample(z_last, c, noise, steps, s2.cfg.strength, maps=maps, guide=guide)
        last, true = images(frames, fl.numpy()), images(frames, fn.numpy())
        frame = s2.vae.decode(z, last, z_last).clamp(0, 1)
        drawn.append(psnr(frame, true))
        copied.append(psnr(last, true))
        mask = changed_mask(last, true)
        moved.append(masked_psnr(frame, true, mask))
        moved_copy.append(masked_psnr(last, true, mask))
    mean = lambda xs: float(torch.cat(xs).nanmean())
    return {"windows": n, "steps": steps, "psnr": mean(drawn), "psnr_copy_last": mean(copied),
            "psnr_changed": mean(moved), "psnr_changed_copy_last": mean(moved_copy)}


def changed_mask(last: torch.Tensor, true: torch.Tensor, threshold: float = 8 / 255) -> torch.Tensor:
    """(b, 1, h, w): the true frame's pixels moving by more than `threshold`
    in some channel from the last frame, dilated by one pixel."""
    moved = ((true - last).abs().amax(1, keepdim=True) > threshold).float()
    return torch.nn.functional.max_pool2d(moved, 3, stride=1, padding=1)


def masked_psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """PSNR per image over the mask's pixels (NaN where the mask is empty)."""
    n = mask.flatten(1).sum(1) * a.shape[1]
    mse = (((a - b) ** 2) * mask).flatten(1).sum(1) / n
    return torch.where(n > 0, 10 * torch.log10(1.0 / mse.clamp(min=1e-10)), torch.full_like(n, float("nan")))


def load_pair(stage1: Path, stage2: Path, decoder: Path | None = None):
    """(Stage I, its SHA-256, Stage II) from weight files; `decoder` (a VAE
    file of the same encoder, a distilled decoder) replaces Stage II's."""
    s1, s1_sha = load_module(StageOne, StageOneConfig, stage1, "stage1")
    s2, s2_sha = load_module(StageTwo, StageTwoConfig, stage2, "stage2")
    if decoder is not None:
        v, vcfg = load_weights(decoder, "vae")
        cfg = StageTwoConfig.from_dict({**json.loads(s2.cfg.to_json()), "vae": vcfg})
        t2 = s2.state_dict()
        s2 = StageTwo(cfg).eval()
        s2.load_state_dict({**{k: x for k, x in t2.items() if not k.startswith("vae.")},
                            **{f"vae.{k}": x for k, x in v.items()}})
    return s1, s1_sha, s2, s2_sha


def evaluate_files(stage1: Path, stage2: Path, ds: Dataset, split: str, windows: int, tok, decoder: Path | None = None,
                   steps: int | None = None) -> dict:
    """`evaluate` on weight files: the split's Φ_V features at the
    conditioner's pooling and its latents by Stage II's encoder (both cached)."""
    s1, s1_sha, s2, s2_sha = load_pair(stage1, stage2, decoder)
    cfg = replace(s1.cfg, vision_pool=s2.cond.cfg.vision_pool)  # a coarser Stage I pools them again
    sp = Split(ds, split, s1.vision, cfg, tok, s1_sha, log=lambda m: None)
    frames = load_frames(ds, split, s2.vae.cfg.image_size)
    enc = tensors_sha256({k: v for k, v in s2.vae.state_dict().items() if k.startswith("encoder.")})
    z_all = latents(ds, split, s2.vae, f"encoder:{enc}")
    return {"split": split, **evaluate(s1, s2, sp, frames, z_all, tok, windows, steps)}


def tensors_sha256(tensors: dict) -> str:
    """A SHA-256 of tensors' values (the cache key of latents by an encoder)."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode())
        h.update(tensors[k].float().contiguous().numpy().tobytes())
    return h.hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, required=True, help="the Stage I whose hidden states condition Stage II")
    p.add_argument("--stage2", type=Path, required=True)
    p.add_argument("--decoder", type=Path, default=None, help="a VAE file whose decoder replaces Stage II's")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--split", default="val")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the Stage II file's)")
    p.add_argument("--tokenizer", type=Path, default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    res = evaluate_files(a.stage1, a.stage2, Dataset(a.data or default_data()), a.split, a.windows,
                         load_tokenizer(a.tokenizer), a.decoder, a.steps)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
