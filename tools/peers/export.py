"""Exports Stage II's UNet and decoder to ONNX with the inputs they get in a
real prediction, and writes those inputs with PyTorch's outputs.

    python -m tools.peers.export --stage1 S1_F32 --stage2 S2_F32 --out DIR [--example push]

S1_F32 / S2_F32 are f32 weight files (`egopm quantize --dtype f32` turns the
shipped Q8_0 files back into the f32 values they load as). The prediction is
`train.pipeline.predict` on an example of assets/examples (the PyTorch mirror
of egopm's, parity-tested); forward pre-hooks catch the first UNet call and
the first decode. Stage I's narration step is one token against
the key/value cache of the prefix (`NarrationStep`, the step model a
KV-cache generator exports). Writes DIR/unet.onnx, DIR/decoder.onnx,
DIR/narration.onnx and DIR/inputs.safetensors: `unet.z_t`, `unet.t`,
`unet.cond`, `unet.z_last`, `unet.maps`, `unet.out`, `decoder.z`,
`decoder.last`, `decoder.z_last`, `decoder.out`, `narration.x`,
`narration.past_k`, `narration.past_v`, `narration.out` (what `egopm bench
--modules` and bench/peers.mjs read).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

from train import ROOT
from train.io.weights import load_module
from train.model.clip import text_ids
from train.model.stage1 import StageOne, StageOneConfig
from train.model.stage2 import StageTwo, StageTwoConfig
from train.model.tokenizer import encode_text, load as load_tokenizer
from train.pipeline import predict

OPSET = 17


class DecodeOver(torch.nn.Module):
    """The decode the pipeline times: scaled latents laid over the frame before."""

    def __init__(self, vae):
        super().__init__()
        self.vae = vae

    def forward(self, z, last, z_last):
        return self.vae.decode(z, last, z_last)


class NarrationStep(torch.nn.Module):
    """One token of Stage I's narration as a generator with a key/value cache
    runs it (egopm's `TokenDecoder::feed` then the LM head): x (1, width)
    through every block against past keys and values (blocks, P, width)
    -> the logits (1, vocab) and the token's keys and values (blocks, 1, width)."""

    def __init__(self, s1: StageOne):
        super().__init__()
        self.blocks, self.ln_final, self.lm_head = s1.blocks, s1.ln_final, s1.lm_head

    def forward(self, x, past_k, past_v):
        ks, vs = [], []
        for i, blk in enumerate(self.blocks):
            heads, width = blk.attn.heads, x.shape[-1]
            d = width // heads
            q, k, v = blk.attn.qkv(blk.ln1(x)).split(width, -1)
            keys = torch.cat([past_k[i], k], 0).reshape(-1, heads, d).transpose(0, 1)  # (heads, P + 1, d)
            vals = torch.cat([past_v[i], v], 0).reshape(-1, heads, d).transpose(0, 1)
            att = (q.reshape(heads, 1, d) @ keys.transpose(1, 2)) * (1.0 / math.sqrt(d))
            y = (att.softmax(-1) @ vals).transpose(0, 1).reshape(1, width)
            x = x + blk.attn.out(y)
            x = x + blk.mlp(blk.ln2(x))
            ks.append(k)
            vs.append(v)
        return self.lm_head(self.ln_final(x)), torch.stack(ks), torch.stack(vs)


def capture(s1: StageOne, s2: StageTwo, example: dict, tok) -> dict:
    """The first UNet call's and the first decode's inputs in a prediction of
    `example`, and Stage I's first narration step: the keys and values of the
    prefix (every block's `qkv` at the first forward) and the next position's
    block input (the second forward's last row)."""
    clip, vae, unet, *_ = s2.cfg.parsed()
    seen = {"qkv": [], "x": []}
    hook = s2.unet.register_forward_pre_hook(lambda _m, args: seen.setdefault("unet", args) and None)
    hooks = [blk.attn.qkv.register_forward_hook(lambda _m, _a, out: seen["qkv"].append(out) and None)
             for blk in s1.blocks]
    hooks.append(s1.blocks[0].register_forward_pre_hook(lambda _m, args: seen["x"].append(args[0]) and None))
    decode = s2.vae.decode
    s2.vae.decode = lambda z, last=None, z_last=None: (seen.setdefault("decoder", (z, last, z_last)),
                                                       decode(z, last, z_last))[1]
    try:
        d = ROOT / "assets/examples"
        size = vae.image_size
        imgs = [np.asarray(Image.open(d / f).convert("RGB").resize((size, size), Image.NEAREST)) for f in example["frames"]]
        images = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float() / 255.0
        boxes = torch.tensor(example["boxes"], dtype=torch.float32)
        prompt = encode_text(tok, example["prompt"])[: s1.cfg.max_prompt_tokens]
        noise = torch.randn(2, unet.latent_channels, vae.latent_size, vae.latent_size,
                            generator=torch.Generator().manual_seed(5))
        predict(s1, s2, images, boxes, prompt, text_ids(tok, [example["prompt"]], clip), noise, s2.cfg.steps,
                s2.cfg.strength, guidance=(s2.cfg.guidance_action, s2.cfg.guidance_text))
    finally:
        for h in [hook, *hooks]:
            h.remove()
        s2.vae.decode = decode
    width = s1.cfg.width
    first = seen["qkv"][: len(s1.blocks)]  # the prefix's forward
    seen["narration"] = (seen["x"][1][0, -1:].clone(), torch.stack([o[0, :, width:2 * width] for o in first]),
                         torch.stack([o[0, :, 2 * width:] for o in first]))
    return seen


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage1", type=Path, required=True)
    p.add_argument("--stage2", type=Path, required=True)
    p.add_argument("--tokenizer", type=Path, default=ROOT / "assets/tokenizer.json")
    p.add_argument("--example", default="push")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    s1, _ = load_module(StageOne, StageOneConfig, a.stage1, "stage1")
    s2, _ = load_module(StageTwo, StageTwoConfig, a.stage2, "stage2")
    examples = json.loads((ROOT / "assets/examples/examples.json").read_text())["examples"]
    ex = next((e for e in examples if e["id"] == a.example), None)
    if ex is None:
        raise SystemExit(f"no example {a.example!r} in assets/examples/examples.json")
    seen = capture(s1, s2, ex, load_tokenizer(a.tokenizer))
    z_t, t, cond, z_last, maps = seen["unet"]
    t = t.float()  # model times as egopm passes them (f32), whatever dtype the scheduler's are
    z, last, z_prev = seen["decoder"]
    if z_t.shape[0] != 1 or maps is None or last is None:
        raise SystemExit("the benchmark expects one UNet pass a step (no guidance), box maps and a composite decode")
    dec = DecodeOver(s2.vae).eval()
    step = NarrationStep(s1).eval()
    nx, pk, pv = seen["narration"]
    with torch.no_grad():
        unet_out = s2.unet(z_t, t, cond, z_last, maps)
        dec_out = dec(z, last, z_prev)
        narr_out = step(nx, pk, pv)[0]
    a.out.mkdir(parents=True, exist_ok=True)
    c = lambda x: x.detach().float().contiguous()
    save_file({"unet.z_t": c(z_t), "unet.t": c(t), "unet.cond": c(cond), "unet.z_last": c(z_last), "unet.maps": c(maps),
               "unet.out": c(unet_out), "decoder.z": c(z), "decoder.last": c(last), "decoder.z_last": c(z_prev),
               "decoder.out": c(dec_out), "narration.x": c(nx), "narration.past_k": c(pk), "narration.past_v": c(pv),
               "narration.out": c(narr_out)}, str(a.out / "inputs.safetensors"))
    export = dict(opset_version=OPSET, dynamo=False, do_constant_folding=True)
    torch.onnx.export(s2.unet, (z_t, t, cond, z_last, maps), str(a.out / "unet.onnx"),
                      input_names=["z_t", "t", "cond", "z_last", "maps"], output_names=["out"], **export)
    torch.onnx.export(dec, (z, last, z_prev), str(a.out / "decoder.onnx"),
                      input_names=["z", "last", "z_last"], output_names=["out"], **export)
    torch.onnx.export(step, (nx, pk, pv), str(a.out / "narration.onnx"), input_names=["x", "past_k", "past_v"],
                      output_names=["out", "k", "v"], **export)
    print(f"wrote {a.out}/unet.onnx, decoder.onnx, narration.onnx and inputs.safetensors (UNet {tuple(z_t.shape)}, "
          f"cond {tuple(cond.shape)}; decoder {tuple(z.shape)} -> {tuple(dec_out.shape)}; narration step against "
          f"{pk.shape[1]} cached positions, {pk.shape[0]} blocks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
