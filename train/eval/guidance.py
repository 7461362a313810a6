"""The classifier-free guidance scales of a generative Stage II, chosen on
the val split: every (action, text) pair of the grid sampled on the same
windows with the same noise (`train.eval.stage2.evaluate`), scored by the
PSNR over the pixels that move (the steering: at scale 1 a model drawn
towards the conditional mean keeps the background and blurs what moves),
and the file written again with the best pair as its defaults.

    python -m train.eval.guidance --stage1 F --stage2 F --data DIR [--split val] [--windows 256]
        [--action 1 1.5 2 3] [--text 1 1.5 2] --out DIR

Writes OUT/grid.json (every pair's figures, the choice, the criterion) and
OUT/stage2.safetensors (the file with `guidance_action`, `guidance_text`
set to the choice). An x0 (or regression) Stage II has no guidance to
choose: its scales are refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

from train.data import Dataset, default_data
from train.eval.stage2 import evaluate, load_pair, tensors_sha256
from train.io.weights import save_weights
from train.model.stage1.data import Split
from train.model.stage2.data import latents
from train.model.stage2.vae_train import load_frames
from train.model.tokenizer import load as load_tokenizer

CRITERION = "psnr_changed"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, required=True, help="the Stage I whose hidden states condition Stage II")
    p.add_argument("--stage2", type=Path, required=True, help="the generative Stage II (trained with conditions dropped)")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--split", default="val")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--tokenizer", type=Path, default=None)
    p.add_argument("--action", type=float, nargs="+", default=[1.0, 1.5, 2.0, 3.0], help="the action scales to try")
    p.add_argument("--text", type=float, nargs="+", default=[1.0, 1.5, 2.0], help="the text scales to try")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if any(not 0 <= g <= 20 for g in [*a.action, *a.text]):
        raise SystemExit("--action/--text: scales between 0 and 20")
    s1, s1_sha, s2, _ = load_pair(a.stage1, a.stage2)
    if s2.scheduler.cfg.prediction == "sample":
        raise SystemExit(f"{a.stage2} predicts the clean latent in one step: it has no guidance to choose")
    ds = Dataset(a.data or default_data())
    tok = load_tokenizer(a.tokenizer)
    cfg = replace(s1.cfg, vision_pool=s2.cond.cfg.vision_pool)
    sp = Split(ds, a.split, s1.vision, cfg, tok, s1_sha, log=lambda m: None)
    frames = load_frames(ds, a.split, s2.vae.cfg.image_size)
    enc = tensors_sha256({k: v for k, v in s2.vae.state_dict().items() if k.startswith("encoder.")})
    z_all = latents(ds, a.split, s2.vae, f"encoder:{enc}")
    base = s2.cfg
    grid = []
    for ga in a.action:
        for gt in a.text:
            s2.cfg = replace(base, guidance_action=ga, guidance_text=gt)
            r = evaluate(s1, s2, sp, frames, z_all, tok, a.windows)
            grid.append({"action": ga, "text": gt, **r})
            print(f"guidance action {ga:g}, text {gt:g}: {a.split} PSNR {r['psnr']:.2f} dB, over what moves "
                  f"{r['psnr_changed']:.2f} dB (copy-last {r['psnr_copy_last']:.2f} / {r['psnr_changed_copy_last']:.2f})",
                  flush=True)
    best = max(grid, key=lambda r: r[CRITERION])
    s2.cfg = replace(base, guidance_action=best["action"], guidance_text=best["text"])
    a.out.mkdir(parents=True, exist_ok=True)
    save_weights(a.out / "stage2.safetensors", s2, "stage2", s2.cfg.to_json())
    res = {"split": a.split, "windows": best["windows"], "criterion": CRITERION, "action": best["action"],
           "text": best["text"], "psnr": best["psnr"], "psnr_changed": best["psnr_changed"],
           "psnr_copy_last": best["psnr_copy_last"], "psnr_changed_copy_last": best["psnr_changed_copy_last"],
           "unguided_psnr_changed": next((r["psnr_changed"] for r in grid if r["action"] == r["text"] == 1.0), None),
           "stage2": str(a.stage2), "grid": grid}
    (a.out / "grid.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"chosen on {a.split}: action {best['action']:g}, text {best['text']:g} ({CRITERION} {best[CRITERION]:.2f} dB); "
          f"{a.out / 'stage2.safetensors'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
