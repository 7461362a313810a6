#!/usr/bin/env python3
"""Measure how well the projected gripper box covers the gripper's pixels in
MuJoCo's segmentation render, on every MT10 task.

    python tools/metaworld/check_boxes.py [--seed 200005] [--steps 150] [--every 10]

Prints, over all checked frames, the smallest and mean share of segmented
gripper pixels inside the box, and the mean ratio of box area to pixel count.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mwgen.episode import TaskRunner  # noqa: E402
from mwgen.tasks import TASKS  # noqa: E402


def coverage(runner: TaskRunner) -> tuple[float, float] | None:
    """(share of gripper pixels inside the box, box area / pixel count), or None if not visible."""
    seg = runner.frames.segmentation(runner.env.data)
    mask = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], runner.geoms)
    box = runner.box()
    if mask.sum() < 4 or box is None:
        return None
    ys, xs = np.nonzero(mask)
    u, v = (xs + 0.5) / mask.shape[1], (ys + 0.5) / mask.shape[0]
    inside = (u >= box[0]) & (u <= box[2]) & (v >= box[1]) & (v <= box[3])
    area = (box[2] - box[0]) * (box[3] - box[1]) * mask.size
    return float(inside.mean()), float(area / mask.sum())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=200_005)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--every", type=int, default=10)
    a = p.parse_args()
    warnings.filterwarnings("ignore", message="Constant")
    shares, ratios = [], []
    for spec in TASKS:
        r = TaskRunner(spec)
        obs = r.reset(a.seed)
        for step in range(a.steps):
            if step % a.every == 0 and (c := coverage(r)) is not None:
                shares.append(c[0])
                ratios.append(c[1])
            obs, _, _, truncated, _ = r.env.step(np.clip(r.policy.get_action(obs), -1, 1))
            if truncated:
                break
        r.close()
    s = np.array(shares)
    print(f"{len(s)} frames over {len(TASKS)} tasks: share of gripper pixels inside the box "
          f"min {s.min():.3f} mean {s.mean():.4f}; box area / gripper pixels mean {np.mean(ratios):.2f}")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)
