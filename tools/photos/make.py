"""Photographs for the out-of-domain check: crops of the natural photographs
that scikit-image ships in its wheel (no download), written as PNG files.

    python -m tools.photos.make --out DIR [--set all|choose|report] [--crops 12] [--seed 0]

The 16 photographs fall into two sets of 8 (every other one of PHOTOS):
`choose`, on which the check's settings are picked, and `report`, on which
its figure is reported (`all`: both). Each photo gives `--crops` square crops (a random side of 35-100% of its
shorter edge, at a random place; grayscale photos as RGB), so the check
sees many views of everyday scenes: people, animals, food, vehicles,
buildings, textures, the sky. `egopm ood check --photos DIR` reads them as
the page reads an upload.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

# the photographs of skimage.data that are files in the wheel (skimage/data/*)
# (the drawings among them, horse, logo, colorwheel and text, are left out)
PHOTOS = ["astronaut", "chelsea", "coffee", "rocket", "stereo_motorcycle", "hubble_deep_field", "camera", "coins", "moon",
          "brick", "grass", "gravel", "retina", "immunohistochemistry", "page", "clock"]


def crops(img: np.ndarray, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    if img.ndim == 2:
        img = np.stack([img] * 3, -1)
    img = img[..., :3]
    h, w = img.shape[:2]
    out = []
    for _ in range(n):
        side = int(rng.uniform(0.35, 1.0) * min(h, w))
        y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
        out.append(np.ascontiguousarray(img[y:y + side, x:x + side]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--set", choices=["all", "choose", "report"], default="all",
                   help="the photographs to crop: every other one from the first (choose), from the second (report), or all")
    p.add_argument("--crops", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    import skimage.data

    a.out.mkdir(parents=True, exist_ok=True)
    names = PHOTOS if a.set == "all" else PHOTOS[0 if a.set == "choose" else 1::2]
    n = 0
    for name in names:
        # each photograph's crops from its own generator: the same crops whichever set it is made in
        rng = np.random.default_rng([a.seed, PHOTOS.index(name)])
        img = getattr(skimage.data, name)()
        if isinstance(img, tuple):  # the stereo pair: its left view
            img = img[0]
        if img.dtype != np.uint8:
            img = (255 * (img - img.min()) / max(1e-9, float(img.max() - img.min()))).astype(np.uint8)
        for k, c in enumerate(crops(img, a.crops, rng)):
            Image.fromarray(c).save(a.out / f"{name}-{k:02d}.png")
            n += 1
    print(f"wrote {n} crops of {len(names)} scikit-image photographs ({a.set}) into {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
