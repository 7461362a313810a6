"""How sharp the VAE's reconstructions are: the mean absolute image gradient
of E→D reconstructions over that of the true frames, over the whole frame
and inside each frame's gripper box (grown by 2 pixels), on every 7th frame
of the first test shards. Stage II's frames cannot be sharper than this.

    python -m train.eval.vae_sharpness [--weights assets/vae.safetensors] [--shards 10]
"""

from __future__ import annotations

import argparse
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=ROOT / "assets/vae.safetensors")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--shards", type=int, default=10)
    a = p.parse_args(argv)
    t, cfg = load_weights(a.weights, "vae")
    m = Vae(VaeConfig.from_dict(cfg)).eval()
    m.load_state_dict(t)
    ds = Dataset(a.data or default_data())
    whole, boxed = [], []
    size = m.cfg.image_size
    for i in list(ds.shards("test"))[: a.shards]:
        sh = ds.load_shard(i)
        x = torch.from_numpy(sh[f"rgb_{size}"][::7]).permute(0, 3, 1, 2).float() / 255
        with torch.no_grad():
            y = m.decode(m.encode(x)).clamp(0, 1)
        gx, gy = gradient(x), gradient(y)
        whole.append((gy.mean() / gx.mean()).item())
        for k, b in enumerate(sh["boxes"][::7][:, 0]):
            if sh["box_count"][::7][k] < 1:
                continue
            x0, y0, x1, y1 = (np.clip(b, 0, 1) * (size - 1)).round().astype(int)
            x0, y0, x1, y1 = max(x0 - 2, 0), max(y0 - 2, 0), min(x1 + 2, size - 1), min(y1 + 2, size - 1)
            ref = gx[k, y0:y1, x0:x1].mean().item()
            if ref > 0:
                boxed.append(gy[k, y0:y1, x0:x1].mean().item() / ref)
    print(f"{a.weights}: reconstruction/truth gradient ratio {np.mean(whole):.3f} over the whole frame, "
          f"{np.mean(boxed):.3f} in the gripper boxes ({len(boxed)} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
