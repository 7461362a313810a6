"""A head round for Stage I: the action decoder (`act_dec`) refitted on the
frozen model's `<ACT>` hidden states, the rest of the file unchanged.

    python -m train.model.stage1.head --stage1 F --clip F --data DIR [--windows N] [--epochs E] --out DIR [--export F]

Why: in L_CoSMo the decoder is one small MLP at the end of a model whose
states drift while it learns, and on the joint (two-domain) Stage I it lags
what those states hold; refitting it on the frozen states costs minutes
(docs/TRAINING.md, "The joint chain", has what it bought). The architecture
is the paper's and the Rust side's as it is (the same `Mlp3` over the same
state); only the decoder's weights change. With `--with-actions` the
decoder also reads the two input states' actions (`act_dec_actions`; the
motion the box-only baseline reads, which the `<ACT>` state carries only
through the blocks), starting as the file's decoder (the new inputs'
weights zero).

The round: N train windows (domains, then tasks, balanced, as Stage I's
batches), each rolled out as inference runs Algorithm 1 (step 2 sees t = 2
as a [MASK] frame with the file's own predicted action), with the inputs
varied as users give them ([MASK] at t = 0 and no boxes at Stage I's
training rates, no robot state half the time, the first hand's box alone
half the time; `rollout_states`), the narration teacher-forced (or with
`--narration generated` the model's own, as at inference). The `<ACT>`
states of both steps are kept with the actions the decoder anchors on.
Then the decoder alone trains on them with the same L_act (L1 +
λ2·(1 - GIoU) on the present boxes, L1 on the normalized robot state, BCE
on presence), on states standardized per channel (folded into its first
layer at export, so the exported `Mlp3` reads the raw state), from the
file's decoder; AdamW, cosine decay. Each epoch is scored on the val
split's windows rolled out as `egopm eval stage1` runs them (the first box,
no robot state, the model's own narration), and the epoch of the best val
Hand IoU (mean of t = 2 and t = 3, slot 0) is exported: choose on val.
The val states are rolled out once, so the per-epoch score's step 2 reads
the file's own decoder's t = 2 action where the exported file reads its
refitted one; the best `--rescore` epochs are therefore rolled out again,
each with its own t = 2 action, and the best of them and of the file's own
decoder is exported (`rescored` in eval.json). The states are cached in
--out, keyed by the file, the dataset's manifest, the tokenizer, the windows
and the seed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train.data import Dataset, default_data
from train.geometry import box_iou
from train.io.weights import load_module, save_weights
from train.model.stage1 import StageOne, StageOneConfig, dec_input, dec_inputs, dec_width, prefix_ids
from train.model.stage1.action import ACTION_DIM, N_BOXES, STATE_DIM, Mlp3, decode_action, presence_logits
from train.model.stage1.data import Split, load_vision
from train.model.stage1.losses import LAMBDA2, action_loss
from train.model.stage1.train import (P_MASK_T0, P_NO_BOXES, P_NO_STATE, acts_target, gather_states,
                                      tail_and_targets)
from train.model.tokenizer import load as load_tokenizer
from train.runs import log


P_FIRST_BOX_ONLY = 0.5  # the input actions carry the first hand's box alone (as `egopm eval stage1` and the CLI give)
# an action vector's entries of the hands after the first: their boxes and presence
OTHER_HANDS = torch.zeros(ACTION_DIM, dtype=torch.bool)
OTHER_HANDS[4:4 * N_BOXES] = True
OTHER_HANDS[4 * N_BOXES + 1:5 * N_BOXES] = True


@torch.no_grad()
def rollout_states(model: StageOne, sp: Split, W: np.ndarray, rng: np.random.Generator | None, batch: int = 64,
                   generated: bool = False):
    """The `<ACT>` states of both rollout steps of windows W, the inputs as
    inference gives them: t = 2's frame is [MASK] in step 2 and its action
    the file's own prediction. With `rng` the inputs vary as users give
    them (Stage I's [MASK] at t = 0 and no-boxes rates, no robot state half
    the time, the first hand's box alone half the time); without it they
    are `egopm eval stage1`'s (the first box, no robot state; t = 0 masked
    only where the window has none). -> dict of (2·len(W), …) tensors: h,
    the anchor action, whether the anchor is usable, the target frames;
    step 1's rows first. The narration before each `<ACT>` is the true one,
    or with `generated` the model's own greedy one (as at inference: where
    it is wrong, so is what the `<ACT>` state was conditioned on)."""
    cfg = model.cfg
    if cfg.states != 2 or cfg.action_mode != "embedding":
        raise SystemExit("the head round is for the CoSMo model with action embeddings (states 2)")
    out = {"h": [[], []], "inputs": [[], []], "anchor": [[], []], "ok": [[], []], "target": [[], []]}
    for s in range(0, len(W), batch):
        w = W[s:s + batch]
        b = len(w)
        draw = (lambda p: rng.random(b) < p) if rng is not None else (lambda p: np.full(b, p >= 1.0))
        no_boxes, masked = draw(P_NO_BOXES), draw(P_MASK_T0)
        has_state = ~draw(P_NO_STATE) if rng is not None else np.zeros(b, dtype=bool)
        first_only = torch.from_numpy(draw(P_FIRST_BOX_ONLY) if rng is not None else np.ones(b, dtype=bool))
        prompts = [sp.prompt_ids[e] for e in w[:, 0]]
        mask_t0 = (w[:, 1] < 0) | masked
        no, yes = np.zeros(b, dtype=bool), np.ones(b, dtype=bool)
        steps = [(np.stack([w[:, 1], w[:, 2]], 1), np.stack([mask_t0, no], 1), np.stack([mask_t0 | no_boxes, no_boxes], 1), w[:, 3]),
                 (np.stack([w[:, 2], w[:, 3]], 1), np.stack([no, yes], 1), np.stack([no_boxes, no], 1), w[:, 4])]
        pred1 = None
        for k, (fr, vm, am, tf) in enumerate(steps):
            feats, acts = gather_states(sp, fr, cfg, has_state)
            # the other hands' boxes and presence left out where only the first box is given
            acts = torch.where(first_only[:, None, None] & OTHER_HANDS[None, None], 0.0, acts)
            if pred1 is not None:
                acts[:, 1] = pred1
            amt = torch.from_numpy(am)
            ok = ~amt[:, 1]
            if generated:
                _, act, h_act, _ = model.generate(prefix_ids(cfg, prompts, None, amt), feats, torch.from_numpy(vm), acts, amt)
            else:
                ids, _, act_pos = tail_and_targets(cfg, prefix_ids(cfg, prompts, None, amt),
                                                   [sp.narr_ids[int(t)] for t in tf], None)
                _, h = model(ids, feats, torch.from_numpy(vm), acts, amt)
                h_act = h[torch.arange(b), act_pos]
                act = decode_action(model.decode(h_act, dec_inputs(acts, amt)), cfg, acts[:, 1], ok)
            if k == 0:
                pred1 = act
            for key, v in (("h", h_act), ("inputs", dec_inputs(acts, amt)), ("anchor", acts[:, 1]), ("ok", ok),
                           ("target", torch.from_numpy(tf))):
                out[key][k].append(v)
    return {k: torch.cat([torch.cat(v[0]), torch.cat(v[1])]) for k, v in out.items()}


def head_loss(raw: torch.Tensor, d: dict, sp: Split, cfg: StageOneConfig) -> torch.Tensor:
    """Stage I's L_act (and the presence BCE) of decoder outputs `raw` on states `d`."""
    pred = decode_action(raw, cfg, d["anchor"], d["ok"])
    tf = d["target"]
    gt = acts_target(sp, tf, cfg)
    pb = pred[:, : 4 * N_BOXES].unflatten(-1, (N_BOXES, 4))
    present = sp.present[tf]
    loss = action_loss(pb, sp.boxes[tf], present, pred[:, 5 * N_BOXES: 5 * N_BOXES + STATE_DIM],
                       gt[:, 5 * N_BOXES: 5 * N_BOXES + STATE_DIM], LAMBDA2)
    return loss + F.binary_cross_entropy_with_logits(presence_logits(raw), present.float())


def slot0_iou(raw: torch.Tensor, d: dict, sp: Split, cfg: StageOneConfig) -> tuple[float, float]:
    """Mean IoU of the first box at t = 2 (step 1's rows) and t = 3 (step 2's)."""
    pred = decode_action(raw, cfg, d["anchor"], d["ok"])[:, :4]
    iou = box_iou(pred, sp.boxes[d["target"], 0])
    n = len(iou) // 2
    return float(iou[:n].mean()), float(iou[n:].mean())


class Standardized(torch.nn.Module):
    """`Mlp3` over (h - mean) / std; `fold()` gives the plain `Mlp3` on h."""

    def __init__(self, dec: Mlp3, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.mean, self.std = mean, std
        self.net = Mlp3(dec.fc1.in_features, dec.fc1.out_features, dec.fc3.out_features)
        self.net.load_state_dict(dec.state_dict())
        with torch.no_grad():  # the same function as `dec` at the start
            self.net.fc1.bias += self.net.fc1.weight @ mean
            self.net.fc1.weight *= std[None]

    def forward(self, h):
        return self.net((h - self.mean) / self.std)

    def fold(self) -> dict:
        w, b = self.net.fc1.weight.detach(), self.net.fc1.bias.detach()
        s = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        s["fc1.weight"] = w / self.std[None]
        s["fc1.bias"] = b - (w / self.std[None]) @ self.mean
        return s


def widen_decoder(model: StageOne) -> StageOneConfig:
    """The model's decoder made to read the input actions too (`act_dec_actions`), as the same
    function: the new inputs' first-layer weights zero. -> the model's new config."""
    cfg = replace(model.cfg, act_dec_actions=True).validate()
    old = model.act_dec
    new = Mlp3(dec_width(cfg), old.fc1.out_features, old.fc3.out_features)
    with torch.no_grad():
        new.load_state_dict({k: v for k, v in old.state_dict().items() if k != "fc1.weight"}, strict=False)
        new.fc1.weight.zero_()
        new.fc1.weight[:, : old.fc1.in_features] = old.fc1.weight
    model.act_dec, model.cfg = new, cfg
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, required=True, help="the Stage I file whose decoder to refit")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--tokenizer", type=Path, default=None)
    p.add_argument("--clip", type=Path, default=None,
                   help="the CLIP file the Stage I was trained on: its Φ_V feature caches are reused (else computed anew)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="val")
    p.add_argument("--windows", type=int, default=16000, help="train windows (two rollout states each)")
    p.add_argument("--eval-windows", type=int, default=1500)
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--narration", choices=["true", "generated"], default="true",
                   help="the narration before each <ACT> in the train states: the true one, or the model's own "
                        "(as at inference; about 20 times slower); the val states always have the model's own")
    p.add_argument("--rescore", type=int, default=3,
                   help="roll out the best N epochs again, each with its own t=2 action, and export the best of "
                        "them and the file's own decoder (0: the per-epoch score alone)")
    p.add_argument("--with-actions", action="store_true",
                   help="the decoder reads the two input states' actions beside the <ACT> state (act_dec_actions: "
                        "the motion the box-only baseline reads); it starts as the file's decoder")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="the run's folder (states cached there, eval.json)")
    p.add_argument("--export", type=Path, default=None, help="default OUT/stage1.safetensors")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    model, sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    cfg = model.cfg
    feat_sha = sha
    if a.clip is not None:
        vision, _, feat_sha = load_vision(a.clip)
        mine = model.vision.state_dict()
        if any(not torch.equal(v, mine[k]) for k, v in vision.state_dict().items()):
            raise SystemExit(f"--clip {a.clip}: its Φ_V is not the one in {a.stage1}")
    ds = Dataset(a.data or default_data())
    tok = load_tokenizer(a.tokenizer)
    a.out.mkdir(parents=True, exist_ok=True)
    data = {}
    # keyed by role, not split name: the smoke runs train and score on one split
    inputs = hashlib.sha256(f"{json.dumps(ds.manifest, sort_keys=True)}\n{tok.to_str()}".encode()).hexdigest()[:8]
    for role, split, n, rng in (("train", a.train_split, a.windows, np.random.default_rng(a.seed)),
                                ("eval", a.eval_split, a.eval_windows, None)):
        gen = rng is None or a.narration == "generated"
        cache = a.out / f"states2-{role}-{split}-{sha[:12]}-{inputs}-{n}-{a.seed}{'-gen' if gen else ''}.pt"
        sp = Split(ds, split, model.vision, cfg, tok, feat_sha, log=log)
        # the val windows are drawn without the train rng: the same ones whether or not the cache exists
        W = None if rng is not None else sp.windows[np.sort(np.random.default_rng(a.seed).permutation(len(sp.windows))[:n])]
        if rng is None:
            val_windows = W
        if cache.exists():
            d = torch.load(cache)
        else:
            t0 = time.time()
            W = sp.windows[sp.sample(rng, n)] if rng is not None else W
            d = rollout_states(model, sp, W, rng, generated=gen)
            torch.save(d, cache.with_suffix(".part"))  # whole or not at all: an interrupted run leaves no cache
            cache.with_suffix(".part").replace(cache)
            log(f"{split}: the <ACT> states of {len(W)} windows in {time.time() - t0:.0f}s")
        data[role] = (sp, d)
    (sp_tr, tr), (sp_ev, ev) = data["train"], data["eval"]
    with torch.no_grad():
        before = slot0_iou(model.decode(ev["h"], ev["inputs"]), ev, sp_ev, cfg)
    log(f"{a.eval_split} Hand IoU of the file's decoder: {before[0]:.3f} / {before[1]:.3f}")
    if a.with_actions and not cfg.act_dec_actions:
        cfg = widen_decoder(model)
        log(f"the decoder reads the input actions too ({dec_width(cfg)} inputs, the new ones' weights starting at zero)")
    x_tr, x_ev = (dec_input(cfg, d["h"], d["inputs"]) for d in (tr, ev))
    # the <ACT> state standardized; the actions (boxes and flags in [0, 1], the normalized robot state) as they are
    mean, std = x_tr.mean(0), x_tr.std(0) + 1e-4
    mean[cfg.width:], std[cfg.width:] = 0.0, 1.0
    head = Standardized(model.act_dec, mean, std)
    opt = torch.optim.AdamW(head.parameters(), a.lr, weight_decay=1e-4)
    n = len(tr["h"])
    per = -(-n // a.batch)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.epochs * per)
    candidates = [(sum(before) / 2, 0, {k: v.clone() for k, v in model.act_dec.state_dict().items()})]
    history = []
    for ep in range(1, a.epochs + 1):
        perm = torch.randperm(n)
        total = 0.0
        for s in range(0, n, a.batch):
            i = perm[s:s + a.batch]
            loss = head_loss(head(x_tr[i]), {k: v[i] for k, v in tr.items()}, sp_tr, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(i)
        with torch.no_grad():
            raw = head(x_ev)
            iou = slot0_iou(raw, ev, sp_ev, cfg)
            vl = head_loss(raw, ev, sp_ev, cfg).item()
        history.append({"epoch": ep, "train_loss": total / n, "val_loss": vl, "iou_t2": iou[0], "iou_t3": iou[1]})
        log(f"epoch {ep}/{a.epochs}: train L_act {total / n:.4f}, {a.eval_split} L_act {vl:.4f}, "
            f"Hand IoU {iou[0]:.3f} / {iou[1]:.3f}")
        candidates.append((sum(iou) / 2, ep, head.fold()))
    # the per-epoch score read step 2's states as the file's own decoder left them; the best few epochs
    # (and the file's decoder) are rolled out again with their own t = 2 action, as the exported file runs
    best = max(candidates, key=lambda c: c[0])  # --rescore 0: the per-epoch score alone
    rescored = []
    if a.rescore:
        top = sorted(candidates, key=lambda c: -c[0])[: a.rescore]
        top += [candidates[0]] if all(c[1] != 0 for c in top) else []
        for approx, ep, state in top:
            if ep == 0:
                iou = before  # the val states were rolled out with the file's own decoder: exact already
            else:
                model.act_dec.load_state_dict(state)
                d = rollout_states(model, sp_ev, val_windows, None, generated=True)
                with torch.no_grad():
                    iou = slot0_iou(model.decode(d["h"], d["inputs"]), d, sp_ev, cfg)
            rescored.append({"epoch": ep, "approx": approx, "iou": iou})
            log(f"epoch {ep} rolled out with its own t=2 action: {a.eval_split} Hand IoU {iou[0]:.3f} / {iou[1]:.3f} "
                f"(the per-epoch score {approx:.3f})")
        i = max(range(len(top)), key=lambda i: sum(rescored[i]["iou"]) / 2)
        best = (sum(rescored[i]["iou"]) / 2, top[i][1], top[i][2])
    model.act_dec.load_state_dict(best[2])
    export = a.export or a.out / "stage1.safetensors"
    save_weights(export, model, "stage1", cfg.to_json())
    (a.out / "eval.json").write_text(json.dumps({"stage1": str(a.stage1), "before": before, "best_epoch": best[1],
                                                 "best_iou_mean": best[0], "rescored": rescored,
                                                 "history": history}, indent=1) + "\n")
    log(f"exported {export}: the decoder of epoch {best[1]} ({a.eval_split} Hand IoU {best[0]:.3f} mean of t=2/t=3, "
        f"the file's own {sum(before) / 2:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
