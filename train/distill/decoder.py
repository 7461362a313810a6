"""The student's decoder: D_student(z) against D_teacher(z) and the frame
(L1 and image-gradient L1) on the train split's latents, with no
convolution at full resolution (a pixel shuffle: `--dec-channels A B 0`);
the encoder is the teacher's, so the latent space is the same. With an x0
teacher, `--predicted P` makes a share P of each batch the teacher's own
predicted frames (`teacher_predictions`, cached) against the true next
frame; `--composite` a composite decoder laid over the last frame through
a learned mask; `--adv W` a patch discriminator (train.model.stage2.vae_train).

    python -m train.distill decoder --stage2 F --vae F --dec-channels 64 32 0 [--predicted 0.9]
        [--composite --frame-weight 8] [--adv 0.5 --disc RUN/disc.pt --disc-lr 1e-4]
        [--init-decoder F [--init-slice]] [--out DIR]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from train import ddp
from train.data import Dataset
from train.distill.common import add_common_args, cache_lookup, cache_store, finish, hash_file, prepare, runs_dir, \
    teacher_latents
from train.io.weights import load_module, load_weights
from train.model.clip import ClipConfig
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split
from train.model.stage2 import StageTwo, StageTwoConfig
from train.model.stage2.data import conditions
from train.model.stage2.vae import Vae, VaeConfig
from train.model.stage2.vae_train import Adversary, gradient_l1, images, load_frames
from train.model.tokenizer import load as load_tokenizer
from train.runs import log, seeded_run

DECODER = [64, 32, 0]  # 0: no full-resolution stage, a pixel-shuffle output (train/model/stage2/vae.py)


def add_args(p) -> None:
    add_common_args(p)
    p.add_argument("--dec-channels", type=int, nargs="+", default=DECODER,
                   help="the decoder's widths from the latents up, one per resolution as the teacher's VAE has them")
    p.add_argument("--predicted", type=float, default=0.0,
                   help="the share of each batch that is the (x0) teacher's predicted frames, against the true next "
                        "frame (instead of perturbed latents; --trajectories windows)")
    p.add_argument("--trajectories", type=int, default=3000, help="--predicted: the teacher's windows to learn from")
    p.add_argument("--init-decoder", type=Path, default=None,
                   help="start from this distilled VAE's decoder (a VAE file, or a Stage II file's VAE)")
    p.add_argument("--init-slice", action="store_true",
                   help="start a narrower --dec-channels from --init-decoder's first channels of each width")
    p.add_argument("--frame-weight", type=float, default=0.5,
                   help="the weight of the frame term (L1 + image-gradient L1 against the true frame) beside "
                        "the teacher term's 1")
    p.add_argument("--composite", action="store_true",
                   help="--predicted: a composite decoder, its frame laid over the last frame through a mask")
    p.add_argument("--adv", type=float, default=0.0,
                   help="weight of a patch discriminator's term on the student's frames (train.model.stage2.vae_train)")
    p.add_argument("--disc", type=Path, default=None, help="--adv: start the discriminator from this disc.pt")
    p.add_argument("--disc-lr", type=float, default=None, help="--adv: the discriminator's learning rate (default --lr)")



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


def teacher_predictions(a, ds: Dataset, t1: StageOne, t2: StageTwo, sp: Split, tok, clip_cfg, z_all, log) -> dict:
    """The teacher's frames (latents) for --trajectories random train
    windows, on its Stage I's teacher-forced conditions: an x0-prediction
    teacher's one step from z_n noised as at inference, a generative
    teacher's whole sampling over its steps with its guidance scales (as
    `egopm predict` draws them, one noise a window); {"z": (n, C, s, s),
    "next": the true next frame's index, "last": the last observed
    frame's}. Cached under $EGOPM_CACHE/features."""
    sched = t2.scheduler
    if sched.cfg.prediction != "sample":
        return sampled_predictions(a, ds, t1, t2, sp, tok, clip_cfg, z_all, log)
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


def sampled_predictions(a, ds: Dataset, t1: StageOne, t2: StageTwo, sp: Split, tok, clip_cfg, z_all, log) -> dict:
    """`teacher_predictions` of a generative (ε, v or flow) teacher."""
    path, hit = cache_lookup("predictions", f"sampled:{t2.cfg.steps}:{t2.cfg.strength}:", a, ds)
    if hit is not None:
        return hit
    rng = np.random.default_rng(a.seed + 2)
    g = torch.Generator().manual_seed(a.seed + 2)
    zs, nxt, lst = [], [], []
    with torch.no_grad():
        for start in range(0, a.trajectories, 64):
            b = min(64, a.trajectories - start)
            W = sp.windows[sp.sample(rng, b)]
            (c, maps), fl, fn, guide = conditions(t1, t2, sp, W, rng.random(b) < 0.5, tok, clip_cfg,
                                                 guide=t2.cfg.guidance)
            z_last = z_all[fl].float()
            noise = torch.randn(z_last.shape, generator=g)
            zs.append(t2.sample(z_last, c, noise, t2.cfg.steps, t2.cfg.strength, None, maps, guide))
            nxt.append(fn)
            lst.append(fl)
            log(f"teacher samples {start + b}/{a.trajectories}")
    return cache_store(path, {"z": torch.cat(zs), "next": torch.cat(nxt), "last": torch.cat(lst)})


def run(a) -> int:
    prepare(a, 1500, 24, 1e-3)
    if (a.disc or a.disc_lr) and not a.adv:
        raise SystemExit("--disc and --disc-lr are for an adversarial run: give --adv W too")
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
    with ddp.rank_zero_first():
        z_all = teacher_latents(ds, a, t2)
    out = a.out or runs_dir("decoder", a.smoke)
    params = list(model.decoder.parameters())
    run_args = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "teacher": str(a.stage2),
                "frame_weight": a.frame_weight}
    pred = None
    if a.predicted:  # the teacher's own frames to draw, with the true next frame as the target
        tok = load_tokenizer(a.tokenizer)
        t1, t1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
        clip_cfg = ClipConfig.from_dict(json.loads(t2.cfg.to_json())["clip"])
        with ddp.rank_zero_first():
            sp = Split(ds, a.train_split, t1.vision, t1.cfg, tok, t1_sha, log=log)
            pred = teacher_predictions(a, ds, t1, t2, sp, tok, clip_cfg, z_all, log)
        run_args.update(predicted=a.predicted, windows=a.trajectories)
        if a.composite:
            run_args["composite"] = True
    if a.init_decoder is not None:
        init, init_cfg = decoder_weights(a.init_decoder)
        narrower = init_cfg["dec_channels"] != cfg.dec_channels
        if narrower and not (a.init_slice and all(n <= m for n, m in zip(cfg.dec_channels, init_cfg["dec_channels"]))
                             and (cfg.dec_channels[-1] == 0) == (init_cfg["dec_channels"][-1] == 0)):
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
        # every random number of the global batch, in every mode the same stream; this rank's rows kept
        idx = rng.integers(0, len(frames), a.batch)
        off = torch.from_numpy(rng.random(a.batch) < (a.predicted if pred is not None else 0.5))
        r = rng.integers(0, len(pred["z"]), a.batch) if pred is not None else None
        noise = torch.randn(a.batch, *z_all.shape[1:]) if pred is None else None
        idx, off, r, noise = (ddp.shard(v) for v in (idx, off, r, noise))
        last = dz = None
        if not a.composite:  # (a composite batch is all windows: these frames go unused)
            x = images(frames, idx)
        with torch.no_grad():
            if a.composite:
                # predicted windows: the share P their predicted latent, the rest their true next latent
                z = torch.where(off[:, None, None, None], pred["z"][r], z_all[pred["next"][r]].float())
                x = images(frames, pred["next"][r].numpy())
                last = images(frames, pred["last"][r].numpy())
                dz = (z - z_all[pred["last"][r]].float()) / cfg.scaling_factor
            elif pred is not None:
                # a share of the batch is the teacher's predicted x0 of a window, the target its true next frame
                z = torch.where(off[:, None, None, None], pred["z"][r], z_all[idx].float())
                x = torch.where(off[:, None, None, None], images(frames, pred["next"][r].numpy()), x)
            else:
                # half the batch off the data manifold, like a denoising step's predicted x0
                z = z_all[idx].float() + noise * 0.3 * off.float()[:, None, None, None]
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
        v = ddp.mean(loss).item()
        run.record(f"{ddp.mean(loss + term).item():.5f}", f"{l_t.item():.5f}", f"{l_x.item():.5f}", f"{gen:.4f}",
                   f"{d_loss:.4f}", f"{lam:.4f}", f"{lr:.6f}")
        run.ema = v if run.ema is None else 0.95 * run.ema + 0.05 * v
        if run.step % 20 == 0 or run.done:
            run.progress(f"pixel loss {run.ema:.4f} disc {d_loss:.3f} λ {lam:.4f} lr {lr:.2e}")
        run.maybe_save(a.ckpt_every)
        adv.maybe_save(run.step, a.ckpt_every, run.done)
    return finish(run, model, a.export or out / "vae.safetensors", "vae", cfg.to_json(), log)
