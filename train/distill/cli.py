"""The distillation's command line: one subcommand a part, each with its
own options (`python -m train.distill PART --help`)."""

from __future__ import annotations

import argparse
import sys

from train import ddp
from train.distill import __doc__ as DOC
from train.distill import assemble, decoder, encoder, stage1, stage2, vision
from train.distill.common import add_common_args, runs_dir

PARTS = {"vision": vision, "stage1": stage1, "decoder": decoder, "encoder": encoder, "stage2": stage2,
         "assemble": assemble}


def parser() -> tuple[argparse.ArgumentParser, dict]:
    p = argparse.ArgumentParser(prog="python -m train.distill", description=DOC,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="part", required=True)
    parts = {}
    for name, mod in PARTS.items():
        parts[name] = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_args(parts[name])
    add_common_args(sub.add_parser("smoke", help="every part in seconds on the given (smoke) teachers"))
    return p, parts


def main(argv=None) -> int:
    p, parts = parser()
    a = p.parse_args(argv)
    a.smoke = a.part == "smoke"
    return smoke(a, parts) if a.smoke else PARTS[a.part].run(a)


def smoke(a, parts: dict) -> int:
    """Every part in seconds on the given (smoke) teachers, under student-smoke-* runs."""
    given = {k: v for k, v in vars(a).items() if k not in ("part", "steps", "batch", "lr", "out", "export")}
    for part, extra in [("stage1", {}), ("decoder", {"dec_channels": [8, 8, 0]}),
                        ("encoder", {"enc_channels": [0, 8, 8], "max_frames": 64, "eval_split": a.train_split,
                                     "eval_frames": 16}),
                        ("stage2", {"to": 0, "unet": "small"}), ("stage2", {"to": 1, "unet": "small"})]:
        ns = parts[part].parse_args([])
        vars(ns).update({**given, "steps": a.steps or 3, "batch": a.batch or 4, "lr": a.lr or 1e-4,
                         "trajectories": 6, **extra})
        if PARTS[part].run(ns):
            return 1
    n1 = runs_dir("stage2-n1", True)
    return assemble.assemble(n1 / "stage2.safetensors", runs_dir("decoder", True) / "vae.safetensors",
                             n1 / "student-stage2.safetensors")


if __name__ == "__main__":
    sys.exit(ddp.run(main))
