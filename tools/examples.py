"""Example inputs for `egopm predict`, the demo page's gallery and the tests:
one window per task from the committed test-split episodes (assets/episodes),
its two input frames as PNG, their hand boxes, the episode's instruction, and
the ground truth at t = 2 and t = 3.

    python tools/examples.py      # rewrites assets/examples/

The window of each task is the one with the largest box motion between t = 1
and t = 3 among the task's first episode, so the examples show movement.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from train.data import Dataset, windows_of  # noqa: E402


def main() -> int:
    ds = Dataset(ROOT / "assets/episodes")
    out = ROOT / "assets/examples"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in ds.shards("test"):
        t = ds.load_shard(i)
        eps = ds.episodes(i)
        ws = [w for w in windows_of(eps, i, ds.frame_skip) if w.episode == 0 and w.frames[0] is not None]
        c = lambda f: (t["boxes"][f, 0, :2] + t["boxes"][f, 0, 2:]) / 2
        w = max(ws, key=lambda w: float(np.abs(c(w.frames[3]) - c(w.frames[1])).sum()))
        ep = eps[w.episode]
        name = ep["task"]
        for k, f in enumerate(w.frames):
            Image.fromarray(t["rgb_64"][f]).save(out / f"{name}-t{k}.png", optimize=True)
        box = lambda f: [round(float(v), 4) for v in t["boxes"][f, 0]]
        rows.append({
            "id": name, "episode": ep["id"], "task": ep["task"], "prompt": ep["instruction"],
            "frames": [f"{name}-t0.png", f"{name}-t1.png"], "boxes": [box(w.frames[0]), box(w.frames[1])],
            "truth": {"frames": [f"{name}-t2.png", f"{name}-t3.png"], "boxes": [box(w.frames[2]), box(w.frames[3])],
                      "narration": [ep["narrations"][w.frames[2] - ep["frame_start"]],
                                    ep["narrations"][w.frames[3] - ep["frame_start"]]]},
        })
    (out / "examples.json").write_text(json.dumps({"resolution": 64, "examples": rows}, indent=1) + "\n")
    print(f"wrote {len(rows)} examples to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
