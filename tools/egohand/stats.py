#!/usr/bin/env python3
"""Per-task statistics of a generated ego-hand dataset, in the layout of `egopm data stats`.

    python tools/egohand/stats.py [--data DIR] [--splits train,val,test]

The columns are computed as crate/src/data/stats.rs computes them (box size and
motion from slot 0, the right hand; windows of stride 8 env steps); a second
table adds what the Rust one does not show: the left hand's boxes and the
hand box size at 128x128 for each slot.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

from generate import default_data_dir  # noqa: E402
from handgen.reader import episodes  # noqa: E402

STRIDE_STEPS = 8


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--splits", default="")
    a = p.parse_args(argv)
    data = a.data or default_data_dir()
    splits = [s for s in a.splits.split(",") if s]
    rows: dict = {}
    order: list = []
    size = 64
    for m, info, t, ep in (x for s in (splits or [None]) for x in episodes(data, s)):
        size = max(m["resolutions"])
        k = STRIDE_STEPS // m["episode"]["frame_skip"]
        name = ep["task"]
        if name not in rows:
            order.append(name)
            rows[name] = dict(episodes=0, frames=0, succ=0, steps=0, boxed=0, w=0.0, h=0.0, motion=0.0, pairs=0,
                              windows=0, left=0, lw=0.0, lh=0.0)
        r = rows[name]
        f0, n = ep["frame_start"], ep["n_frames"]
        b, c = t["boxes"][f0:f0 + n].astype(np.float64), t["box_count"][f0:f0 + n]
        r["episodes"] += 1
        r["frames"] += n
        r["succ"] += bool(ep["success"])
        r["steps"] += ep["env_steps"]
        r["windows"] += max(0, n - 2 * k)
        has = c >= 1
        r["boxed"] += int(has.sum())
        r["w"] += float((b[has, 0, 2] - b[has, 0, 0]).sum())
        r["h"] += float((b[has, 0, 3] - b[has, 0, 1]).sum())
        cen = np.stack([(b[:, 0, 0] + b[:, 0, 2]) / 2, (b[:, 0, 1] + b[:, 0, 3]) / 2], 1)
        ok = has[:-k] & has[k:] if n > k else np.zeros(0, bool)
        if n > k:
            r["motion"] += float(np.linalg.norm(cen[:-k] - cen[k:], axis=1)[ok].sum())
            r["pairs"] += int(ok.sum())
        two = c >= 2
        r["left"] += int(two.sum())
        r["lw"] += float((b[two, 1, 2] - b[two, 1, 0]).sum())
        r["lh"] += float((b[two, 1, 3] - b[two, 1, 1]).sum())
    if not rows:
        print("no episodes", file=sys.stderr)
        return 1
    total = {key: sum(r[key] for r in rows.values()) for key in next(iter(rows.values()))}
    div = lambda x, y: x / y if y else 0.0  # noqa: E731
    print(f"# {'+'.join(splits) if splits else 'all splits'}; motion = mean box-centre shift between states "
          f"{STRIDE_STEPS} env steps apart; box size in px at {size}x{size}")
    print(f"{'task':<22} {'episodes':>8} {'frames':>8} {'success':>8} {'steps/ep':>9} {'boxed':>8} "
          f"{'box w x h px':>13} {'motion':>8} {'windows':>8}")
    for name in order + ["all"]:
        r = rows.get(name, total)
        wh = f"{div(r['w'], r['boxed']) * size:.1f} x {div(r['h'], r['boxed']) * size:.1f}"
        print(f"{name:<22} {r['episodes']:>8} {r['frames']:>8} {100 * div(r['succ'], r['episodes']):>7.1f}% "
              f"{div(r['steps'], r['episodes']):>9.1f} {100 * div(r['boxed'], r['frames']):>7.1f}% {wh:>13} "
              f"{div(r['motion'], r['pairs']):>8.4f} {r['windows']:>8}")
    print()
    print(f"{'task':<22} {'left hand boxed':>16} {'left box w x h px':>18}")
    for name in order + ["all"]:
        r = rows.get(name, total)
        wh = f"{div(r['lw'], r['left']) * size:.1f} x {div(r['lh'], r['left']) * size:.1f}" if r["left"] else "-"
        print(f"{name:<22} {100 * div(r['left'], r['frames']):>15.1f}% {wh:>18}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
