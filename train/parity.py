"""Parity fixtures: fixed inputs and PyTorch outputs of each module at a
small config, for the candle tests in `crate/tests/` (tolerance stated there).

    python -m train.parity              # rewrites crate/tests/fixtures/*_tiny*.safetensors
    python -m train.parity --out DIR    # writes them into DIR instead (to compare)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import save_file

from train import ROOT
from train.io.weights import save_weights
from train.model.clip import PRESETS, Clip

FIXTURES = ROOT / "crate/tests/fixtures"


def clip_fixture(out: Path = FIXTURES) -> None:
    torch.manual_seed(0)
    cfg = PRESETS["tiny"]
    model = Clip(cfg).eval()
    # non-trivial LayerNorm and bias values, so a wrong name or layout shows
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or ".ln" in name or "ln_" in name:
                p.add_(torch.randn_like(p) * 0.1)
    save_weights(out / "clip_tiny.safetensors", model, "clip", cfg.to_json())
    g = torch.Generator().manual_seed(1)
    images = torch.rand(2, 3, cfg.image_size, cfg.image_size, generator=g)
    ids = torch.full((3, cfg.max_text_len), cfg.pad_id, dtype=torch.long)
    for r, n in enumerate([3, 7, cfg.max_text_len - 2]):
        ids[r, 0] = cfg.bos_id
        ids[r, 1:1 + n] = torch.randint(11, cfg.vocab_size, (n,), generator=g)
        ids[r, 1 + n] = cfg.eos_id
    with torch.no_grad():
        io = {
            "images": images,
            "ids": ids.to(torch.int64),
            "vision_tokens": model.vision.tokens(images),
            "image_embeds": model.vision(images),
            "text_tokens": model.text.tokens(ids),
            "text_embeds": model.text(ids),
            "score": model.score(images, ids),
        }
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "clip_tiny_io.safetensors"))


def perturb(model: torch.nn.Module) -> None:
    """Non-trivial LayerNorm and bias values, so a wrong name or layout shows."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or ".ln" in name or "ln_" in name:
                p.add_(torch.randn_like(p) * 0.1)


ACT_SCALE = 12.0


def stage1_fixture(out: Path = FIXTURES) -> None:
    """Stage I at the tiny config: the teacher-forced forward (logits, hidden
    states, action decoder) and the end-to-end greedy rollout, for CoSMo, the
    two ablations, the short prefix and the decoder that reads the input
    actions (predict only)."""
    from train.model.stage1 import (PRESETS as S1, ACTION_DIM, StageOne, StageOneConfig, dec_inputs, predict, prefix_ids,
                                    prompt_pad_mask)
    from train.model.stage1.train import tail_and_targets

    io = {}
    # "packed": the student's shorter prefix (a coarser pooling, fed the finer
    # features Stage II reads, and the prompt's [PAD]s masked as keys)
    for name, extra in [("cosmo", {}), ("text", {"action_mode": "text"}), ("single", {"states": 1}),
                        ("packed", {"vision_pool": 4, "mask_prompt_pad": True}), ("actions", {"act_dec_actions": True})]:
        torch.manual_seed(0)
        cfg = StageOneConfig(clip=PRESETS["tiny"], **{**S1["tiny"], **extra}).validate()
        model = StageOne(cfg).eval()
        perturb(model)
        with torch.no_grad():
            # large <ACT> and digit logits of either sign, so rows stop at different lengths
            # (the model's own <ACT> as well as the forced one) and digits vary
            model.lm_head.weight[cfg.act_id] *= ACT_SCALE
            model.lm_head.weight[cfg.digit_ids] *= 8.0
        save_weights(out / f"stage1_tiny_{name}.safetensors", model, "stage1", cfg.to_json())
        g = torch.Generator().manual_seed(2)
        s = cfg.clip.image_size
        images = torch.rand(2, 2, 3, s, s, generator=g)
        with torch.no_grad():
            feats = model.features(images.flatten(0, 1), 2).unflatten(0, (2, 2))
        prompts = [[int(x) for x in torch.randint(11, cfg.vocab_size, (n,), generator=g)] for n in (3, cfg.max_prompt_tokens + 2)]
        boxes = torch.rand(2, 2, 2, generator=g) * 0.5
        boxes = torch.cat([boxes, boxes + 0.1 + torch.rand(2, 2, 2, generator=g) * 0.3], -1)  # (b, 2, 4) xyxy
        pb, narr = predict(model, feats, torch.tensor([True, False]), boxes, prompts)
        nb, nnarr = predict(model, feats, torch.tensor([False, False]), None, prompts)
        pad = lambda rows: torch.tensor([[r + [-1] * (cfg.max_narration_tokens - len(r)) for r in step] for step in rows]).transpose(0, 1)
        io.update({f"{name}.images": images, f"{name}.feats": feats, f"{name}.boxes": boxes,
                   f"{name}.prompt0": torch.tensor(prompts[0]), f"{name}.prompt1": torch.tensor(prompts[1]),
                   f"{name}.pred_boxes": pb, f"{name}.pred_narr": pad(narr),
                   f"{name}.nobox_pred_boxes": nb, f"{name}.nobox_pred_narr": pad(nnarr)})
        if name in ("cosmo", "packed", "actions"):
            vm = torch.tensor([[True, False], [False, False]])
            am = torch.tensor([[True, False], [False, True]])
            acts = torch.rand(2, 2, ACTION_DIM, generator=g)
            narr_ids = [[int(x) for x in torch.randint(11, cfg.vocab_size, (n,), generator=g)] for n in (2, cfg.max_narration_tokens)]
            ids, _, act_pos = tail_and_targets(cfg, prefix_ids(cfg, prompts, None, am), narr_ids, None)
            with torch.no_grad():
                logits, h = model(ids, feats, vm, acts, am)
                raw = model.decode(h[torch.arange(2), act_pos], dec_inputs(acts, am))
            io.update({f"{name}.ids": ids, f"{name}.vis_masked": vm.to(torch.uint8), f"{name}.act_masked": am.to(torch.uint8),
                       f"{name}.actions": acts, f"{name}.logits": logits, f"{name}.hidden": h, f"{name}.act_pos": act_pos,
                       f"{name}.raw": raw})
            if cfg.mask_prompt_pad:
                io[f"{name}.kept"] = (~prompt_pad_mask(ids, cfg)).to(torch.uint8)
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "stage1_tiny_io.safetensors"))


def stage1_eval_fixture(out: Path = FIXTURES) -> None:
    """`train.eval.stage1`'s evaluation and the baselines on every
    window of the committed subset, with the tiny fixture models and float32
    features: `egopm eval stage1` must print the same numbers."""
    import json
    import os
    import tempfile

    from train.data import Dataset
    from train.eval.stage1 import baselines, evaluate
    from train.io.weights import load_weights
    from train.model.stage1 import StageOne, StageOneConfig
    from train.model.stage1.blind import Blind, BlindConfig
    from train.model.stage1.data import Split
    from train.model.tokenizer import load as load_tokenizer

    tensors, cfg = load_weights(out / "stage1_tiny_cosmo.safetensors", "stage1")
    cfg = StageOneConfig.from_dict(cfg)
    model = StageOne(cfg).eval()
    model.load_state_dict(tensors)
    bt, bcfg = load_weights(out / "blind_tiny.safetensors", "blind")
    blind = Blind(BlindConfig.from_dict(bcfg)).eval()
    blind.load_state_dict(bt)
    old = os.environ.get("EGOPM_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["EGOPM_CACHE"] = tmp
        sp = Split(Dataset(ROOT / "assets/episodes"), "test", model.vision, cfg, load_tokenizer(), "fixture",
                   log=lambda m: None, half=False)
    if old is None:
        os.environ.pop("EGOPM_CACHE")
    else:
        os.environ["EGOPM_CACHE"] = old
    res = {"model": evaluate(model, sp, None), **baselines(sp, sp.windows, blind)}
    (out / "stage1_eval_subset.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")


def scheduler_fixture(out: Path = FIXTURES) -> None:
    """Schedules, DDIM timesteps and one step per prediction type."""
    from train.diffusion.scheduler import Scheduler, SchedulerConfig

    io = {}
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 4, 3, 3, generator=g)
    out_ = torch.randn(2, 4, 3, 3, generator=g)
    noise = torch.randn(2, 4, 3, 3, generator=g)
    for pred in ("epsilon", "v", "sample"):
        for sched in ("scaled_linear", "linear"):
            s = Scheduler(SchedulerConfig(prediction=pred, beta_schedule=sched))
            k = f"{pred}.{sched}"
            io[f"{k}.alphas_cumprod"] = s.alphas_cumprod.float()
            ts = s.set_timesteps(8, strength=0.6)
            io[f"{k}.timesteps"] = torch.tensor(ts)
            prev, x0 = s.step(out_, ts[1], x)
            io[f"{k}.prev"], io[f"{k}.x0"] = prev, x0
            last, _ = s.step(out_, ts[-1], x)
            io[f"{k}.last"] = last
            io[f"{k}.noised"] = s.add_noise(x, noise, torch.tensor([ts[0], ts[0]]))
    io.update({"x": x, "out": out_, "noise": noise})
    save_file({k: v.clone().contiguous() for k, v in io.items()}, str(out / "scheduler_io.safetensors"))
    # rectified flow: the σ schedule with a time shift, from part-way (strength) and from pure noise
    io = {}
    for shift in (1.0, 3.0):
        for strength in (1.0, 0.6):
            s = Scheduler(SchedulerConfig(prediction="flow", shift=shift))
            k = f"flow.{shift}.{strength}"
            ts = s.set_timesteps(8, strength=strength)
            io[f"{k}.timesteps"] = torch.tensor(ts, dtype=torch.float64)
            io[f"{k}.prev"], io[f"{k}.x0"] = s.step(out_, ts[1], x)
            io[f"{k}.last"] = s.step(out_, ts[-1], x)[0]
            io[f"{k}.noised"] = s.add_noise(x, noise, torch.tensor([ts[0], ts[0]]))
    save_file({k: v.clone().contiguous() for k, v in io.items()}, str(out / "scheduler_flow_io.safetensors"))


def cca_fixture(out: Path = FIXTURES) -> None:
    """Block-wise causal cross-attention: 3 action queries (t = 1..3) over 3
    blocks of 4 visual tokens, plus a query at t = 4 that no token allows."""
    from train.model.stage2.cca import CausalCrossAttention

    torch.manual_seed(0)
    m = CausalCrossAttention(16, 12, 2).eval()
    perturb(m)
    save_weights(out / "cca_tiny.safetensors", m, "cca", '{"width": 16, "kv_width": 12, "heads": 2}')
    g = torch.Generator().manual_seed(5)
    queries = torch.randn(2, 4, 16, generator=g)
    tokens = torch.randn(2, 12, 12, generator=g)
    q_time = torch.tensor([1, 2, 3, 4])
    kv_time = torch.tensor([1] * 4 + [2] * 4 + [3] * 4)
    with torch.no_grad():
        y = m(queries, tokens, q_time, kv_time)
    save_file({"queries": queries, "tokens": tokens, "q_time": q_time, "kv_time": kv_time, "out": y.contiguous()},
              str(out / "cca_tiny_io.safetensors"))


def vae_fixture(out: Path = FIXTURES) -> None:
    from train.model.stage2.vae import Vae, VaeConfig

    torch.manual_seed(0)
    cfg = VaeConfig(image_size=16, enc_channels=[8, 12, 12], dec_channels=[12, 8, 8], scaling_factor=0.7)
    m = Vae(cfg).eval()
    perturb(m)
    save_weights(out / "vae_tiny.safetensors", m, "vae", cfg.to_json())
    g = torch.Generator().manual_seed(6)
    x = torch.rand(2, 3, 16, 16, generator=g)
    z = torch.randn(2, cfg.latent_channels, 4, 4, generator=g)
    with torch.no_grad():
        mean, logvar = m.encoder(x)
        io = {"x": x, "z": z, "mean": mean, "logvar": logvar, "encoded": m.encode(x), "decoded": m.decode(z)}
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vae_tiny_io.safetensors"))
    # the student's decoder: no full-resolution stage, a pixel-shuffle output
    cfg = VaeConfig(image_size=16, enc_channels=[8, 12, 12], dec_channels=[12, 8, 0], scaling_factor=0.7)
    m = Vae(cfg).eval()
    perturb(m)
    save_weights(out / "vae_tiny_shuffle.safetensors", m, "vae", cfg.to_json())
    with torch.no_grad():
        io = {"z": z, "decoded": m.decode(z)}
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vae_tiny_shuffle_io.safetensors"))
    # the composite decoder: the pixel-shuffle one laid over a last frame through its mask
    cfg = VaeConfig(image_size=16, enc_channels=[8, 12, 12], dec_channels=[12, 8, 0], scaling_factor=0.7, composite=True)
    m = Vae(cfg).eval()
    perturb(m)
    save_weights(out / "vae_tiny_composite.safetensors", m, "vae", cfg.to_json())
    last = torch.rand(2, 3, 16, 16, generator=g)
    z_last = torch.randn(2, cfg.latent_channels, 4, 4, generator=g)
    with torch.no_grad():
        io = {"z": z, "last": last, "z_last": z_last, "decoded": m.decode(z), "composited": m.decode(z, last, z_last)}
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vae_tiny_composite_io.safetensors"))
    # three downsamplings (the 128x128 autoencoder's shape: 8x), 8 latent channels, a pixel-shuffle output
    torch.manual_seed(1)
    cfg = VaeConfig(image_size=32, latent_channels=8, enc_channels=[4, 8, 12, 12], dec_channels=[12, 8, 8, 0],
                    scaling_factor=0.9)
    m = Vae(cfg).eval()
    perturb(m)
    save_weights(out / "vae_tiny_deep.safetensors", m, "vae", cfg.to_json())
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 3, 32, 32, generator=g)
    z = torch.randn(2, 8, 4, 4, generator=g)
    with torch.no_grad():
        io = {"x": x, "z": z, "encoded": m.encode(x), "decoded": m.decode(z)}
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vae_tiny_deep_io.safetensors"))
    # the student's encoder: no convolution at full or half resolution (its frame 4x4-unshuffled)
    torch.manual_seed(2)
    cfg = VaeConfig(image_size=32, latent_channels=8, enc_channels=[0, 0, 6, 10], dec_channels=[12, 8, 8, 0],
                    scaling_factor=0.8)
    m = Vae(cfg).eval()
    perturb(m)
    save_weights(out / "vae_tiny_unshuffle.safetensors", m, "vae", cfg.to_json())
    with torch.no_grad():
        mean, logvar = m.encoder(x)
        io = {"x": x, "mean": mean, "logvar": logvar, "encoded": m.encode(x)}
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "vae_tiny_unshuffle_io.safetensors"))


def unet_fixture(out: Path = FIXTURES) -> None:
    from train.model.stage2.unet import Unet, UnetConfig

    torch.manual_seed(0)
    cfg = UnetConfig(channels=16, cond_width=12, heads=2, groups=4, time_dim=24)
    m = Unet(cfg).eval()
    perturb(m)
    with torch.no_grad():  # GroupNorm weights too, so a wrong name shows
        for name, p in m.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.add_(torch.randn_like(p) * 0.1)
    save_weights(out / "unet_tiny.safetensors", m, "unet", cfg.to_json())
    g = torch.Generator().manual_seed(7)
    z = torch.randn(2, 4, 8, 8, generator=g)
    z_last = torch.randn(2, 4, 8, 8, generator=g)
    cond = torch.randn(2, 5, 12, generator=g)
    t = torch.tensor([10, 900])
    with torch.no_grad():
        y = m(z, t, cond, z_last)
    save_file({"z": z, "z_last": z_last, "cond": cond, "t": t, "out": y.contiguous()},
              str(out / "unet_tiny_io.safetensors"))
    # with the two box maps, painted from action vectors (box_map's parity too)
    from train.model.stage1 import ACTION_DIM, N_BOXES
    from train.model.stage2.unet import box_map

    torch.manual_seed(1)
    cfg = UnetConfig(channels=16, cond_width=12, heads=2, groups=4, time_dim=24, box_maps=2)
    m = Unet(cfg).eval()
    perturb(m)
    save_weights(out / "unet_maps_tiny.safetensors", m, "unet", cfg.to_json())
    acts = torch.zeros(4, ACTION_DIM)
    acts[0, :8] = torch.tensor([0.1, 0.2, 0.45, 0.5, 0.6, 0.6, 0.9, 0.95])
    acts[0, 8:10] = torch.tensor([1.0, 1.0])
    acts[1, :4] = torch.tensor([0.3, 0.31, 0.52, 0.7])
    acts[1, 8:10] = torch.tensor([0.9, 0.2])  # second box absent
    acts[2, :4] = torch.tensor([-0.2, 0.5, 0.33, 1.3])  # clamped
    acts[2, 8] = 0.7
    # acts[3]: nothing present
    maps = torch.stack([box_map(acts[[0, 2]], 8, N_BOXES), box_map(acts[[1, 3]], 8, N_BOXES)], 1)
    with torch.no_grad():
        y = m(z, t, cond, z_last, maps)
    save_file({"z": z, "z_last": z_last, "cond": cond, "t": t, "actions": acts, "maps": maps.contiguous(),
               "out": y.contiguous()}, str(out / "unet_maps_tiny_io.safetensors"))


def stage2_fixture(out: Path = FIXTURES) -> None:
    """Condition fusion at a tiny config: two rows with different narration lengths."""
    from train.model.stage2 import ConditionConfig, Conditioner

    torch.manual_seed(0)
    cfg = ConditionConfig(vision_width=12, text_width=10, stage1_width=14, width=16, heads=2, states=2)
    m = Conditioner(cfg).eval()
    perturb(m)
    save_weights(out / "cond_tiny.safetensors", m, "conditioner", cfg.to_json())
    g = torch.Generator().manual_seed(8)
    vis = torch.randn(2, 2, 5, 12, generator=g)
    text = torch.randn(2, 10, generator=g)
    narr = torch.randn(2, 4, 14, generator=g)
    narr_len = torch.tensor([2, 4])
    actions = torch.randn(2, 3, 14, generator=g)
    with torch.no_grad():
        c = m(vis, text, narr, narr_len, actions)
    save_file({"vis": vis, "text": text, "narr": narr, "narr_len": narr_len, "actions": actions, "out": c.contiguous()},
              str(out / "cond_tiny_io.safetensors"))


def cond_ablation_fixture(out: Path = FIXTURES) -> None:
    """The Table 5 ablations of the conditioner: cond_tiny's weights and
    inputs with `causal` off, then with `action` off."""
    from train.io.weights import load_weights
    from train.model.stage2 import ConditionConfig, Conditioner

    state, cfg = load_weights(out / "cond_tiny.safetensors", "conditioner")
    io = load_file_io(out / "cond_tiny_io.safetensors")
    res = {}
    for name, off in [("no_causal", {"causal": False}), ("no_action", {"action": False})]:
        m = Conditioner(ConditionConfig.from_dict({**cfg, **off})).eval()
        m.load_state_dict(state)
        with torch.no_grad():
            res[name] = m(io["vis"], io["text"], io["narr"], io["narr_len"], io["actions"]).contiguous()
    save_file(res, str(out / "cond_tiny_ablations.safetensors"))


def pipeline_fixture(out: Path = FIXTURES) -> None:
    """The whole prediction (Stage I + Stage II, two frames) with the tiny
    CoSMo Stage I fixture and a tiny random Stage II, fixed noise."""
    from dataclasses import asdict

    from train.diffusion.scheduler import SchedulerConfig
    from train.io.weights import load_weights
    from train.model.clip import Clip
    from train.model.stage1 import StageOne, StageOneConfig
    from train.model.stage2 import ConditionConfig, StageTwo, StageTwoConfig
    from train.model.stage2.unet import UnetConfig
    from train.model.stage2.vae import VaeConfig
    from train.pipeline import predict

    tensors, c1 = load_weights(out / "stage1_tiny_cosmo.safetensors", "stage1")
    s1 = StageOne(StageOneConfig.from_dict(c1)).eval()
    s1.load_state_dict(tensors)
    clip = PRESETS["tiny"]
    torch.manual_seed(0)
    cfg = StageTwoConfig(
        clip=asdict(clip), vae=asdict(VaeConfig(enc_channels=[8, 12, 12], dec_channels=[12, 8, 8])),
        unet=asdict(UnetConfig(channels=16, cond_width=16, heads=2, groups=4, time_dim=24, box_maps=2)),
        cond=ConditionConfig(vision_width=clip.vision_width, text_width=clip.embed_dim,
                             stage1_width=s1.cfg.width, width=16, heads=2).to_dict(),
        scheduler=asdict(SchedulerConfig()), steps=3, strength=0.8)
    io = load_file_io(out / "stage1_tiny_io.safetensors")
    images = io["cosmo.images"][0]  # (2, 3, 64, 64)
    boxes = io["cosmo.boxes"][0]
    prompt = io["cosmo.prompt0"].tolist()
    g = torch.Generator().manual_seed(9)
    noise = torch.randn(2, 4, 16, 16, generator=g)
    text_ids = text_ids_fixed(clip, prompt)
    pad = lambda r: r + [-1] * (s1.cfg.max_narration_tokens - len(r))
    # the teacher's kind of decoder, then the student's composite one (frames laid over the frame before)
    for name, vae in [("", VaeConfig(enc_channels=[8, 12, 12], dec_channels=[12, 8, 8])),
                      ("_composite", VaeConfig(enc_channels=[8, 12, 12], dec_channels=[12, 8, 0], composite=True))]:
        cfg.vae = json.loads(vae.to_json())
        torch.manual_seed(0)
        s2 = StageTwo(cfg).eval()
        perturb(s2)
        s2.text.load_state_dict(Clip(clip).text.state_dict())  # any fixed text tower
        save_weights(out / f"stage2_tiny{name}.safetensors", s2, "stage2", cfg.to_json())
        previews = []
        res = predict(s1, s2, images, boxes, prompt, text_ids, noise, cfg.steps, cfg.strength,
                      callback=lambda s, i, t, x0, last, z_last: previews.append(s2.vae.decode(x0, last, z_last)))
        save_file({"images": images, "boxes": boxes, "prompt": torch.tensor(prompt), "text_ids": text_ids,
                   "noise": noise, "pred_boxes": res["boxes"],
                   "pred_narr": torch.tensor([pad(r) for r in res["narration"]]),
                   "frames": res["frames"], "previews": torch.cat(previews)},
                  str(out / f"pipeline_tiny{name}_io.safetensors"))
    # rectified flow at twice Stage I's size (a three-downsampling VAE), both guidance scales on
    cfg.vae = json.loads(VaeConfig(image_size=128, latent_channels=8, enc_channels=[8, 12, 12, 12],
                                   dec_channels=[12, 8, 8, 0]).to_json())
    cfg.unet = asdict(UnetConfig(latent_channels=8, channels=16, cond_width=16, heads=2, groups=4, time_dim=24,
                                 box_maps=2))
    cfg.scheduler = asdict(SchedulerConfig(prediction="flow", shift=2.0))
    cfg.steps, cfg.strength, cfg.guidance_action, cfg.guidance_text = 3, 1.0, 2.0, 1.5
    torch.manual_seed(0)
    s2 = StageTwo(cfg).eval()
    perturb(s2)
    s2.text.load_state_dict(Clip(clip).text.state_dict())
    save_weights(out / "stage2_tiny_flow.safetensors", s2, "stage2", cfg.to_json())
    big = images.repeat_interleave(2, -1).repeat_interleave(2, -2)  # 128x128 frames whose means are the 64x64 ones
    noise = torch.randn(2, 8, 16, 16, generator=g)
    previews = []
    res = predict(s1, s2, big, boxes, prompt, text_ids, noise, cfg.steps, cfg.strength,
                  callback=lambda s, i, t, x0, last, z_last: previews.append(s2.vae.decode(x0, last, z_last)),
                  guidance=(cfg.guidance_action, cfg.guidance_text))
    save_file({"images": big, "boxes": boxes, "prompt": torch.tensor(prompt), "text_ids": text_ids,
               "noise": noise, "pred_boxes": res["boxes"],
               "pred_narr": torch.tensor([pad(r) for r in res["narration"]]),
               "frames": res["frames"], "previews": torch.cat(previews)},
              str(out / "pipeline_tiny_flow_io.safetensors"))


def load_file_io(path: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(path))


def text_ids_fixed(cfg, prompt: list) -> torch.Tensor:
    """ψ's ids for a prompt given as token ids: [BOS] ids [EOS] [PAD]..."""
    ids = [cfg.bos_id, *prompt[: cfg.max_text_len - 2], cfg.eos_id]
    return torch.tensor([ids + [cfg.pad_id] * (cfg.max_text_len - len(ids))])


def metrics_fixture(out: Path = FIXTURES) -> None:
    """PSNR and SSIM of `train.eval.metrics` on two fixed 16x16 frames."""
    from train.eval.metrics import psnr, ssim

    g = torch.Generator().manual_seed(10)
    a = (torch.rand(16, 16, 3, generator=g) * 255).round()
    b = (a + torch.randn(16, 16, 3, generator=g) * 20).clamp(0, 255).round()
    to = lambda x: (x / 255.0).permute(2, 0, 1)[None]
    res = {"a": a.flatten().int().tolist(), "b": b.flatten().int().tolist(),
           "psnr": float(psnr(to(a), to(b))), "ssim": float(ssim(to(a), to(b)))}
    (out / "metrics_cases.json").write_text(json.dumps(res) + "\n")


def blind_fixture(out: Path = FIXTURES) -> None:
    from train.model.stage1.blind import Blind, BlindConfig

    torch.manual_seed(0)
    cfg = BlindConfig(n_tasks=10, hidden=16)
    model = Blind(cfg).eval()
    perturb(model)
    save_weights(out / "blind_tiny.safetensors", model, "blind", cfg.to_json())
    g = torch.Generator().manual_seed(3)
    box0 = torch.rand(3, 4, generator=g) * 0.5
    box1 = torch.rand(3, 4, generator=g) * 0.5 + 0.2
    has0 = torch.tensor([True, False, True])
    task = torch.tensor([0, 4, 9])
    ti = torch.tensor([0, 7, 40])
    with torch.no_grad():
        y = model(model.inputs(box0, has0, box1, task, ti), box1)
    save_file({"box0": box0, "box1": box1, "has0": has0.to(torch.uint8), "task": task, "time": ti, "out": y.contiguous()},
              str(out / "blind_tiny_io.safetensors"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=FIXTURES, help="the fixtures' directory (default crate/tests/fixtures)")
    out = p.parse_args(argv).out
    out.mkdir(parents=True, exist_ok=True)
    for fixture in (clip_fixture, stage1_fixture, blind_fixture, stage1_eval_fixture, scheduler_fixture, cca_fixture,
                    vae_fixture, unet_fixture, stage2_fixture, cond_ablation_fixture, pipeline_fixture, metrics_fixture):
        fixture(out)
    print(f"wrote parity fixtures to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
