"""Train Stage II (the conditioner and the UNet; ψ, Φ_V, Stage I and the VAE
frozen) with the paper's L_LDM on the windows of the train split.

    python -m train.stage2_train --config base --stage1 assets/stage1.safetensors --vae assets/vae.safetensors
    python -m train.stage2_train --config smoke ...       # seconds, for tests

Each sample draws the frame of t = n+1 from the two states before it, as
Algorithm 1's Stage II loop: half the batch predicts t = 2 from (t = 0, t = 1)
(t = 0 the [MASK] state where missing), half t = 3 from (t = 1, t = 2). In
training the conditions are teacher-forced: the true frame t = 2 stands for
v̂_2, the true action of the drawn state for Stage I's predicted one (so the
action condition is what moves the gripper), and T_A is Stage I's hidden
states over the true narration. The target is ε (or v) for z_{n+1} = E(v_{n+1})
noised at a uniform timestep; z_n is the UNet's concatenated input.
Checkpoints (resumable) and loss.csv in --out; the final weights (ψ
included) go to --export.

`--regression` trains the baseline the issue asks for: the same UNet
(box maps, z_n concatenated, the same conditions) trained with L1 to output
z_{n+1} itself in one step (prediction "sample", the one timestep T - 1 of
a 1-step schedule, its input z_n noised there exactly as at inference), so
it runs through the same pipeline, CLI and evaluation as the diffusion
teacher.

`--ablate cca` / `--ablate action` train the paper's Table 5 ablations with
the same recipe: the conditioner's CCAs without their block mask, or no
action condition at all (action embeddings zeroed, no box maps).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .clip import ClipConfig, text_ids
from .data import Dataset
from .runs import add_run_args, seeded_run
from .scheduler import SchedulerConfig
from .stage1 import StageOne, StageOneConfig, action_vector, prefix_ids
from .stage1_data import ROOT, Split, cache_dir, default_data
from .stage1_train import tail_and_targets
from .stage2 import ConditionConfig, StageTwo, StageTwoConfig
from .tokenizer import load as load_tokenizer
from .unet import UnetConfig
from .vae import Vae, VaeConfig
from .weights import load_weights, save_weights

RUN_PRESETS = {
    # name: (unet config overrides, steps, batch)
    "base": ({}, 8000, 32),
    # the base UNet with the two box-map inputs (unet.box_map); trained by
    # fine-tuning a base run (--init), the new input channels starting at zero
    "maps": ({"box_maps": 2}, 8000, 32),
    "smoke": ({"channels": 16, "heads": 2, "groups": 4, "time_dim": 32, "box_maps": 2}, 20, 4),
}


def load_module(cls, cfg_cls, path: Path, kind: str):
    tensors, cfg = load_weights(path, kind)
    cfg = cfg_cls.from_dict(cfg)
    m = cls(cfg).eval()
    m.load_state_dict(tensors)
    for p in m.parameters():
        p.requires_grad_(False)
    return m, hashlib.sha256(Path(path).read_bytes()).hexdigest()


def latents(ds: Dataset, split: str, vae: Vae, sha: str) -> torch.Tensor:
    """E(v) of every frame of a split (scaled), cached on disk as float16."""
    key = hashlib.sha256(f"{sha}:{ds.manifest['generator_version']}:{split}:{ds.root.resolve()}".encode()).hexdigest()[:16]
    path = cache_dir() / "features" / f"latents-{split}-{key}.npy"
    if path.exists():
        return torch.from_numpy(np.load(path))
    out = []
    size = vae.cfg.image_size
    with torch.no_grad():
        for i in ds.shards(split):
            x = torch.from_numpy(ds.load_shard(i)[f"rgb_{size}"]).permute(0, 3, 1, 2).float() / 255.0
            out += [vae.encode(x[s:s + 256]).half() for s in range(0, len(x), 256)]
    z = torch.cat(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path.with_suffix(".tmp.npy"), z.numpy())
    os.replace(path.with_suffix(".tmp.npy"), path)
    return z


def conditions(s1: StageOne, s2: StageTwo, sp: Split, W: np.ndarray, second: np.ndarray, tok, clip_cfg: ClipConfig,
               rng: np.random.Generator | None = None, drop_last_map: float = 0.0):
    """C, z_n and z_{n+1} frame indices and the UNet's box maps (None if it
    takes none) for windows W: rows with `second` draw t = 3 from (t = 1,
    t = 2), the others t = 2 from (t = 0, t = 1). With `rng`, the last
    frame's map is blanked in a `drop_last_map` share of rows (the CLI and
    the page may give no input boxes)."""
    cfg = s1.cfg
    b = len(W)
    f_prev = np.where(second, W[:, 2], W[:, 1])
    f_last = np.where(second, W[:, 3], W[:, 2])
    f_next = np.where(second, W[:, 4], W[:, 3])
    masked0 = f_prev < 0
    fp = torch.from_numpy(np.maximum(f_prev, 0))
    fl, fn = torch.from_numpy(f_last), torch.from_numpy(f_next)
    feats = torch.stack([sp.feats[fp].float(), sp.feats[fl].float()], 1)
    no = torch.zeros(b, dtype=torch.bool)
    act = lambda f: action_vector(sp.boxes[f], sp.present[f], sp.ee[f], sp.grip[f], cfg, no)
    acts = torch.stack([act(fp), act(fl)], 1)
    m0 = torch.from_numpy(masked0)
    vm = torch.stack([m0, no], 1)
    am = vm.clone()
    prompts = [sp.prompt_ids[e] for e in W[:, 0]]
    narr = [sp.narr_ids[int(t)] for t in f_next]
    ids, _, act_pos = tail_and_targets(cfg, prefix_ids(cfg, prompts, None, am), narr, None)
    with torch.no_grad():
        _, h = s1(ids, feats, vm, acts, am)
        slots = torch.stack([s1.slot_embedding(acts[:, 0], m0), s1.slot_embedding(acts[:, 1], no),
                             s1.slot_embedding(act(fn), no)], 1)
        L = cfg.max_narration_tokens + 1
        t_a = torch.zeros(b, L, cfg.width)
        lens = torch.tensor([len(n) + 1 for n in narr])
        s0 = cfg.narr_start + 1
        for r in range(b):
            t_a[r, : lens[r]] = h[r, s0: s0 + lens[r]]  # narration positions, then the <ACT>
        psi = s2.text(text_ids(tok, [sp.episodes[e]["instruction"] for e in W[:, 0]], clip_cfg))
    vis = torch.where(vm[:, :, None, None], torch.zeros_like(feats), feats)
    c = s2.cond(vis, psi, t_a, lens, slots)
    maps = s2.box_maps(act(fl), act(fn), b)
    if maps is not None and rng is not None and drop_last_map > 0:
        keep = torch.from_numpy(rng.random(b) >= drop_last_map).float()
        maps[:, 0] *= keep[:, None, None]
    return c, fl, fn, maps


def init_from(s2: StageTwo, run_dir: Path) -> str:
    """Loads a Stage II checkpoint's weights into s2, except the (frozen) VAE,
    which stays the one given; a conv_in with fewer input channels fills
    the first ones and leaves the new ones at zero. -> what was loaded."""
    st = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    own = s2.state_dict()
    src = {k: v for k, v in st["model"].items() if not k.startswith("vae.")}
    w = src.get("unet.conv_in.weight")
    if w is not None and w.shape != own["unet.conv_in.weight"].shape:
        new = torch.zeros_like(own["unet.conv_in.weight"])
        if new.shape[0] != w.shape[0] or new.shape[1] < w.shape[1]:
            raise SystemExit(f"{run_dir}: its UNet's conv_in {tuple(w.shape)} does not fit {tuple(new.shape)}")
        new[:, : w.shape[1]] = w
        src["unet.conv_in.weight"] = new
    missing = [k for k in own if not k.startswith("vae.") and k not in src]
    if missing:
        raise SystemExit(f"{run_dir}: its checkpoint lacks {missing[:5]}…; --init needs the same UNet and conditioner")
    s2.load_state_dict({**own, **src})
    return f"{run_dir} @ step {st['step']}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="base", choices=sorted(RUN_PRESETS))
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--stage1", type=Path, default=ROOT / "assets/stage1.safetensors")
    p.add_argument("--vae", type=Path, default=ROOT / "assets/vae.safetensors")
    p.add_argument("--clip", type=Path, default=ROOT / "assets/clip.safetensors")
    p.add_argument("--train-split", default="train")
    add_run_args(p, ckpt_every=200)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--prediction", default="epsilon", choices=["epsilon", "v", "sample"],
                   help="what the UNet predicts (with --regression: x0, always)")
    p.add_argument("--ablate", choices=["cca", "action"], default=None,
                   help="a Table 5 ablation: the CCAs without the block mask, or no action condition (train/stage2.py)")
    p.add_argument("--regression", action="store_true",
                   help="the one-step regression baseline (module doc): x0 at t = T - 1 with L1, exported with 1 step")
    p.add_argument("--init", type=Path, default=None,
                   help="a Stage II run directory to start from (its checkpoint's weights; a new VAE and new input "
                        "channels allowed: those start from the --vae file and from zero)")
    p.add_argument("--drop-last-map", type=float, default=0.2,
                   help="share of samples whose last-frame box map is blanked (box-map UNets)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    overrides, steps, bsz = RUN_PRESETS[a.config]
    steps, bsz = a.steps or steps, a.batch or bsz
    prediction = "sample" if a.regression else a.prediction
    data = a.data or default_data()
    out = a.out or cache_dir() / "runs" / (f"stage2-{a.config}{'-regression' if a.regression else ''}"
                                           f"{f'-no-{a.ablate}' if a.ablate else ''}")
    export = a.export or (ROOT / "assets/stage2.safetensors" if a.config == "base" else out / "stage2.safetensors")
    out.mkdir(parents=True, exist_ok=True)
    tok = load_tokenizer()
    s1, s1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    vae, vae_sha = load_module(Vae, VaeConfig, a.vae, "vae")
    clip_t, clip_cfg = load_weights(a.clip, "clip")
    clip_cfg = ClipConfig.from_dict(clip_cfg)
    ds = Dataset(data)
    sp = Split(ds, a.train_split, s1.vision, s1.cfg, tok, s1_sha, log=lambda m: print(m, flush=True))
    z_all = latents(ds, a.train_split, vae, vae_sha)
    if a.ablate == "action":  # no action condition: no box maps either (they are the action's boxes)
        overrides = {**overrides, "box_maps": 0}
    unet = UnetConfig(latent_channels=vae.cfg.latent_channels, **overrides)
    cfg = StageTwoConfig(
        clip=asdict(clip_cfg), vae=json.loads(vae.cfg.to_json()), unet=asdict(unet),
        cond=ConditionConfig(vision_width=clip_cfg.vision_width, text_width=clip_cfg.embed_dim,
                             stage1_width=s1.cfg.width, width=unet.cond_width, heads=unet.heads,
                             causal=a.ablate != "cca", action=a.ablate != "action").to_dict(),
        scheduler=asdict(SchedulerConfig(prediction=prediction)), **({"steps": 1} if a.regression else {}))
    torch.manual_seed(a.seed)
    s2 = StageTwo(cfg)
    s2.text.load_state_dict({k[len("text."):]: v for k, v in clip_t.items() if k.startswith("text.")})
    s2.vae.load_state_dict(vae.state_dict())
    for p_ in s2.vae.parameters():
        p_.requires_grad_(False)
    run_args = {"steps": steps, "batch": bsz, "lr": a.lr, "seed": a.seed, "data": str(data), "stage1": s1_sha,
                "regression": a.regression,
                **({"ablate": a.ablate} if a.ablate else {}),
                "vae": vae_sha}
    if unet.box_maps:
        run_args["drop_last_map"] = a.drop_last_map
    if a.init is not None:
        run_args["init"] = init_from(s2, a.init)
    trainable = [x for x in s2.parameters() if x.requires_grad]
    log = lambda m: print(m, flush=True)
    run, rng = seeded_run(out, s2, trainable, a.seed, steps=steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=["step", "loss", "lr"], betas=(0.9, 0.999), warmup=steps // 50,
                          log=log)
    log(f"stage2-{a.config}: {sum(x.numel() for x in trainable) / 1e6:.2f}M trainable parameters, {steps} steps of {bsz}")
    T = s2.scheduler.cfg.train_timesteps
    while not run.done:
        W = sp.windows[sp.sample(rng, bsz)]
        second = rng.random(bsz) < 0.5
        c, fl, fn, maps = conditions(s1, s2, sp, W, second, tok, clip_cfg, rng, a.drop_last_map)
        z_last, z0 = z_all[fl].float(), z_all[fn].float()
        noise = torch.randn_like(z0)
        if a.regression:  # the 1-step schedule's timestep, from z_n noised as at inference
            t = torch.full((bsz,), s2.scheduler.set_timesteps(1)[0])
            loss = F.l1_loss(s2.unet(s2.scheduler.add_noise(z_last, noise, t), t, c, z_last, maps), z0)
        else:
            t = torch.from_numpy(rng.integers(0, T, bsz))
            z_t = s2.scheduler.add_noise(z0, noise, t)
            loss = F.mse_loss(s2.unet(z_t, t, c, z_last, maps), s2.scheduler.target(z0, noise, t))
        run.train_step(loss, ckpt_every=a.ckpt_every)
    run.close()
    s2.eval()
    save_weights(export, s2, "stage2", cfg.to_json())
    print(f"exported {export}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
