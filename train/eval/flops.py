"""Parameters and GFLOP of a model pair (Stage I + Stage II weight files),
counted by PyTorch's FlopCounterMode on the mirrors (a multiply-add is 2
FLOPs; matmuls and convolutions, which are all but a sliver of the work).

    python -m train.eval.flops --stage1 FILE --stage2 FILE [--steps N] [--narration 8]

Per predicted frame, as `egopm bench` times it: Stage I over its prefix and
a narration of --narration tokens plus <ACT> (one pass, what the cached
generation computes; with `mask_prompt_pad` the prefix without the padding
of a --prompt-tokens prompt, as inference runs it), half a Φ_V (the drawn t = 2 is Stage I's input for
t = 3; nothing reads Φ_V of the drawn t = 3), the conditioner, N UNet steps
and one decode. Once a prediction (not per frame): Φ_V of the two inputs,
ψ(prompt) and E(v_1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from train.io.weights import load_module
from train.model.stage1 import ACTION_DIM, StageOne, StageOneConfig, prompt_pad_mask
from train.model.stage2 import StageTwo, StageTwoConfig


def count(fn) -> float:
    with FlopCounterMode(display=False) as m:
        fn()
    return m.get_total_flops() / 1e9


@torch.no_grad()
def stage1_pass(s1: StageOne, ids, feats, no, acts):
    """The autoregressive model over the rows inference computes (the
    prompt's padding left out where the model masks it) and the LM head."""
    x = s1.embed(ids, feats, no, acts, no)
    if s1.cfg.mask_prompt_pad:
        x = x[:, ~prompt_pad_mask(ids, s1.cfg)[0]]
    return s1.lm_head(s1.hidden(x))


def measure(s1: StageOne, s2: StageTwo, steps: int, narration: int, prompt_tokens: int = 6) -> dict:
    c1 = s1.cfg
    vc, uc, cc = s2.vae.cfg, s2.unet.cfg, s2.cond.cfg
    S = vc.image_size
    img = torch.rand(1, 3, S, S)
    L = c1.narr_start + 1 + narration + 1
    ids = torch.full((1, L), c1.pad_id, dtype=torch.long)
    p0 = 1 + c1.states * c1.state_len
    ids[:, p0 + 1: p0 + 1 + min(prompt_tokens, c1.max_prompt_tokens)] = c1.narr_id + 1  # any non-[PAD] token
    feats = torch.randn(1, c1.states, c1.vision_tokens, c1.clip.vision_width)
    no = torch.zeros(1, c1.states, dtype=torch.bool)
    acts = torch.zeros(1, c1.states, ACTION_DIM)
    s = vc.latent_size
    z = torch.randn(1, vc.latent_channels, s, s)
    n_c = 2 * (cc.states + 1) + cc.states
    cond = torch.randn(1, n_c, uc.cond_width)
    maps = torch.rand(1, uc.box_maps, s, s) if uc.box_maps else None
    t_a = torch.randn(1, narration + 1, cc.stage1_width)
    slots = torch.randn(1, cc.states + 1, cc.stage1_width)
    g = c1.clip.image_size // c1.clip.patch_size // cc.vision_pool
    vis = torch.randn(1, cc.states, 1 + g * g, cc.vision_width)  # the conditioner's pooling, not Stage I's
    psi = torch.randn(1, cc.text_width)
    text = torch.ones(1, s2.text.cfg.max_text_len, dtype=torch.long)
    parts = {
        "stage1": count(lambda: stage1_pass(s1, ids, feats, no, acts)),
        "phi_v": count(lambda: s1.features(img)),
        "cond": count(lambda: s2.cond(vis, psi, t_a, torch.tensor([narration + 1]), slots)),
        "unet_step": count(lambda: s2.unet(z, torch.tensor([500]), cond, z, maps)),
        "decode": count(lambda: s2.vae.decode(z, img)),  # over a last frame (a composite decoder draws over it)
        "encode": count(lambda: s2.vae.encode(img)),
        "psi": count(lambda: s2.text(text)),
    }
    per_frame = parts["stage1"] + parts["phi_v"] / 2 + parts["cond"] + steps * parts["unet_step"] + parts["decode"]
    once = 2 * parts["phi_v"] + parts["psi"] + parts["encode"]
    n1 = sum(p.numel() for p in s1.parameters())
    n2 = sum(p.numel() for n, p in s2.named_parameters() if not n.startswith("text."))  # ψ is Φ_V's CLIP twin
    return {"params_stage1": n1, "params_stage2": n2, "params_text": sum(p.numel() for p in s2.text.parameters()),
            "steps": steps, "gflop_per_frame": per_frame, "gflop_once": once,
            **{f"gflop_{k}": v for k, v in parts.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, required=True)
    p.add_argument("--stage2", type=Path, required=True)
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the Stage II file's)")
    p.add_argument("--narration", type=int, default=8, help="narration tokens generated (test-split mean: ~8)")
    p.add_argument("--prompt-tokens", type=int, default=6,
                   help="prompt length where the model leaves the padding out (the bench's push example: 6)")
    a = p.parse_args(argv)
    s1, _ = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    s2, _ = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    r = measure(s1, s2, a.steps or s2.cfg.steps, a.narration, a.prompt_tokens)
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
