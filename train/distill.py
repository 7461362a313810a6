"""Distil the student that ships to the browser from the teachers (issue 6).
The student is the same module code as the teachers with a smaller config;
only what is slow shrinks (measured: `egopm bench`, docs/RESULTS.md).

    python -m train.distill stage1          # Stage I: 2 of the teacher's 4 layers, then KD
    python -m train.distill stage2 --to 2   # the teacher's UNet, 2 steps along its own trajectories (also --to 1)
    python -m train.distill decoder         # the VAE decoder, no full-resolution stage (the encoder is the teacher's)
    python -m train.distill assemble --to 2 # that Stage II with the distilled decoder (--export F)
    python -m train.distill assemble --out RUN --to 1   # RUN's Stage II with it, run at 1 step
    python -m train.distill all             # the four above in order, skipping finished parts (an ε teacher)
    python -m train.distill decoder --predicted 0.5 --init-decoder F    # with an x0 teacher: the decoder on its
                                            # predicted frames; its UNet runs as the 1-step student (`assemble --to 1`)
    python -m train.distill stage2 --to 0 --unet small                 # the small UNet's ε warm start, then
    python -m train.distill stage2 --to 2 --unet small                 # its trajectory distillation (a negative result)
    python -m train.distill smoke           # every part on the smoke teachers, seconds (tests)

- **Stage I**: the teacher's width (Stage II reads its hidden states and
  action embeddings, so they stay comparable), half its layers, started
  from the teacher's blocks 0 and 3 and everything else; Φ_V, the token
  embeddings and the action encoder frozen (the action embeddings Stage II
  queries with are the teacher's). Loss: L_CoSMo on the data plus, at every
  narration and <ACT> target, KL(teacher || student) of the next-token
  distribution and the squared difference of the hidden states.
- **Decoder**: D_student(z) against D_teacher(z) and the frame (L1 and
  image-gradient L1) on the train split's latents, half of them perturbed
  like a denoising step's x0; the encoder is the teacher's, so the latent
  space is the same. No convolution at full resolution (a pixel shuffle).
  With an x0 teacher, `--predicted P` replaces the perturbed half: a share
  P of each batch is the teacher's own predicted frame for a train window
  (`teacher_predictions`, cached), against D_teacher of it and the true
  next frame: the latents the decoder meets in the pipeline. `--adv W`
  adds train.vae_train's patch discriminator on the student's frames
  against the true ones (its term W times VQGAN's adaptive weight;
  `--disc` starts it from another run's `disc.pt`, `--disc-lr` sets its
  learning rate), which trades PSNR for sharpness (docs/RESULTS.md).
  `--composite` (with `--predicted`) makes it a composite decoder
  (train/vae.py): its frame laid over the window's last frame through a
  learned mask; each batch is predicted windows (their predicted latents in
  the share P, the true next latents in the rest) drawn over their last
  frames, the frame term on the composite, the teacher term on the decoder's
  own frame. From a plain `--init-decoder` the colours start as its, the
  mask as a threshold on |y - last|.
- **Stage II**, step distillation. A warm start (`--to 0`) trains the small
  UNet and conditioner to output the teacher's ε at every timestep, on the
  student Stage I's conditions (the teacher sees its own). Alone it samples
  badly (docs/RESULTS.md: errors in ε at high noise are amplified ~15x in
  x0), so `--to N` then learns N steps from the teacher's own sampling:
  the teacher's DDIM trajectories over its 8 steps, from z_n noised as at
  inference (`teacher_trajectories`, cached), and for each student step
  t_i -> t_{i+1} of the N-step grid the x̃ of progressive distillation
  (Salimans & Ho 2022: the x0 whose one DDIM step lands where the teacher's
  8/N steps land), loss on x0 weighted by max(SNR, 1). Progressive
  distillation halves the steps a round with the previous round as
  teacher; here every N is taught by the teacher's trajectory directly
  (what the rounds approximate), one run per N. From an x0 teacher the
  student is one step (`distill_stage2_x0`); `--pixel W --pixel-decoder F`
  adds its x0 decoded by a frozen decoder against the true frame (a round
  of it gained nothing on the small UNet: docs/RESULTS.md).

Every run writes checkpoints and loss.csv under $EGOPM_CACHE/runs/student-*;
the weights go to --export (default: the run directory).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .clip import ClipConfig
from .data import Dataset
from .runs import add_run_args, seeded_run
from .stage1 import StageOne, StageOneConfig
from .stage1_data import ROOT, Split, cache_dir, default_data
from .stage1_train import cosmo_step
from .stage2 import StageTwo, StageTwoConfig
from .stage2_train import conditions, latents, load_module
from .tokenizer import load as load_tokenizer
from .vae import Vae, VaeConfig
from .vae_train import Adversary, gradient_l1, images, load_frames
from .weights import load_weights, save_weights

# the student's sizes (the teacher's config with these changes)
STAGE1_LAYERS = [0, 3]  # teacher blocks the student's start from
DECODER = [64, 32, 0]  # 0: no full-resolution stage, a pixel-shuffle output (train/vae.py)
UNET = {"channels": 24, "time_dim": 96}
SMOKE_UNET = {"channels": 8, "heads": 2, "groups": 4, "time_dim": 16}

KD_WEIGHT = 1.0
HIDDEN_WEIGHT = 1.0


def runs_dir(name: str, smoke: bool) -> Path:
    return cache_dir() / "runs" / (f"student-smoke-{name}" if smoke else f"student-{name}")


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


def student_stage1(teacher: StageOne, layers: list[int], changes: dict | None = None) -> StageOne:
    """The teacher's config with `layers` of its blocks and `changes` (a
    coarser `vision_pool`, `mask_prompt_pad`), started from its weights (the
    positional embeddings through `layout_map`)."""
    cfg = StageOneConfig.from_dict({**json.loads(teacher.cfg.to_json()), "layers": len(layers), **(changes or {})})
    s = StageOne(cfg)
    own = s.state_dict()
    src = teacher.state_dict()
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


def distill_stage1(a) -> int:
    tok = load_tokenizer()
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
    model = student_stage1(teacher, layers, changes)
    cfg = model.cfg
    ds = Dataset(a.data)
    log = lambda m: print(m, flush=True)
    sp = Split(ds, a.train_split, teacher.vision, teacher.cfg, tok, t_sha, log=log)
    out = a.out or runs_dir("stage1", a.smoke)
    trainable = [x for x in model.parameters() if x.requires_grad]
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": t_sha, "layers": layers,
                "kd": KD_WEIGHT, "hidden": HIDDEN_WEIGHT, **({"changes": changes} if changes else {})}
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


def composite_init(sd: dict) -> dict:
    """A plain pixel-shuffle decoder's weights as a composite one's start:
    its colours unchanged (the latents' change read at zero weight,
    conv_out's 12 channels, then 4 mask logits at zero) and the mask
    convolution a threshold, m = sigmoid(20 * sum|y -
    last| - 2): pixels whose colours moved by more than ~8/255 a channel
    take the decoded frame."""
    sd = dict(sd)
    w = sd["conv_in.weight"]  # the latents' change: a new input, at zero
    sd["conv_in.weight"] = torch.cat([w, torch.zeros_like(w)], 1)
    w, b = sd["conv_out.weight"], sd["conv_out.bias"]
    sd["conv_out.weight"] = torch.cat([w, torch.zeros(4, *w.shape[1:])])
    sd["conv_out.bias"] = torch.cat([b, torch.zeros(4)])
    mw = torch.zeros(1, 6, 3, 3)
    mw[0, 3:, 1, 1] = 20.0
    sd["mask.weight"], sd["mask.bias"] = mw, torch.tensor([-2.0])
    return sd


def distill_decoder(a) -> int:
    t2, _ = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    tv = t2.vae
    if a.composite and not a.predicted:
        raise SystemExit("--composite learns on predicted windows over their last frames: give --predicted P")
    cfg = VaeConfig.from_dict({**json.loads(tv.cfg.to_json()), "dec_channels": a.dec_channels,
                               **({"composite": True} if a.composite else {})})
    model = Vae(cfg)
    model.encoder.load_state_dict(tv.encoder.state_dict())
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    ds = Dataset(a.data)
    frames = load_frames(ds, a.train_split, cfg.image_size)
    z_all = teacher_latents(ds, a, t2)
    log = lambda m: print(m, flush=True)
    out = a.out or runs_dir("decoder", a.smoke)
    params = list(model.decoder.parameters())
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": str(a.stage2),
                "frame_weight": a.frame_weight}
    pred = None
    if a.predicted:  # the teacher's own frames to draw, with the true next frame as the target
        tok = load_tokenizer()
        t1, t1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
        sp = Split(ds, a.train_split, t1.vision, t1.cfg, tok, t1_sha, log=log)
        clip_cfg = ClipConfig.from_dict(json.loads(t2.cfg.to_json())["clip"])
        pred = teacher_predictions(a, ds, t1, t2, sp, tok, clip_cfg, z_all, log)
        run_args.update(predicted=a.predicted, windows=a.trajectories)
        if a.composite:
            run_args["composite"] = True
    if a.init_decoder is not None:
        init, init_cfg = decoder_weights(a.init_decoder)
        narrower = init_cfg["dec_channels"] != cfg.dec_channels
        if narrower and not (a.init_slice and all(n <= m for n, m in zip(cfg.dec_channels, init_cfg["dec_channels"]))
                             and (cfg.dec_channels[2] == 0) == (init_cfg["dec_channels"][2] == 0)):
            raise SystemExit(f"{a.init_decoder} has the decoder {init_cfg['dec_channels']}, not --dec-channels "
                             f"{cfg.dec_channels}" + ("" if a.init_slice else " (--init-slice starts a narrower one from it)"))
        sd = {k[len("decoder."):]: v for k, v in init.items() if k.startswith("decoder.")}
        if a.composite and not init_cfg.get("composite"):
            sd = composite_init(sd)
        elif bool(init_cfg.get("composite")) != a.composite:
            raise SystemExit(f"{a.init_decoder} is a composite decoder: continue it with --composite")
        if narrower:  # every width's first channels (one index kept through every layer and residual)
            own = model.decoder.state_dict()
            sd = {k: v[tuple(slice(0, n) for n in own[k].shape)] for k, v in sd.items()}
        model.decoder.load_state_dict(sd)
        run_args["init"] = hash_file(a.init_decoder)
    if a.adv:
        run_args.update(adv=a.adv, disc=str(a.disc) if a.disc else None, disc_lr=a.disc_lr or a.lr)
    cols = ["step", "loss", "teacher", "frame", *(["gen", "disc", "lambda"] if a.adv else []), "lr"]
    run, rng = seeded_run(out, model, params, a.seed, steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=cols, weight_decay=0.0, betas=(0.9, 0.99), log=log)
    adv = Adversary(a.adv, a.disc_lr or a.lr, out, run.step, a.disc, log) if a.adv else None
    log(f"student decoder {cfg.dec_channels} (teacher {tv.cfg.dec_channels}): "
        f"{sum(x.numel() for x in params) / 1e6:.3f}M parameters, {a.steps} steps of {a.batch}"
        + (f", adversarial weight {a.adv}" if adv else ""))
    while not run.done:
        idx = rng.integers(0, len(frames), a.batch)  # drawn in every mode: the same random stream
        last = dz = None
        if not a.composite:  # (a composite batch is all windows: these frames go unused)
            x = images(frames, idx)
        with torch.no_grad():
            z = None if a.composite else z_all[idx].float()
            off = torch.from_numpy(rng.random(a.batch) < (a.predicted if pred is not None else 0.5))
            if a.composite:
                # predicted windows: the share P their predicted latent, the rest their true next latent
                r = rng.integers(0, len(pred["z"]), a.batch)
                z = torch.where(off[:, None, None, None], pred["z"][r], z_all[pred["next"][r]].float())
                x = images(frames, pred["next"][r].numpy())
                last = images(frames, pred["last"][r].numpy())
                dz = (z - z_all[pred["last"][r]].float()) / cfg.scaling_factor
            elif pred is not None:
                # a share of the batch is the teacher's predicted x0 of a window, the target its true next frame
                r = rng.integers(0, len(pred["z"]), a.batch)
                z = torch.where(off[:, None, None, None], pred["z"][r], z)
                x = torch.where(off[:, None, None, None], images(frames, pred["next"][r].numpy()), x)
            else:
                # half the batch off the data manifold, like a denoising step's predicted x0
                z = z + torch.randn_like(z) * 0.3 * off.float()[:, None, None, None]
            y_t = tv.decode(z)
        y, logit = model.decoder.draw(z / cfg.scaling_factor, dz)
        l_t = (y - y_t).abs().mean() + gradient_l1(y, y_t)
        if last is not None:  # the frame term on the composite over the last frame
            y = model.decoder.lay_over(y, logit, last)
        l_x = (y - x).abs().mean() + gradient_l1(y, x)
        loss = l_t + a.frame_weight * l_x
        if adv is None:
            run.train_step(loss, f"{l_t.item():.5f}", f"{l_x.item():.5f}", smoothing=0.95, every=20,
                           ckpt_every=a.ckpt_every)
            continue
        term, gen, lam = adv.generator_term(y, loss, model.decoder.conv_out.weight)
        lr = run.update(loss + term)
        d_loss = adv.step(x, y)  # real frames against the student's
        run.record(f"{(loss + term).item():.5f}", f"{l_t.item():.5f}", f"{l_x.item():.5f}", f"{gen:.4f}",
                   f"{d_loss:.4f}", f"{lam:.4f}", f"{lr:.6f}")
        run.ema = loss.item() if run.ema is None else 0.95 * run.ema + 0.05 * loss.item()
        if run.step % 20 == 0 or run.done:
            run.progress(f"pixel loss {run.ema:.4f} disc {d_loss:.3f} λ {lam:.4f} lr {lr:.2e}")
        run.maybe_save(a.ckpt_every)
        adv.maybe_save(run.step, a.ckpt_every, run.done)
    return finish(run, model, a.export or out / "vae.safetensors", "vae", cfg.to_json(), log)


def ddim_step(sched, out: torch.Tensor, t: torch.Tensor, t_prev: torch.Tensor, z: torch.Tensor):
    """Batched DDIM (η = 0) from t to t_prev (-1: clean) -> (z_prev, x0)."""
    x0, eps = batched_x0(sched, out, t, z)
    a_prev = torch.where(t_prev >= 0, sched.abar(t_prev.clamp(min=0)), torch.ones(len(t)))[:, None, None, None]
    return a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps, x0


def batched_x0(sched, out, t, z):
    a = sched.abar(t)[:, None, None, None]
    if sched.cfg.prediction == "epsilon":
        x0 = (z - (1 - a).sqrt() * out) / a.sqrt()
        return x0, out
    if sched.cfg.prediction == "sample":
        return out, (z - a.sqrt() * out) / (1 - a).sqrt()
    return a.sqrt() * z - (1 - a).sqrt() * out, a.sqrt() * out + (1 - a).sqrt() * z


def distillation_target(sched, z_t: torch.Tensor, t: torch.Tensor, z_next: torch.Tensor, t_next: torch.Tensor):
    """x̃ (Salimans & Ho, Algorithm 2): the x0 whose one DDIM step from
    (z_t, t) lands on z_next at t_next (-1: clean, where x̃ = z_next)."""
    a_t = sched.abar(t)[:, None, None, None]
    a_n = torch.where(t_next >= 0, sched.abar(t_next.clamp(min=0)), torch.ones(len(t)))[:, None, None, None]
    r = ((1 - a_n) / (1 - a_t)).sqrt()
    return (z_next - r * z_t) / (a_n.sqrt() - r * a_t.sqrt())


def grid(sched, n: int) -> list[int]:
    """The trailing DDIM grid of n steps, then -1 (clean)."""
    return sched.set_timesteps(n) + [-1]


def student_stage2(teacher: StageTwo, vae: Vae, unet: dict) -> StageTwo:
    cfg = json.loads(teacher.cfg.to_json())
    cfg["unet"].update(unet)
    cfg["vae"] = json.loads(vae.cfg.to_json())
    s = StageTwo(StageTwoConfig.from_dict(cfg))
    s.text.load_state_dict(teacher.text.state_dict())
    s.vae.load_state_dict(vae.state_dict())
    s.cond.load_state_dict(teacher.cond.state_dict())
    for m in (s.text, s.vae):
        for p in m.parameters():
            p.requires_grad_(False)
    return s


def teacher_trajectories(a, ds: Dataset, t1: StageOne, t2: StageTwo, sp: Split, tok, clip_cfg, z_all, log) -> dict:
    """The teacher's own sampling, as at inference (DDIM over its steps from
    z_n noised to the last timestep, on its Stage I's teacher-forced
    conditions) for --trajectories random train windows: the window, which
    frame it draws, the box maps and z at every grid point (n, steps + 1, C,
    s, s). Cached under $EGOPM_CACHE/features."""
    sched, steps = t2.scheduler, t2.cfg.steps
    path, hit = cache_lookup("trajectories", "", a, ds, a.drop_last_map)
    if hit is not None:
        return hit
    rng = np.random.default_rng(a.seed + 1)
    g = torch.Generator().manual_seed(a.seed + 1)
    ts = grid(sched, steps)
    out = {"widx": [], "second": [], "maps": [], "z": []}
    with torch.no_grad():
        for start in range(0, a.trajectories, 64):
            b = min(64, a.trajectories - start)
            widx = sp.sample(rng, b)
            second = rng.random(b) < 0.5
            c, fl, _, maps = conditions(t1, t2, sp, sp.windows[widx], second, tok, clip_cfg, rng, a.drop_last_map)
            z_last = z_all[fl].float()
            x = sched.add_noise(z_last, torch.randn(z_last.shape, generator=g), torch.full((b,), ts[0]))
            zs = [x]
            for i in range(steps):
                t, t_next = torch.full((b,), ts[i]), torch.full((b,), ts[i + 1])
                x, _ = ddim_step(sched, t2.unet(x, t, c, z_last, maps), t, t_next, x)
                zs.append(x)
            for k, v in [("widx", torch.from_numpy(widx)), ("second", torch.from_numpy(second)), ("maps", maps),
                         ("z", torch.stack(zs, 1))]:
                out[k].append(v)
            log(f"teacher trajectories {start + b}/{a.trajectories}")
    return cache_store(path, {k: torch.cat(v) for k, v in out.items()})


def cache_lookup(kind: str, prefix: str, a, ds: Dataset, *extra):
    """(path, the cached value or None) of a feature cache entry under
    $EGOPM_CACHE/features, keyed by the teachers' files, the data, the
    split, --trajectories, --seed and `extra`."""
    key = ":".join(str(x) for x in [f"{prefix}{hash_file(a.stage2)}", hash_file(a.stage1), ds.root.resolve(),
                                     a.train_split, a.trajectories, a.seed, *extra])
    path = cache_dir() / "features" / f"{kind}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.pt"
    return path, (torch.load(path) if path.exists() else None)


def cache_store(path: Path, value):
    """Writes a cache entry atomically; returns the value."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(value, path.with_suffix(".tmp"))
    os.replace(path.with_suffix(".tmp"), path)
    return value


def teacher_predictions(a, ds: Dataset, t1: StageOne, t2: StageTwo, sp: Split, tok, clip_cfg, z_all, log) -> dict:
    """The x0-prediction teacher's one-step frames (latents) for
    --trajectories random train windows, on its Stage I's teacher-forced
    conditions from z_n noised as at inference: {"z": (n, C, s, s), "next":
    the true next frame's index, "last": the last observed frame's}. Cached
    under $EGOPM_CACHE/features."""
    sched = t2.scheduler
    if sched.cfg.prediction != "sample":
        raise SystemExit("--predicted needs an x0-prediction teacher (--stage2)")
    path, hit = cache_lookup("predictions", "pred:", a, ds)
    if hit is not None and "last" in hit:
        return hit
    rng = np.random.default_rng(a.seed + 2)
    g = torch.Generator().manual_seed(a.seed + 2)
    (t_one,) = sched.set_timesteps(1)
    zs, nxt, lst = [], [], []
    with torch.no_grad():
        for start in range(0, a.trajectories, 64):
            b = min(64, a.trajectories - start)
            W = sp.windows[sp.sample(rng, b)]
            c, fl, fn, maps = conditions(t1, t2, sp, W, rng.random(b) < 0.5, tok, clip_cfg)
            z_last = z_all[fl].float()
            t = torch.full((b,), t_one)
            zs.append(t2.unet(sched.add_noise(z_last, torch.randn(z_last.shape, generator=g), t), t, c, z_last, maps))
            nxt.append(fn)
            lst.append(fl)
            log(f"teacher predictions {start + b}/{a.trajectories}")
    return cache_store(path, {"z": torch.cat(zs), "next": torch.cat(nxt), "last": torch.cat(lst)})


def distill_stage2(a) -> int:
    tok = load_tokenizer()
    t1, t1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    s1, s1_sha = load_module(StageOne, StageOneConfig, a.student_stage1, "stage1")
    t2, t2_sha = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    clip_cfg = ClipConfig.from_dict(json.loads(t2.cfg.to_json())["clip"])
    sched = t2.scheduler
    ds = Dataset(a.data)
    log = lambda m: print(m, flush=True)
    sp = Split(ds, a.train_split, t1.vision, t1.cfg, tok, t1_sha, log=log)
    z_all = teacher_latents(ds, a, t2)
    n, teacher_steps = a.to, t2.cfg.steps
    if sched.cfg.prediction == "sample":
        return distill_stage2_x0(a, t1, s1, s1_sha, t2, t2_sha, sp, tok, clip_cfg, z_all, log)
    if a.pixel:
        raise SystemExit("--pixel is for a 1-step student of an x0 teacher (this teacher predicts "
                         f"{sched.cfg.prediction})")
    if n and (n > teacher_steps or teacher_steps % n):
        raise SystemExit(f"--to {n}: the student's steps must divide the teacher's {teacher_steps}")
    if n == 0:
        # the teacher's VAE rides along (the UNet never runs the decoder); `assemble` puts the distilled one in
        model = student_stage2(t2, t2.vae, SMOKE_UNET if a.smoke else UNET)
        traj = None
    else:
        if a.unet == "teacher":  # the teacher's UNet and conditioner, fewer steps
            init = a.stage2
        else:
            init = runs_dir("stage2-r0", a.smoke) / "stage2.safetensors"
            if not init.exists():
                raise SystemExit(f"--to {n} starts from the warm start: run `python -m train.distill stage2 --to 0` first ({init} is missing)")
        model, _ = load_module(StageTwo, StageTwoConfig, init, "stage2")
        for name, p in model.named_parameters():
            p.requires_grad_(not name.startswith(("text.", "vae.")))
        traj = teacher_trajectories(a, ds, t1, t2, sp, tok, clip_cfg, z_all, log)
    cfg = StageTwoConfig.from_dict({**json.loads(model.cfg.to_json()), "steps": n or teacher_steps})
    model.cfg = cfg
    if n == 0 and a.unet == "teacher":
        raise SystemExit("--unet teacher starts from the teacher itself: it needs no warm start (--to 0)")
    out = a.out or runs_dir(stage2_run(n, a.unet), a.smoke)
    trainable = [x for x in model.parameters() if x.requires_grad]
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "to": n, "unet": a.unet, "teacher": t2_sha,
                "stage1": s1_sha, "drop_last_map": a.drop_last_map}
    if n:
        run_args["trajectories"] = a.trajectories
    run, rng = seeded_run(out, model, trainable, a.seed, steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=["step", "loss", "lr"], betas=(0.9, 0.999), warmup=a.steps // 50,
                          log=log)
    what = "ε of the teacher at every timestep" if not n else f"{n} steps along the teacher's {teacher_steps}-step trajectories"
    log(f"student stage2 ({what}): {sum(x.numel() for x in trainable) / 1e6:.2f}M trainable "
        f"(UNet {sum(x.numel() for x in model.unet.parameters()) / 1e6:.2f}M, teacher's "
        f"{sum(x.numel() for x in t2.unet.parameters()) / 1e6:.2f}M), {a.steps} steps of {a.batch}")
    T = sched.cfg.train_timesteps
    if n:
        coarse, stride = grid(sched, n), teacher_steps // n
    while not run.done:
        b = a.batch
        if not n:
            c_s, c_t, fl, fn, maps, maps_t = paired_conditions(a, s1, model, t1, t2, sp, tok, clip_cfg, rng, b)
            z_last, z0 = z_all[fl].float(), z_all[fn].float()
            t = torch.from_numpy(rng.integers(0, T, b))
            z_t = sched.add_noise(z0, torch.randn_like(z0), t)
            with torch.no_grad():
                target = t2.unet(z_t, t, c_t, z_last, maps_t)
            loss = F.mse_loss(model.unet(z_t, t, c_s, z_last, maps), target)
        else:
            r = torch.from_numpy(rng.integers(0, len(traj["widx"]), b))
            i = rng.integers(0, n, b)
            W = sp.windows[traj["widx"][r].numpy()]
            c_s, fl, _, _ = conditions(s1, model, sp, W, traj["second"][r].numpy(), tok, clip_cfg)
            maps = traj["maps"][r]
            z_last = z_all[fl].float()
            t, t_next = torch.tensor([coarse[j] for j in i]), torch.tensor([coarse[j + 1] for j in i])
            z_t = traj["z"][r, torch.from_numpy(i * stride)]
            z_next = traj["z"][r, torch.from_numpy((i + 1) * stride)]
            x_tilde = distillation_target(sched, z_t, t, z_next, t_next)
            a_t = sched.abar(t)[:, None, None, None]
            w = (a_t / (1 - a_t)).clamp(min=1.0)  # truncated SNR
            x0, _ = batched_x0(sched, model.unet(z_t, t, c_s, z_last, maps), t, z_t)
            loss = (w * (x0 - x_tilde) ** 2).mean()
        run.train_step(loss, ckpt_every=a.ckpt_every)
    return finish(run, model, a.export or out / "stage2.safetensors", "stage2", cfg.to_json(), log,
                  f" ({cfg.steps} steps)")


def paired_conditions(a, s1, model, t1, t2, sp, tok, clip_cfg, rng, b: int):
    """`b` random train windows' conditions for the student (its Stage I,
    `model`'s conditioner) and, without gradients, for the teacher, with the
    same box-map blanking: (c_student, c_teacher, last and next frame
    indices, the student's maps, the teacher's)."""
    W = sp.windows[sp.sample(rng, b)]
    second = rng.random(b) < 0.5
    state = rng.bit_generator.state
    c_s, fl, fn, maps = conditions(s1, model, sp, W, second, tok, clip_cfg, rng, a.drop_last_map)
    rng.bit_generator.state = state
    with torch.no_grad():
        c_t, _, _, maps_t = conditions(t1, t2, sp, W, second, tok, clip_cfg, rng, a.drop_last_map)
    return c_s, c_t, fl, fn, maps, maps_t


def distill_stage2_x0(a, t1, s1, s1_sha, t2, t2_sha, sp, tok, clip_cfg, z_all, log) -> int:
    """One step from an x0-prediction teacher. Its DDIM lands on the same
    frame from any step count (docs/RESULTS.md), so there is no trajectory
    to follow: the student learns the teacher's x0 at the 1-step grid's
    timestep, from z_n noised as at inference, on fresh windows and noise
    every batch (student Stage I's conditions for the student, the teacher's
    for the teacher), plus the frame itself: L1 to both. `--unet small`
    starts the UNet from scratch (the conditioner from the teacher's),
    `--unet teacher` from the teacher."""
    if a.to != 1:
        raise SystemExit(f"--to {a.to}: an x0 teacher gives the same frame at every step count; distil it --to 1")
    sched = t2.scheduler
    if a.unet == "small":
        model = student_stage2(t2, t2.vae, SMOKE_UNET if a.smoke else UNET)
        if a.init_student is not None:  # a second round: the small UNet and its conditioner from an earlier run
            init, init_cfg = load_weights(a.init_student, "stage2")
            if init_cfg["unet"] != json.loads(model.cfg.to_json())["unet"]:
                raise SystemExit(f"{a.init_student} has the UNet {init_cfg['unet']}, not the small config's")
            r = model.load_state_dict({k: v for k, v in init.items() if k.startswith(("unet.", "cond."))}, strict=False)
            if r.unexpected_keys or any(k.startswith(("unet.", "cond.")) for k in r.missing_keys):
                raise SystemExit(f"{a.init_student} does not fit the small student: {r.unexpected_keys or r.missing_keys}")
    else:
        model, _ = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
        for name, p in model.named_parameters():
            p.requires_grad_(not name.startswith(("text.", "vae.")))
    cfg = StageTwoConfig.from_dict({**json.loads(model.cfg.to_json()), "steps": 1})
    model.cfg = cfg
    out = a.out or runs_dir(stage2_run(1, a.unet, x0=True), a.smoke)
    trainable = [x for x in model.parameters() if x.requires_grad]
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "to": 1, "unet": a.unet, "teacher": t2_sha,
                "init": a.init_student and hash_file(a.init_student),
                "stage1": s1_sha, "drop_last_map": a.drop_last_map, "loss": "l1(teacher x0) + l1(frame)"}
    pixel = None
    if a.pixel:  # the frame through a frozen decoder, against the true frame's pixels
        dec = pixel_decoder(a.pixel_decoder, t2.vae)
        pixel = (dec, load_frames(Dataset(a.data), a.train_split, dec.cfg.image_size))
        run_args.update(pixel=a.pixel, pixel_decoder=hash_file(a.pixel_decoder),
                        loss=run_args["loss"] + f" + {a.pixel} (l1 + gradient l1)(decoded, frame)")
    cols = ["step", "loss", "teacher", "frame", *(["pixels"] if pixel else []), "lr"]
    run, rng = seeded_run(out, model, trainable, a.seed, steps=a.steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=cols, betas=(0.9, 0.999), warmup=a.steps // 50, log=log)
    log(f"student stage2 (1 step from the x0 teacher): {sum(x.numel() for x in trainable) / 1e6:.2f}M trainable "
        f"(UNet {sum(x.numel() for x in model.unet.parameters()) / 1e6:.2f}M, teacher's "
        f"{sum(x.numel() for x in t2.unet.parameters()) / 1e6:.2f}M), {a.steps} steps of {a.batch}")
    t_one = sched.set_timesteps(1)[0]
    while not run.done:
        b = a.batch
        c_s, c_t, fl, fn, maps, maps_t = paired_conditions(a, s1, model, t1, t2, sp, tok, clip_cfg, rng, b)
        z_last, z0 = z_all[fl].float(), z_all[fn].float()
        t = torch.full((b,), t_one)
        z_t = sched.add_noise(z_last, torch.randn_like(z_last), t)
        with torch.no_grad():
            target = t2.unet(z_t, t, c_t, z_last, maps_t)
        x0 = model.unet(z_t, t, c_s, z_last, maps)
        l_t, l_x = F.l1_loss(x0, target), F.l1_loss(x0, z0)
        if pixel is None:
            run.train_step(l_t + l_x, f"{l_t.item():.5f}", f"{l_x.item():.5f}", ckpt_every=a.ckpt_every)
            continue
        dec, frames = pixel
        y, x = dec.decode(x0), images(frames, np.asarray(fn))
        l_p = (y - x).abs().mean() + gradient_l1(y, x)
        run.train_step(l_t + l_x + a.pixel * l_p, f"{l_t.item():.5f}", f"{l_x.item():.5f}", f"{l_p.item():.5f}",
                       ckpt_every=a.ckpt_every)
    return finish(run, model, a.export or out / "stage2.safetensors", "stage2", cfg.to_json(), log, " (1 step)")


def pixel_decoder(path: Path | None, teacher_vae: Vae) -> Vae:
    """The frozen VAE whose decoder renders a 1-step student's x0 for `--pixel`
    (its latents must be the teacher's: the same scaling factor)."""
    if path is None:
        raise SystemExit("--pixel W renders the student's x0 with a decoder: give --pixel-decoder F (a distilled VAE)")
    sd, cfg = load_weights(path, "vae")
    vae = Vae(VaeConfig.from_dict(cfg))
    vae.load_state_dict(sd)
    if vae.cfg.composite:
        raise SystemExit(f"{path} is a composite decoder (it draws over each window's last frame); "
                         "--pixel renders x0 with a plain one")
    if abs(vae.cfg.scaling_factor - teacher_vae.cfg.scaling_factor) > 1e-6:
        raise SystemExit(f"{path} scales latents by {vae.cfg.scaling_factor}, the teacher by "
                         f"{teacher_vae.cfg.scaling_factor}: not a decoder of these latents")
    for p in vae.parameters():
        p.requires_grad_(False)
    return vae.eval()


def finish(run, model, export: Path, kind: str, config_json: str, log, what: str = "") -> int:
    """Closes the run and exports the weights."""
    run.close()
    save_weights(export, model.eval(), kind, config_json)
    log(f"exported {export}{what}")
    return 0


def stage2_run(n: int, unet: str, x0: bool = False) -> str:
    """The run directory name of a Stage II student (`x0`: from an x0 teacher)."""
    if x0:
        return f"stage2-x0-n{n}-{unet}-unet"
    return "stage2-r0" if n == 0 else f"stage2-n{n}" + ("-teacher-unet" if unet == "teacher" else "")


def stage2_prediction(path: Path) -> str:
    """What a Stage II file's UNet predicts (its scheduler config)."""
    return load_weights(path, "stage2")[1]["scheduler"]["prediction"]


def hash_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def same_weights(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal, or equal within Q8_0's rounding (a block's step is at most its
    max |w| / 127): a Stage II file dequantized from a shipped student
    (`egopm quantize --dtype f32`) holds the teacher's encoder so rounded."""
    if a.shape != b.shape:
        return False
    return torch.equal(a, b) or bool((a - b).abs().max() <= a.abs().max() / 127 + 1e-7)


def decoder_weights(path: Path) -> tuple[dict, dict]:
    """A VAE file's weights and config, or those of the VAE inside a Stage II
    file (a shipped student, dequantized)."""
    try:
        return load_weights(path, "vae")
    except ValueError as e:
        if "'stage2' weights" not in str(e):
            raise
        t2, cfg = load_weights(path, "stage2")
        return {k[len("vae."):]: v for k, v in t2.items() if k.startswith("vae.")}, cfg["vae"]


def assemble(stage2: Path, decoder: Path, export: Path, steps: int | None = None) -> int:
    """A distilled Stage II with the distilled decoder in place of the
    teacher's (the encoder, and so the latent space, is the same); `steps`
    sets its default step count (an x0 teacher's UNet runs as a 1-step
    student unchanged)."""
    t2, cfg = load_weights(stage2, "stage2")
    if steps:
        cfg = {**cfg, "steps": steps}
    v, vcfg = load_weights(decoder, "vae")
    enc = {k: x for k, x in v.items() if k.startswith("encoder.")}
    if any(not same_weights(x, t2[f"vae.{k}"]) for k, x in enc.items()) or len(enc) != sum(
            k.startswith("vae.encoder.") for k in t2):
        raise SystemExit(f"{decoder}'s encoder is not the one in {stage2}: distil the decoder from this teacher")
    model = StageTwo(StageTwoConfig.from_dict({**cfg, "vae": vcfg}))
    model.load_state_dict({**{k: x for k, x in t2.items() if not k.startswith("vae.")},
                           **{f"vae.{k}": x for k, x in v.items()}})
    save_weights(export, model.eval(), "stage2", model.cfg.to_json())
    print(f"exported {export}: {stage2.parent.name} ({cfg['steps']} steps) with the decoder {vcfg['dec_channels']}",
          flush=True)
    return 0


def teacher_latents(ds: Dataset, a, t2: StageTwo) -> torch.Tensor:
    """E(v) of the train split by the teacher's VAE, from the cache Stage II's
    training filled (keyed by the --vae file, which must be the teacher's)."""
    vae, sha = load_module(Vae, VaeConfig, a.vae, "vae")
    own = t2.vae.state_dict()
    if vae.cfg.to_json() != t2.vae.cfg.to_json() or any(not torch.equal(v, own[k]) for k, v in vae.state_dict().items()):
        raise SystemExit(f"{a.vae} is not the VAE inside {a.stage2}; pass the teacher's with --vae")
    return latents(ds, a.train_split, vae, sha)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("part", choices=["stage1", "decoder", "stage2", "all", "assemble", "smoke"])
    p.add_argument("--to", type=int, default=0, help="stage2: the student's steps (0: the ε warm start)")
    p.add_argument("--unet", default="teacher", choices=["small", "teacher"],
                   help="stage2: the student's UNet: the teacher's own (started from its weights; shipped) or the "
                        "small config UNET (from the --to 0 warm start; did not learn to sample, docs/RESULTS.md)")
    p.add_argument("--trajectories", type=int, default=3000, help="stage2 --to N: teacher trajectories to learn from")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--train-split", default="train")
    p.add_argument("--stage1", type=Path, default=ROOT / "assets/stage1.safetensors", help="the Stage I teacher")
    p.add_argument("--stage2", type=Path, default=ROOT / "assets/stage2.safetensors", help="the Stage II teacher")
    p.add_argument("--vae", type=Path, default=ROOT / "assets/vae.safetensors", help="the teacher's VAE (for the latent cache)")
    p.add_argument("--student-stage1", type=Path, default=None, help="stage2: the distilled Stage I (default: its run)")
    p.add_argument("--decoder", type=Path, default=None, help="assemble: the distilled VAE (default: its run)")
    p.add_argument("--dec-channels", type=int, nargs=3, default=DECODER)
    p.add_argument("--predicted", type=float, default=0.0,
                   help="decoder: the share of each batch that is the (x0) teacher's predicted frames, "
                        "against the true next frame (instead of perturbed latents; --trajectories windows)")
    p.add_argument("--init-decoder", type=Path, default=None,
                   help="decoder: start from this distilled VAE's decoder (a VAE file, or a Stage II file's VAE)")
    p.add_argument("--init-slice", action="store_true",
                   help="decoder: start a narrower --dec-channels from --init-decoder's first channels of each width")
    p.add_argument("--frame-weight", type=float, default=0.5,
                   help="decoder: the weight of the frame term (L1 + image-gradient L1 against the true frame) beside "
                        "the teacher term's 1")
    p.add_argument("--composite", action="store_true",
                   help="decoder --predicted: a composite decoder, its frame laid over the last frame through a mask")
    p.add_argument("--adv", type=float, default=0.0,
                   help="decoder: weight of a patch discriminator's term on the student's frames (train.vae_train)")
    p.add_argument("--disc", type=Path, default=None, help="decoder --adv: start the discriminator from this disc.pt")
    p.add_argument("--disc-lr", type=float, default=None, help="decoder --adv: the discriminator's learning rate (default --lr)")
    p.add_argument("--stage1-layers", type=int, nargs="+", default=None,
                   help=f"stage1: the teacher blocks the student's start from (its depth; default {STAGE1_LAYERS})")
    p.add_argument("--vision-pool", type=int, default=None,
                   help="stage1: the student's pooling of Φ_V's patch grid (the teacher's: 2, 17 tokens a frame; 4: 5)")
    p.add_argument("--mask-prompt-pad", action="store_true",
                   help="stage1: the prompt's [PAD]s are no position's keys, so inference leaves them out")
    p.add_argument("--init-student", type=Path, default=None,
                   help="stage2 --to 1 --unet small: start the UNet and conditioner from this student's file")
    p.add_argument("--pixel", type=float, default=0.0,
                   help="stage2 --to 1 from an x0 teacher: weight of an L1 + image-gradient loss on the student's x0 "
                        "decoded by --pixel-decoder, against the true frame")
    p.add_argument("--pixel-decoder", type=Path, default=None, help="stage2 --pixel: the (frozen) VAE that decodes")
    p.add_argument("--drop-last-map", type=float, default=0.2)
    p.add_argument("--lr", type=float, default=None)
    add_run_args(p, ckpt_every=100)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    a.data = a.data or default_data()
    a.smoke = a.part == "smoke"
    if a.smoke:
        return smoke(a)
    a.student_stage1 = a.student_stage1 or runs_dir("stage1", False) / "stage1.safetensors"
    a.decoder = a.decoder or runs_dir("decoder", False) / "vae.safetensors"
    if a.part == "assemble":
        d = a.out or runs_dir(stage2_run(a.to, a.unet), False)  # --out: the stage2 run to assemble
        return assemble(d / "stage2.safetensors", a.decoder, a.export or d / "student-stage2.safetensors",
                        a.to if a.out and a.to else None)
    if a.part == "all":
        if stage2_prediction(a.stage2) == "sample":
            raise SystemExit(f"{a.stage2} is an x0 teacher: its student is its own UNet at 1 step with a decoder "
                             "fine-tuned on its predictions; run the commands of docs/RESULTS.md, \"The shipped student\"")
        if a.out or a.export or a.steps:
            raise SystemExit("`all` runs every part with its defaults; give --out/--export/--steps to one part")
        plan = [("stage1", [], a.student_stage1),
                ("stage2", ["--to", "2"], runs_dir(stage2_run(2, a.unet), False) / "stage2.safetensors"),
                ("decoder", [], a.decoder)]
        for part, extra, done in plan:
            if done.exists():
                print(f"{part} {' '.join(extra)}: {done} exists, skipped", flush=True)
                continue
            if main([part, *extra, *argv_rest(argv)]):
                return 1
        return main(["assemble", "--to", "2", *argv_rest(argv)])
    small = a.unet == "small"
    defaults = {"stage1": (3000, 24, 3e-4), "decoder": (1500, 24, 1e-3),
                "stage2": (1500, 24, 5e-4) if a.to == 0 else (800, 24, 2e-4) if small else (400, 24, 1e-4)}
    if a.part == "stage2" and stage2_prediction(a.stage2) == "sample":  # distill_stage2_x0
        defaults["stage2"] = (2400, 24, 5e-4) if small else (600, 24, 1e-4)
    if a.init_student is not None and (a.part != "stage2" or a.unet != "small" or a.to != 1):
        raise SystemExit("--init-student starts a small 1-step student: give it with stage2 --to 1 --unet small")
    if (a.stage1_layers is not None or a.vision_pool or a.mask_prompt_pad) and a.part != "stage1":
        raise SystemExit("--stage1-layers, --vision-pool and --mask-prompt-pad are for the stage1 part")
    if (a.pixel or a.pixel_decoder) and a.part != "stage2":
        raise SystemExit("--pixel and --pixel-decoder are for the stage2 part (an x0 teacher, --to 1)")
    if (a.adv or a.disc or a.disc_lr) and a.part != "decoder":
        raise SystemExit("--adv, --disc and --disc-lr are for the decoder part")
    if (a.disc or a.disc_lr) and not a.adv:
        raise SystemExit("--disc and --disc-lr are for an adversarial run: give --adv W too")
    steps, batch, lr = defaults[a.part]
    a.steps, a.batch, a.lr = a.steps or steps, a.batch or batch, a.lr or lr
    return {"stage1": distill_stage1, "decoder": distill_decoder, "stage2": distill_stage2}[a.part](a)


def argv_rest(argv) -> list[str]:
    """The options given to `all`, passed on to each part."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return [x for x in argv if x != "all"]


def smoke(a) -> int:
    """Every part in seconds on the given (smoke) teachers, under student-smoke-* runs."""
    base = dict(vars(a))
    for part, fn, extra in [("stage1", distill_stage1, {}), ("decoder", distill_decoder, {"dec_channels": [8, 8, 0]}),
                            ("stage2", distill_stage2, {"to": 0, "unet": "small"}),
                            ("stage2", distill_stage2, {"to": 1, "unet": "small"})]:
        ns = argparse.Namespace(**{**base, "steps": a.steps or 3, "batch": a.batch or 4, "lr": a.lr or 1e-4,
                                   "out": None, "export": None, "trajectories": 6, **extra})
        ns.student_stage1 = runs_dir("stage1", True) / "stage1.safetensors"
        ns.decoder = runs_dir("decoder", True) / "vae.safetensors"
        if fn(ns):
            return 1
    n1 = runs_dir("stage2-n1", True)
    return assemble(n1 / "stage2.safetensors", runs_dir("decoder", True) / "vae.safetensors", n1 / "student-stage2.safetensors")


if __name__ == "__main__":
    sys.exit(main())
