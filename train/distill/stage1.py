"""The student's Stage I: the teacher's width (Stage II reads its hidden
states and action embeddings, so they stay comparable), half its layers
(started from teacher blocks `STAGE1_LAYERS`), optionally a shorter prefix
(a coarser `--vision-pool`, the prompt's padding masked), optionally a
smaller Φ_V (`--vision F`: the vision part's CLIP file; the student reads
its features, the teacher its own); Φ_V, the token embeddings and the
action encoder frozen. Loss: L_CoSMo on the data plus, at every narration
and <ACT> target, KL(teacher || student) of the next-token distribution and
the squared difference of the hidden states.

    python -m train.distill stage1 [--vision-pool 4 --mask-prompt-pad] [--vision F] [--stage1-layers 0 3] [--out DIR]
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from train import ddp
from train.data import Dataset
from train.distill.common import add_common_args, finish, prepare, runs_dir
from train.io.weights import load_module
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split, load_vision
from train.model.stage1.train import cosmo_step
from train.model.tokenizer import load as load_tokenizer
from train.runs import log, seeded_run

STAGE1_LAYERS = [0, 3]  # teacher blocks the student's start from
KD_WEIGHT = 1.0
HIDDEN_WEIGHT = 1.0


def add_args(p) -> None:
    add_common_args(p)
    p.add_argument("--stage1-layers", type=int, nargs="+", default=None,
                   help=f"the teacher blocks the student's start from (its depth; default {STAGE1_LAYERS})")
    p.add_argument("--vision-pool", type=int, default=None,
                   help="the student's pooling of Φ_V's patch grid (the teacher's: 2, 17 tokens a frame; 4: 5)")
    p.add_argument("--vision", type=Path, default=None,
                   help="the student's Φ_V: a CLIP file from the vision part (default: the teacher's Φ_V)")
    p.add_argument("--mask-prompt-pad", action="store_true",
                   help="the prompt's [PAD]s are no position's keys, so inference leaves them out")


def layout_map(src: StageOneConfig, dst: StageOneConfig) -> list[list[int]]:
    """For each position of `dst`'s sequence the positions of `src`'s that
    hold the same thing (the same layout but for the vision tokens per
    state: a pooled token maps to the finer tokens it averages), to start a
    student's positional embeddings from the teacher's."""
    if (src.states, src.action_mode, src.max_prompt_tokens, src.out_len) != (dst.states, dst.action_mode,
                                                                             dst.max_prompt_tokens, dst.out_len):
        raise ValueError("the layouts differ in more than the vision tokens")
    gs, gd = (c.clip.image_size // c.clip.patch_size // c.vision_pool for c in (src, dst))
    if gs % gd:
        raise ValueError(f"a {gd}x{gd} token grid does not pool a {gs}x{gs} one")
    f = gs // gd
    out = [[0]]
    for s in range(dst.states):
        b_s, b_d = 1 + s * src.state_len, 1 + s * dst.state_len
        out += [[b_s], [b_s + 1], [vision_slot(src, s)]]  # <STATE>, <IMG>, the class token
        for j in range(gd * gd):
            gy, gx = divmod(j, gd)
            out.append([vision_slot(src, s) + 1 + (gy * f + dy) * gs + gx * f + dx for dy in range(f) for dx in range(f)])
        rest = dst.state_len - 2 - dst.vision_tokens  # </IMG>, <ACT> (and digits), </STATE>
        e_s = vision_slot(src, s) + src.vision_tokens
        out += [[e_s + o] for o in range(rest)]
        assert len(out) == b_d + dst.state_len
    p_s, p_d = 1 + src.states * src.state_len, 1 + dst.states * dst.state_len
    out += [[p_s + o] for o in range(dst.max_seq - p_d)]
    return out


def vision_slot(cfg: StageOneConfig, s: int) -> int:
    return 1 + s * cfg.state_len + 2


def student_stage1(teacher: StageOne, layers: list[int], changes: dict | None = None, vision=None) -> StageOne:
    """The teacher's config with `layers` of its blocks and `changes` (a
    coarser `vision_pool`, `mask_prompt_pad`), started from its weights (the
    positional embeddings through `layout_map`); with `vision` (a
    VisionEncoder) that Φ_V and its config in place of the teacher's."""
    d = {**json.loads(teacher.cfg.to_json()), "layers": len(layers), **(changes or {})}
    if vision is not None:
        d["clip"] = json.loads(vision.cfg.to_json())
    cfg = StageOneConfig.from_dict(d)
    s = StageOne(cfg)
    own = s.state_dict()
    src = teacher.state_dict()
    if vision is not None:
        src = {**src, **{f"vision.{k}": v for k, v in vision.state_dict().items()}}
    for k in own:
        if k.startswith("blocks."):
            i, rest = k.split(".", 2)[1:]
            own[k] = src[f"blocks.{layers[int(i)]}.{rest}"].clone()
        elif k == "pos_embed":
            own[k] = torch.stack([src[k][ix].mean(0) for ix in layout_map(teacher.cfg, cfg)])
        else:
            own[k] = src[k].clone()
    s.load_state_dict(own)
    for m in (s.vision, s.token_embed, s.act_enc):
        for p in m.parameters():
            p.requires_grad_(False)
    return s


def student_split(ds: Dataset, split: str, teacher: StageOne, t_sha: str, vision=None, v_sha: str | None = None,
                  tok=None) -> Split:
    """The split at the teacher's pooling with the student's features: the
    teacher's Φ_V (`vision` None), or `vision`'s, with the teacher's own
    features beside them (`Split.teacher_feats`) for the teacher's terms."""
    t_sp = Split(ds, split, teacher.vision, teacher.cfg, tok, t_sha, log=log)
    if vision is None:
        return t_sp
    sp = Split(ds, split, vision, teacher.cfg, tok, v_sha, log=log)
    sp.teacher_feats = t_sp.feats
    return sp


def run(a) -> int:
    prepare(a, 3000, 24, 3e-4)
    tok = load_tokenizer(a.tokenizer)
    teacher, t_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    layers = a.stage1_layers or (STAGE1_LAYERS if teacher.cfg.layers >= 4
                                 else [0, teacher.cfg.layers - 1][: max(1, teacher.cfg.layers // 2)])
    if any(not 0 <= i < teacher.cfg.layers for i in layers):
        raise SystemExit(f"--stage1-layers {layers}: the teacher has blocks 0..{teacher.cfg.layers - 1}")
    changes = {}
    if a.vision_pool:
        changes["vision_pool"] = a.vision_pool
    if a.mask_prompt_pad:
        changes["mask_prompt_pad"] = True
    vision = v_sha = None
    if a.vision is not None:
        vision, v_cfg, v_sha = load_vision(a.vision)
        tc = teacher.cfg.clip
        if (v_cfg.image_size, v_cfg.patch_size, v_cfg.vision_width) != (tc.image_size, tc.patch_size, tc.vision_width):
            raise SystemExit(f"{a.vision}: its Φ_V reads {v_cfg.image_size}x{v_cfg.image_size} frames in "
                             f"{v_cfg.patch_size}-pixel patches into width {v_cfg.vision_width}, the teacher's "
                             f"{tc.image_size}, {tc.patch_size} and {tc.vision_width} (the splits pool on its grid)")
    model = student_stage1(teacher, layers, changes, vision)
    cfg = model.cfg
    ds = Dataset(a.data)
    with ddp.rank_zero_first():
        sp = student_split(ds, a.train_split, teacher, t_sha, vision, v_sha, tok)
    out = a.out or runs_dir("stage1", a.smoke)
    trainable = [x for x in model.parameters() if x.requires_grad]
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": t_sha, "layers": layers,
                "kd": KD_WEIGHT, "hidden": HIDDEN_WEIGHT, **({"changes": changes} if changes else {}),
                **({"vision": v_sha} if v_sha else {})}
    cols = ["step", "loss", "cosmo", "kl", "hidden", "lr"]
    run, rng = seeded_run(out, model, trainable, a.seed, steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=cols, log=log)
    log(f"student stage1: {cfg.layers} layers of width {cfg.width} (teacher {teacher.cfg.layers}), "
        f"{cfg.narr_start + 1} prefix positions (teacher {teacher.cfg.narr_start + 1}"
        f"{', less the prompt padding' if cfg.mask_prompt_pad else ''}), "
        f"{sum(x.numel() for x in trainable) / 1e6:.2f}M trainable, {a.steps} steps of {a.batch}")
    model.train()
    while not run.done:
        kd: list = []
        cosmo, _ = cosmo_step(model, sp, sp.sample(rng, a.batch), rng, teacher=teacher, kd=kd)
        kl = sum(k for k, _ in kd)
        hid = sum(h for _, h in kd)
        loss = cosmo + KD_WEIGHT * kl + HIDDEN_WEIGHT * hid
        run.train_step(loss, f"{cosmo.item():.5f}", f"{kl.item():.5f}", f"{hid.item():.5f}", smoothing=0.95,
                       ckpt_every=a.ckpt_every,
                       note=f" (cosmo {cosmo.item():.3f} kl {kl.item():.3f} hidden {hid.item():.4f})")
    return finish(run, model, a.export or out / "stage1.safetensors", "stage1", cfg.to_json(), log)
