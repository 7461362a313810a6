"""Procedural meshes: closed solids of revolution (cups, bowls, bottles) for MJCF.

A profile is a polyline of (radius, height) points that starts and ends on
the axis (radius 0); revolving it gives a closed, outward-oriented triangle
mesh, so MuJoCo can compute its volume. The meshes are drawn only; the
objects collide through primitive geoms (scene.py), which keeps contacts
cheap and lets cups and bowls be hollow for what is put or poured in them.
"""

from __future__ import annotations

import numpy as np

from .geom import fmt


def revolve(profile, segments: int = 28) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3), faces (m, 3)) of the profile revolved about z."""
    prof = [(float(r), float(z)) for r, z in profile]
    if prof[0][0] != 0 or prof[-1][0] != 0:
        raise ValueError("a profile must start and end on the axis")
    verts: list = []
    rings: list = []  # per profile point: list of vertex ids (1 for axis points)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    for r, z in prof:
        if r == 0:
            rings.append([len(verts)])
            verts.append((0.0, 0.0, z))
        else:
            ids = list(range(len(verts), len(verts) + segments))
            rings.append(ids)
            verts += [(r * np.cos(a), r * np.sin(a), z) for a in ang]
    faces = []
    for a, b in zip(rings[:-1], rings[1:]):
        if len(a) == 1 and len(b) == 1:
            continue
        for k in range(segments):
            k1 = (k + 1) % segments
            if len(a) == 1:
                faces.append((a[0], b[k1], b[k]))
            elif len(b) == 1:
                faces.append((a[k], a[k1], b[0]))
            else:
                faces.append((a[k], a[k1], b[k1]))
                faces.append((a[k], b[k1], b[k]))
    V = np.array(verts)
    F = np.array(faces, dtype=np.int64)
    # orient outward: the signed volume must be positive
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    if vol < 0:
        F = F[:, [0, 2, 1]]
    return V, F


def _arc(r0, z0, r1, z1, n, bulge=1.0):
    """Quarter-ellipse points from (r0, z0) to (r1, z1), excluding the first."""
    t = np.linspace(0, np.pi / 2, n + 1)[1:]
    return [(r0 + (r1 - r0) * np.sin(a) ** bulge, z0 + (z1 - z0) * (1 - np.cos(a))) for a in t]


def cup_profile(radius: float, height: float, wall: float = 0.004, base: float = 0.006, taper: float = 0.88):
    """A cup or mug: slightly tapered walls, a rim, a hollow inside."""
    rb = radius * taper
    return [(0, 0), (rb - 0.003, 0), (rb, 0.003), (radius, height), (radius - wall, height),
            (rb - wall, base + 0.003), (rb - wall - 0.003, base), (0, base)]


def bowl_profile(radius: float, height: float, wall: float = 0.004):
    foot = 0.45 * radius
    outer = [(0, 0), (foot, 0)] + _arc(foot, 0, radius, height, 6)
    inner = [(radius - wall, height)] + [
        (r, z) for r, z in reversed(_arc(foot - wall, wall, radius - wall, height, 6)[:-1])
    ] + [(foot - wall, wall), (0, wall)]
    return outer + inner


def bottle_profile(radius: float, height: float):
    neck = 0.36 * radius
    sh = 0.62 * height
    pts = [(0, 0), (radius - 0.003, 0), (radius, 0.003), (radius, sh)]
    for a in np.linspace(0, np.pi / 2, 6)[1:]:
        pts.append((neck + (radius - neck) * np.cos(a), sh + (0.84 * height - sh) * np.sin(a)))
    pts += [(neck, 0.93 * height), (0, 0.93 * height)]
    return pts


def mesh_xml(name: str, V: np.ndarray, F: np.ndarray) -> str:
    return (f'<mesh name="{name}" inertia="shell" vertex="{fmt(V, 5)}" '
            f'face="{" ".join(str(int(i)) for i in F.ravel())}"/>')
