"""The blind baseline for Stage I: a small MLP that sees only the two past
hand boxes (t = 0 may be missing), the task and the time index (frame of
t = 1 within its episode), no pixels and no prompt, and predicts the first
hand box at t = 2 and t = 3 as offsets from the box at t = 1. The PyTorch
mirror of `crate/src/blind.rs`.

    python -m train.blind [--steps N]     # -> assets/blind.safetensors

Trained on the same train split and windows as Stage I with the same box
loss (L1 + λ2·(1 - GIoU)).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import JsonConfig
from .data import Dataset
from .losses import LAMBDA2, giou
from .stage1 import Mlp3

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class BlindConfig(JsonConfig):
    """One schema for both sides (`egopm::blind::BlindConfig`)."""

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
    """Inputs for windows of a `stage1_data.Split`."""
    f0 = torch.from_numpy(np.maximum(W[:, 1], 0))
    f1 = torch.from_numpy(W[:, 2])
    has0 = torch.from_numpy(W[:, 1] >= 0)
    task = torch.tensor([sp.episodes[e]["task"] for e in W[:, 0]])
    ti = torch.tensor([sp.frame_in_episode[int(f)] for f in W[:, 2]])
    box1 = sp.boxes[f1, 0]
    return model.inputs(sp.boxes[f0, 0], has0, box1, task, ti), box1


def main(argv=None) -> int:
    from .stage1 import StageOneConfig
    from .stage1_data import Split, default_data, load_vision
    from .tokenizer import load as load_tokenizer
    from .weights import save_weights

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--clip", type=Path, default=ROOT / "assets/clip.safetensors")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="test")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--export", type=Path, default=ROOT / "assets/blind.safetensors")
    a = p.parse_args(argv)
    torch.set_num_threads(os.cpu_count() or 1)
    ds = Dataset(a.data or default_data())
    tok = load_tokenizer()
    vision, clip_cfg, sha = load_vision(a.clip)
    scfg = StageOneConfig(clip=clip_cfg, vocab_size=tok.get_vocab_size())
    tr = Split(ds, a.train_split, vision, scfg, tok, sha)
    ev = Split(ds, a.eval_split, vision, scfg, tok, sha)
    cfg = BlindConfig(n_tasks=len(tr.task_names))
    torch.manual_seed(a.seed)
    model = Blind(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps)
    rng = np.random.default_rng(a.seed)
    t0 = time.time()
    for step in range(1, a.steps + 1):
        W = tr.windows[tr.sample(rng, a.batch)]
        x, box1 = window_inputs(tr, W, model)
        pred = model(x, box1)
        gt = torch.stack([tr.boxes[torch.from_numpy(W[:, 3]), 0], tr.boxes[torch.from_numpy(W[:, 4]), 0]], 1)
        loss = (pred - gt).abs().sum(-1).mean() + LAMBDA2 * (1 - giou(pred, gt)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0:
            print(f"step {step}/{a.steps} loss {loss.item():.4f} ({time.time() - t0:.0f}s)", flush=True)
    model.eval()
    save_weights(a.export, model, "blind", cfg.to_json())
    from .stage1_train import box_iou

    with torch.no_grad():
        x, box1 = window_inputs(ev, ev.windows, model)
        pred = model(x, box1)
        for k in range(2):
            iou = box_iou(pred[:, k], ev.boxes[torch.from_numpy(ev.windows[:, 3 + k]), 0]).mean()
            print(f"{a.eval_split} hand IoU t={k + 2}: {iou:.4f} over {len(ev.windows)} windows")
    print(f"exported {a.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
