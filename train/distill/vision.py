"""The student's Φ_V: the teacher's CLIP vision encoder with fewer blocks
(`--vision-layers N`, started from the teacher's last N blocks, with its
patch and position embeddings and its final norm), trained to give the
teacher's pooled tokens (the class token and the pooled patch grid at the
teacher Stage I's pooling: the features Stage I and Stage II read) by mean
squared error, on frames of the train split. Reading a frame costs about
N / vision_layers of the teacher's Φ_V, the largest part of handling an
input frame in the page. Exported as a CLIP file: the teacher's with the
vision tower replaced (`vision_layers` N; the text encoder unchanged), which
`train.distill stage1 --vision F` builds the student Stage I on. At the
end the val split's error and the cosine similarity of the tokens are
printed (and written to the run's eval.json).

    python -m train.distill vision --stage1 TEACHER --clip TEACHER_CLIP --vision-layers 1 [--out DIR]
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train import ROOT
from train.data import Dataset
from train.distill.common import add_common_args, prepare, runs_dir
from train.io.weights import load_module, load_weights, save_weights
from train.model.clip import Clip, ClipConfig, VisionEncoder
from train.model.stage1 import StageOne, StageOneConfig, pool_tokens
from train.model.stage2.vae_train import images, load_frames
from train.runs import log, seeded_run


def add_args(p) -> None:
    add_common_args(p)
    p.add_argument("--clip", type=Path, default=ROOT / "assets/clip.safetensors",
                   help="the teacher's CLIP file (its text encoder goes into the exported file)")
    p.add_argument("--vision-layers", type=int, default=1)
    p.add_argument("--max-frames", type=int, default=60000, help="train frames to learn from (every k-th of each shard)")
    p.add_argument("--eval-split", default="val")
    p.add_argument("--eval-frames", type=int, default=1000)


def student_vision(teacher: VisionEncoder, layers: int) -> VisionEncoder:
    """The teacher's tower with its last `layers` blocks."""
    n = teacher.cfg.vision_layers
    if not 1 <= layers <= n:
        raise SystemExit(f"--vision-layers {layers}: the teacher's Φ_V has {n} blocks")
    s = VisionEncoder(replace(teacher.cfg, vision_layers=layers))
    src = teacher.state_dict()
    own = {}
    for k in s.state_dict():
        if k.startswith("blocks."):
            i, rest = k.split(".", 2)[1:]
            own[k] = src[f"blocks.{n - layers + int(i)}.{rest}"].clone()
        else:
            own[k] = src[k].clone()
    s.load_state_dict(own)
    return s


@torch.no_grad()
def agreement(student: VisionEncoder, teacher: VisionEncoder, cfg: StageOneConfig, frames: np.ndarray) -> dict:
    """MSE and mean cosine similarity of the pooled tokens, the teacher's tokens' mean square beside them."""
    se, cos, ref, n = 0.0, 0.0, 0.0, 0
    for s in range(0, len(frames), 256):
        x = images(frames, np.arange(s, min(s + 256, len(frames))))
        t, y = pool_tokens(teacher.tokens(x), cfg), pool_tokens(student.tokens(x), cfg)
        se += float(((y - t) ** 2).mean(-1).sum())
        ref += float((t ** 2).mean(-1).sum())
        cos += float(F.cosine_similarity(y, t, dim=-1).sum())
        n += t.shape[0] * t.shape[1]
    return {"mse": se / n, "teacher_mean_square": ref / n, "cosine": cos / n}


def run(a) -> int:
    prepare(a, 3000, 64, 5e-4)
    t1, _ = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    teacher = t1.vision.eval()
    clip_t, clip_cfg = load_weights(a.clip, "clip")
    if ClipConfig.from_dict(clip_cfg) != t1.cfg.clip:  # (only its text encoder goes on, to make a whole CLIP file)
        raise SystemExit(f"{a.clip} is not the CLIP of {a.stage1} (their configs differ)")
    model = student_vision(teacher, a.vision_layers)
    for p in teacher.parameters():
        p.requires_grad_(False)
    ds = Dataset(a.data)
    size = t1.cfg.clip.image_size
    frames = load_frames(ds, a.train_split, size, a.max_frames)
    val = load_frames(ds, a.eval_split, size, a.eval_frames) if list(ds.shards(a.eval_split)) else []
    out = a.out or runs_dir("vision", a.smoke)
    params = list(model.parameters())
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": str(a.stage1),
                "layers": a.vision_layers, "max_frames": a.max_frames}
    run, rng = seeded_run(out, model, params, a.seed, steps=a.steps, lr=a.lr, config_json=model.cfg.to_json(),
                          run_args=run_args, columns=["step", "loss", "lr"], weight_decay=0.0, log=log)
    log(f"student Φ_V: {a.vision_layers} of the teacher's {teacher.cfg.vision_layers} blocks, "
        f"{sum(x.numel() for x in params) / 1e6:.3f}M parameters, {len(frames)} frames, {a.steps} steps of {a.batch}")
    while not run.done:
        x = images(frames, rng.integers(0, len(frames), a.batch))
        with torch.no_grad():
            target = pool_tokens(teacher.tokens(x), t1.cfg)
        loss = F.mse_loss(pool_tokens(model.tokens(x), t1.cfg), target)
        run.train_step(loss, smoothing=0.95, every=20, ckpt_every=a.ckpt_every)
    run.close()
    if not run.main:
        return 0
    model.eval()
    export = a.export or out / "clip.safetensors"
    clip = Clip(model.cfg)
    clip.load_state_dict({**{k: v for k, v in clip_t.items() if not k.startswith("vision.")},
                          **{f"vision.{k}": v for k, v in model.state_dict().items()}})
    save_weights(export, clip, "clip", model.cfg.to_json())
    log(f"exported {export}")
    if len(val):
        res = {"split": a.eval_split, "frames": len(val), **agreement(model, teacher, t1.cfg, val)}
        (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
        log(f"{a.eval_split} ({len(val)} frames): pooled tokens' MSE {res['mse']:.4f} (the teacher's mean square "
            f"{res['teacher_mean_square']:.4f}), cosine similarity {res['cosine']:.4f}")
    return 0
