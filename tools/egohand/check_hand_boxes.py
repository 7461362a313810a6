#!/usr/bin/env python3
"""Measure how well the projected hand boxes cover the hands' pixels in MuJoCo's
segmentation render, on every ego-hand task.

    python tools/egohand/check_hand_boxes.py [--seeds 200000:200005] [--every 1] [--tasks ...]

For each task it runs the episodes of the given seeds and, at every `every`-th
stored frame, renders the segmentation: a hand's pixels are those of the geoms
under its wrist body (palm and fingers; the forearm is not part of the hand
box). It prints per task and hand the smallest and mean share of those pixels
inside the box, the share of frames with >= 90% inside, and the mean ratio of
box area to the visible pixel count; then, from a second segmentation with
everything but that hand hidden (its whole silhouette, occluders removed), the
ratio of box area to the silhouette's pixels and to the tightest pixel box
round them (1.0 = as tight as the pixels allow).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from handgen.boxcheck import Collector  # noqa: E402
from handgen.episode import EpisodeConfig, EpisodeRunner  # noqa: E402
from handgen.tasks import TASK_BY_NAME, TASKS  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="200000:200005", help="seed range start:end")
    p.add_argument("--every", type=int, default=1, help="check every n-th stored frame")
    p.add_argument("--tasks", default=",".join(t.name for t in TASKS))
    a = p.parse_args()
    s0, s1 = (int(x) for x in a.seeds.split(":"))
    allshares, allratios, alltight, allalone = [], [], [], []
    for name in a.tasks.split(","):
        col = Collector(a.every)
        r = EpisodeRunner(TASK_BY_NAME[name], on_frame=col)
        for seed in range(s0, s1):
            r.run(seed, EpisodeConfig())
        for side in ("right", "left"):
            rows = [x for x in col.rows if x[0] == side]
            if not rows:
                continue
            sh = np.array([x[1] for x in rows])
            ra = np.array([x[2] for x in rows])
            ti = np.array([x[4] for x in rows])
            al = np.array([x[5] for x in rows])
            allshares += list(sh)
            allratios += list(ra)
            alltight += list(ti)
            print(f"{name:14s} {side:5s} {len(sh):4d} frames: inside min {sh.min():.3f} mean {sh.mean():.4f} "
                  f">=0.9 in {np.mean(sh >= 0.9) * 100:.1f}%; box area / visible pixels {ra.mean():.2f}, "
                  f"/ hand-alone pixels {al.mean():.2f} (max {al.max():.2f}), / tight box of them {ti.mean():.2f}",
                  flush=True)
            allalone += list(al)
    s = np.array(allshares)
    print(f"all: {len(s)} hand-frames, share of hand pixels inside the box min {s.min():.3f} mean {s.mean():.4f}, "
          f">=0.9 in {np.mean(s >= 0.9) * 100:.1f}%; box area / visible hand pixels {np.mean(allratios):.2f}, "
          f"/ hand-alone pixels {np.mean(allalone):.2f} (max {np.max(allalone):.2f}), "
          f"/ tight box of the hand-alone pixels {np.mean(alltight):.2f}")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)
