"""A first-person tabletop: sampled per episode, written as MJCF.

World frame: the table top is z = 0, the person sits at -y looking toward +y,
x is to their right. Everything that varies per episode (table texture,
room, lighting, head pose, hands' size and colours, objects' kinds, sizes,
colours and places) is drawn from the episode's own random generator, so an
episode is fixed by its seed.

Objects collide through primitive geoms (group 3, not drawn) and are drawn
by separate geoms (meshes of revolution for cups, bowls and bottles). Cups
and bowls are hollow for collision (a base and a ring of wall boxes), so
marbles stay in a cup and fall into a bowl. Each movable object has one
inactive weld per hand (`{side}_grab_{obj}`), switched on to hold it.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from .geom import fmt, mat2quat
from .hand import HandLook, hand_assets_xml, hand_body_xml
from .meshes import bottle_profile, bowl_profile, cup_profile, mesh_xml, revolve

TIMESTEP = 0.0025  # physics step (s)
SUBSTEPS = 10  # physics steps per control (environment) step
CONTROL_DT = TIMESTEP * SUBSTEPS  # 0.025 s: 40 environment steps per second

#: Object colours by name (the name is what instructions and narrations say).
COLOURS: dict[str, tuple] = {
    "red": (0.78, 0.10, 0.09),
    "blue": (0.10, 0.27, 0.78),
    "green": (0.12, 0.55, 0.20),
    "yellow": (0.95, 0.78, 0.08),
    "orange": (0.95, 0.42, 0.05),
    "purple": (0.45, 0.18, 0.62),
    "pink": (0.95, 0.48, 0.68),
    "white": (0.90, 0.90, 0.88),
    "black": (0.08, 0.08, 0.09),
    "teal": (0.05, 0.55, 0.55),
}
#: Skin tones from light to dark; a hand's tone is drawn between two neighbours.
SKIN_TONES = [
    (0.97, 0.82, 0.71), (0.93, 0.74, 0.61), (0.85, 0.63, 0.49), (0.76, 0.54, 0.39),
    (0.65, 0.45, 0.31), (0.53, 0.35, 0.23), (0.41, 0.26, 0.17), (0.30, 0.19, 0.12),
]
SLEEVE_COLOURS = [
    (0.12, 0.15, 0.30), (0.20, 0.20, 0.22), (0.06, 0.06, 0.07), (0.85, 0.85, 0.83), (0.55, 0.10, 0.10),
    (0.15, 0.35, 0.20), (0.30, 0.42, 0.62), (0.75, 0.68, 0.52), (0.45, 0.30, 0.55), (0.80, 0.55, 0.15),
    (0.50, 0.52, 0.55), (0.10, 0.35, 0.45),
]

#: kinds of movable objects and the word used for them
GRASPABLE = ("cup", "mug", "bottle", "box", "block")
TABLE_Z = 0.0
SHOULDER_OFFSET = np.array([0.18, -0.05, -0.27])  # right shoulder relative to the eyes at rest


@dataclass
class ObjSpec:
    name: str  # body name
    kind: str  # cup, mug, bottle, box, block, bowl, plate, mat, ball
    colour: str
    rgb: tuple
    pos: tuple  # (x, y) on the table
    yaw: float
    #: kind-specific sizes: radius/height (cup, mug, bottle, bowl, plate, ball), half (box, block, mat)
    radius: float = 0.0
    height: float = 0.0
    half: tuple = (0.0, 0.0, 0.0)
    movable: bool = True

    @property
    def words(self) -> str:
        return f"{self.colour} {self.kind}"

    @property
    def footprint(self) -> float:
        """Radius of the circle it covers on the table."""
        if self.half[0] > 0:
            return float(np.hypot(self.half[0], self.half[1]))
        return self.radius + (0.03 if self.kind == "mug" else 0.0)

    @property
    def top(self) -> float:
        return 2 * self.half[2] if self.half[2] > 0 else self.height


@dataclass
class DrawerSpec:
    pos: tuple  # front-bottom centre of the cabinet
    yaw: float  # 0: the drawer opens toward -y
    width: float
    depth: float
    height: float
    travel: float
    q0: float  # initial opening
    colour: str
    rgb: tuple
    handle_rgb: tuple


@dataclass
class HeadSpec:
    eye: tuple  # eye position at rest
    yaw: float  # rad, 0 = looking toward +y, positive turns left
    pitch: float  # rad below the horizon
    roll: float
    fovy: float  # degrees
    # slow head motion: (amplitude, frequency Hz, phase) for pan, tilt, bob (m) and sway (m)
    pan: tuple
    tilt: tuple
    bob: tuple
    sway: tuple
    gaze_gain: float  # how much the head turns toward what the hand goes for


@dataclass
class Scene:
    seed: int
    hands: tuple  # ("right",) or ("right", "left")
    looks: dict  # side -> HandLook
    head: HeadSpec
    objects: list  # ObjSpec
    drawer: DrawerSpec | None = None
    marbles: int = 0
    marble_radius: float = 0.0
    marble_rgb: tuple = (0, 0, 0)
    marble_cup: str | None = None
    rest: dict = field(default_factory=dict)  # side -> (wrist pos, finger yaw)
    shoulders: dict = field(default_factory=dict)  # side -> shoulder position
    xml: str = ""
    assets: dict = field(default_factory=dict)

    def obj(self, name: str) -> ObjSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)


# --- sampling -----------------------------------------------------------------------


def jitter_rgb(rng, rgb, amount=0.05):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in rgb)


def sample_look(rng) -> HandLook:
    i = int(rng.integers(0, len(SKIN_TONES) - 1))
    t = rng.uniform()
    skin = tuple(float((1 - t) * a + t * b) for a, b in zip(SKIN_TONES[i], SKIN_TONES[i + 1]))
    nail = tuple(float(min(1.0, 0.55 * c + 0.45 * p)) for c, p in zip(skin, (0.98, 0.80, 0.78)))
    sleeve = jitter_rgb(rng, SLEEVE_COLOURS[int(rng.integers(len(SLEEVE_COLOURS)))], 0.04)
    style = rng.uniform()
    gap = rng.uniform(0.015, 0.04) if style < 0.45 else rng.uniform(0.07, 0.15) if style < 0.85 else 1.0
    return HandLook(scale=float(rng.uniform(0.93, 1.07)), skin=skin, nail=nail, sleeve=sleeve,
                    sleeve_gap=float(gap), sleeve_radius=float(rng.uniform(0.037, 0.045)))


def sample_head(rng) -> HeadSpec:
    eye = (rng.uniform(-0.03, 0.03), rng.uniform(-0.36, -0.30), rng.uniform(0.36, 0.42))
    return HeadSpec(
        eye=tuple(float(v) for v in eye),
        yaw=float(rng.uniform(-0.07, 0.07)),
        pitch=float(rng.uniform(0.66, 0.80)),
        roll=float(rng.uniform(-0.04, 0.04)),
        fovy=float(rng.uniform(58.0, 64.0)),
        pan=(float(rng.uniform(0.01, 0.03)), float(rng.uniform(0.15, 0.4)), float(rng.uniform(0, 2 * np.pi))),
        tilt=(float(rng.uniform(0.008, 0.02)), float(rng.uniform(0.2, 0.5)), float(rng.uniform(0, 2 * np.pi))),
        bob=(float(rng.uniform(0.002, 0.006)), float(rng.uniform(0.4, 0.9)), float(rng.uniform(0, 2 * np.pi))),
        sway=(float(rng.uniform(0.002, 0.008)), float(rng.uniform(0.1, 0.3)), float(rng.uniform(0, 2 * np.pi))),
        gaze_gain=float(rng.uniform(0.25, 0.45)),
    )


def sample_object(rng, name: str, kind: str, colour: str, pos=(0.0, 0.0)) -> ObjSpec:
    rgb = jitter_rgb(rng, COLOURS[colour], 0.04)
    yaw = float(rng.uniform(-np.pi, np.pi))
    o = ObjSpec(name, kind, colour, rgb, tuple(pos), yaw)
    if kind == "cup":
        o.radius, o.height = float(rng.uniform(0.032, 0.038)), float(rng.uniform(0.080, 0.095))
    elif kind == "mug":
        o.radius, o.height = float(rng.uniform(0.036, 0.040)), float(rng.uniform(0.080, 0.092))
    elif kind == "bottle":
        o.radius, o.height = float(rng.uniform(0.028, 0.033)), float(rng.uniform(0.15, 0.19))
    elif kind == "bowl":
        o.radius, o.height = float(rng.uniform(0.065, 0.078)), float(rng.uniform(0.045, 0.058))
    elif kind == "plate":
        o.radius, o.height, o.movable = float(rng.uniform(0.075, 0.09)), 0.014, False
    elif kind == "ball":
        o.radius = float(rng.uniform(0.017, 0.020))
        o.height = 2 * o.radius
    elif kind == "box":
        o.half = (float(rng.uniform(0.028, 0.034)), float(rng.uniform(0.032, 0.045)), float(rng.uniform(0.032, 0.04)))
    elif kind == "block":
        e = float(rng.uniform(0.028, 0.032))
        o.half = (e, e, e)
    elif kind == "mat":
        o.half, o.movable = (float(rng.uniform(0.065, 0.08)), float(rng.uniform(0.055, 0.07)), 0.0025), False
    else:
        raise ValueError(kind)
    return o


def place_objects(rng, objs: list, region, keep_out: list, gap=0.025, tries=60, rounds=20) -> bool:
    """Give each object a table position in `region` (x0, x1, y0, y1), `gap` apart from each
    other and 1 cm clear of the `keep_out` circles (x, y, r); the whole set is drawn again
    (up to `rounds` times) when one of them finds no place."""
    x0, x1, y0, y1 = region
    for _ in range(rounds):
        placed = []
        for o in objs:
            r = o.footprint
            for _ in range(tries):
                p = (float(rng.uniform(x0 + r, x1 - r)), float(rng.uniform(y0 + r, y1 - r)))
                if all(np.hypot(p[0] - qx, p[1] - qy) > r + qr + gap for qx, qy, qr in placed) and \
                        all(np.hypot(p[0] - qx, p[1] - qy) > r + qr + 0.01 for qx, qy, qr in keep_out):
                    o.pos = p
                    placed.append((p[0], p[1], r))
                    break
            else:
                break
        else:
            return True
    return False


def distinct_colours(rng, n: int, exclude=()) -> list:
    names = [c for c in COLOURS if c not in exclude]
    idx = rng.permutation(len(names))[:n]
    return [names[i] for i in idx]


# --- textures -------------------------------------------------------------------------


def _png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def wood_texture(rng, size=256) -> np.ndarray:
    base = np.array(jitter_rgb(rng, [(0.55, 0.38, 0.22), (0.68, 0.50, 0.32), (0.40, 0.26, 0.15),
                                     (0.78, 0.64, 0.46)][int(rng.integers(4))], 0.04))
    y, x = np.mgrid[0:size, 0:size] / size
    freq = rng.uniform(18, 40)
    warp = 0.04 * np.sin(2 * np.pi * (x * rng.uniform(1, 3) + rng.uniform())) + 0.02 * np.sin(2 * np.pi * y * 5)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (y + warp) * freq)
    grain = rng.normal(0, 1, (size, 1)) * 0.05 + rng.normal(0, 1, (size, size)) * 0.02
    shade = 0.82 + 0.18 * rings[..., None] + grain[..., None]
    return (np.clip(base[None, None] * shade, 0, 1) * 255).astype(np.uint8)


def cloth_texture(rng, size=256) -> np.ndarray:
    a = 0.55 * np.array(jitter_rgb(rng, COLOURS[str(rng.choice(list(COLOURS)))], 0.05)) + 0.45 * np.array([0.8, 0.8, 0.78])
    b = np.array(jitter_rgb(rng, (0.92, 0.92, 0.90), 0.05))
    y, x = np.mgrid[0:size, 0:size]
    period = int(rng.integers(24, 48))
    stripes = (((x // period) + (y // period)) % 2 == 0) if rng.uniform() < 0.5 else ((x // period) % 2 == 0)
    soft = 0.6 * stripes + 0.4 * ((y // (period // 2)) % 2 == 0) * stripes
    img = a[None, None] * soft[..., None] + b[None, None] * (1 - soft[..., None])
    img *= 0.94 + 0.06 * rng.uniform(size=(size, size, 1))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def table_material(rng, assets: dict) -> str:
    """MJCF for the table's texture and material (name `table`)."""
    kind = rng.uniform()
    if kind < 0.3:
        assets["table.png"] = _png(wood_texture(rng))
        tex = '<texture name="table" type="2d" file="table.png"/>'
        rep = f"{rng.uniform(1.0, 2.0):.3f} {rng.uniform(1.0, 2.0):.3f}"
    elif kind < 0.5:
        assets["table.png"] = _png(cloth_texture(rng))
        tex = '<texture name="table" type="2d" file="table.png"/>'
        rep = f"{rng.uniform(2.0, 4.0):.3f} {rng.uniform(2.0, 4.0):.3f}"
    elif kind < 0.7:
        c1 = jitter_rgb(rng, [(0.85, 0.82, 0.75), (0.5, 0.5, 0.52), (0.3, 0.35, 0.45), (0.75, 0.7, 0.6)][int(rng.integers(4))], 0.06)
        c2 = tuple(float(np.clip(c * rng.uniform(0.75, 0.92), 0, 1)) for c in c1)
        tex = (f'<texture name="table" type="2d" builtin="checker" rgb1="{fmt(c1, 3)}" rgb2="{fmt(c2, 3)}" '
               f'width="256" height="256"/>')
        rep = f"{rng.uniform(3, 8):.3f} {rng.uniform(3, 8):.3f}"
    elif kind < 0.85:
        c1 = jitter_rgb(rng, [(0.9, 0.9, 0.88), (0.2, 0.2, 0.22), (0.6, 0.45, 0.3), (0.7, 0.75, 0.8)][int(rng.integers(4))], 0.06)
        c2 = jitter_rgb(rng, c1, 0.15)
        tex = (f'<texture name="table" type="2d" builtin="flat" rgb1="{fmt(c1, 3)}" rgb2="{fmt(c2, 3)}" '
               f'mark="random" random="{rng.uniform(0.05, 0.3):.3f}" markrgb="{fmt(c2, 3)}" width="256" height="256"/>')
        rep = "2 2"
    else:
        c1 = jitter_rgb(rng, [(0.85, 0.8, 0.7), (0.55, 0.6, 0.65), (0.45, 0.32, 0.22)][int(rng.integers(3))], 0.06)
        c2 = tuple(float(np.clip(c * rng.uniform(0.7, 0.9), 0, 1)) for c in c1)
        tex = (f'<texture name="table" type="2d" builtin="gradient" rgb1="{fmt(c1, 3)}" rgb2="{fmt(c2, 3)}" '
               f'width="256" height="256"/>')
        rep = "1 1"
    spec = rng.uniform(0.05, 0.35)
    return tex + (f'\n<material name="table" texture="table" texrepeat="{rep}" specular="{spec:.3f}" '
                  f'shininess="{rng.uniform(0.1, 0.5):.3f}" reflectance="0"/>')


def room_materials(rng) -> str:
    floor = jitter_rgb(rng, [(0.45, 0.35, 0.25), (0.6, 0.6, 0.58), (0.3, 0.3, 0.32)][int(rng.integers(3))], 0.06)
    floor2 = tuple(float(c * 0.85) for c in floor)
    wall = jitter_rgb(rng, [(0.92, 0.9, 0.85), (0.75, 0.8, 0.85), (0.85, 0.78, 0.65), (0.6, 0.65, 0.6)][int(rng.integers(4))], 0.05)
    wall2 = tuple(float(c * 0.93) for c in wall)
    return (f'<texture name="floor" type="2d" builtin="checker" rgb1="{fmt(floor, 3)}" rgb2="{fmt(floor2, 3)}" width="128" height="128"/>\n'
            f'<material name="floor" texture="floor" texrepeat="12 12"/>\n'
            f'<texture name="wall" type="2d" builtin="flat" rgb1="{fmt(wall, 3)}" mark="random" random="0.05" '
            f'markrgb="{fmt(wall2, 3)}" width="128" height="128"/>\n'
            f'<material name="wall" texture="wall" texrepeat="4 4"/>')


def lights_xml(rng) -> tuple[str, str]:
    """(headlight settings for <visual>, light elements for <worldbody>)."""
    warm = rng.uniform(-1, 1)
    tint = np.array([1.0 + 0.06 * warm, 1.0, 1.0 - 0.08 * warm])
    tint /= tint.max()
    key = rng.uniform(0.45, 0.75) * tint
    az = rng.uniform(-np.pi, np.pi)
    el = rng.uniform(0.9, 1.35)
    d = -np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    pos = -d * 2.0 + np.array([0, 0.2, 0])
    amb = rng.uniform(0.18, 0.32)
    head = (f'<headlight ambient="{fmt(amb * tint, 3)}" diffuse="{fmt(rng.uniform(0.25, 0.45) * tint, 3)}" '
            f'specular="0.1 0.1 0.1"/>')
    lights = [f'<light name="key" directional="true" castshadow="true" pos="{fmt(pos, 3)}" dir="{fmt(d, 4)}" '
              f'diffuse="{fmt(key, 3)}" specular="0.25 0.25 0.25"/>']
    if rng.uniform() < 0.6:
        fp = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 1.0), rng.uniform(1.2, 2.0)])
        fd = np.array([0, 0.15, 0]) - fp
        lights.append(f'<light name="fill" directional="false" castshadow="false" pos="{fmt(fp, 3)}" '
                      f'dir="{fmt(fd / np.linalg.norm(fd), 4)}" diffuse="{fmt(rng.uniform(0.1, 0.25) * tint, 3)}" '
                      f'specular="0 0 0" attenuation="1 0 0" cutoff="70"/>')
    return head, "\n".join(lights)


# --- objects to MJCF ------------------------------------------------------------------


def _ring_walls(r_out, wall, z0, z1, n, grow=0.0):
    """Collision boxes round a hollow cylinder (a cup's or bowl's wall); `grow` flares it outward."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        rm = r_out - wall / 2 + grow / 2
        tilt = np.arctan2(grow, z1 - z0)
        hl = (np.pi * r_out / n) * 1.08
        hz = np.hypot(z1 - z0, grow) / 2
        # box frame: x radial, y tangential; tilt about y for a flared bowl
        ca, sa = np.cos(a), np.sin(a)
        R = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]]) @ np.array(
            [[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
        q = mat2quat(R)
        pos = (rm * ca, rm * sa, (z0 + z1) / 2)
        out.append(f'<geom class="col" type="box" size="{fmt((wall / 2, hl, hz))}" pos="{fmt(pos)}" quat="{fmt(q, 6)}"/>')
    return out


def object_xml(o: ObjSpec) -> tuple[str, str]:
    """(asset MJCF, body MJCF) of one object."""
    mat = f'<material name="m_{o.name}" rgba="{fmt(o.rgb, 4)} 1" specular="0.3" shininess="0.5"/>'
    assets = [mat]
    g = []
    if o.kind in ("cup", "mug"):
        V, F = revolve(cup_profile(o.radius, o.height))
        assets.append(mesh_xml(f"mesh_{o.name}", V, F))
        g.append(f'<geom class="vis" type="mesh" mesh="mesh_{o.name}" material="m_{o.name}"/>')
        rb = o.radius * 0.88
        g.append(f'<geom class="col" type="cylinder" size="{fmt((rb, 0.003))}" pos="0 0 0.003"/>')
        g += _ring_walls((o.radius + rb) / 2, 0.004, 0.004, o.height, 12)
        if o.kind == "mug":
            # a handle: five capsules on a half ring at +x
            hr = 0.45 * o.height / 2
            c = np.array([o.radius * 0.98 + 0.0, 0, 0.52 * o.height])
            pts = [c + hr * np.array([np.sin(a) * 0.9, 0, np.cos(a)]) for a in np.linspace(0, np.pi, 6)]
            for p0, p1 in zip(pts[:-1], pts[1:]):
                g.append(f'<geom class="vis" type="capsule" fromto="{fmt(np.r_[p0, p1])}" size="0.0055" material="m_{o.name}"/>')
        mass = 0.15
    elif o.kind == "bowl":
        V, F = revolve(bowl_profile(o.radius, o.height))
        assets.append(mesh_xml(f"mesh_{o.name}", V, F))
        g.append(f'<geom class="vis" type="mesh" mesh="mesh_{o.name}" material="m_{o.name}"/>')
        foot = 0.45 * o.radius
        g.append(f'<geom class="col" type="cylinder" size="{fmt((foot + 0.01, 0.003))}" pos="0 0 0.003"/>')
        g += _ring_walls(foot + 0.01, 0.005, 0.004, o.height, 16, grow=o.radius - foot - 0.01)
        mass = 0.25
    elif o.kind == "bottle":
        V, F = revolve(bottle_profile(o.radius, o.height))
        assets.append(mesh_xml(f"mesh_{o.name}", V, F))
        cap = "0.9 0.9 0.9" if o.colour != "white" else "0.15 0.3 0.7"
        g.append(f'<geom class="vis" type="mesh" mesh="mesh_{o.name}" material="m_{o.name}"/>')
        g.append(f'<geom class="vis" type="cylinder" size="{fmt((0.38 * o.radius + 0.002, 0.04 * o.height))}" '
                 f'pos="0 0 {fmt(0.965 * o.height)}" rgba="{cap} 1"/>')
        g.append(f'<geom class="col" type="cylinder" size="{fmt((o.radius, 0.31 * o.height))}" pos="0 0 {fmt(0.31 * o.height)}"/>')
        g.append(f'<geom class="col" type="cylinder" size="{fmt((0.4 * o.radius, 0.19 * o.height))}" pos="0 0 {fmt(0.81 * o.height)}"/>')
        mass = 0.3
    elif o.kind in ("box", "block"):
        g.append(f'<geom class="vis" type="box" size="{fmt(o.half)}" pos="0 0 {fmt(o.half[2])}" material="m_{o.name}"/>')
        g.append(f'<geom class="col" type="box" size="{fmt(o.half)}" pos="0 0 {fmt(o.half[2])}"/>')
        mass = 0.12
    elif o.kind == "ball":
        g.append(f'<geom class="vis" type="sphere" size="{fmt(o.radius)}" pos="0 0 {fmt(o.radius)}" material="m_{o.name}"/>')
        g.append(f'<geom class="col" type="sphere" size="{fmt(o.radius)}" pos="0 0 {fmt(o.radius)}" condim="6" '
                 f'friction="1 0.01 0.001"/>')
        mass = 0.03
    elif o.kind == "plate":
        g.append(f'<geom class="vis" type="cylinder" size="{fmt((o.radius, o.height / 2))}" pos="0 0 {fmt(o.height / 2)}" material="m_{o.name}"/>')
        g.append(f'<geom class="vis" type="cylinder" size="{fmt((o.radius * 0.72, 0.0008))}" pos="0 0 {fmt(o.height + 0.0003)}" '
                 f'rgba="{fmt(tuple(c * 0.9 for c in o.rgb), 3)} 1"/>')
        g.append(f'<geom class="col" type="cylinder" size="{fmt((o.radius, o.height / 2))}" pos="0 0 {fmt(o.height / 2)}"/>')
        mass = 0.0
    elif o.kind == "mat":
        g.append(f'<geom class="vis" type="box" size="{fmt(o.half)}" pos="0 0 {fmt(o.half[2])}" material="m_{o.name}"/>')
        g.append(f'<geom class="col" type="box" size="{fmt(o.half)}" pos="0 0 {fmt(o.half[2])}"/>')
        mass = 0.0
    else:
        raise ValueError(o.kind)
    pos = (o.pos[0], o.pos[1], TABLE_Z + 0.0005)
    q = (np.cos(o.yaw / 2), 0, 0, np.sin(o.yaw / 2))
    body = [f'<body name="{o.name}" pos="{fmt(pos)}" quat="{fmt(q, 7)}">']
    if o.movable:
        body.append('<freejoint/>')
        body.append(f'<inertial pos="0 0 {fmt(0.4 * o.top)}" mass="{mass}" diaginertia="{fmt([mass * 0.0012] * 3, 7)}"/>')
    body += g
    body.append("</body>")
    return "\n".join(assets), "\n".join(body)


def drawer_xml(dr: DrawerSpec) -> tuple[str, str]:
    t = 0.012
    W, D, H = dr.width, dr.depth, dr.height
    mat = (f'<material name="m_cabinet" rgba="{fmt(dr.rgb, 4)} 1" specular="0.2" shininess="0.3"/>\n'
           f'<material name="m_drawer" rgba="{fmt(tuple(min(1, c * 1.06) for c in dr.rgb), 4)} 1" specular="0.25" shininess="0.3"/>\n'
           f'<material name="m_inside" rgba="{fmt(tuple(c * 0.75 for c in dr.rgb), 4)} 1" specular="0.1"/>\n'
           f'<material name="m_handle" rgba="{fmt(dr.handle_rgb, 3)} 1" specular="0.6" shininess="0.8"/>')
    q = (np.cos(dr.yaw / 2), 0, 0, np.sin(dr.yaw / 2))

    def box(cls, half, pos, material):
        return f'<geom class="{cls}" type="box" size="{fmt(half)}" pos="{fmt(pos)}" material="{material}"/>'

    cab = [f'<body name="cabinet" pos="{fmt((dr.pos[0], dr.pos[1], TABLE_Z))}" quat="{fmt(q, 7)}">',
           box("solid", (W / 2, D / 2, t / 2), (0, D / 2, t / 2), "m_cabinet"),
           box("solid", (W / 2, D / 2, t / 2), (0, D / 2, H - t / 2), "m_cabinet"),
           box("solid", (t / 2, D / 2, H / 2), (-W / 2 + t / 2, D / 2, H / 2), "m_cabinet"),
           box("solid", (t / 2, D / 2, H / 2), (W / 2 - t / 2, D / 2, H / 2), "m_cabinet"),
           box("solid", (W / 2, t / 2, H / 2), (0, D - t / 2, H / 2), "m_cabinet")]
    wi, di, hi = W / 2 - t - 0.003, D / 2 - t - 0.004, (H - 2 * t) / 2 - 0.003
    dz = t + 0.002 + hi
    hh = 0.62 * hi
    cab += [f'<body name="drawer" pos="0 0 0">',
            f'<joint name="drawer" type="slide" axis="0 -1 0" range="0 {fmt(dr.travel)}" damping="5" armature="0.1"/>',
            '<inertial pos="0 0.1 0.05" mass="0.5" diaginertia="0.002 0.002 0.002"/>',
            box("solid", (wi, t / 2, hi), (0, t / 2, dz), "m_drawer"),
            box("solid", (wi - t, di - t, 0.003), (0, t + di, t + 0.005), "m_inside"),
            box("solid", (t / 2, di - t, hh), (-wi + t / 2, t + di, t + 0.005 + hh), "m_inside"),
            box("solid", (t / 2, di - t, hh), (wi - t / 2, t + di, t + 0.005 + hh), "m_inside"),
            box("solid", (wi, t / 2, hh), (0, 2 * di + t / 2, t + 0.005 + hh), "m_inside"),
            # a bar handle on two standoffs
            f'<geom class="vis" type="capsule" fromto="{fmt((-0.045, -0.028, dz, 0.045, -0.028, dz))}" size="0.0065" material="m_handle"/>',
            f'<geom class="vis" type="capsule" fromto="{fmt((-0.04, -0.028, dz, -0.04, 0.0, dz))}" size="0.005" material="m_handle"/>',
            f'<geom class="vis" type="capsule" fromto="{fmt((0.04, -0.028, dz, 0.04, 0.0, dz))}" size="0.005" material="m_handle"/>',
            f'<geom name="handle" class="col" type="capsule" fromto="{fmt((-0.045, -0.028, dz, 0.045, -0.028, dz))}" size="0.0065"/>',
            f'<site name="handle" pos="{fmt((0, -0.028, dz))}" size="0.005"/>',
            f'<site name="drawer_inside" pos="{fmt((0, t + di, t + 0.008))}" size="{fmt((wi - t, di - t, 0.003))}" type="box"/>',
            "</body>", "</body>"]
    return mat, "\n".join(cab)


def build_xml(scene: Scene, rng) -> None:
    """Fill scene.xml and scene.assets."""
    assets: dict = {}
    head_light, lights = lights_xml(rng)
    asset = [table_material(rng, assets), room_materials(rng)]
    bodies = []
    for side in scene.hands:
        asset.append(hand_assets_xml(side, scene.looks[side]))
        bodies.append(hand_body_xml(side, scene.looks[side]))
    for o in scene.objects:
        a, b = object_xml(o)
        asset.append(a)
        bodies.append(b)
    if scene.drawer is not None:
        a, b = drawer_xml(scene.drawer)
        asset.append(a)
        bodies.append(b)
    if scene.marbles:
        asset.append(f'<material name="m_marble" rgba="{fmt(scene.marble_rgb, 3)} 1" specular="0.7" shininess="0.9"/>')
        cup = scene.obj(scene.marble_cup)
        r = scene.marble_radius
        inner = cup.radius * 0.88 - 0.004 - r - 0.001
        for k in range(scene.marbles):
            a = 2 * np.pi * k / 4 + (k // 4) * 0.6
            rad = inner * (0.55 if k % 4 else 0.0) if k >= 4 else inner * 0.6
            p = (cup.pos[0] + rad * np.cos(a), cup.pos[1] + rad * np.sin(a), 0.008 + r + (k // 4) * 2.05 * r)
            bodies.append(f'<body name="marble{k}" pos="{fmt(p)}"><freejoint/>'
                          f'<geom class="solid" type="sphere" size="{fmt(r)}" material="m_marble" mass="0.008" '
                          f'condim="6" friction="0.6 0.005 0.0005"/></body>')
    welds = [f'<weld name="{side}_grab_{o.name}" body1="{side}_hand" body2="{o.name}" active="false" solref="0.005 1"/>'
             for side in scene.hands for o in scene.objects if o.movable]

    scene.assets = assets
    scene.xml = f"""<mujoco model="egohand-{scene.seed}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="5"/>
<size memory="20M"/>
<statistic extent="1.5" center="0 0.2 0"/>
<visual>
<quality shadowsize="1024" offsamples="0" numslices="16" numstacks="8"/>
<map znear="0.01" zfar="10" shadowclip="0.5" shadowscale="0.6"/>
{head_light}
</visual>
<default>
<default class="hand"><geom contype="0" conaffinity="0" group="1"/></default>
<default class="vis"><geom contype="0" conaffinity="0" group="2" mass="0"/></default>
<default class="col"><geom group="3" rgba="0.5 0.5 0.5 1" density="300"/></default>
<default class="solid"><geom group="2" density="400"/></default>
</default>
<asset>
{chr(10).join(asset)}
</asset>
<worldbody>
{lights}
<geom name="table" type="box" size="0.7 0.51 0.02" pos="0 0.24 -0.02" material="table" group="0"/>
<geom name="floor" type="plane" size="4 4 2" pos="0 0 -0.74" material="floor" group="0" contype="0" conaffinity="0"/>
<geom name="wall" type="plane" size="4 2 2" pos="0 1.9 0.5" quat="0.7071068 0.7071068 0 0" material="wall" group="0" contype="0" conaffinity="0"/>
<body name="head" mocap="true" pos="{fmt(scene.head.eye)}"><camera name="head" pos="0 0 0" fovy="{fmt(scene.head.fovy, 3)}"/></body>
{chr(10).join(bodies)}
</worldbody>
<equality>
{chr(10).join(welds)}
</equality>
</mujoco>
"""
