"""A distilled Stage II with the distilled decoder in place of the
teacher's (the encoder, and so the latent space, is the same), and
optionally the distilled encoder (`--encoder F`, the encoder part's file:
trained on the teacher's latents, so the latent space is still the same).

    python -m train.distill assemble --out RUN [--to N] [--decoder F] [--encoder F] [--guidance A,T] [--export F]

RUN's `stage2.safetensors` with the VAE file --decoder (default: the
decoder part's run) into --export (default RUN/student-stage2.safetensors);
--to N with --out sets its default steps (an x0 teacher's UNet runs as a
1-step student unchanged); --guidance writes the classifier-free guidance
scales (action, text) chosen on the val split as the file's defaults.
"""

from __future__ import annotations

from pathlib import Path

import torch

from train.distill.common import runs_dir
from train.distill.stage2 import stage2_run
from train.io.weights import load_weights, save_weights
from train.model.stage2 import StageTwo, StageTwoConfig


def add_args(p) -> None:
    p.add_argument("--out", type=Path, default=None, help="the Stage II run to assemble (default: the --to N student's)")
    p.add_argument("--to", type=int, default=0, help="the student's steps (with --out: written as its default)")
    p.add_argument("--unet", default="teacher", choices=["small", "teacher"], help="without --out: which student's run")
    p.add_argument("--decoder", type=Path, default=None, help="the distilled VAE (default: the decoder part's run)")
    p.add_argument("--encoder", type=Path, default=None,
                   help="the distilled encoder (the encoder part's VAE file) in place of the teacher's")
    p.add_argument("--export", type=Path, default=None)
    p.add_argument("--guidance", default=None, help="ACTION,TEXT: the guidance scales written as the file's defaults")


def run(a) -> int:
    d = a.out or runs_dir(stage2_run(a.to, a.unet), False)
    decoder = a.decoder or runs_dir("decoder", False) / "vae.safetensors"
    guidance = None
    if a.guidance is not None:
        try:
            guidance = [float(x) for x in a.guidance.split(",")]
        except ValueError:
            guidance = []
        if len(guidance) != 2 or not all(0 <= g <= 20 for g in guidance):
            raise SystemExit(f"--guidance {a.guidance!r}: give ACTION,TEXT scales between 0 and 20")
    return assemble(d / "stage2.safetensors", decoder, a.export or d / "student-stage2.safetensors",
                    a.to if a.out and a.to else None, guidance, a.encoder)


def same_weights(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal, or equal within Q8_0's rounding (a block's step is at most its
    max |w| / 127): a Stage II file dequantized from a shipped student
    (`egopm quantize --dtype f32`) holds the teacher's encoder so rounded."""
    if a.shape != b.shape:
        return False
    return torch.equal(a, b) or bool((a - b).abs().max() <= a.abs().max() / 127 + 1e-7)



def assemble(stage2: Path, decoder: Path, export: Path, steps: int | None = None, guidance=None,
             encoder: Path | None = None) -> int:
    """A distilled Stage II with the distilled decoder in place of the
    teacher's (the encoder, and so the latent space, is the same), and with
    `encoder` (a VAE file from the encoder part) the distilled encoder in
    place of the teacher's; `steps` sets its default step count (an x0
    teacher's UNet runs as a 1-step student unchanged)."""
    t2, cfg = load_weights(stage2, "stage2")
    if steps:
        cfg = {**cfg, "steps": steps}
    if guidance:
        cfg = {**cfg, "guidance_action": guidance[0], "guidance_text": guidance[1]}
    v, vcfg = load_weights(decoder, "vae")
    enc = {k: x for k, x in v.items() if k.startswith("encoder.")}
    if any(not same_weights(x, t2[f"vae.{k}"]) for k, x in enc.items()) or len(enc) != sum(
            k.startswith("vae.encoder.") for k in t2):
        raise SystemExit(f"{decoder}'s encoder is not the one in {stage2}: distil the decoder from this teacher")
    what = ""
    if encoder is not None:
        e, ecfg = load_weights(encoder, "vae")
        same = ("image_size", "latent_channels", "scaling_factor")
        # the encoder part's file carries the teacher's decoder beside the student's encoder: the same latent space
        teacher_dec = {k[len("vae."):]: x for k, x in t2.items() if k.startswith("vae.decoder.")}
        if (any(ecfg[k] != vcfg[k] for k in same) or len(ecfg["enc_channels"]) != len(vcfg["enc_channels"])
                or any(k not in e or not same_weights(x, e[k]) for k, x in teacher_dec.items())):
            raise SystemExit(f"{encoder} encodes {[ecfg[k] for k in same]} in {len(ecfg['enc_channels']) - 1} "
                             f"downsamplings, the teacher {[vcfg[k] for k in same]} in "
                             f"{len(vcfg['enc_channels']) - 1}: not an encoder of these latents")
        v = {**{k: x for k, x in v.items() if not k.startswith("encoder.")},
             **{k: x for k, x in e.items() if k.startswith("encoder.")}}
        vcfg = {**vcfg, "enc_channels": ecfg["enc_channels"]}
        what = f" and the encoder {ecfg['enc_channels']}"
    model = StageTwo(StageTwoConfig.from_dict({**cfg, "vae": vcfg}))
    model.load_state_dict({**{k: x for k, x in t2.items() if not k.startswith("vae.")},
                           **{f"vae.{k}": x for k, x in v.items()}})
    save_weights(export, model.eval(), "stage2", model.cfg.to_json())
    print(f"exported {export}: {stage2.parent.name} ({cfg['steps']} steps) with the decoder {vcfg['dec_channels']}"
          f"{what}", flush=True)
    return 0
