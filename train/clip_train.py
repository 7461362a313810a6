"""Train the small CLIP (Φ_V, ψ) contrastively on (frame, text) pairs of the
train split, where a frame's text is its episode's instruction (one of the
task's paraphrases) or the narration of its phase.

    python -m train.clip_train --config base [--data DIR] [--steps N] [--out DIR]

Progress with loss and ETA; checkpoints (weights + optimizer, resumable:
rerun the same command) and `loss.csv` in --out (default
$EGOPM_CACHE/runs/clip-<config>); the final weights go to --export (default
assets/clip.safetensors for `base`). Every --eval-every steps and at the end
it reports zero-shot task accuracy on the test split: for each frame, which
of the ten canonical instructions scores highest.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .clip import PRESETS, Clip, ClipConfig, text_ids
from .data import Dataset, shard_episodes
from .tokenizer import load as load_tokenizer
from .weights import save_weights

ROOT = Path(__file__).resolve().parents[1]


def default_data() -> Path:
    env = os.environ.get("EGOPM_DATA")
    return Path(env) if env else Path.home() / ".cache/egopm/data"


class Frames:
    """Every 64x64 frame of some splits in memory, with its texts."""

    def __init__(self, ds: Dataset, split: str):
        frames, instr_task, narrs, tasks = [], [], [], []
        task_names = [t["name"] for t in ds.manifest["tasks"]]
        for i in ds.shards(split):
            t = ds.load_shard(i)
            frames.append(t["rgb_64"])
            for ep in shard_episodes(ds.shard_path(i)):
                k = task_names.index(ep["task"])
                tasks += [k] * ep["n_frames"]
                narrs += ep["narrations"]
        self.rgb = np.concatenate(frames)  # (n, 64, 64, 3) u8
        self.task = np.array(tasks)
        self.narration = narrs
        self.instructions = [t["instructions"] for t in ds.manifest["tasks"]]
        self.task_names = task_names

    def __len__(self) -> int:
        return len(self.task)

    def images(self, idx) -> torch.Tensor:
        return torch.from_numpy(self.rgb[idx]).permute(0, 3, 1, 2).float() / 255.0


def batch(fr: Frames, rng: random.Random, size: int):
    idx = [rng.randrange(len(fr)) for _ in range(size)]
    texts = []
    for i in idx:
        if rng.random() < 0.5:
            texts.append(rng.choice(fr.instructions[fr.task[i]]))
        else:
            texts.append(fr.narration[i])
    same = torch.tensor([[a == b for b in texts] for a in texts])
    return fr.images(idx), texts, same


@torch.no_grad()
def zero_shot(model: Clip, tok, fr: Frames, cfg: ClipConfig, limit: int | None = None) -> dict:
    model.eval()
    prompts = [ins[0] for ins in fr.instructions]
    tids = text_ids(tok, prompts, cfg)
    t = torch.nn.functional.normalize(model.text(tids), dim=-1)
    n = len(fr) if limit is None else min(limit, len(fr))
    order = np.arange(len(fr)) if limit is None else np.random.default_rng(0).permutation(len(fr))[:n]
    correct = np.zeros(len(prompts))
    count = np.zeros(len(prompts))
    for s in range(0, n, 512):
        idx = order[s:s + 512]
        v = torch.nn.functional.normalize(model.vision(fr.images(idx)), dim=-1)
        pred = (v @ t.T).argmax(1).numpy()
        for k, p in zip(fr.task[idx], pred):
            count[k] += 1
            correct[k] += p == k
    model.train()
    return {"accuracy": float(correct.sum() / count.sum()), "frames": int(count.sum()),
            "per_task": {fr.task_names[k]: float(correct[k] / max(count[k], 1)) for k in range(len(prompts))}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="base", choices=sorted(PRESETS))
    p.add_argument("--data", type=Path, default=None, help="dataset dir (default $EGOPM_DATA or ~/.cache/egopm/data)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="test")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--export", type=Path, default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    data = a.data or default_data()
    cache = Path(os.environ.get("EGOPM_CACHE", Path.home() / ".cache/egopm"))
    out = a.out or cache / "runs" / f"clip-{a.config}"
    export = a.export or (ROOT / "assets/clip.safetensors" if a.config == "base" else out / "clip.safetensors")
    out.mkdir(parents=True, exist_ok=True)

    cfg = PRESETS[a.config]
    tok = load_tokenizer()
    if tok.get_vocab_size() != cfg.vocab_size:
        raise SystemExit(f"config vocab_size {cfg.vocab_size} != tokenizer's {tok.get_vocab_size()}")
    ds = Dataset(data)
    t0 = time.time()
    train_fr = Frames(ds, a.train_split)
    eval_fr = Frames(ds, a.eval_split)
    print(f"data {data}: {len(train_fr)} {a.train_split} frames, {len(eval_fr)} {a.eval_split} frames "
          f"({time.time() - t0:.1f}s)", flush=True)

    torch.manual_seed(a.seed)
    model = Clip(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=0.05, betas=(0.9, 0.98))
    warmup = max(a.steps // 20, 1)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, a.steps) / a.steps)))
    step = 0
    ckpt = out / "checkpoint.pt"
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "data": str(data),
                "train_split": a.train_split}
    if ckpt.exists():
        st = torch.load(ckpt, weights_only=False)
        if st["config"] != cfg.to_json() or st.get("run") != run_args:
            raise SystemExit(f"{ckpt} was trained with other settings ({st.get('run')}); use another --out")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        step = st["step"]
        print(f"resumed from {ckpt} at step {step}", flush=True)
    rng = random.Random(a.seed)
    if step:
        rng.setstate(st["rng"])
    # keep the loss log in step with the checkpoint: drop rows written after it
    csv_path = out / "loss.csv"
    rows = csv_path.read_text().splitlines()[1:] if csv_path.exists() else []
    rows = [r for r in rows if int(r.split(",")[0]) <= step]
    with open(csv_path, "w", newline="") as f:
        f.write("\n".join(["step,loss,lr,zero_shot_accuracy", *rows]) + "\n")
    log = open(csv_path, "a", newline="")
    w = csv.writer(log)
    params = sum(x.numel() for x in model.parameters())
    print(f"clip-{a.config}: {params / 1e6:.2f}M parameters, {a.steps} steps of {a.batch}", flush=True)
    model.train()
    t_start, s_start, ema = time.time(), step, None
    while step < a.steps:
        images, texts, same = batch(train_fr, rng, a.batch)
        loss = model.loss(images, text_ids(tok, texts, cfg), same)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        lr = sched.get_last_lr()[0]  # the rate this step uses
        opt.step()
        sched.step()
        step += 1
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        acc = ""
        if step % a.eval_every == 0 or step == a.steps:
            acc = zero_shot(model, tok, eval_fr, cfg)["accuracy"]
        w.writerow([step, f"{loss.item():.5f}", f"{lr:.6f}", acc])
        if step % 10 == 0 or acc != "":
            el = time.time() - t_start
            eta = el / (step - s_start) * (a.steps - step)
            extra = f" zero-shot {acc:.3f}" if acc != "" else ""
            print(f"step {step}/{a.steps} loss {ema:.4f} lr {lr:.2e} "
                  f"{el / (step - s_start):.2f}s/step eta {eta / 60:.1f}m{extra}", flush=True)
        if step % a.ckpt_every == 0 or step == a.steps:
            log.flush()
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "step": step, "config": cfg.to_json(), "run": run_args, "rng": rng.getstate()}, tmp)
            os.replace(tmp, ckpt)
    log.close()
    model.eval()
    save_weights(export, model, "clip", cfg.to_json())
    res = zero_shot(model, tok, eval_fr, cfg)
    (out / "zero_shot.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"exported {export}; zero-shot task accuracy on {a.eval_split}: {res['accuracy']:.4f} "
          f"over {res['frames']} frames", flush=True)
    for k, v in res["per_task"].items():
        print(f"  {k:22s} {v:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
