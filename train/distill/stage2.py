"""The student's Stage II. From an ε (or a flow) teacher, step distillation: a warm
start (`--to 0`) trains the small UNet and conditioner to output the
teacher's ε at every timestep, on the student Stage I's conditions (the
teacher sees its own); alone it samples badly (docs/ARCHITECTURE.md: errors in ε
at high noise are amplified ~15x in x0), so `--to N` then learns N steps
from the teacher's own sampling: its DDIM trajectories over its steps from
z_n noised as at inference (`teacher_trajectories`, cached), and for each
student step t_i -> t_{i+1} of the N-step grid the x̃ of progressive
distillation (Salimans & Ho 2022: the x0 whose one DDIM step lands where
the teacher's steps land; for flow, one Euler step), loss on x0 weighted by
max(SNR, 1). The trajectories are sampled with the teacher's guidance
scales, so the student learns the guided path in one pass a step (the
guidance distilled into it). From an x0
teacher the student is one step (`distill_x0`): the teacher's x0 and the
frame itself, L1 to both; `--pixel W --pixel-decoder F` adds its x0
decoded by a frozen decoder against the true frame.

    python -m train.distill stage2 --to 1 --unet small --stage2 F --vae F [--init-student F] [--out DIR]
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from train import ddp
from train.data import Dataset
from train.distill.common import (add_common_args, cache_lookup, cache_store, finish, hash_file, prepare, runs_dir,
                                  teacher_latents)
from train.distill.stage1 import student_split
from train.io.weights import load_module, load_weights
from train.model.clip import ClipConfig
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split
from train.model.stage2 import StageTwo, StageTwoConfig
from train.model.stage2.data import conditions, keep_last_maps
from train.model.stage2.vae import Vae, VaeConfig
from train.model.stage2.vae_train import gradient_l1, images, load_frames
from train.model.tokenizer import load as load_tokenizer
from train.runs import log, seeded_run

UNET = {"channels": 24, "time_dim": 96}  # the small UNet (over the teacher's config)
SMOKE_UNET = {"channels": 8, "heads": 2, "groups": 4, "time_dim": 16}


def add_args(p) -> None:
    add_common_args(p)
    p.add_argument("--to", type=int, default=0, help="the student's steps (0: the ε warm start)")
    p.add_argument("--unet", default="teacher", choices=["small", "teacher"],
                   help="the student's UNet: the teacher's own (started from its weights) or the small config UNET "
                        "(shipped, from an x0 teacher; from an ε teacher it starts from the --to 0 warm start)")
    p.add_argument("--trajectories", type=int, default=3000, help="--to N: teacher trajectories to learn from")
    p.add_argument("--student-stage1", type=Path, default=None, help="the distilled Stage I (default: its run)")
    p.add_argument("--init-student", type=Path, default=None,
                   help="--to 1 --unet small: start the UNet and conditioner from this student's file")
    p.add_argument("--pixel", type=float, default=0.0,
                   help="--to 1 from an x0 teacher: weight of an L1 + image-gradient loss on the student's x0 "
                        "decoded by --pixel-decoder, against the true frame")
    p.add_argument("--pixel-decoder", type=Path, default=None, help="--pixel: the (frozen) VAE that decodes")
    p.add_argument("--warm", type=Path, default=None,
                   help="--to N --unet small: the warm start's file (default: the --to 0 run's in its run folder)")
    p.add_argument("--drop-last-map", type=float, default=0.2)


def distillation_target(sched, z_t: torch.Tensor, t: torch.Tensor, z_next: torch.Tensor, t_next: torch.Tensor):
    """x̃ (Salimans & Ho, Algorithm 2): the x0 whose one DDIM step (flow: one
    Euler step) from (z_t, t) lands on z_next at t_next (-1: clean, where x̃
    = z_next). With x_t = α x0 + σ ε: x̃ = (z_next − r z_t) / (α_n − r α_t),
    r = σ_n / σ_t."""
    (a_t, s_t), (a_n, s_n) = sched.coefficients(t, z_t), sched.coefficients(t_next, z_t)
    r = s_n / s_t
    return (z_next - r * z_t) / (a_n - r * a_t)


def grid(sched, n: int) -> list:
    """The sampling grid of n steps (trailing DDIM, or flow's σ·T), then -1 (clean)."""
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


def teacher_trajectories(a, ds: Dataset, t1: StageOne, t2: StageTwo, sp: Split, tok, clip_cfg, z_all) -> dict:
    """The teacher's own sampling, as at inference (`StageTwo.sample`: DDIM
    over its steps from z_n noised to the last timestep, on its Stage I's
    teacher-forced conditions) for --trajectories random train windows:
    the window, which frame it draws, the box maps and z at every grid
    point (n, steps + 1, C, s, s). Cached under $EGOPM_CACHE/features."""
    sched, steps = t2.scheduler, t2.cfg.steps
    path, hit = cache_lookup("trajectories", "", a, ds, a.drop_last_map)
    if hit is not None:
        return hit
    rng = np.random.default_rng(a.seed + 1)
    g = torch.Generator().manual_seed(a.seed + 1)
    t0 = torch.tensor(grid(sched, steps)[0])
    out = {"widx": [], "second": [], "maps": [], "z": []}
    with torch.no_grad():
        for start in range(0, a.trajectories, 64):
            b = min(64, a.trajectories - start)
            widx = sp.sample(rng, b)
            second = rng.random(b) < 0.5
            keep = keep_last_maps(t2, rng, b, a.drop_last_map)
            (c, maps), fl, _, guide = conditions(t1, t2, sp, sp.windows[widx], second, tok, clip_cfg, keep,
                                                 guide=t2.cfg.guidance)
            z_last = z_all[fl].float()
            noise = torch.randn(z_last.shape, generator=g)
            zs = [sched.add_noise(z_last, noise, t0.expand(b))]
            t2.sample(z_last, c, noise, steps, 1.0, lambda i, t, x0, x: zs.append(x), maps, guide)
            for k, v in [("widx", torch.from_numpy(widx)), ("second", torch.from_numpy(second)), ("maps", maps),
                         ("z", torch.stack(zs, 1))]:
                out[k].append(v)
            log(f"teacher trajectories {start + b}/{a.trajectories}")
    return cache_store(path, {k: torch.cat(v) for k, v in out.items()})


def teacher_view(sp: Split) -> Split:
    """The split as the teacher reads it: its own Φ_V features where the
    student's Stage I has another Φ_V (`Split.teacher_feats`), the same
    windows and labels."""
    if sp.teacher_feats is None:
        return sp
    view = copy.copy(sp)
    view.feats, view.teacher_feats = sp.teacher_feats, None
    return view


def own_vision(s1: StageOne, t1: StageOne) -> bool:
    """Whether the student's Stage I has a Φ_V of its own (train.distill vision)."""
    own = t1.vision.state_dict()
    return s1.cfg.clip != t1.cfg.clip or any(not torch.equal(v, own[k]) for k, v in s1.vision.state_dict().items())


def paired_conditions(a, s1, model, t1, t2, sp, tok, clip_cfg, rng, b: int):
    """`b` random train windows (the global batch; this rank's rows kept)
    and their conditions for the student (its Stage I, `model`'s
    conditioner) and, without gradients, for the teacher, with the same
    box-map blanking: (c_student, c_teacher, last and next frame indices,
    the student's maps, the teacher's)."""
    W = sp.windows[sp.sample(rng, b)]
    second = rng.random(b) < 0.5
    keep = keep_last_maps(t2, rng, b, a.drop_last_map)
    W, second, keep = (ddp.shard(x) for x in (W, second, keep))
    c_s, fl, fn, maps = conditions(s1, model, sp, W, second, tok, clip_cfg, keep)
    with torch.no_grad():
        c_t, _, _, maps_t = conditions(t1, t2, teacher_view(sp), W, second, tok, clip_cfg, keep)
    return c_s, c_t, fl, fn, maps, maps_t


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


def stage2_run(n: int, unet: str, x0: bool = False) -> str:
    """The run directory name of a Stage II student (`x0`: from an x0 teacher)."""
    if x0:
        return f"stage2-x0-n{n}-{unet}-unet"
    return "stage2-r0" if n == 0 else f"stage2-n{n}" + ("-teacher-unet" if unet == "teacher" else "")


def stage2_prediction(path: Path) -> str:
    """What a Stage II file's UNet predicts (its scheduler config)."""
    return load_weights(path, "stage2")[1]["scheduler"]["prediction"]


def run(a) -> int:
    small = a.unet == "small"
    if stage2_prediction(a.stage2) == "sample":
        prepare(a, *((2400, 24, 5e-4) if small else (600, 24, 1e-4)))
    else:
        prepare(a, *((1500, 24, 5e-4) if a.to == 0 else (800, 24, 2e-4) if small else (400, 24, 1e-4)))
    if a.warm is not None and not (small and a.to):
        raise SystemExit("--warm starts a small N-step student from its warm start: give it with --to N --unet small")
    if a.init_student is not None and (not small or a.to != 1):
        raise SystemExit("--init-student starts a small 1-step student: give it with --to 1 --unet small")
    a.student_stage1 = a.student_stage1 or runs_dir("stage1", a.smoke) / "stage1.safetensors"
    tok = load_tokenizer(a.tokenizer)
    t1, t1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    s1, s1_sha = load_module(StageOne, StageOneConfig, a.student_stage1, "stage1")
    t2, t2_sha = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    clip_cfg = ClipConfig.from_dict(json.loads(t2.cfg.to_json())["clip"])
    sched = t2.scheduler
    ds = Dataset(a.data)
    with ddp.rank_zero_first():  # the student's features, and the teacher's beside them where they differ
        sp = student_split(ds, a.train_split, t1, t1_sha, s1.vision if own_vision(s1, t1) else None, s1_sha, tok)
        z_all = teacher_latents(ds, a, t2)
    n, teacher_steps = a.to, t2.cfg.steps
    if sched.cfg.prediction == "sample":
        return distill_x0(a, t1, s1, s1_sha, t2, t2_sha, sp, tok, clip_cfg, z_all)
    if a.pixel:
        raise SystemExit("--pixel is for a 1-step student of an x0 teacher (this teacher predicts "
                         f"{sched.cfg.prediction})")
    if n and (n > teacher_steps or teacher_steps % n):
        raise SystemExit(f"--to {n}: the student's steps must divide the teacher's {teacher_steps}")
    if n == 0 and not small:
        raise SystemExit("--unet teacher starts from the teacher itself: it needs no warm start (--to 0)")
    if n == 0:
        # the teacher's VAE rides along (the UNet never runs the decoder); `assemble` puts the distilled one in
        model = student_stage2(t2, t2.vae, SMOKE_UNET if a.smoke else UNET)
        traj = None
    else:
        if not small:  # the teacher's UNet and conditioner, fewer steps
            init = a.stage2
        else:
            init = a.warm or runs_dir("stage2-r0", a.smoke) / "stage2.safetensors"
            if not init.exists():
                raise SystemExit(f"--to {n} starts from the warm start: run `python -m train.distill stage2 --to 0` "
                                 f"first ({init} is missing)")
        model, _ = load_module(StageTwo, StageTwoConfig, init, "stage2")
        for name, p in model.named_parameters():
            p.requires_grad_(not name.startswith(("text.", "vae.")))
        with ddp.rank_zero_first():
            traj = teacher_trajectories(a, ds, t1, t2, teacher_view(sp), tok, clip_cfg, z_all)
    cfg = StageTwoConfig.from_dict({**json.loads(model.cfg.to_json()), "steps": n or teacher_steps,
                                    # it learns the guided trajectories in one pass a step: no guidance of its own
                                    **({"guidance_action": 1.0, "guidance_text": 1.0} if n else {})})
    model.cfg = cfg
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
    if n:
        coarse, stride = grid(sched, n), teacher_steps // n
    while not run.done:  # every random number of the global batch drawn, this rank's rows kept
        b = a.batch
        if not n:
            c_s, c_t, fl, fn, maps, maps_t = paired_conditions(a, s1, model, t1, t2, sp, tok, clip_cfg, rng, b)
            t = ddp.shard(sched.draw_times(rng, b))
            z_last, z0 = z_all[fl].float(), z_all[fn].float()
            z_t = sched.add_noise(z0, ddp.shard(torch.randn(b, *z0.shape[1:])), t)
            with torch.no_grad():
                target = t2.unet(z_t, t, c_t, z_last, maps_t)
            loss = F.mse_loss(model.unet(z_t, t, c_s, z_last, maps), target)
        else:
            r = torch.from_numpy(rng.integers(0, len(traj["widx"]), b))
            i = rng.integers(0, n, b)
            r, i = ddp.shard(r), ddp.shard(i)
            W = sp.windows[traj["widx"][r].numpy()]
            c_s, fl, _, _ = conditions(s1, model, sp, W, traj["second"][r].numpy(), tok, clip_cfg)
            maps = traj["maps"][r]
            z_last = z_all[fl].float()
            t, t_next = torch.tensor([coarse[j] for j in i]), torch.tensor([coarse[j + 1] for j in i])
            z_t = traj["z"][r, torch.from_numpy(i * stride)]
            z_next = traj["z"][r, torch.from_numpy((i + 1) * stride)]
            x_tilde = distillation_target(sched, z_t, t, z_next, t_next)
            al, si = sched.coefficients(t, z_t)
            w = (al ** 2 / si ** 2).clamp(min=1.0)  # truncated SNR
            x0, _ = sched.pred_x0(model.unet(z_t, t, c_s, z_last, maps), t, z_t)
            loss = (w * (x0 - x_tilde) ** 2).mean()
        run.train_step(loss, ckpt_every=a.ckpt_every)
    return finish(run, model, a.export or out / "stage2.safetensors", "stage2", cfg.to_json(), log,
                  f" ({cfg.steps} steps)")


def distill_x0(a, t1, s1, s1_sha, t2, t2_sha, sp, tok, clip_cfg, z_all) -> int:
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
        t = torch.full((len(fl),), t_one)
        z_t = sched.add_noise(z_last, ddp.shard(torch.randn(b, *z_last.shape[1:])), t)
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
