"""Train the small CLIP (Φ_V, ψ) contrastively on (frame, text) pairs of the
train split, where a frame's text is its episode's instruction (one of the
task's paraphrases) or the narration of its phase.

    python -m train.model.clip_train --config base [--data DIR] [--steps N] [--out DIR]

Progress with loss and ETA; checkpoints (weights + optimizer, resumable:
rerun the same command) and `loss.csv` in --out (default
$EGOPM_CACHE/runs/clip-<config>); the final weights go to --export (default
assets/clip.safetensors for `base`). Every --eval-every steps and at the end
it reports zero-shot task accuracy on the test split: for each frame, which
of the ten canonical instructions scores highest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from train import ROOT, cache_dir, ddp
from train.data import Dataset, default_data
from train.io.weights import save_weights
from train.model.clip import PRESETS, Clip, ClipConfig, text_ids
from train.model.tokenizer import load as load_tokenizer
from train.runs import Run, add_run_args, log


class Frames:
    """Every 64x64 frame of some splits in memory, with its texts."""

    def __init__(self, ds: Dataset, split: str):
        frames, narrs, tasks = [], [], []
        task_names = [t["name"] for t in ds.manifest["tasks"]]
        for i in ds.shards(split):
            t = ds.load_shard(i)
            frames.append(t["rgb_64"])
            for ep in ds.episodes(i):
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
    """A batch of `size` (frame, text) pairs: the frames' indices, the texts,
    and which texts are equal (b, b)."""
    idx = [rng.randrange(len(fr)) for _ in range(size)]
    texts = []
    for i in idx:
        if rng.random() < 0.5:
            texts.append(rng.choice(fr.instructions[fr.task[i]]))
        else:
            texts.append(fr.narration[i])
    same = torch.tensor([[a == b for b in texts] for a in texts])
    return idx, texts, same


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
    add_run_args(p, steps=1500, batch=128, ckpt_every=100)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-every", type=int, default=500)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    ddp.init()
    data = a.data or default_data()
    out = a.out or cache_dir() / "runs" / f"clip-{a.config}"
    export = a.export or (ROOT / "assets/clip.safetensors" if a.config == "base" else out / "clip.safetensors")

    tok = load_tokenizer(a.tokenizer)
    # the text embedding is the tokenizer's size (a tokenizer of both domains' texts has more ids than the shipped one)
    cfg = dataclasses.replace(PRESETS[a.config], vocab_size=tok.get_vocab_size()).validate()
    specials = {"[PAD]": cfg.pad_id, "[BOS]": cfg.bos_id, "[EOS]": cfg.eos_id}
    bad = {t: i for t, i in specials.items() if tok.token_to_id(t) != i}
    if bad:
        raise SystemExit(f"the tokenizer's special ids are not the config's {bad}: {a.tokenizer} is not an egopm tokenizer")
    ds = Dataset(data)
    t0 = time.time()
    train_fr = Frames(ds, a.train_split)
    eval_fr = Frames(ds, a.eval_split)
    log(f"data {data}: {len(train_fr)} {a.train_split} frames, {len(eval_fr)} {a.eval_split} frames "
        f"({time.time() - t0:.1f}s)")

    torch.manual_seed(a.seed)
    model = Clip(cfg)
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "data": str(data),
                "train_split": a.train_split}
    rng = random.Random(a.seed)
    run = Run(out, model, list(model.parameters()), steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
              run_args=run_args, columns=["step", "loss", "lr", "zero_shot_accuracy"], rng_state=rng.getstate,
              set_rng_state=rng.setstate, weight_decay=0.05, betas=(0.9, 0.98), log=log)
    params = sum(x.numel() for x in model.parameters())
    log(f"clip-{a.config}: {params / 1e6:.2f}M parameters, {a.steps} steps of {a.batch}")
    model.train()
    ema = None
    while not run.done:
        idx, texts, same = batch(train_fr, rng, a.batch)  # the global batch; this rank embeds its rows
        loss = model.loss_of(ddp.gather(model.vision(train_fr.images(ddp.shard(idx)))),
                             ddp.gather(model.text(text_ids(tok, ddp.shard(texts), cfg))), same)
        lr = run.update(loss)
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        acc = ""
        if run.main and (run.step % a.eval_every == 0 or run.done):
            acc = zero_shot(model, tok, eval_fr, cfg)["accuracy"]
        run.record(f"{loss.item():.5f}", f"{lr:.6f}", acc)
        if run.step % 10 == 0 or acc != "":
            run.progress(f"loss {ema:.4f} lr {lr:.2e}" + (f" zero-shot {acc:.3f}" if acc != "" else ""))
        run.maybe_save(a.ckpt_every)
    run.close()
    if not run.main:
        return 0
    model.eval()
    save_weights(export, model, "clip", cfg.to_json())
    res = zero_shot(model, tok, eval_fr, cfg)
    res["split"] = a.eval_split
    (out / "zero_shot.json").write_text(json.dumps(res, indent=1) + "\n")
    log(f"exported {export}; zero-shot task accuracy on {a.eval_split}: {res['accuracy']:.4f} "
        f"over {res['frames']} frames")
    for k, v in res["per_task"].items():
        log(f"  {k:22s} {v:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(ddp.run(main))
