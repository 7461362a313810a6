"""Train Stage II (the conditioner and the UNet; ψ, Φ_V, Stage I and the VAE
frozen) with the paper's L_LDM on the windows of the train split.

    python -m train.model.stage2.train --config base --stage1 assets/stage1.safetensors --vae assets/vae.safetensors
    python -m train.model.stage2.train --config smoke ...       # seconds, for tests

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

`--regression` trains the one-step regression baseline: the same UNet
(box maps, z_n concatenated, the same conditions) trained with L1 to output
z_{n+1} itself in one step (prediction "sample", the one timestep T - 1 of
a 1-step schedule, its input z_n noised there exactly as at inference), so
it runs through the same pipeline, CLI and evaluation as the diffusion
teacher.

`--changed-weight W` weights each latent position's loss by how much it
changes from z_n to z_{n+1} (`data.changed_weights`), so that the UNet's
capacity goes to what moves rather than to copying the static rest.

`--ablate cca` / `--ablate action` train the paper's Table 5 ablations with
the same recipe: the conditioner's CCAs without their block mask, or no
action condition at all (action embeddings zeroed, no box maps).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import torch
from torch.nn import functional as F

from train import ROOT, cache_dir, ddp
from train.data import Dataset, default_data
from train.diffusion.scheduler import SchedulerConfig
from train.io.weights import load_module, load_weights, save_weights
from train.model.clip import ClipConfig
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage1.data import Split
from train.model.stage2 import ConditionConfig, StageTwo, StageTwoConfig
from train.model.stage2.data import changed_weights, conditions, drop_rows, keep_last_maps, latents
from train.model.stage2.unet import UnetConfig
from train.model.stage2.vae import Vae, VaeConfig
from train.model.tokenizer import load as load_tokenizer
from train.runs import add_run_args, log, seeded_run

RUN_PRESETS = {
    # name: (unet config overrides, steps, batch)
    "base": ({}, 8000, 32),
    # the base UNet with the two box-map inputs (unet.box_map); trained by
    # fine-tuning a base run (--init), the new input channels starting at zero
    "maps": ({"box_maps": 2}, 8000, 32),
    "smoke": ({"channels": 16, "heads": 2, "groups": 4, "time_dim": 32, "box_maps": 2}, 20, 4),
}


def init_from(s2: StageTwo, run_dir: Path) -> str:
    """Loads a Stage II checkpoint's weights into s2, except the frozen VAE
    and ψ (the text encoder), which stay the ones given (a new CLIP and
    tokenizer: the conditioner learns their features from the old ones'
    start); a conv_in with fewer input channels fills the first ones and
    leaves the new ones at zero. -> what was loaded."""
    if run_dir.suffix == ".safetensors":  # a Stage II weight file (a shipped teacher)
        st = {"model": load_weights(run_dir, "stage2")[0], "step": "its end"}
    else:
        st = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    own = s2.state_dict()
    src = {k: v for k, v in st["model"].items() if not k.startswith(("vae.", "text."))}
    fresh = [k for k in ("unet.conv_in.weight", "unet.conv_in.bias", "unet.conv_out.weight", "unet.conv_out.bias")
             if k in src and src[k].shape != own[k].shape and s2.unet.cfg.latent_channels != _latents_of(src)]
    for k in fresh:  # another latent space (a new VAE's channels): the UNet's ends start afresh
        del src[k]
    w = src.get("unet.conv_in.weight")
    if w is not None and w.shape != own["unet.conv_in.weight"].shape:
        new = torch.zeros_like(own["unet.conv_in.weight"])
        if new.shape[0] != w.shape[0] or new.shape[1] < w.shape[1]:
            raise SystemExit(f"{run_dir}: its UNet's conv_in {tuple(w.shape)} does not fit {tuple(new.shape)}")
        new[:, : w.shape[1]] = w
        src["unet.conv_in.weight"] = new
    missing = [k for k in own if not k.startswith(("vae.", "text.")) and k not in src and k not in fresh]
    if missing:
        raise SystemExit(f"{run_dir}: its checkpoint lacks {missing[:5]}…; --init needs the same UNet and conditioner")
    s2.load_state_dict({**own, **src})
    return f"{run_dir} @ step {st['step']}" + (f" (the UNet's conv_in and conv_out new: {_latents_of(st['model'])} "
                                              f"latent channels there)" if fresh else "")


def _latents_of(state: dict) -> int:
    return state["unet.conv_out.weight"].shape[0]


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
    p.add_argument("--prediction", default="epsilon", choices=["epsilon", "v", "sample", "flow"],
                   help="what the UNet predicts (with --regression: x0, always; flow: rectified flow's velocity)")
    p.add_argument("--shift", type=float, default=1.0, help="flow: the sampling schedule's time shift")
    p.add_argument("--steps-default", type=int, default=None,
                   help="the denoising steps written into the file (default 8; 1 with --regression)")
    p.add_argument("--drop-text", type=float, default=0.0,
                   help="share of samples whose text condition is dropped (classifier-free guidance; 0.1 is usual)")
    p.add_argument("--drop-action", type=float, default=0.0,
                   help="share of samples whose action condition (embeddings, box maps) is dropped")
    p.add_argument("--guidance-action", type=float, default=1.0, help="the action's guidance scale written into the file")
    p.add_argument("--guidance-text", type=float, default=1.0, help="the text's guidance scale written into the file")
    p.add_argument("--ablate", choices=["cca", "action"], default=None,
                   help="a Table 5 ablation: the CCAs without the block mask, or no action condition (train/model/stage2/fusion.py)")
    p.add_argument("--regression", action="store_true",
                   help="the one-step regression baseline (module doc): x0 at t = T - 1 with L1, exported with 1 step")
    p.add_argument("--init", type=Path, default=None,
                   help="a Stage II run directory (its checkpoint's weights) or weight file to start from (a new VAE "
                        "and new input channels allowed: those start from the --vae file and from zero; a VAE of "
                        "other latent channels: the UNet's conv_in and conv_out start afresh)")
    p.add_argument("--drop-last-map", type=float, default=0.2,
                   help="share of samples whose last-frame box map is blanked (box-map UNets)")
    p.add_argument("--eval-split", default=None, help="evaluate the exported model on this split (train.eval.stage2)")
    p.add_argument("--eval-windows", type=int, default=256, help="--eval-split windows to evaluate")
    p.add_argument("--changed-weight", type=float, default=0.0,
                   help="weight the loss where the latents change from z_n to z_{n+1} (data.changed_weights); 0: uniform")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    ddp.init()
    if a.regression and a.changed_weight:
        raise SystemExit("--changed-weight weights the diffusion loss; the --regression baseline's L1 takes none")
    overrides, steps, bsz = RUN_PRESETS[a.config]
    steps, bsz = a.steps or steps, a.batch or bsz
    prediction = "sample" if a.regression else a.prediction
    data = a.data or default_data()
    out = a.out or cache_dir() / "runs" / (f"stage2-{a.config}{'-regression' if a.regression else ''}"
                                           f"{f'-no-{a.ablate}' if a.ablate else ''}")
    export = a.export or (ROOT / "assets/stage2.safetensors" if a.config == "base" else out / "stage2.safetensors")
    tok = load_tokenizer(a.tokenizer)
    s1, s1_sha = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    vae, vae_sha = load_module(Vae, VaeConfig, a.vae, "vae")
    clip_t, clip_cfg = load_weights(a.clip, "clip")
    clip_cfg = ClipConfig.from_dict(clip_cfg)
    ds = Dataset(data)
    with ddp.rank_zero_first():  # rank 0 fills the feature and latent caches
        sp = Split(ds, a.train_split, s1.vision, s1.cfg, tok, s1_sha, log=log)
        z_all = latents(ds, a.train_split, vae, vae_sha, log=log)
    if a.ablate == "action":  # no action condition: no box maps either (they are the action's boxes)
        overrides = {**overrides, "box_maps": 0}
    unet = UnetConfig(latent_channels=vae.cfg.latent_channels, **overrides)
    cfg = StageTwoConfig(
        clip=asdict(clip_cfg), vae=json.loads(vae.cfg.to_json()), unet=asdict(unet),
        cond=ConditionConfig(vision_width=clip_cfg.vision_width, text_width=clip_cfg.embed_dim,
                             stage1_width=s1.cfg.width, width=unet.cond_width, heads=unet.heads,
                             causal=a.ablate != "cca", action=a.ablate != "action").to_dict(),
        scheduler=asdict(SchedulerConfig(prediction=prediction, shift=a.shift)),
        **({"steps": 1} if a.regression else {"steps": a.steps_default} if a.steps_default else {}),
        guidance_action=a.guidance_action, guidance_text=a.guidance_text)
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
    for k in ("drop_text", "drop_action", "changed_weight"):
        if getattr(a, k):
            run_args[k] = getattr(a, k)
    if a.init is not None:
        run_args["init"] = init_from(s2, a.init)
    trainable = [x for x in s2.parameters() if x.requires_grad]
    run, rng = seeded_run(out, s2, trainable, a.seed, steps=steps, lr=a.lr, config_json=cfg.to_json(),
                          run_args=run_args, columns=["step", "loss", "lr"], betas=(0.9, 0.999), warmup=steps // 50,
                          log=log)
    log(f"stage2-{a.config}: {sum(x.numel() for x in trainable) / 1e6:.2f}M trainable parameters, {steps} steps of {bsz}")
    while not run.done:  # every random number of the global batch drawn, this rank's rows kept
        W = sp.windows[sp.sample(rng, bsz)]
        second = rng.random(bsz) < 0.5
        keep = keep_last_maps(s2, rng, bsz, a.drop_last_map)
        noise = torch.randn(bsz, *z_all.shape[1:])
        t = (torch.full((bsz,), s2.scheduler.set_timesteps(1)[0]) if a.regression
             else s2.scheduler.draw_times(rng, bsz))
        d_text, d_act = drop_rows(rng, bsz, a.drop_text), drop_rows(rng, bsz, a.drop_action)
        W, second, keep, noise, t, d_text, d_act = (ddp.shard(x) for x in (W, second, keep, noise, t, d_text, d_act))
        c, fl, fn, maps = conditions(s1, s2, sp, W, second, tok, clip_cfg, keep, d_text, d_act)
        z_last, z0 = z_all[fl].float(), z_all[fn].float()
        if a.regression:  # the 1-step schedule's timestep, from z_n noised as at inference
            loss = F.l1_loss(s2.unet(s2.scheduler.add_noise(z_last, noise, t), t, c, z_last, maps), z0)
        else:
            z_t = s2.scheduler.add_noise(z0, noise, t)
            err = (s2.unet(z_t, t, c, z_last, maps) - s2.scheduler.target(z0, noise, t)).pow(2)
            if a.changed_weight:
                w = changed_weights(z0, z_last, a.changed_weight)
                loss = (w * err).mean() / w.mean()
            else:
                loss = err.mean()
        run.train_step(loss, ckpt_every=a.ckpt_every)
    run.close()
    if not run.main:
        return 0
    s2.eval()
    save_weights(export, s2, "stage2", cfg.to_json())
    log(f"exported {export}")
    if a.eval_split:
        from train.eval.stage2 import evaluate_files

        res = evaluate_files(a.stage1, export, ds, a.eval_split, a.eval_windows, tok)
        (out / "eval.json").write_text(json.dumps(res, indent=1) + "\n")
        log(f"{a.eval_split} ({res['windows']} windows, {res['steps']} steps): PSNR {res['psnr']:.2f} dB "
            f"(copying the last frame {res['psnr_copy_last']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(ddp.run(main))
