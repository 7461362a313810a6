"""How sharp the VAE's reconstructions are: the mean absolute image gradient
of E→D reconstructions over that of the true frames, over the whole frame
and inside each frame's first hand box (grown by 2 pixels), with the
reconstruction PSNR, on every 7th frame of a split's first shards, for each
dataset given (a domain each). Stage II's frames cannot be sharper than this.

    python -m train.eval.vae_sharpness [--weights assets/vae.safetensors] [--shards 10]
    python -m train.eval.vae_sharpness --weights RUN_DIR --data DATA EGOHAND --split val --sheet out.png

--weights takes an exported file or a training run's directory (its
checkpoint.pt, so a run can be looked at while it trains). --sheet draws
each domain's first frames above their reconstructions.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from train import ROOT
from train.data import Dataset, default_data
from train.io.weights import load_weights
from train.model.stage2.vae import Vae, VaeConfig


def gradient(a: torch.Tensor) -> torch.Tensor:
    """(b, 3, H, W) -> (b, H-1, W-1): |∂x| + |∂y|, averaged over channels."""
    return ((a[..., 1:, :-1] - a[..., :-1, :-1]).abs() + (a[..., :-1, 1:] - a[..., :-1, :-1]).abs()).mean(1)


def load_vae(path: Path) -> tuple[Vae, str]:
    """An exported VAE file, or a run directory's checkpoint -> (model, what was loaded)."""
    if path.is_dir():
        st = torch.load(path / "checkpoint.pt", weights_only=False)
        m = Vae(VaeConfig.from_dict(json.loads(st["config"])))
        m.load_state_dict(st["model"])
        return m.eval(), f"{path} @ step {st['step']}"
    t, cfg = load_weights(path, "vae")
    m = Vae(VaeConfig.from_dict(cfg))
    m.load_state_dict(t)
    return m.eval(), str(path)


def measure(m: Vae, ds: Dataset, split: str, shards: int, every: int = 7) -> dict:
    """-> whole-frame and in-box gradient ratios, PSNR, and the first frames with their reconstructions."""
    size = m.cfg.image_size
    whole, boxed, psnrs, shown = [], [], [], []
    for i in list(ds.shards(split))[:shards]:
        sh = ds.load_shard(i)
        x = torch.from_numpy(sh[f"rgb_{size}"][::every]).permute(0, 3, 1, 2).float() / 255
        with torch.no_grad():
            y = m.decode(m.encode(x)).clamp(0, 1)
        if len(shown) < 6:
            shown.append((x[0], y[0]))
        mse = ((y - x) ** 2).mean((1, 2, 3)).clamp_min(1e-10)
        psnrs.extend((10 * torch.log10(1 / mse)).tolist())
        gx, gy = gradient(x), gradient(y)
        whole.append((gy.mean() / gx.mean()).item())
        for k, b in enumerate(sh["boxes"][::every][:, 0]):
            if sh["box_count"][::every][k] < 1:
                continue
            x0, y0, x1, y1 = (np.clip(b, 0, 1) * (size - 1)).round().astype(int)
            x0, y0, x1, y1 = max(x0 - 2, 0), max(y0 - 2, 0), min(x1 + 2, size - 1), min(y1 + 2, size - 1)
            ref = gx[k, y0:y1, x0:x1].mean().item()
            if ref > 0:
                boxed.append(gy[k, y0:y1, x0:x1].mean().item() / ref)
    return {"whole": float(np.mean(whole)), "boxed": float(np.mean(boxed)) if boxed else float("nan"),
            "boxes": len(boxed), "psnr": float(np.mean(psnrs)), "frames": len(psnrs), "shown": shown}


def sheet(path: Path, rows: list) -> None:
    """Each domain's frames above their reconstructions, one PNG."""
    from PIL import Image

    tiles = []
    for shown in rows:
        tiles.append(torch.cat([x for x, _ in shown], 2))
        tiles.append(torch.cat([y for _, y in shown], 2))
    w = max(t.shape[2] for t in tiles)
    grid = torch.cat([torch.nn.functional.pad(t, (0, w - t.shape[2])) for t in tiles], 1)
    Image.fromarray((grid.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=ROOT / "assets/vae.safetensors")
    p.add_argument("--data", type=Path, nargs="+", default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--shards", type=int, default=10)
    p.add_argument("--sheet", type=Path, default=None)
    a = p.parse_args(argv)
    m, what = load_vae(a.weights)
    rows = []
    for d in a.data or [default_data()]:
        ds = Dataset(d)
        r = measure(m, ds, a.split, a.shards)
        rows.append(r["shown"])
        print(f"{what} on {ds.manifest.get('domain', d.name)} {a.split} ({r['frames']} frames): PSNR "
              f"{r['psnr']:.2f} dB; reconstruction/truth gradient ratio {r['whole']:.3f} over the whole frame, "
              f"{r['boxed']:.3f} in the hand boxes ({r['boxes']} frames)")
    if a.sheet:
        sheet(a.sheet, rows)
        print(f"wrote {a.sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
