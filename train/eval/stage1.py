"""Stage I on a split (the training side of `egopm eval stage1`): Hand IoU
at t = 2 and t = 3 of the greedy two-step rollout from the input frames'
first boxes, exact and per-token narration accuracy, and the baselines
(copy the last box, constant velocity, the blind model).

    python -m train.eval.stage1 --weights F [--clip F] [--split val] [--windows N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from train.data import Dataset, default_data
from train.geometry import box_iou
from train.io.weights import load_module
from train.model.stage1 import StageOne, StageOneConfig, predict
from train.model.stage1.data import Split
from train.model.tokenizer import load as load_tokenizer


def predict_windows(model: StageOne, sp: Split, W: np.ndarray):
    """Greedy two-step prediction (`stage1.predict`) for windows W (rows of
    sp.windows), from the input frames' first boxes."""
    f = torch.from_numpy(np.maximum(W[:, 1:3], 0))
    return predict(model, sp.feats[f].float(), torch.from_numpy(W[:, 1] < 0), sp.boxes[f][:, :, 0],
                   [sp.prompt_ids[e] for e in W[:, 0]])


def constant_velocity(b0: torch.Tensor, b1: torch.Tensor, s: float) -> torch.Tensor:
    """Mirror of `egopm::eval::constant_velocity`: centre and size move on as
    from b0 to b1, `s` states past b1."""
    c = lambda b: torch.stack([(b[..., 0] + b[..., 2]) / 2, (b[..., 1] + b[..., 3]) / 2, b[..., 2] - b[..., 0],
                               b[..., 3] - b[..., 1]], -1)
    p, q = c(b0), c(b1)
    r = q + s * (q - p)
    wh = r[..., 2:].clamp(min=0) / 2
    return torch.cat([r[..., :2] - wh, r[..., :2] + wh], -1).clamp(0, 1)


def baselines(sp: Split, W: np.ndarray, blind_model=None) -> dict:
    """Mean IoU of copy-last, constant velocity (copy-last without t = 0) and
    the blind model on windows W, as `egopm eval stage1` computes them."""
    from train.model.stage1.blind import window_inputs

    f = lambda k: torch.from_numpy(np.maximum(W[:, k], 0))
    b0, b1 = sp.boxes[f(1), 0], sp.boxes[f(2), 0]
    truth = [sp.boxes[f(3), 0], sp.boxes[f(4), 0]]
    has0 = torch.from_numpy(W[:, 1] >= 0)[:, None]
    out = {}
    preds = {"copy_last": [b1, b1],
             "constant_velocity": [torch.where(has0, constant_velocity(b0, b1, s), b1) for s in (1.0, 2.0)]}
    if blind_model is not None:
        with torch.no_grad():
            x, bb1 = window_inputs(sp, W, blind_model)
            y = blind_model(x, bb1)
        preds["blind"] = [y[:, 0], y[:, 1]]
    for name, p in preds.items():
        for k in range(2):
            out[f"{name}_iou_t{k + 2}"] = float(box_iou(p[k], truth[k]).mean())
    return out


def evaluate(model: StageOne, sp: Split, n: int | None, seed: int = 0, batch: int = 128) -> dict:
    model.eval()
    idx = np.arange(len(sp.windows)) if n is None or n >= len(sp.windows) else \
        np.sort(np.random.default_rng(seed).permutation(len(sp.windows))[:n])
    ious, exact, tok_acc = [[], []], [[], []], [[], []]
    for s in range(0, len(idx), batch):
        W = sp.windows[idx[s:s + batch]]
        boxes, narr = predict_windows(model, sp, W)
        for k in range(2):
            tf = torch.from_numpy(W[:, 3 + k])
            ious[k] += box_iou(boxes[:, k], sp.boxes[tf, 0]).tolist()
            for r, t in enumerate(W[:, 3 + k]):
                gt = sp.narr_ids[int(t)]
                p = narr[k][r]
                exact[k].append(p == gt)
                tok_acc[k].append(sum(1 for i, g in enumerate(gt) if i < len(p) and p[i] == g) / max(len(gt), 1))
    model.train()
    m = lambda v: float(np.mean(v)) if v else float("nan")
    return {"windows": len(idx), "hand_iou_t2": m(ious[0]), "hand_iou_t3": m(ious[1]),
            "narr_exact_t2": m(exact[0]), "narr_exact_t3": m(exact[1]),
            "narr_tok_t2": m(tok_acc[0]), "narr_tok_t3": m(tok_acc[1])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, required=True, help="a Stage I weight file (f32)")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--split", default="val")
    p.add_argument("--windows", type=int, default=0, help="windows to evaluate (0: all)")
    p.add_argument("--blind", type=Path, default=None, help="the blind baseline's weights, to compare")
    p.add_argument("--tokenizer", type=Path, default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, sha = load_module(StageOne, StageOneConfig, a.weights, "stage1")
    sp = Split(Dataset(a.data or default_data()), a.split, model.vision, model.cfg, load_tokenizer(a.tokenizer), sha,
               log=lambda m: None)
    res = {"split": a.split, **evaluate(model, sp, a.windows or None)}
    if a.blind is not None:
        from train.model.stage1.blind import Blind, BlindConfig

        blind, _ = load_module(Blind, BlindConfig, a.blind, "blind")
        res.update(baselines(sp, sp.windows, blind))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
