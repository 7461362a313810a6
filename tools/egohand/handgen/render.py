"""Rendering the head camera and projecting the hands into it.

The head camera (`head`) renders upright, so unlike tools/metaworld's
`corner4` nothing is rotated: a box is normalized xyxy in [0, 1] of the
image as rendered, (0, 0) its top-left corner. The projection is the same
pinhole math as tools/metaworld/mwgen/render.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from episodes.shards import OFFSAMPLES, RENDER_SIZE, SHADOW_SIZE, downsample  # noqa: F401  (downsample: the 64x64 frames)
from episodes.shards import render_settings as shared_render_settings

CAMERA = "head"
SMALL_SIZE = 64


def render_settings() -> dict:
    """The settings recorded in the manifest."""
    return shared_render_settings(
        CAMERA, rotate_180=False,
        head_motion="per-episode head pose; slow pan, tilt, bob and sway; gaze follows the hand's goal")


def configure_model(model: mujoco.MjModel) -> None:
    model.vis.quality.offsamples = OFFSAMPLES
    model.vis.quality.shadowsize = SHADOW_SIZE
    model.site_rgba[:, 3] = 0.0


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


@dataclass
class Camera:
    cam_id: int
    size: int

    @classmethod
    def of(cls, model: mujoco.MjModel, size: int = RENDER_SIZE) -> "Camera":
        return cls(model.camera(CAMERA).id, size)

    def project(self, model: mujoco.MjModel, data: mujoco.MjData, pts: np.ndarray):
        """World points (n, 3) -> pixel (u, v) (row 0 at the top) and depth."""
        R = data.cam_xmat[self.cam_id].reshape(3, 3)
        pc = (pts - data.cam_xpos[self.cam_id]) @ R
        depth = -pc[:, 2]
        f = 0.5 * self.size / np.tan(np.deg2rad(model.cam_fovy[self.cam_id]) / 2)
        u = self.size / 2 + f * pc[:, 0] / depth
        v = self.size / 2 - f * pc[:, 1] / depth
        return u, v, depth


def _sphere_dirs(n_lat: int = 7, n_lon: int = 12) -> np.ndarray:
    """Unit vectors spread over the sphere (poles included)."""
    out = [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0)]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * (j + 0.5 * (i % 2)) / n_lon
            out.append((np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)))
    return np.array(out)


_DIRS = _sphere_dirs()


def surface_points(model: mujoco.MjModel, geoms: np.ndarray) -> list[np.ndarray]:
    """Points on each geom's surface in its own frame (capsules, ellipsoids, spheres exactly on
    the surface; other types by their AABB corners). Spaced at most 26 degrees apart on each
    rounded end, which puts every silhouette within 2.6% of a radius of a sample (a tenth of a
    pixel for a finger at arm's length)."""
    out = []
    for g in geoms:
        t, size = int(model.geom_type[g]), model.geom_size[g]
        if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            r, h = size[0], size[1]
            p = _DIRS * r
            p[:, 2] += np.where(_DIRS[:, 2] >= 0, h, -h)
            out.append(p)
        elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            out.append(_DIRS * size[None, :3])
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            out.append(_DIRS * size[0])
        else:
            aabb = model.geom_aabb[g]
            out.append(aabb[None, :3] + _CORNERS * aabb[None, 3:])
    return out


class HandGeometry:
    """The sample points of a hand's geoms, for its box."""

    def __init__(self, model: mujoco.MjModel, geoms: np.ndarray):
        self.geoms = np.asarray(geoms)
        pts = surface_points(model, self.geoms)
        self.owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(pts)])
        self.local = np.concatenate(pts)

    def world(self, data: mujoco.MjData) -> np.ndarray:
        xmat = data.geom_xmat[self.geoms].reshape(-1, 3, 3)[self.owner]
        return data.geom_xpos[self.geoms][self.owner] + np.einsum("nij,nj->ni", xmat, self.local)


def hand_box(model: mujoco.MjModel, data: mujoco.MjData, cam: Camera, hand: "HandGeometry") -> np.ndarray | None:
    """A hand's box, normalized xyxy, or None when it is out of view.

    The min/max of the projected surface points of the hand's geoms (palm and
    fingers, from the wrist on), clipped to the image; None if any point is
    behind the camera or less than a pixel of the box is in view.
    """
    u, v, depth = cam.project(model, data, hand.world(data))
    if np.any(depth <= 1e-6):
        return None
    s = float(cam.size)
    x0, x1, y0, y1 = u.min() / s, u.max() / s, v.min() / s, v.max() / s
    if x1 <= 0 or y1 <= 0 or x0 >= 1 or y0 >= 1:
        return None
    b = np.clip(np.array([x0, y0, x1, y1]), 0.0, 1.0)
    if b[2] - b[0] < 1.0 / s or b[3] - b[1] < 1.0 / s:
        return None  # less than a pixel of it in view
    return b


class FrameRenderer:
    """Renders the head camera at 128x128 (and segmentation, for the tests)."""

    def __init__(self, model: mujoco.MjModel):
        configure_model(model)
        self.model = model
        self.renderer = mujoco.Renderer(model, RENDER_SIZE, RENDER_SIZE)

    def rgb(self, data: mujoco.MjData) -> np.ndarray:
        self.renderer.update_scene(data, camera=CAMERA)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = True
        return np.ascontiguousarray(self.renderer.render())

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W, 2) int32 of (object id, object type)."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(data, camera=CAMERA)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        return np.ascontiguousarray(seg)

    def close(self) -> None:
        self.renderer.close()
