"""Train Stage I (the autoregressive model with the action intent encoder and
decoder) with the two-step CoSMo rollout of Algorithm 1, on the frozen CLIP's
vision features.

    python -m train.model.stage1.train --config base [--steps N] [--out DIR] [--export FILE]
    python -m train.model.stage1.train --config smoke        # under a minute, for CI

Configs: base (the shipped model), no-cosmo and text-action (the ablations),
tiny/smoke (a small model for tests). Progress lines with loss and ETA;
checkpoints (resumable: rerun the same command) and loss.csv in --out
(default $EGOPM_CACHE/runs/stage1-<config>); `--init F` starts from a Stage I
file's weights (the same config and vision encoder: a longer run continued
on a fresh schedule); weights exported as safetensors
(kind "stage1", config in the header) to --export (default
assets/stage1.safetensors for base). At the end it evaluates Hand IoU and
narration accuracy on --eval-windows windows of --eval-split (`train.eval.stage1`;
the official numbers come from `egopm eval stage1`).

L_CoSMo = L_lang,1 + λ1·L_act,1 + L_lang,2 + λ1·L_act,2 with
L_act = L1 + λ2·(1 - GIoU) on the present boxes + L1 on the normalized robot
state + BCE on box presence (our addition: the number of hands varies in
human video; in Meta-World it is always one gripper box).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train import ROOT, cache_dir, ddp
from train.data import Dataset, default_data
from train.eval.stage1 import evaluate
from train.io.weights import save_weights
from train.model.stage1 import PRESETS, StageOne, StageOneConfig, dec_inputs, prefix_ids
from train.model.stage1.action import (ACTION_DIM, N_BOXES, TEXT_DIGITS, action_vector, box_digits, decode_action,
                                       presence_logits)
from train.model.stage1.data import Split, load_vision
from train.model.stage1.losses import LAMBDA1, LAMBDA2, action_loss, cosmo_loss
from train.model.tokenizer import SPECIAL_TOKENS
from train.model.tokenizer import load as load_tokenizer
from train.runs import add_run_args, log, seeded_run

P_MASK_T0 = 0.15  # extra [MASK] at t = 0, so the model also works without history
P_NO_BOXES = 0.1  # no action history: both input actions masked
P_FRAME_STEP2 = 0.5  # step 2 sees the true frame at t = 2 (else [MASK])
P_NO_STATE = 0.5  # input actions without the robot state (boxes only, as `egopm predict` gives them)

RUN_PRESETS = {
    # name: (model preset, steps, batch)
    "base": ("base", 2400, 32),
    "no-cosmo": ("no-cosmo", 2400, 32),
    "text-action": ("text-action", 2400, 32),
    "smoke": ("tiny", 60, 16),
}


def make_config(preset: str, clip_cfg, tok, **overrides) -> StageOneConfig:
    """The preset's config with the tokenizer's vocabulary, special and digit
    ids, and `overrides` (e.g. max_narration_tokens) over the preset."""
    names = ["pad_id", "bos_id", "eos_id", "mask_id", "act_id", "img_start_id", "img_end_id", "state_start_id",
             "state_end_id", "prompt_id", "narr_id"]
    ids = {n: tok.token_to_id(t) for n, t in zip(names, SPECIAL_TOKENS)}
    digits = [tok.token_to_id(str(d)) for d in range(10)]
    if None in ids.values() or None in digits:
        raise SystemExit("the tokenizer lacks a special token or a digit; retrain it with python -m train.model.tokenizer")
    return StageOneConfig(clip=clip_cfg, vocab_size=tok.get_vocab_size(), digit_ids=digits, **ids,
                          **{**PRESETS[preset], **overrides}).validate()


def gather_states(sp: Split, frames: np.ndarray, cfg: StageOneConfig, has_state: np.ndarray | None = None):
    """frames (b, S) global indices (-1 = none) -> feats (b, S, K, Cv) f32,
    actions (b, S, ACTION_DIM); `has_state` (b,) False drops the robot state."""
    f = torch.from_numpy(np.maximum(frames, 0))
    feats = sp.feats[f].float()
    b, s = frames.shape
    hs = None if has_state is None else torch.from_numpy(np.repeat(has_state, s))
    acts = action_vector(sp.boxes[f].reshape(b * s, N_BOXES, 4), sp.present[f].reshape(b * s, N_BOXES),
                         sp.ee[f].reshape(b * s, 3), sp.grip[f].reshape(b * s), cfg, hs).reshape(b, s, ACTION_DIM)
    return feats, acts


def tail_and_targets(cfg: StageOneConfig, prefix: torch.Tensor, narr: list, digits: torch.Tensor | None):
    """Full ids (b, max_seq), LM targets (b, max_seq) (-100 = ignored) and the
    input position of each row's output <ACT>."""
    b = prefix.shape[0]
    ids = torch.full((b, cfg.max_seq), cfg.pad_id, dtype=torch.long)
    ids[:, : prefix.shape[1]] = prefix
    tgt = torch.full((b, cfg.max_seq), -100, dtype=torch.long)
    act_pos = torch.zeros(b, dtype=torch.long)
    s0 = cfg.narr_start + 1
    digit_ids = torch.tensor(cfg.digit_ids)
    for r, n_ids in enumerate(narr):
        n = len(n_ids)
        ids[r, s0:s0 + n] = torch.tensor(n_ids, dtype=torch.long)
        ids[r, s0 + n] = cfg.act_id
        act_pos[r] = s0 + n
        last = s0 + n
        if digits is not None:
            ids[r, s0 + n + 1: s0 + n + 1 + TEXT_DIGITS] = digit_ids[digits[r]]
            last += TEXT_DIGITS
        tgt[r, cfg.narr_start:last] = ids[r, cfg.narr_start + 1:last + 1]
    return ids, tgt, act_pos


def step_loss(model: StageOne, sp: Split, cfg, prompts, frames, vis_masked, act_masked, actions_override,
              digits_override, target_frames, lambda2: float, has_state=None, teacher: StageOne | None = None,
              kd: list | None = None):
    """One rollout step. Returns (lang loss, act loss, the predicted action
    vector or None, predicted digits (b, 8) or None). With a `teacher` (the
    same layout and width), appends to `kd` the distillation terms of this
    step: KL(teacher || model) of the next-token distributions over the
    narration and <ACT> targets, and the mean squared difference of the
    hidden states at the narration and <ACT> positions (what Stage II reads
    as T_A and the action embedding)."""
    feats, acts = gather_states(sp, frames, cfg, has_state)
    # the split's pooling, the teacher's (StageOne.embed pools them to a coarser student's); the teacher's own
    # Φ_V features where the student reads another's
    t_feats = feats if sp.teacher_feats is None else sp.teacher_feats[torch.from_numpy(np.maximum(frames, 0))].float()
    if actions_override is not None:
        for s, a in actions_override.items():
            acts[:, s] = a
    tf = torch.from_numpy(target_frames)
    text = cfg.action_mode == "text"
    digits_in = None
    if text:
        digits_in = box_digits(sp.boxes[torch.from_numpy(np.maximum(frames, 0))][:, :, 0])  # (b, S, 8)
        for s, d in (digits_override or {}).items():
            digits_in[:, s] = d
    prefix = prefix_ids(cfg, prompts, digits_in, torch.from_numpy(act_masked))
    narr = [sp.narr_ids[int(t)] for t in target_frames]
    ids, tgt, act_pos = tail_and_targets(cfg, prefix, narr, box_digits(sp.boxes[tf, 0]) if text else None)
    logits, h = model(ids, feats, torch.from_numpy(vis_masked), acts, torch.from_numpy(act_masked))
    lang = F.cross_entropy(logits.flatten(0, 1), tgt.flatten(), ignore_index=-100)
    b = ids.shape[0]
    if teacher is not None:
        tc = teacher.cfg
        t_ids, t_tgt, t_act = ids, tgt, act_pos
        if tc.narr_start != cfg.narr_start:  # a student with fewer vision tokens: the teacher's own layout
            t_prefix = prefix_ids(tc, prompts, digits_in, torch.from_numpy(act_masked))
            t_ids, t_tgt, t_act = tail_and_targets(tc, t_prefix, narr, box_digits(sp.boxes[tf, 0]) if text else None)
        with torch.no_grad():
            t_logits, t_h = teacher(t_ids, t_feats, torch.from_numpy(vis_masked), acts, torch.from_numpy(act_masked))
        # narr_start .. the last target: the narration positions and the <ACT>, the same rows in both layouts
        on, t_on = tgt != -100, t_tgt != -100
        kl = F.kl_div(logits[on].log_softmax(-1), t_logits[t_on].log_softmax(-1), log_target=True, reduction="batchmean")
        hid = torch.zeros(b, ids.shape[1], dtype=torch.bool)
        t_hid = torch.zeros(b, t_ids.shape[1], dtype=torch.bool)
        for r in range(b):
            hid[r, cfg.narr_start + 1: act_pos[r] + 1] = True
            t_hid[r, tc.narr_start + 1: t_act[r] + 1] = True
        kd.append((kl, F.mse_loss(h[hid], t_h[t_hid])))
    if text:
        digit_ids = torch.tensor(cfg.digit_ids)
        pos = act_pos[:, None] + torch.arange(TEXT_DIGITS)[None]
        dl = logits[torch.arange(b)[:, None], pos][..., digit_ids]  # (b, 8, 10)
        return lang, torch.zeros(()), None, dl.argmax(-1)
    raw = model.decode(h[torch.arange(b), act_pos], dec_inputs(acts, torch.from_numpy(act_masked)))
    last = cfg.states - 1
    pred = decode_action(raw, cfg, acts[:, last], ~torch.from_numpy(act_masked[:, last]))
    gt = acts_target(sp, tf, cfg)
    pb = pred[:, : 4 * N_BOXES].reshape(b, N_BOXES, 4)
    present = sp.present[tf]
    act = action_loss(pb, sp.boxes[tf], present, pred[:, 5 * N_BOXES: 5 * N_BOXES + 4],
                      gt[:, 5 * N_BOXES: 5 * N_BOXES + 4], lambda2)
    act = act + F.binary_cross_entropy_with_logits(presence_logits(raw), present.float())
    return lang, act, pred, None


def acts_target(sp: Split, tf: torch.Tensor, cfg) -> torch.Tensor:
    return action_vector(sp.boxes[tf], sp.present[tf], sp.ee[tf], sp.grip[tf], cfg)


def cosmo_step(model: StageOne, sp: Split, widx: np.ndarray, rng: np.random.Generator, lambda1=LAMBDA1,
               lambda2=LAMBDA2, teacher: StageOne | None = None, kd: list | None = None):
    """L_CoSMo on a batch of windows (Algorithm 1's Stage I loop); with a
    `teacher`, each step's distillation terms are appended to `kd`. Under
    torchrun `widx` is the global batch: every rank draws its random masks
    and computes the loss of its rows (`ddp.shard`)."""
    cfg = model.cfg
    b = len(widx)
    no_boxes = rng.random(b) < P_NO_BOXES
    masked = rng.random(b) < P_MASK_T0
    f2_masked = rng.random(b) >= P_FRAME_STEP2
    has_state = rng.random(b) >= P_NO_STATE
    widx, no_boxes, masked, f2_masked, has_state = (ddp.shard(x) for x in (widx, no_boxes, masked, f2_masked, has_state))
    W = sp.windows[widx]
    b = len(W)
    prompts = [sp.prompt_ids[e] for e in W[:, 0]]
    mask_t0 = (W[:, 1] < 0) | masked
    no = np.zeros(b, dtype=bool)
    if cfg.states == 2:
        fr1, vm1, am1 = np.stack([W[:, 1], W[:, 2]], 1), np.stack([mask_t0, no], 1), np.stack([mask_t0 | no_boxes, no_boxes], 1)
        fr2, vm2, am2 = np.stack([W[:, 2], W[:, 3]], 1), np.stack([no, f2_masked], 1), np.stack([no_boxes, no], 1)
        s_hat = 1
    else:
        fr1, vm1, am1 = W[:, 2:3], no[:, None], no_boxes[:, None]
        fr2, vm2, am2 = W[:, 3:4], f2_masked[:, None], no[:, None]
        s_hat = 0
    lang1, act1, pred1, dig1 = step_loss(model, sp, cfg, prompts, fr1, vm1, am1, None, None, W[:, 3], lambda2, has_state, teacher, kd)
    over = None if pred1 is None else {s_hat: pred1}
    dover = None if dig1 is None else {s_hat: dig1}
    lang2, act2, _, _ = step_loss(model, sp, cfg, prompts, fr2, vm2, am2, over, dover, W[:, 4], lambda2, has_state, teacher, kd)
    loss = cosmo_loss(lang1, act1, lang2, act2, lambda1)
    return loss, {"lang1": lang1.item(), "act1": act1.item(), "lang2": lang2.item(), "act2": act2.item()}


# what --init may change: a longer narration (new position rows, the old ones kept)
GROWABLE = ("max_narration_tokens",)


def init_from(model: StageOne, path: Path) -> str:
    """Loads a Stage I file's weights into `model`, which must have its config
    and vision encoder (the run's CLIP), except that `model` may allow longer
    narrations (`GROWABLE`): the file's position embeddings fill the first
    rows, the new rows keep their fresh initialization. -> its SHA-256."""
    import hashlib

    from train.io.weights import load_weights

    state, cfg = load_weights(path, "stage1")
    theirs = StageOneConfig.from_dict(cfg)
    if replace(theirs, **{k: getattr(model.cfg, k) for k in GROWABLE}) != model.cfg or \
            theirs.max_narration_tokens > model.cfg.max_narration_tokens:
        raise SystemExit(f"--init {path}: its Stage I has another config than --config with this CLIP and tokenizer "
                         f"(only a longer --narration-tokens may differ)")
    own = model.vision.state_dict()
    if any(not torch.equal(state[f"vision.{k}"], v) for k, v in own.items()):
        raise SystemExit(f"--init {path}: its vision encoder is not --clip's")
    pe = model.pos_embed.detach().clone()
    pe[: len(state["pos_embed"])] = state["pos_embed"]
    model.load_state_dict({**state, "pos_embed": pe})
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="base", choices=sorted(RUN_PRESETS))
    p.add_argument("--data", type=Path, default=None, help="dataset dir (default $EGOPM_DATA or ~/.cache/egopm/data)")
    p.add_argument("--clip", type=Path, default=ROOT / "assets/clip.safetensors")
    p.add_argument("--train-split", default="train")
    p.add_argument("--eval-split", default="test")
    add_run_args(p, ckpt_every=100)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-windows", type=int, default=512, help="--eval-split windows to evaluate at the end (0 = all)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this Stage I file's weights (the same config, or a shorter narration)")
    p.add_argument("--narration-tokens", type=int, default=None,
                   help="the longest narration in tokens (default the preset's: 12 for base; longer narrations are cut)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    ddp.init()
    preset, steps, bsz = RUN_PRESETS[a.config]
    steps = a.steps or steps
    bsz = a.batch or bsz
    data = a.data or default_data()
    out = a.out or cache_dir() / "runs" / f"stage1-{a.config}"
    export = a.export or (ROOT / "assets/stage1.safetensors" if a.config == "base" else out / "stage1.safetensors")

    tok = load_tokenizer(a.tokenizer)
    vision, clip_cfg, clip_sha = load_vision(a.clip)
    cfg = make_config(preset, clip_cfg, tok, **({} if a.narration_tokens is None else
                                                 {"max_narration_tokens": a.narration_tokens}))
    ds = Dataset(data)
    t0 = time.time()
    with ddp.rank_zero_first():  # rank 0 fills the feature cache
        train_sp = Split(ds, a.train_split, vision, cfg, tok, clip_sha, log=log)
        eval_sp = Split(ds, a.eval_split, vision, cfg, tok, clip_sha, log=log)
    log(f"data {data}: {len(train_sp.windows)} {a.train_split} windows, {len(eval_sp.windows)} {a.eval_split} "
        f"windows ({time.time() - t0:.1f}s)")

    torch.manual_seed(a.seed)
    model = StageOne(cfg)
    model.vision.load_state_dict(vision.state_dict())
    run_args = {"steps": steps, "batch": bsz, "lr": a.lr, "seed": a.seed, "data": str(data),
                "train_split": a.train_split, "clip_sha256": clip_sha}
    if a.init is not None:
        run_args["init"] = init_from(model, a.init)
    trainable = [x for x in model.parameters() if x.requires_grad]
    cols = ["step", "loss", "lang1", "act1", "lang2", "act2", "lr"]
    run, rng = seeded_run(out, model, trainable, a.seed, steps=steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=cols, log=log)
    n_train = sum(x.numel() for x in trainable)
    log(f"stage1-{a.config}: {n_train / 1e6:.2f}M trainable parameters (+{sum(x.numel() for x in model.vision.parameters()) / 1e6:.2f}M frozen Φ_V), "
        f"sequence {cfg.max_seq}, {steps} steps of {bsz}")
    model.train()
    ema = None
    while not run.done:
        loss, parts = cosmo_step(model, train_sp, train_sp.sample(rng, bsz), rng)
        lr = run.update(loss)
        v = ddp.mean(loss).item()
        ema = v if ema is None else 0.95 * ema + 0.05 * v
        run.record(f"{v:.5f}", *(f"{parts[k]:.5f}" for k in cols[2:6]), f"{lr:.6f}")
        if run.step % 10 == 0 or run.done:
            run.progress(f"loss {ema:.4f} (lang {parts['lang1']:.3f}/{parts['lang2']:.3f} act "
                         f"{parts['act1']:.3f}/{parts['act2']:.3f}) lr {lr:.2e}")
        run.maybe_save(a.ckpt_every)
    run.close()
    if not run.main:
        return 0
    model.eval()
    save_weights(export, model, "stage1", cfg.to_json())
    res = evaluate(model, eval_sp, a.eval_windows or None)
    res["config"], res["split"] = a.config, a.eval_split
    (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
    log(f"exported {export}; {a.eval_split} ({res['windows']} windows): " +
        ", ".join(f"{k} {v:.3f}" for k, v in res.items() if isinstance(v, float)))
    return 0


if __name__ == "__main__":
    sys.exit(ddp.run(main))
