"""Rendering the `corner4` camera and projecting the gripper into it.

`corner4` renders upside down, so every image is rotated 180 degrees
(`img[::-1, ::-1]`) and every pixel coordinate with it (x -> W - x,
y -> H - y). Boxes are normalized xyxy in [0, 1] of the rotated image, with
(0, 0) the top-left corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from episodes.shards import OFFSAMPLES, RENDER_SIZE, SHADOW_SIZE, downsample  # noqa: F401  (downsample: the 64x64 frames)
from episodes.shards import render_settings as shared_render_settings

CAMERA = "corner4"
SMALL_SIZE = 64
HAND_BODY = "right_hand"


def render_settings() -> dict:
    """The settings recorded in the manifest."""
    return shared_render_settings(CAMERA, rotate_180=True)


def configure_model(model: mujoco.MjModel) -> None:
    """Apply the dataset's render settings to a model, before any Renderer is made."""
    model.vis.quality.offsamples = OFFSAMPLES
    model.vis.quality.shadowsize = SHADOW_SIZE
    model.site_rgba[:, 3] = 0.0  # hide goal dots and markers


def _in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return body == root


def gripper_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the visible geoms (group <= 2, alpha > 0) under body `right_hand`."""
    root = model.body(HAND_BODY).id
    ids = [
        g
        for g in range(model.ngeom)
        if _in_subtree(model, int(model.geom_bodyid[g]), root)
        and model.geom_group[g] <= 2
        and model.geom_rgba[g, 3] > 0
    ]
    if not ids:
        raise RuntimeError(f"no visible geoms under body {HAND_BODY!r}")
    return np.array(ids, dtype=np.int64)


_CORNERS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
)


@dataclass
class Camera:
    """The camera's pose and intrinsics, read from the model and data."""

    cam_id: int
    size: int

    @classmethod
    def of(cls, model: mujoco.MjModel, size: int = RENDER_SIZE) -> "Camera":
        return cls(model.camera(CAMERA).id, size)

    def project(self, model: mujoco.MjModel, data: mujoco.MjData, pts: np.ndarray):
        """World points (n, 3) -> pixel (u, v) of the *unrotated* render and depth.

        Row 0 is the top of the image. `R`'s columns are the camera's right, up
        and back axes; depth is the distance along the viewing direction.
        """
        R = data.cam_xmat[self.cam_id].reshape(3, 3)
        pc = (pts - data.cam_xpos[self.cam_id]) @ R
        depth = -pc[:, 2]
        f = 0.5 * self.size / np.tan(np.deg2rad(model.cam_fovy[self.cam_id]) / 2)
        u = self.size / 2 + f * pc[:, 0] / depth
        v = self.size / 2 - f * pc[:, 1] / depth
        return u, v, depth


def gripper_box(
    model: mujoco.MjModel, data: mujoco.MjData, cam: Camera, geoms: np.ndarray
) -> np.ndarray | None:
    """The gripper's box, normalized xyxy of the rotated image, or None when out of view.

    It is the min/max of the projected 8 corners of each geom's local AABB
    (`model.geom_aabb` = centre, half-size), clipped to the image.
    """
    aabb = model.geom_aabb[geoms]  # (g, 6)
    centre, half = aabb[:, None, :3], aabb[:, None, 3:]
    local = centre + _CORNERS[None] * half  # (g, 8, 3)
    xmat = data.geom_xmat[geoms].reshape(-1, 3, 3)
    world = data.geom_xpos[geoms][:, None, :] + np.einsum("gkj,gij->gki", local, xmat)
    u, v, depth = cam.project(model, data, world.reshape(-1, 3))
    if np.any(depth <= 1e-6):
        return None
    s = float(cam.size)
    # rotate 180 degrees: x -> W - x, y -> H - y, then normalize
    x0, x1 = (s - u.max()) / s, (s - u.min()) / s
    y0, y1 = (s - v.max()) / s, (s - v.min()) / s
    if x1 <= 0 or y1 <= 0 or x0 >= 1 or y0 >= 1:
        return None
    return np.clip(np.array([x0, y0, x1, y1]), 0.0, 1.0)


class FrameRenderer:
    """Renders the rotated `corner4` view at 128x128 (and segmentation for tests)."""

    def __init__(self, model: mujoco.MjModel):
        configure_model(model)
        self.model = model
        self.renderer = mujoco.Renderer(model, RENDER_SIZE, RENDER_SIZE)

    def rgb(self, data: mujoco.MjData) -> np.ndarray:
        self.renderer.update_scene(data, camera=CAMERA)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = True
        return np.ascontiguousarray(self.renderer.render()[::-1, ::-1])

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W, 2) int32 of (object id, object type), rotated like `rgb`."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(data, camera=CAMERA)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        return np.ascontiguousarray(seg[::-1, ::-1])

    def close(self) -> None:
        self.renderer.close()
