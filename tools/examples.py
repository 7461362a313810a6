"""Example inputs for `egopm predict`, the demo page's gallery and the tests:
one window per task of each dataset's test split, its two input frames as
PNG, their hand boxes, the episode's instruction, and the ground truth at
t = 2 and t = 3.

    python tools/examples.py      # rewrites assets/examples/ from the committed subsets (64x64)
    python tools/examples.py --data ~/.cache/egopm/data ~/.cache/egopm/data-egohand --resolution 128

The window of each task is the one with the largest box motion between t = 1
and t = 3 in the task's first test episode (where the task has two hands, among
the windows whose four frames show both), so the examples show movement.
Each example names its `domain`; `boxes` holds the first hand's box of each
input frame (what `egopm predict --example` and the benchmarks give), `hands`
every present hand's box (what the page gives: two hands, two tracks). Ids are
the task names, prefixed with the domain but for Meta-World (whose ids came
first): `ego-hand-pick-place`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from train.data import Dataset, windows_of  # noqa: E402

DEFAULT_DATA = [ROOT / "assets/episodes", ROOT / "assets/episodes-egohand"]


def examples_of(ds: Dataset, resolution: int, out: Path) -> list[dict]:
    """One example a task of `ds`'s test split, its frames written into `out`."""
    domain = ds.manifest.get("domain", "metaworld")
    if domain == "joint":
        raise SystemExit(f"{ds.root} is a joint dataset: give its parts ({', '.join(str(q.root) for q in ds.parts)}) as --data")
    rows = []
    done = set()
    for i in ds.shards("test"):
        t = ds.load_shard(i)
        key = f"rgb_{resolution}"
        if key not in t:
            raise SystemExit(f"{ds.root}: shard {i} has no {resolution}x{resolution} frames (it has "
                             f"{sorted(k for k in t if k.startswith('rgb_'))}); pick --resolution or --data")
        eps = ds.episodes(i)
        for e, ep in enumerate(eps):
            if ep["task"] in done:
                continue
            ws = [w for w in windows_of(eps, i, ds.frame_skip) if w.episode == e and w.frames[0] is not None]
            if not ws:
                continue
            both = [w for w in ws if all(t["box_count"][f] >= 2 for f in w.frames)]
            c = lambda f: (t["boxes"][f, 0, :2] + t["boxes"][f, 0, 2:]) / 2
            w = max(both or ws, key=lambda w: float(np.abs(c(w.frames[3]) - c(w.frames[1])).sum()))
            done.add(ep["task"])
            name = ep["task"] if domain == "metaworld" else f"{domain}-{ep['task']}"
            for k, f in enumerate(w.frames):
                Image.fromarray(t[key][f]).save(out / f"{name}-t{k}.png", optimize=True)
            box = lambda f, j=0: [round(float(v), 4) for v in t["boxes"][f, j]]
            hands = lambda f: [box(f, j) for j in range(int(t["box_count"][f]))]
            rows.append({
                "id": name, "domain": domain, "episode": ep["id"], "task": ep["task"], "prompt": ep["instruction"],
                "frames": [f"{name}-t0.png", f"{name}-t1.png"], "boxes": [box(w.frames[0]), box(w.frames[1])],
                "hands": [hands(w.frames[0]), hands(w.frames[1])],
                "truth": {"frames": [f"{name}-t2.png", f"{name}-t3.png"], "boxes": [box(w.frames[2]), box(w.frames[3])],
                          "hands": [hands(w.frames[2]), hands(w.frames[3])],
                          "narration": [ep["narrations"][w.frames[2] - ep["frame_start"]],
                                        ep["narrations"][w.frames[3] - ep["frame_start"]]]},
            })
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, nargs="+", default=DEFAULT_DATA, help="datasets (their test splits)")
    p.add_argument("--resolution", type=int, default=64, help="the frames' edge (64 or 128: what the datasets store)")
    p.add_argument("--out", type=Path, default=ROOT / "assets/examples")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    # made beside the old set, which is replaced only once every dataset has given its examples
    with tempfile.TemporaryDirectory(dir=a.out, prefix=".staging-") as tmp:
        rows = [r for d in a.data for r in examples_of(Dataset(d), a.resolution, Path(tmp))]
        for old in a.out.glob("*.png"):
            old.unlink()
        for new in Path(tmp).glob("*.png"):
            new.replace(a.out / new.name)
    (a.out / "examples.json").write_text(json.dumps({"resolution": a.resolution, "examples": rows}, indent=1) + "\n")
    print(f"wrote {len(rows)} examples to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
