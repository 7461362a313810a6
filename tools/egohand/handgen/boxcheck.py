"""Hand boxes against MuJoCo's segmentation render (used by check_hand_boxes.py and the tests)."""

from __future__ import annotations

import mujoco
import numpy as np

MIN_PIXELS = 4


def coverage(seg: np.ndarray, geoms: np.ndarray, box) -> tuple[float, float, float] | None:
    """(share of the hand's segmented pixels inside the box, box area / pixel count, box area /
    area of the tightest pixel-aligned box round those pixels), or None if fewer than
    MIN_PIXELS of it are visible."""
    mask = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], geoms)
    if mask.sum() < MIN_PIXELS or box is None:
        return None
    ys, xs = np.nonzero(mask)
    u, v = (xs + 0.5) / mask.shape[1], (ys + 0.5) / mask.shape[0]
    inside = (u >= box[0]) & (u <= box[2]) & (v >= box[1]) & (v <= box[3])
    area = (box[2] - box[0]) * (box[3] - box[1]) * mask.size
    tight = (xs.max() - xs.min() + 1) * (ys.max() - ys.min() + 1)
    return float(inside.mean()), float(area / mask.sum()), float(area / tight)


class Collector:
    """An EpisodeRunner.on_frame hook that records the coverage of every hand in use."""

    def __init__(self, every: int = 1):
        self.every = every
        self.rows: list = []  # (side, share, ratio, step)
        self._n = 0

    def __call__(self, sim, frames, boxes, step):
        self._n += 1
        if (self._n - 1) % self.every:
            return
        seg = frames.segmentation(sim.data)
        m = sim.model
        for i, side in enumerate(("right", "left")):
            if side in sim.sides:
                geoms = sim.geoms_of_body(f"{side}_hand")
                c = coverage(seg, geoms, boxes[i])
                if c is None:
                    continue
                # the hand alone (everything else hidden): its whole silhouette, for how tight the box is
                groups = m.geom_group.copy()
                others = np.setdiff1d(np.arange(m.ngeom), geoms)
                m.geom_group[others] = 5
                try:
                    alone = coverage(frames.segmentation(sim.data), geoms, boxes[i])
                finally:
                    m.geom_group[:] = groups
                self.rows.append((side, c[0], c[1], step, alone[2] if alone else c[2], alone[1] if alone else c[1]))
