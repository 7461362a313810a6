"""The whole training recipe: every stage that made the shipped teachers
and student, from the dataset, in order, in one command.

    python -m train.recipe [STAGE ...] [--config full|smoke|joint|joint-smoke] [--out DIR] [--nproc N] [--egopm CMD | --no-egopm]
    python -m train.recipe --list            # the stages and their commands
    bash scripts/train.sh [STAGE ...] [...]   # the same, after scripts/setup.sh

Each stage is one of the trainers (`python -m train.model...`, `python -m
train.distill ...`) with the options the shipped run used, its outputs in
its own directory under --out (default $EGOPM_CACHE/runs/recipe for
`full`). A stage whose outputs exist is skipped; an interrupted one
resumes from its checkpoint when rerun (the trainers' own resume). Each
stage's result is evaluated on the val split (`train.eval.*`, or the
trainer's own evaluation at the end) and the run report
(`report.md`, `report.json` under --out) is rewritten after every stage;
the test split is for the final figures only (`egopm eval`, the
`test-eval` stage). With `--nproc N` (or `--launcher "torchrun ..."` for
several machines) the trainers run under torchrun, data-parallel.

Configs: `joint` (and `joint-smoke`), the joint chain of both domains (`plan_joint`,
docs/TRAINING.md "The joint chain"); `full`, the shipped recipe on the dataset of docs/DATA.md (the
times README and docs/RESULTS.md state for its stages on the 2-core
development machine add up to about 7.4 hours, without the eight
composite-decoder rounds whose times are not recorded), and `smoke`, every stage for a few steps on the
tiny configs and the committed subset (assets/episodes, the test split
standing in for train and val), a few minutes. Stages marked optional
(README's first ε teacher, and copying the results into assets/) run
only when named. The two stages that need the Rust CLI (`quantize`,
`test-eval`) are skipped with --no-egopm (or EGOPM_BIN=none).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from train import ROOT, cache_dir
from train.data import default_data


@dataclass
class Stage:
    """One step of the recipe: a command and what it leaves behind."""

    name: str
    what: str  # one line: what it makes
    argv: list  # python -m argv (a trainer or tool), or the egopm CLI's argv when `egopm`
    outputs: list  # files whose presence means done
    steps: int = 0  # training steps (for the ETA where no time is stated)
    minutes: float | None = None  # the time README / docs/RESULTS.md state for it on the 2-core machine (full)
    trainer: bool = True  # runs under torchrun with --nproc
    val: tuple | None = None  # ("file", path) of the trainer's own evaluation, or ("cmd", argv, path)
    egopm: bool = False  # needs the Rust CLI
    optional: bool = False  # only when named


@dataclass
class Config:
    """What differs between the shipped recipe and its smoke run."""

    name: str
    data: Path
    train: str  # the splits: train on, evaluate each stage on, report on
    val: str
    test: str
    smoke: bool
    val_windows: int  # windows of the val split a Stage II evaluation draws
    steps: dict = field(default_factory=dict)  # a stage's steps where the smoke run shortens them
    ego: Path | None = None  # the ego-hand dataset beside `data` (the 128x128 autoencoder trains on both domains)
    joint: bool = False  # the joint chain (`plan_joint`): one model for both domains, the generative Stage II


def steps(cfg: Config, n: int) -> int:
    return cfg.steps.get("all", n) if cfg.smoke else n


def plan(cfg: Config, R: Path) -> list[Stage]:
    """The stages, in order (R: the run directory)."""
    if cfg.joint:
        return plan_joint(cfg, R)
    D = ["--data", str(cfg.data)]
    T = R / "tokenizer/tokenizer.json"
    tok = ["--tokenizer", str(T)]
    s = lambda n: str(steps(cfg, n))
    b = lambda n: str(cfg.steps.get("batch", n) if cfg.smoke else n)
    split = ["--train-split", cfg.train]
    ev = ["--eval-split", cfg.val]
    f = lambda stage, name: str(R / stage / name)
    clip, stage1 = f("clip", "clip.safetensors"), f("stage1", "stage1.safetensors")
    vae = {k: f(k, "vae.safetensors") for k in ("vae-base", "vae-sharp", "vae-gan", "vae-gan2")}
    x0 = f("stage2-x0", "stage2.safetensors")
    s1_student, s1_p4m = f("student-stage1", "stage1.safetensors"), f("student-stage1-p4m", "stage1.safetensors")
    unet_r2 = f("student-unet-r2", "stage2.safetensors")
    dec = (["8", "8", "0"], ["4", "8", "0"]) if cfg.smoke else (["64", "32", "0"], ["32", "32", "0"])
    traj = ["--trajectories", "6"] if cfg.smoke else []
    vw = str(cfg.val_windows)

    def stage2_val(stage1: str, stage2: str, decoder: str | None = None, at: int | None = None, name: str = "val"):
        argv = ["train.eval.stage2", "--stage1", stage1, "--stage2", stage2, *D, "--split", cfg.val, "--windows", vw,
                *tok, *(["--decoder", decoder] if decoder else []), *(["--steps", str(at)] if at else [])]
        return "cmd", argv, None

    def stage1_val(weights: str):
        return "cmd", ["train.eval.stage1", "--weights", weights, *D, "--split", cfg.val, *tok,
                       "--windows", "16" if cfg.smoke else "512"], None

    out = []
    add = lambda *a, **k: out.append(Stage(*a, **k))
    add("tokenizer", "the byte-level BPE tokenizer (assets/tokenizer.json)",
        ["train.model.tokenizer", "--manifest", str(cfg.data / "manifest.json"), "--out", str(T),
         "--fixtures", f("tokenizer", "tokenizer_cases.json")], [str(T)], trainer=False, val=("tokenizer",))
    add("clip", "the small CLIP, Φ_V and ψ (assets/clip.safetensors)",
        ["train.model.clip_train", "--config", "tiny" if cfg.smoke else "base", "--steps", s(1500),
         "--batch", b(128), *D, *split, *ev, *tok, "--out", f("clip", ""), "--export", clip], [clip],
        steps=1500, minutes=25, val=("file", f("clip", "zero_shot.json")))
    add("stage1", "the Stage I teacher (assets/stage1.safetensors)",
        ["train.model.stage1.train", "--config", "smoke" if cfg.smoke else "base", "--steps", s(2400),
         "--batch", b(32), "--clip", clip, *D, *split, *ev, "--eval-windows", "16" if cfg.smoke else "512", *tok,
         "--out", f("stage1", ""),
         "--export", stage1], [stage1], steps=2400, minutes=45, val=("file", f("stage1", "eval.json")))
    add("blind", "the blind baseline (assets/blind.safetensors)",
        ["train.model.stage1.blind", "--steps", s(4000), "--batch", b(256), "--clip", clip, *D, *split, *ev, *tok,
         "--out", f("blind", ""), "--export", f("blind", "blind.safetensors")], [f("blind", "blind.safetensors")],
        steps=4000, minutes=0.5, val=("file", f("blind", "eval.json")))
    vae_preset = ["--config", "smoke" if cfg.smoke else "base"]
    for name, init, extra, n, mins, what in [
            ("vae-base", None, [], 1500, 41, "run 1: L1 + MSE + KL"),
            ("vae-sharp", "vae-base", ["--grad", "1.0", "--lr", "3e-4"], 2000, 60, "run 2: + the image-gradient loss"),
            ("vae-gan", "vae-sharp", ["--decoder-only", "--grad", "1.0", "--adv", "0.5", "--lr", "1e-4", "--batch", b(16)],
             1000, 15, "run 3: the decoder against a patch discriminator"),
            ("vae-gan2", "vae-gan", ["--decoder-only", "--grad", "1.0", "--adv", "2", "--lr", "1e-4", "--batch", b(16)],
             600, 8, "run 4: the shipped VAE (assets/vae.safetensors)")]:
        batch = [] if "--batch" in extra else ["--batch", b(32)]
        add(name, f"the VAE, {what}",
            ["train.model.stage2.vae_train", *vae_preset, *(["--init", f(init, "")] if init else []), *extra, *batch,
             "--steps", s(n), *D, *split, *ev, "--out", f(name, ""), "--export", vae[name]], [vae[name]],
            steps=n, minutes=mins, val=("file", f(name, "eval.json")))
    s2 = ["train.model.stage2.train", "--stage1", stage1, "--clip", clip, *D, *split, *tok, *ev, "--eval-windows", vw]
    maps = ["--config", "smoke" if cfg.smoke else "maps"]
    for name, extra, n, mins, what, optional in [
            ("stage2-base", ["--config", "smoke" if cfg.smoke else "base", "--vae", vae["vae-base"]], 3000, 70,
             "README's first Stage II (ε), on VAE run 1", True),
            ("stage2-maps", [*maps, "--vae", vae["vae-sharp"], "--init", f("stage2-base", ""), "--lr", "3e-4"], 2400, 45,
             "README's first teacher (ε, box maps)", True),
            ("stage2-regression", [*maps, "--vae", vae["vae-sharp"], "--regression"], 2400, 38,
             "the one-step regression baseline", False),
            ("stage2-x0", [*maps, "--vae", vae["vae-sharp"], "--prediction", "sample", "--init",
                           f("stage2-regression", ""), "--lr", "3e-4"], 1200, 20, "the x0 teacher (VAE run 2's decoder)",
             False)]:
        add(name, f"Stage II: {what}", [*s2, *extra, "--steps", s(n), "--batch", b(32), "--out", f(name, ""),
                                         "--export", f(name, "stage2.safetensors")],
            [f(name, "stage2.safetensors")], steps=n, minutes=mins, val=("file", f(name, "eval.json")),
            optional=optional)
    teacher = f("teacher", "stage2.safetensors")
    add("teacher", "the shipped Stage II teacher: the x0 teacher with VAE run 4's decoder (assets/stage2.safetensors)",
        ["train.distill", "assemble", "--out", f("stage2-x0", ""), "--decoder", vae["vae-gan2"], "--export", teacher],
        [teacher], trainer=False, val=stage2_val(stage1, teacher))
    # the generative Stage II (issue 21): the 128x128 autoencoder on both domains, the rectified-flow teacher
    hd = f("vae-hd", "vae.safetensors")
    parts = [str(cfg.data), *([str(cfg.ego)] if cfg.ego else [])]
    add("vae-hd", "the 128x128 autoencoder (8x down: 16x16x8 latents) on both domains, trained on 64x64 crops",
        ["train.model.stage2.vae_train", "--config", "hd-smoke" if cfg.smoke else "hd", "--data", *parts,
         *([] if cfg.smoke else ["--max-frames", "30000", "--crop", "64"]), "--grad", "1.0", "--lr", "1e-3",
         "--batch", b(24), "--steps", s(2000), *split, *ev, "--out", f("vae-hd", ""), "--export", hd], [hd],
        steps=2000, minutes=None, val=("file", f("vae-hd", "eval.json")))
    flow = f("teacher-flow", "stage2.safetensors")
    add("teacher-flow", "the generative Stage II teacher: rectified flow on the 128x128 latents, classifier-free "
        "guidance (text and action dropped 10% each), from the x0 teacher's conditioner and UNet",
        [*s2, *maps, "--vae", hd, "--prediction", "flow", "--drop-text", "0.1", "--drop-action", "0.1",
         "--init", teacher, "--lr", "3e-4", "--steps", s(3000), "--batch", b(32), "--out", f("teacher-flow", ""),
         "--export", flow], [flow], steps=3000, val=("file", f("teacher-flow", "eval.json")))
    d = ["--stage1", stage1, *D, *split, *tok]
    add("student-stage1", "Stage I student: 2 of the 4 layers (what the small UNet is distilled with)",
        ["train.distill", "stage1", *d, "--steps", s(3000), "--batch", b(24), "--out", f("student-stage1", "")],
        [s1_student], steps=3000, minutes=33, val=stage1_val(s1_student))
    add("student-stage1-p4m", "the shipped Stage I student: 2 layers, 5 vision tokens a frame, the prompt's padding masked",
        ["train.distill", "stage1", *d, "--vision-pool", "4", "--mask-prompt-pad", "--steps", s(3000), "--batch", b(24),
         "--out", f("student-stage1-p4m", "")], [s1_p4m], steps=3000, minutes=35, val=stage1_val(s1_p4m))
    unet = ["train.distill", "stage2", "--to", "1", "--unet", "small", *d, "--student-stage1", s1_student,
            "--stage2", x0, "--vae", vae["vae-sharp"], "--batch", b(24)]
    r1 = f("student-unet", "stage2.safetensors")
    add("student-unet", "the small UNet distilled from the x0 teacher for one step, round 1",
        [*unet, "--steps", s(2400), "--out", f("student-unet", "")], [r1], steps=2400, minutes=30,
        val=stage2_val(s1_student, r1))
    add("student-unet-r2", "the small UNet, round 2 (shipped)",
        [*unet, "--init-student", r1, "--steps", s(2400), "--lr", "2.5e-4", "--out", f("student-unet-r2", "")],
        [unet_r2], steps=2400, minutes=34, val=stage2_val(s1_student, unet_r2))
    dd = ["train.distill", "decoder", *d, *traj, "--batch", b(24)]
    for name, stage2, vae_f, extra, n, lr, mins, pair in [
            ("student-decoder", x0, vae["vae-sharp"], [], 1500, None, 10, (stage1, x0, 1)),
            ("student-decoder-x0", x0, vae["vae-sharp"], ["--predicted", "0.5", "--init-decoder",
                                                         f("student-decoder", "vae.safetensors")], 800, "3e-4", 5,
             (stage1, x0, 1)),
            ("student-decoder-x0b", x0, vae["vae-sharp"], ["--predicted", "0.9", "--init-decoder",
                                                          f("student-decoder-x0", "vae.safetensors")], 1200, "3e-4", 14,
             (stage1, x0, 1)),
            ("student-decoder-small", unet_r2, vae["vae-sharp"], ["--predicted", "0.9", "--init-decoder",
                                                                  f("student-decoder-x0b", "vae.safetensors")],
             1200, "3e-4", 13, (s1_student, unet_r2, None))]:
        add(name, "the student's decoder" + (" on its teacher's predicted frames" if extra else ""),
            [*dd, "--stage2", stage2, "--vae", vae_f, "--dec-channels", *dec[0], *extra, "--steps", s(n),
             *(["--lr", lr] if lr else []), "--out", f(name, "")], [f(name, "vae.safetensors")], steps=n, minutes=mins,
            val=stage2_val(pair[0], pair[1], f(name, "vae.safetensors"), pair[2]))
    pair = f("student-unet-r2", "student-stage2.safetensors")
    add("student-pair", "the small UNet with its own decoder (the student before the composite decoder)",
        ["train.distill", "assemble", "--out", f("student-unet-r2", ""), "--to", "1", "--decoder",
         f("student-decoder-small", "vae.safetensors"), "--export", pair], [pair], trainer=False,
        val=stage2_val(s1_p4m, pair))
    g = f("student-unet-r2", "teacher-dec-stage2.safetensors")
    add("student-teacher-decoder", "the small UNet with the shipped teacher's decoder (the composite rounds' teacher term)",
        ["train.distill", "assemble", "--out", f("student-unet-r2", ""), "--to", "1", "--decoder", vae["vae-gan2"],
         "--export", g], [g], trainer=False)
    comp = [*dd, "--stage2", g, "--vae", vae["vae-gan2"], "--predicted", "0.9", "--composite", "--frame-weight"]
    prev = pair
    rounds = [  # (channels, frame weight, adversarial weight, discriminator from round, init-slice, steps, lr, minutes)
        (0, "0.5", None, None, False, 1200, "3e-4", None), (0, "2", None, None, False, 1500, "2e-4", None),
        (0, "4", None, None, False, 2000, "2e-4", None), (0, "8", None, None, False, 2000, "2e-4", None),
        (0, "8", "0.3", None, False, 1200, "2e-4", None), (0, "8", "0.5", 5, False, 1200, "2e-4", None),
        (1, "8", None, None, True, 2000, "3e-4", None), (1, "8", "0.5", 6, False, 1200, "2e-4", None),
        (1, "8", "0.5", 8, False, 2000, "2e-4", 8), (1, "8", "0.6", 9, False, 2000, "2e-4", 8)]
    for k, (ch, fw, adv, disc, sl, n, lr, mins) in enumerate(rounds, 1):
        name = f"composite-{k}"
        extra = [*(["--adv", adv, "--disc-lr", "1e-4"] if adv else []),
                 *(["--disc", f(f"composite-{disc}", "disc.pt")] if disc else []), *(["--init-slice"] if sl else [])]
        add(name, f"the composite decoder, round {k} of 10" + (" (shipped)" if k == 10 else ""),
            [*comp, fw, "--dec-channels", *dec[ch], *extra, "--init-decoder", prev, "--steps", s(n), "--lr", lr,
             "--out", f(name, "")], [f(name, "vae.safetensors")], steps=n, minutes=mins,
            val=stage2_val(s1_p4m, unet_r2, f(name, "vae.safetensors")))
        prev = f(name, "vae.safetensors")
    st2 = f("student", "stage2-f32.safetensors")
    add("student-stage2", "the shipped Stage II student in f32: the small UNet with the round-10 composite decoder",
        ["train.distill", "assemble", "--out", f("student-unet-r2", ""), "--to", "1", "--decoder", prev, "--export", st2],
        [st2], trainer=False, val=stage2_val(s1_p4m, st2))
    q1, q2 = f("student", "stage1.safetensors"), f("student", "stage2.safetensors")
    add("quantize", "the shipped student, Q8_0 (assets/student/): `egopm quantize`",
        [["quantize", "--weights", s1_p4m, "--dtype", "q8_0", "--tokenizer", str(T), "--out", q1],
         ["quantize", "--weights", st2, "--dtype", "q8_0", "--tokenizer", str(T), "--out", q2]],
        [q1, q2], trainer=False, egopm=True)
    add("test-eval", "the final figures on the test split: `egopm eval stage1` and `egopm eval stage2`",
        [["eval", "stage1", *D, "--split", cfg.test, "--tokenizer", str(T), "--blind", f("blind", "blind.safetensors"),
          "--weights", f"teacher={stage1}", "--weights", f"student={q1}"],
         ["eval", "stage2", *D, "--split", cfg.test, "--tokenizer", str(T), "--clip", clip, "--stage1", q1,
          "--max-windows", "8" if cfg.smoke else "300", "--weights", f"teacher={teacher}@8",
          "--weights", f"student={q2}@1"]],
        [f("test-eval", "stage1.txt"), f("test-eval", "stage2.txt")], trainer=False, egopm=True)
    add("install", "copies the results over the shipped files in assets/ (then `egopm manifest`)",
        [], [], trainer=False, optional=True)
    return out


def plan_joint(cfg: Config, R: Path) -> list[Stage]:
    """The joint chain of issues 21 and 22 (docs/TRAINING.md, "The joint chain"), as far as its
    stages are settled: both domains joined, their tokenizer and CLIP, each domain's blind
    baseline, Stage I with whole narrations and its head round (first, so that its figures, which
    issue 22's bars read against the blind models, come while the autoencoder trains), the 128x128
    autoencoder and its adversarial decoder round, the rectified-flow teacher, and the student's
    encoder, Φ_V and Stage I (with its own head round). The guidance scales, the few-step student UNet and
    its decoder follow by hand until they are settled too."""
    sm = cfg.smoke
    s = lambda n: str(steps(cfg, n))
    b = lambda n: str(cfg.steps.get("batch", n) if sm else n)
    f = lambda stage, name: str(R / stage / name)
    J = R / "data-joint"
    parts = [str(cfg.data), str(cfg.ego)]
    D = ["--data", str(J)]
    T = R / "tokenizer/tokenizer.json"
    tok = ["--tokenizer", str(T)]
    split, ev = ["--train-split", cfg.train], ["--eval-split", cfg.val]
    clip = f("clip", "clip.safetensors")
    out = []
    add = lambda *a, **k: out.append(Stage(*a, **k))
    add("joint-data", "both domains as one dataset (a manifest naming the two; nothing copied)",
        ["train.data.joint", "--out", str(J), *parts], [str(J / "manifest.json")], trainer=False)
    add("tokenizer", "the tokenizer of both domains' texts",
        ["train.model.tokenizer", "--manifest", str(J / "manifest.json"), "--out", str(T),
         "--fixtures", f("tokenizer", "tokenizer_cases.json")], [str(T)], trainer=False)
    add("clip", "CLIP on both domains: Φ_V and ψ",
        ["train.model.clip_train", "--config", "tiny" if sm else "base", "--steps", s(1500), "--batch", b(128), *D,
         *split, *ev, *tok, "--out", f("clip", ""), "--export", clip], [clip], steps=1500,
        val=("file", f("clip", "zero_shot.json")))
    for name, data in (("metaworld", cfg.data), ("egohand", cfg.ego)):
        blind = f(f"blind-{name}", "blind.safetensors")
        add(f"blind-{name}", f"the blind box-only baseline of the {name} domain",
            ["train.model.stage1.blind", "--steps", s(4000), "--batch", b(256), "--clip", clip, "--data", str(data),
             *split, *ev, *tok, "--out", f(f"blind-{name}", ""), "--export", blind], [blind], steps=4000,
            val=("file", f(f"blind-{name}", "eval.json")))
    stage1, head = f("stage1", "stage1.safetensors"), f("stage1-head", "stage1.safetensors")
    add("stage1", "the Stage I teacher on both domains, whole narrations (32 tokens)",
        ["train.model.stage1.train", "--config", "smoke" if sm else "base", "--narration-tokens", "32",
         "--steps", s(8000), "--batch", b(32), "--clip", clip, *D, *split, *ev,
         "--eval-windows", "16" if sm else "512", *tok, "--out", f("stage1", ""), "--export", stage1], [stage1],
        steps=8000, val=("file", f("stage1", "eval.json")))
    rounds = ["--windows", "16", "--eval-windows", "8", "--epochs", "2"] if sm else ["--windows", "8000", "--epochs", "30"]
    head_a, pick = f("stage1-head-actions", "stage1.safetensors"), f("stage1-pick", "stage1.safetensors")
    add("stage1-head", "its action decoder refitted on the frozen <ACT> states (the head round)",
        ["train.model.stage1.head", "--stage1", stage1, "--clip", clip, *D, *tok, *split, *ev, *rounds,
         "--out", f("stage1-head", ""), "--export", head], [head], trainer=False,
        val=("file", f("stage1-head", "eval.json")))
    add("stage1-head-actions", "the head round with a decoder that also reads the input states' actions",
        ["train.model.stage1.head", "--stage1", stage1, "--clip", clip, *D, *tok, *split, *ev, *rounds,
         "--with-actions", "--out", f("stage1-head-actions", ""), "--export", head_a], [head_a], trainer=False,
        val=("file", f("stage1-head-actions", "eval.json")))
    add("stage1-pick", "the Stage I teacher: the better head round on val (Hand IoU, mean of t=2 and t=3)",
        ["train.pick", "--key", "best_iou_mean", "--file", "stage1.safetensors", "--out", f("stage1-pick", ""),
         f("stage1-head", ""), f("stage1-head-actions", "")], [pick], trainer=False,
        val=("file", f("stage1-pick", "eval.json")))
    crops = [] if sm else ["--max-frames", "30000", "--crop", "64"]
    hd, hd_gan = f("vae-hd-wide", "vae.safetensors"), f("vae-hd-gan", "vae.safetensors")
    add("vae-hd-wide", "the 128x128 autoencoder (8x down, 16 latent channels) on 64x64 crops of both domains",
        ["train.model.stage2.vae_train", "--config", "hd-smoke" if sm else "hd-wide", "--data", *parts, *crops,
         "--grad", "1.0", "--lr", "1e-3", "--batch", b(24), "--steps", s(9000), *split, *ev,
         "--out", f("vae-hd-wide", ""), "--export", hd], [hd], steps=9000, val=("file", f("vae-hd-wide", "eval.json")))
    add("vae-hd-gan", "its decoder against a patch discriminator (encoder, latents and scale kept): the teacher's VAE",
        ["train.model.stage2.vae_train", "--config", "hd-smoke" if sm else "hd-wide", "--data", *parts, *crops,
         "--init", f("vae-hd-wide", ""), "--decoder-only", "--grad", "1.0", "--adv", "0.5", "--lr", "1e-4",
         "--batch", b(16), "--steps", s(1500), *split, *ev, "--out", f("vae-hd-gan", ""), "--export", hd_gan],
        [hd_gan], steps=1500, val=("file", f("vae-hd-gan", "eval.json")))
    flow = f("teacher-flow", "stage2.safetensors")
    add("teacher-flow", "the generative Stage II teacher: rectified flow on the 128x128 latents, classifier-free "
        "guidance (text and action dropped 10% each), the loss weighted towards what changes",
        ["train.model.stage2.train", "--config", "smoke" if sm else "maps", *D, "--stage1", pick, "--vae", hd_gan,
         "--clip", clip, *tok, *split, *ev, "--eval-windows", str(cfg.val_windows), "--prediction", "flow",
         "--drop-text", "0.1", "--drop-action", "0.1", "--changed-weight", "1.0",
         *([] if sm else ["--init", str(ROOT / "assets/stage2.safetensors")]), "--lr", "3e-4", "--steps", s(6000),
         "--batch", b(32), "--out", f("teacher-flow", ""), "--export", flow], [flow], steps=6000,
        val=("file", f("teacher-flow", "eval.json")))
    guided = f("teacher-guidance", "stage2.safetensors")
    add("teacher-guidance", "its classifier-free guidance scales (action, text) chosen on val by the PSNR over what "
        "moves: the teacher",
        ["train.eval.guidance", "--stage1", pick, "--stage2", flow, *D, "--split", cfg.val, *tok,
         "--windows", "8" if sm else "256", *(["--action", "1", "2", "--text", "1", "2"] if sm else []),
         "--out", f("teacher-guidance", "")], [guided], trainer=False, val=("file", f("teacher-guidance", "grid.json")))
    enc = f("student-encoder", "vae.safetensors")
    add("student-encoder", "the student's encoder (the page's input): no convolution at full or half resolution",
        ["train.distill", "encoder", "--vae", hd_gan, *D, *split, *ev, "--enc-channels", *(["0", "0", "8", "8"] if sm else
                                                                                       ["0", "0", "16", "48"]),
         "--steps", s(2000), "--batch", b(32), "--out", f("student-encoder", "")], [enc], steps=2000,
        val=("file", f("student-encoder", "eval.json")))
    vision = f("student-vision", "clip.safetensors")
    add("student-vision", "the student's Φ_V: 1 of the teacher's vision blocks",
        ["train.distill", "vision", "--stage1", pick, "--clip", clip, *D, *split, *ev, "--vision-layers", "1",
         "--steps", s(3000), "--batch", b(64), "--out", f("student-vision", "")], [vision], steps=3000,
        val=("file", f("student-vision", "eval.json")))
    s1, s1_head = f("student-stage1", "stage1.safetensors"), f("student-stage1-head", "stage1.safetensors")
    add("student-stage1", "the Stage I student on that Φ_V: 2 layers, 5 vision tokens a frame, the prompt's padding masked",
        ["train.distill", "stage1", "--stage1", pick, "--vision", vision, "--vision-pool", "4", "--mask-prompt-pad",
         *D, *split, *tok, "--steps", s(3000), "--batch", b(24), "--out", f("student-stage1", "")], [s1], steps=3000)
    add("student-stage1-head", "the Stage I student's head round",
        ["train.model.stage1.head", "--stage1", s1, "--clip", vision, *D, *tok, *split, *ev, *rounds,
         "--out", f("student-stage1-head", ""), "--export", s1_head], [s1_head], trainer=False,
        val=("file", f("student-stage1-head", "eval.json")))
    # the student's Stage II: the small UNet distilled to N steps along the guided teacher's trajectories, its
    # composite decoder on its own sampled frames, the student's encoder; then quantized and tested by egopm
    # 2 steps and a narrow decoder: the page re-imagines both frames while a box is dragged (issue 23: >= 15 a
    # second); the 128x128 decoder [32, 32, 16, 0] is the shipped 64x64 student's [32, 32, 0] and a 16-channel level
    n = "2"
    vw = str(cfg.val_windows)

    def val2(stage2: str, decoder: str | None = None):
        return "cmd", ["train.eval.stage2", "--stage1", s1_head, "--stage2", stage2, *D, "--split", cfg.val,
                       "--windows", vw, *tok, *(["--decoder", decoder] if decoder else [])], None

    d2 = ["--stage1", pick, *D, *split, *tok]
    warm, unet = f("student-unet-warm", "stage2.safetensors"), f("student-unet", "stage2.safetensors")
    s2d = ["train.distill", "stage2", "--unet", "small", *d2, "--student-stage1", s1_head, "--stage2", guided,
           "--vae", hd_gan, "--batch", b(24)]
    add("student-unet-warm", "the small UNet's warm start: the teacher's output at every time, on the student's conditions",
        [*s2d, "--to", "0", "--steps", s(1500), "--out", f("student-unet-warm", "")], [warm], steps=1500)
    add("student-unet", f"the small UNet distilled to {n} steps along the guided teacher's trajectories",
        [*s2d, "--to", n, "--warm", warm, "--steps", s(2000), "--lr", "2e-4",
         *(["--trajectories", "6"] if sm else []), "--out", f("student-unet", "")], [unet], steps=2000, val=val2(unet))
    sdec = ["4", "4", "4", "0"] if sm else ["32", "32", "16", "0"]
    dd = ["train.distill", "decoder", *d2, *(["--trajectories", "6"] if sm else []), "--batch", b(24),
          "--dec-channels", *sdec]
    plain = f("student-decoder", "vae.safetensors")
    add("student-decoder", "the student's decoder (no convolution at full resolution) against the teacher's",
        [*dd, "--stage2", guided, "--vae", hd_gan, "--steps", s(1500), "--out", f("student-decoder", "")], [plain],
        steps=1500, val=val2(unet, plain))
    g = f("student-unet", "teacher-dec-stage2.safetensors")
    add("student-teacher-decoder", "the small UNet with the teacher's decoder (what the composite rounds learn from)",
        ["train.distill", "assemble", "--out", f("student-unet", ""), "--to", n, "--decoder", hd_gan, "--export", g],
        [g], trainer=False)
    prev = plain
    for k, (fw, adv, steps_, lr) in enumerate([("8", None, 2000, "3e-4"), ("8", "0.5", 1500, "2e-4")], 1):
        name = f"composite-{k}"
        add(name, f"the student's composite decoder on its own {n}-step frames, round {k} of 2"
                  + (" (against a patch discriminator)" if adv else ""),
            [*dd, "--stage2", g, "--vae", hd_gan, "--predicted", "0.9", "--composite", "--frame-weight", fw,
             *(["--adv", adv, "--disc-lr", "1e-4"] if adv else []), "--init-decoder", prev, "--steps", s(steps_),
             "--lr", lr, "--out", f(name, "")], [f(name, "vae.safetensors")], steps=steps_,
            val=val2(unet, f(name, "vae.safetensors")))
        prev = f(name, "vae.safetensors")
    st2 = f("student", "stage2-f32.safetensors")
    add("student-stage2", "the Stage II student in f32: the small UNet, the composite decoder, the student's encoder",
        ["train.distill", "assemble", "--out", f("student-unet", ""), "--to", n, "--decoder", prev, "--encoder", enc,
         "--export", st2], [st2], trainer=False, val=val2(st2))
    q1, q2 = f("student", "stage1.safetensors"), f("student", "stage2.safetensors")
    add("quantize", "the student, Q8_0: `egopm quantize`",
        [["quantize", "--weights", s1_head, "--dtype", "q8_0", "--tokenizer", str(T), "--out", q1],
         ["quantize", "--weights", st2, "--dtype", "q8_0", "--tokenizer", str(T), "--out", q2]],
        [q1, q2], trainer=False, egopm=True)
    return out


INSTALL = {  # stage output -> the shipped file it reproduces
    ("tokenizer", "tokenizer.json"): "assets/tokenizer.json", ("clip", "clip.safetensors"): "assets/clip.safetensors",
    ("stage1", "stage1.safetensors"): "assets/stage1.safetensors", ("blind", "blind.safetensors"): "assets/blind.safetensors",
    ("vae-gan2", "vae.safetensors"): "assets/vae.safetensors", ("teacher", "stage2.safetensors"): "assets/stage2.safetensors",
    ("student", "stage1.safetensors"): "assets/student/stage1.safetensors",
    ("student", "stage2.safetensors"): "assets/student/stage2.safetensors",
}


CONFIGS = ("full", "smoke", "joint", "joint-smoke")


def config(name: str, data: Path | None, ego: Path | None = None) -> Config:
    joint = name.startswith("joint")
    if name.endswith("smoke"):
        return Config(name, data or ROOT / "assets/episodes", "test", "test", "test", True, 4,
                      {"all": 2, "batch": 4}, ego=ego or (ROOT / "assets/episodes-egohand" if joint else None), joint=joint)
    ego = ego or os.environ.get("EGOPM_EGOHAND")  # docs/DATA.md: bash scripts/generate-egohand.sh
    ego = Path(ego) if ego else Path.home() / ".cache/egopm/data-egohand"
    return Config(name, data or default_data(), "train", "val", "test", False, 256, ego=ego, joint=joint)


class Recipe:
    def __init__(self, cfg: Config, out: Path, launcher: list | None, egopm: list | None, log=print):
        self.cfg, self.out, self.launcher, self.egopm, self.log = cfg, out, launcher, egopm, log
        self.stages = plan(cfg, out)
        self.report_path = out / "report.json"
        self.report = json.loads(self.report_path.read_text()) if self.report_path.exists() else {}
        self.report.setdefault("stages", {})
        self.report.update(config=cfg.name, data=str(cfg.data), splits={"train": cfg.train, "val": cfg.val,
                                                                         "test": cfg.test})

    def done(self, st: Stage) -> bool:
        return bool(st.outputs) and all(Path(p).exists() for p in st.outputs)

    def command(self, st: Stage, argv: list) -> list:
        if st.egopm:
            return [*self.egopm, *argv]
        py = [sys.executable, "-m", *argv]
        if st.trainer and self.launcher:
            return [*self.launcher, "-m", *argv]
        return py

    def run(self, names: list[str], redo: bool = False) -> int:
        known = {s.name for s in self.stages}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise SystemExit(f"no stage {unknown}; the stages: {' '.join(s.name for s in self.stages)}")
        todo = [s for s in self.stages if (s.name in names if names else not s.optional)]
        self.out.mkdir(parents=True, exist_ok=True)
        t_start, spent = time.time(), {"stated": 0.0, "actual": 0.0, "steps": 0, "step_s": 0.0}
        for k, st in enumerate(todo, 1):
            rec = self.report["stages"].setdefault(st.name, {})
            rec["what"] = st.what
            eta = self.eta(todo[k - 1:], spent)
            head = f"[recipe {self.cfg.name}] {k}/{len(todo)} {st.name}: {st.what}"
            if st.egopm and self.egopm is None:
                self.log(f"{head}: skipped (no egopm CLI: --egopm CMD or EGOPM_BIN)")
                rec["status"] = "skipped (no egopm)"
                self.save()
                continue
            if st.name == "install":
                self.install()
                rec["status"] = "done"
                self.save()
                continue
            ran = not self.done(st) or redo
            if not ran:
                self.log(f"{head}: done before, skipped")
                rec.setdefault("status", "done")
            else:
                self.log(f"{head}" + (f" (the rest: about {eta:.0f} min)" if eta is not None else ""))
                t0 = time.time()
                for argv in (st.argv if st.egopm else [st.argv]):
                    cmd = self.command(st, argv)
                    self.log("  $ " + shlex.join(cmd))
                    log_path = self.out / st.name / "recipe.log"
                    log_path.parent.mkdir(parents=True, exist_ok=True)
                    if st.egopm and st.name == "test-eval":
                        res = self.capture(cmd, self.out / "test-eval" / (argv[1] + ".txt"))
                    else:
                        res = subprocess.run(cmd, cwd=ROOT, env=self.env())
                    if res.returncode:
                        rec.update(status=f"failed (exit {res.returncode})", seconds=round(time.time() - t0, 1))
                        self.save()
                        self.log(f"[recipe] {st.name} failed: rerun the same command to resume it")
                        return res.returncode
                dt = time.time() - t0
                rec.update(status="done", seconds=round(dt, 1))
                if st.minutes:
                    spent["stated"] += st.minutes
                    spent["actual"] += dt / 60
                elif st.steps:
                    spent["steps"] += steps(self.cfg, st.steps)
                    spent["step_s"] += dt
            if st.val is not None and (ran or "val" not in rec):
                rec["val"] = self.evaluate(st)
            if st.name == "test-eval" and self.done(st):
                rec["test"] = {p: Path(p).read_text() for p in st.outputs}
            rec["outputs"] = st.outputs
            self.save()
        self.report["seconds_this_run"] = round(time.time() - t_start, 1)
        self.save()
        self.log(f"[recipe] report: {self.out / 'report.md'}")
        return 0

    def eta(self, rest: list[Stage], spent: dict) -> float | None:
        """Minutes for `rest`: the stated times scaled by how the stated
        stages went so far, the others by the seconds a step took so far."""
        ratio = spent["actual"] / spent["stated"] if spent["stated"] else 1.0
        per_step = spent["step_s"] / spent["steps"] if spent["steps"] else None
        total, known = 0.0, False
        for st in rest:
            if self.done(st):
                continue
            if st.minutes and not self.cfg.smoke:
                total, known = total + st.minutes * ratio, True
            elif st.steps and per_step is not None:
                total, known = total + steps(self.cfg, st.steps) * per_step / 60, True
        return total if known else None

    def env(self) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
        return env

    def capture(self, cmd: list, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        res = subprocess.run(cmd, cwd=ROOT, env=self.env(), stdout=subprocess.PIPE, text=True)
        sys.stdout.write(res.stdout)
        if res.returncode == 0:
            path.write_text(res.stdout)
        return res

    def evaluate(self, st: Stage) -> dict:
        """The stage's figures on the val split."""
        kind = st.val[0]
        if kind == "file":
            p = Path(st.val[1])
            return json.loads(p.read_text()) if p.exists() else {"missing": str(p)}
        if kind == "tokenizer":
            return tokenizer_check(Path(st.outputs[0]), self.cfg)
        module, *argv = [*st.val[1], "--json", str(self.out / st.name / "val.json")]
        self.log("  $ python -m " + shlex.join([module, *argv]))
        with contextlib.redirect_stdout(io.StringIO()):  # in this process: one torch start for all of them
            code = importlib.import_module(module).main(argv)
        if code:
            return {"failed": code}
        return json.loads((self.out / st.name / "val.json").read_text())

    def install(self) -> None:
        for (stage, name), dst in INSTALL.items():
            src = self.out / stage / name
            if src.exists():
                (ROOT / dst).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, ROOT / dst)
                self.log(f"  {src} -> {dst}")
        if self.egopm is not None:
            subprocess.run([*self.egopm, "manifest"], cwd=ROOT, env=self.env())

    def save(self) -> None:
        self.report_path.write_text(json.dumps(self.report, indent=1) + "\n")
        (self.out / "report.md").write_text(report_md(self.report, self.stages))


def tokenizer_check(path: Path, cfg: Config) -> dict:
    """The tokenizer on the val split's texts: every instruction and
    narration encodes and decodes back, its length, and whether it is the
    shipped tokenizer byte for byte."""
    from train.data import Dataset
    from train.model.tokenizer import decode_text, encode_text, load

    tok = load(path)
    ds = Dataset(cfg.data)
    texts = set()
    for i in ds.shards(cfg.val):
        for ep in ds.episodes(i):
            texts.add(ep["instruction"])
            texts.update(ep["narrations"])
    lens = [len(encode_text(tok, t)) for t in texts]
    back = sum(decode_text(tok, encode_text(tok, t)) == t.strip() for t in texts)
    shipped = ROOT / "assets/tokenizer.json"
    return {"split": cfg.val, "texts": len(texts), "round_trip": back, "vocab_size": tok.get_vocab_size(),
            "mean_tokens": round(sum(lens) / max(len(lens), 1), 2),
            "same_as_shipped": shipped.exists() and shipped.read_bytes() == path.read_bytes()}


def report_md(rep: dict, stages: list[Stage]) -> str:
    lines = [f"# Training recipe: `{rep['config']}`", "",
             f"Data `{rep['data']}`; each stage evaluated on `{rep['splits']['val']}`, the final figures on "
             f"`{rep['splits']['test']}` (test-eval). Written by `python -m train.recipe`.", "",
             "| stage | what | status | minutes | val |", "|---|---|---|---|---|"]
    for st in stages:
        r = rep["stages"].get(st.name)
        if r is None:
            continue
        val = r.get("val", {})
        figs = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in val.items()
                         if k not in ("per_task", "split", "config", "grid", "candidates", "history", "rescored"))
        mins = f"{r['seconds'] / 60:.1f}" if "seconds" in r else ""
        lines.append(f"| {st.name} | {st.what} | {r.get('status', '')} | {mins} | {figs} |")
    for p, text in rep["stages"].get("test-eval", {}).get("test", {}).items():
        lines += ["", f"## {Path(p).stem} on {rep['splits']['test']}", "", "```", text.rstrip(), "```"]
    return "\n".join(lines) + "\n"


def egopm_command(arg: str | None, disabled: bool) -> list | None:
    """The Rust CLI to call: --egopm, else $EGOPM_BIN, else cargo run; None when
    disabled (--no-egopm, EGOPM_BIN=none) or when neither it nor cargo is there."""
    if disabled:
        return None
    spec = arg or os.environ.get("EGOPM_BIN")
    if spec == "none":
        return None
    if spec:
        return shlex.split(spec)
    if shutil.which("cargo") is None:
        return None
    return ["cargo", "run", "--release", "--locked", "--bin", "egopm", "--"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stages", nargs="*", help="run these stages only (default: every stage but the optional ones)")
    p.add_argument("--config", choices=CONFIGS, default="full",
                   help="full: the shipped model's recipe; joint: the joint chain (both domains; plan_joint); "
                        "*smoke: every stage for a few steps on the committed subsets")
    p.add_argument("--data", type=Path, default=None, help="the dataset (default: full $EGOPM_DATA or "
                                                            "~/.cache/egopm/data; smoke assets/episodes)")
    p.add_argument("--egohand", type=Path, default=None, help="the ego-hand dataset (default: $EGOPM_EGOHAND or "
                                                               "~/.cache/egopm/data-egohand; smoke assets/episodes-egohand)")
    p.add_argument("--out", type=Path, default=None,
                   help="the run directory (default $EGOPM_CACHE/runs/recipe, recipe-smoke, joint or joint-smoke)")
    p.add_argument("--nproc", type=int, default=1, help="processes a trainer runs on (torchrun --standalone)")
    p.add_argument("--launcher", default=None,
                   help='the launcher of the trainers, e.g. "torchrun --nnodes 2 --node-rank 0 --nproc-per-node 8 '
                        '--rdzv-backend c10d --rdzv-endpoint HOST:29500" (overrides --nproc)')
    p.add_argument("--egopm", default=None, help="the egopm CLI command (default $EGOPM_BIN, else cargo run --release)")
    p.add_argument("--no-egopm", action="store_true", help="skip the stages that need the Rust CLI")
    p.add_argument("--redo", action="store_true", help="rerun the named stages even where their outputs exist")
    p.add_argument("--list", action="store_true", help="print the stages and their commands")
    a = p.parse_args(argv)
    cfg = config(a.config, a.data, a.egohand)
    out = a.out or cache_dir() / "runs" / {"full": "recipe", "smoke": "recipe-smoke"}.get(a.config, a.config)
    launcher = shlex.split(a.launcher) if a.launcher else (
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(a.nproc)]
        if a.nproc > 1 else None)
    recipe = Recipe(cfg, out, launcher, egopm_command(a.egopm, a.no_egopm), log=lambda m: print(m, flush=True))
    if a.list:
        for st in recipe.stages:
            tag = " (optional)" if st.optional else ""
            t = f", ~{st.minutes:g} min" if st.minutes and not cfg.smoke else ""
            print(f"{st.name}{tag}: {st.what}{t}")
            for argv_ in (st.argv if st.egopm else [st.argv] if st.argv else []):
                print("    " + shlex.join(recipe.command(st, argv_) if (recipe.egopm or not st.egopm)
                                          else ["egopm", *argv_]))
        return 0
    return recipe.run(a.stages, a.redo)


if __name__ == "__main__":
    sys.exit(main())
