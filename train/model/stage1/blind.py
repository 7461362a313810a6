"""The blind baseline for Stage I: a small MLP that sees only the two past
hand boxes (t = 0 may be missing), the task and the time index (frame of
t = 1 within its episode), no pixels and no prompt, and predicts the first
hand box at t = 2 and t = 3 as offsets from the box at t = 1. The PyTorch
mirror of `crate/src/model/stage1/blind.rs`.

    python -m train.model.stage1.blind [--steps N] [--out DIR] [--export F]   # -> assets/blind.safetensors

Trained on the same train split and windows as Stage I with the same box
loss (L1 + λ2·(1 - GIoU)): AdamW, lr 2e-3 with cosine decay, no warmup.
Resumable (checkpoint and loss.csv in --out, default
$EGOPM_CACHE/runs/blind); Hand IoU on the --eval-split windows printed and
written to eval.json at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from train import ROOT, cache_dir, ddp
from train.config import JsonConfig
from train.data import Dataset, default_data
from train.geometry import box_iou, giou
from train.model.stage1.action import Mlp3
from train.model.stage1.losses import LAMBDA2
from train.runs import add_run_args, log, seeded_run


@dataclass
class BlindConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage1::blind::BlindConfig`)."""

    n_tasks: int = 10
    hidden: int = 128
    time_scale: float = 0.02  # time index (frames) times this is the input

    @property
    def d_in(self) -> int:
        return 4 + 1 + 4 + self.n_tasks + 1


class Blind(torch.nn.Module):
    def __init__(self, cfg: BlindConfig):
        super().__init__()
        self.cfg = cfg
        self.mlp = Mlp3(cfg.d_in, cfg.hidden, 8)

    def inputs(self, box0, has0, box1, task, time_index):
        """box0/box1 (b, 4), has0 (b,) bool, task (b,) long, time_index (b,) -> (b, d_in)."""
        onehot = torch.nn.functional.one_hot(task, self.cfg.n_tasks).float()
        box0 = torch.where(has0[:, None], box0, box1)
        return torch.cat([box0, has0.float()[:, None], box1, onehot,
                          time_index.float()[:, None] * self.cfg.time_scale], 1)

    def forward(self, x: torch.Tensor, box1: torch.Tensor) -> torch.Tensor:
        """-> (b, 2, 4) boxes at t = 2, 3, clamped to [0, 1]."""
        return (box1[:, None] + self.mlp(x).reshape(-1, 2, 4) * 0.1).clamp(0.0, 1.0)


def window_inputs(sp, W: np.ndarray, model: Blind):
    """Inputs for windows of a `train.model.stage1.data.Split`."""
    f0 = torch.from_numpy(np.maximum(W[:, 1], 0))
    f1 = torch.from_numpy(W[:, 2])
    has0 = torch.from_numpy(W[:, 1] >= 0)
    task = torch.tensor([sp.episodes[e]["task"] for e in W[:, 0]])
    ti = torch.tensor([sp.frame_in_episode[int(f)] for f in W[:, 2]])
    box1 = sp.boxes[f1, 0]
    return model.inputs(sp.boxes[f0, 0], has0, box1, task, ti), box1


def main(argv=None) -> int:
    from train.model.stage1 import StageOneConfig
    from train.model.stage1.data import Split, load_vision
    from train.model.tokenizer import load as load_tokenizer
    from train.io.weights import save_weights

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--clip", type=Path, default=ROOT / "assets/clip.safetensors")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="test")
    p.add_argument("--no-time", action="store_true",
                   help="without the time index (its input zero): what the boxes and the task alone give")
    add_run_args(p, steps=4000, batch=256, ckpt_every=500)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    ddp.init()
    # --no-time is a diagnosis: by default it writes beside the shipped baseline, never over it
    out = a.out or cache_dir() / "runs" / ("blind-no-time" if a.no_time else "blind")
    export = a.export or (out / "blind.safetensors" if a.no_time else ROOT / "assets/blind.safetensors")
    ds = Dataset(a.data or default_data())
    tok = load_tokenizer(a.tokenizer)
    vision, clip_cfg, sha = load_vision(a.clip)
    scfg = StageOneConfig(clip=clip_cfg, vocab_size=tok.get_vocab_size())
    with ddp.rank_zero_first():
        tr = Split(ds, a.train_split, vision, scfg, tok, sha, log=log)
        ev = Split(ds, a.eval_split, vision, scfg, tok, sha, log=log)
    cfg = BlindConfig(n_tasks=len(tr.task_names), **({"time_scale": 0.0} if a.no_time else {}))
    torch.manual_seed(a.seed)
    model = Blind(cfg)
    run_args = {"steps": a.steps, "batch": a.batch, "seed": a.seed, "clip_sha256": sha}
    run, rng = seeded_run(out, model, list(model.parameters()), a.seed, steps=a.steps, lr=2e-3,
                          config_json=cfg.to_json(), run_args=run_args, columns=["step", "loss", "lr"],
                          betas=(0.9, 0.999), warmup=0, log=log)
    while not run.done:
        W = tr.windows[ddp.shard(tr.sample(rng, a.batch))]
        x, box1 = window_inputs(tr, W, model)
        pred = model(x, box1)
        gt = torch.stack([tr.boxes[torch.from_numpy(W[:, 3]), 0], tr.boxes[torch.from_numpy(W[:, 4]), 0]], 1)
        loss = (pred - gt).abs().sum(-1).mean() + LAMBDA2 * (1 - giou(pred, gt)).mean()
        run.train_step(loss, every=500, ckpt_every=a.ckpt_every, clip=None)
    run.close()
    if not run.main:
        return 0
    model.eval()
    save_weights(export, model, "blind", cfg.to_json())
    res = {"split": a.eval_split, "windows": len(ev.windows)}
    with torch.no_grad():
        x, box1 = window_inputs(ev, ev.windows, model)
        pred = model(x, box1)
        for k in range(2):
            res[f"hand_iou_t{k + 2}"] = float(box_iou(pred[:, k], ev.boxes[torch.from_numpy(ev.windows[:, 3 + k]), 0]).mean())
            log(f"{a.eval_split} hand IoU t={k + 2}: {res[f'hand_iou_t{k + 2}']:.4f} over {len(ev.windows)} windows")
    (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
    log(f"exported {export}")
    return 0


if __name__ == "__main__":
    sys.exit(ddp.run(main))
