"""A five-fingered human hand with forearm and sleeve, built from MuJoCo primitives.

Each hand is three mocap bodies, so the script moves it by kinematics:

- `{side}_hand`: the wrist. Its frame has x toward the fingers, z out of the
  back of the hand (dorsal), y = z x x; the right hand's thumb is on +y, the
  left hand's on -y (the left hand is the right one mirrored in its xz plane).
  Under it: the wrist, palm (metacarpal capsules, an ellipsoid filling, thenar
  and hypothenar pads), four fingers of three phalanges and a thumb of three
  bones, on hinge joints (20 per hand) with nails on the distal phalanges.
- `{side}_forearm`: origin at the elbow, z toward the wrist; skin capsules
  tapering to the wrist and a sleeve (a cylinder with a crisp cuff).
- `{side}_upperarm`: origin at the shoulder, z toward the elbow, in the sleeve.

The hand box of a frame is the projection of the geoms under `{side}_hand`
(the hand from the wrist crease on, as hand boxes in egocentric datasets are);
the forearm and sleeve are drawn but not boxed. No hand geom collides: grasped
objects are welded to the wrist body (see scene.py). Finger joints are set
directly from the synergies below at every physics substep (the bodies are
gravity compensated and nothing else acts on them).

Lengths follow adult hand anthropometry (hand length 18-19 cm, palm width
8.5 cm) times a per-episode `scale`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geom import fmt, frame, mat2quat, rot_axis

FINGERS = ("index", "middle", "ring", "little")
#: Joint names (without the `{side}_` prefix), in the order a hand pose vector uses.
JOINTS = [f"{f}_{j}" for f in FINGERS for j in ("abd", "mcp", "pip", "dip")] + [
    "thumb_abd",
    "thumb_cmc",
    "thumb_mcp",
    "thumb_ip",
]
JOINT_INDEX = {n: i for i, n in enumerate(JOINTS)}
DIGITS = FINGERS + ("thumb",)

# --- geometry of the right hand, metres at scale 1 ---------------------------------

# knuckle (MCP) positions in the wrist frame and the wrist end of each metacarpal
_KNUCKLE = {"index": (0.090, 0.027, -0.001), "middle": (0.094, 0.008, 0.0),
            "ring": (0.089, -0.011, -0.001), "little": (0.080, -0.028, -0.003)}
_META_BASE = {"index": (0.012, 0.015, -0.003), "middle": (0.012, 0.005, -0.002),
              "ring": (0.012, -0.006, -0.003), "little": (0.012, -0.015, -0.004)}
_META_R = {"index": 0.0095, "middle": 0.0097, "ring": 0.0093, "little": 0.0088}
# phalanx lengths (proximal, middle, distal) and radii
_PHAL_L = {"index": (0.040, 0.024, 0.021), "middle": (0.044, 0.028, 0.022),
           "ring": (0.041, 0.027, 0.022), "little": (0.032, 0.020, 0.019)}
_PHAL_R = {"index": (0.0090, 0.0081, 0.0074), "middle": (0.0093, 0.0084, 0.0076),
           "ring": (0.0088, 0.0080, 0.0072), "little": (0.0078, 0.0071, 0.0065)}
_SPLAY = {"index": 0.07, "middle": 0.0, "ring": -0.06, "little": -0.13}  # rest yaw, rad
# thumb: carpometacarpal joint, rest direction of the metacarpal, nail direction hint
_THUMB_BASE = (0.024, 0.020, -0.009)
_THUMB_DIR = (0.721, 0.650, -0.241)
_THUMB_NAIL = (-0.499, 0.728, 0.471)
_THUMB_L = (0.046, 0.031, 0.027)
_THUMB_R = (0.0112, 0.0098, 0.0090)

FOREARM_LEN = 0.255  # elbow to wrist
UPPERARM_LEN = 0.29  # shoulder to elbow


@dataclass(frozen=True)
class HandLook:
    """What varies per episode in a hand's appearance and size."""

    scale: float = 1.0
    skin: tuple = (0.80, 0.60, 0.47)
    nail: tuple = (0.90, 0.75, 0.70)
    sleeve: tuple = (0.15, 0.20, 0.35)
    #: distance from the wrist to the sleeve's cuff (m); > FOREARM_LEN: bare forearm
    sleeve_gap: float = 0.06
    sleeve_radius: float = 0.041


@dataclass
class _Body:
    name: str
    pos: tuple
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    joints: list = field(default_factory=list)  # (name, axis)
    geoms: list = field(default_factory=list)  # dicts of MJCF attributes (numbers as arrays)
    children: list = field(default_factory=list)


def _capsule(p0, p1, r, mat):
    return {"type": "capsule", "fromto": np.r_[p0, p1], "size": [r], "material": mat}


def _ellipsoid(pos, size, mat, quat=(1, 0, 0, 0)):
    return {"type": "ellipsoid", "pos": pos, "size": size, "quat": quat, "material": mat}


def _finger(side: str, f: str, s: float) -> _Body:
    L = [x * s for x in _PHAL_L[f]]
    R = [x * s for x in _PHAL_R[f]]
    q = mat2quat(rot_axis([0, 0, 1], _SPLAY[f]))
    dist = _Body(f"{side}_{f}_3", (L[1], 0, 0), joints=[(f"{side}_{f}_dip", (0, 1, 0))])
    dist.geoms.append(_capsule((0, 0, 0), (L[2] - R[2], 0, 0), R[2], "skin"))
    # the nail: a thin lighter ellipsoid on the back of the distal phalanx
    dist.geoms.append(_ellipsoid((0.55 * L[2], 0, 0.62 * R[2]), (0.34 * L[2], 0.62 * R[2], 0.38 * R[2]), "nail"))
    mid = _Body(f"{side}_{f}_2", (L[0], 0, 0), joints=[(f"{side}_{f}_pip", (0, 1, 0))], children=[dist])
    mid.geoms.append(_capsule((0, 0, 0), (L[1], 0, 0), R[1], "skin"))
    prox = _Body(
        f"{side}_{f}_1",
        tuple(np.array(_KNUCKLE[f]) * s),
        tuple(q),
        joints=[(f"{side}_{f}_abd", (0, 0, 1)), (f"{side}_{f}_mcp", (0, 1, 0))],
        children=[mid],
    )
    prox.geoms.append(_capsule((0, 0, 0), (L[0], 0, 0), R[0], "skin"))
    return prox


def _thumb(side: str, s: float) -> _Body:
    L = [x * s for x in _THUMB_L]
    R = [x * s for x in _THUMB_R]
    Rt = frame(_THUMB_DIR, _THUMB_NAIL)
    q = mat2quat(Rt)
    # carpometacarpal: opposition about the hand's -x (swings the thumb under the palm),
    # then flexion about the hand's -z (across the palm), both expressed in the bone's frame
    opp_axis, flex_axis = Rt.T @ np.array([-1.0, 0, 0]), Rt.T @ np.array([0, 0, -1.0])
    dist = _Body(f"{side}_thumb_3", (L[1], 0, 0), joints=[(f"{side}_thumb_ip", (0, 1, 0))])
    dist.geoms.append(_capsule((0, 0, 0), (L[2] - R[2], 0, 0), R[2], "skin"))
    dist.geoms.append(_ellipsoid((0.55 * L[2], 0, 0.62 * R[2]), (0.34 * L[2], 0.62 * R[2], 0.38 * R[2]), "nail"))
    prox = _Body(f"{side}_thumb_2", (L[0], 0, 0), joints=[(f"{side}_thumb_mcp", (0, 1, 0))], children=[dist])
    prox.geoms.append(_capsule((0, 0, 0), (L[1], 0, 0), R[1], "skin"))
    meta = _Body(
        f"{side}_thumb_1",
        tuple(np.array(_THUMB_BASE) * s),
        tuple(q),
        joints=[(f"{side}_thumb_abd", tuple(opp_axis)), (f"{side}_thumb_cmc", tuple(flex_axis))],
        children=[prox],
    )
    meta.geoms.append(_capsule((0, 0, 0), (L[0], 0, 0), R[0], "skin"))
    return meta


def _right_hand(side: str, s: float) -> _Body:
    hand = _Body(f"{side}_hand", (0, 0, 0))
    g = hand.geoms
    g.append(_ellipsoid((0.006 * s, 0.0, -0.002 * s), (0.022 * s, 0.025 * s, 0.0150 * s), "skin"))  # wrist
    g.append(_ellipsoid((0.052 * s, 0.0, -0.002 * s), (0.046 * s, 0.038 * s, 0.0135 * s), "skin"))  # palm
    for f in FINGERS:
        g.append(_capsule(np.array(_META_BASE[f]) * s, np.array(_KNUCKLE[f]) * s, _META_R[f] * s, "skin"))
    thenar_q = mat2quat(rot_axis([0, 0, 1], 0.55))
    g.append(_ellipsoid((0.036 * s, 0.020 * s, -0.008 * s), (0.028 * s, 0.015 * s, 0.0125 * s), "skin", thenar_q))
    g.append(_ellipsoid((0.048 * s, -0.024 * s, -0.006 * s), (0.034 * s, 0.011 * s, 0.011 * s), "skin"))
    hand.children = [_finger(side, f, s) for f in FINGERS] + [_thumb(side, s)]
    return hand


# --- mirroring: the left hand is the right hand reflected in its xz plane -----------

_M = np.diag([1.0, -1.0, 1.0])


def _mirror_quat(q):
    w, x, y, z = q
    return (w, -x, y, -z)


def _mirror(b: _Body) -> _Body:
    geoms = []
    for g in b.geoms:
        g = dict(g)
        if "fromto" in g:
            ft = np.asarray(g["fromto"], dtype=np.float64).reshape(2, 3) @ _M
            g["fromto"] = ft.ravel()
        if "pos" in g:
            g["pos"] = tuple(np.asarray(g["pos"]) @ _M)
        if "quat" in g:
            g["quat"] = _mirror_quat(g["quat"])
        geoms.append(g)
    joints = [(n, (-a[0], a[1], -a[2])) for n, a in b.joints]
    return _Body(b.name, tuple(np.asarray(b.pos) @ _M), _mirror_quat(b.quat), joints, geoms,
                 [_mirror(c) for c in b.children])


# --- MJCF ---------------------------------------------------------------------------


def _geom_xml(g: dict, prefix: str) -> str:
    attrs = [f'type="{g["type"]}"', f'material="{prefix}_{g["material"]}"']
    for k in ("pos", "quat", "fromto", "size"):
        if k in g:
            attrs.append(f'{k}="{fmt(g[k])}"')
    return f'<geom {" ".join(attrs)} class="hand"/>'


def _body_xml(b: _Body, prefix: str, mocap: bool = False) -> str:
    head = f'<body name="{b.name}" pos="{fmt(b.pos)}" quat="{fmt(b.quat, 7)}"'
    if mocap:
        head += ' mocap="true"'
    else:
        head += ' gravcomp="1"'
    out = [head + ">"]
    if not mocap:
        out.append('<inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>')
    for n, a in b.joints:
        out.append(f'<joint name="{n}" type="hinge" axis="{fmt(a)}" limited="false" damping="0"/>')
    out += [_geom_xml(g, prefix) for g in b.geoms]
    out += [_body_xml(c, prefix) for c in b.children]
    out.append("</body>")
    return "\n".join(out)


def hand_assets_xml(side: str, look: HandLook) -> str:
    skin = fmt(look.skin, 4)
    return "\n".join(
        [
            f'<material name="{side}_skin" rgba="{skin} 1" specular="0.18" shininess="0.25" reflectance="0"/>',
            f'<material name="{side}_nail" rgba="{fmt(look.nail, 4)} 1" specular="0.4" shininess="0.6"/>',
            f'<material name="{side}_sleeve" rgba="{fmt(look.sleeve, 4)} 1" specular="0.05" shininess="0.1"/>',
        ]
    )


def hand_body_xml(side: str, look: HandLook) -> str:
    """The three mocap bodies of one hand (wrist + fingers, forearm, upper arm)."""
    if side not in ("right", "left"):
        raise ValueError(side)
    s = look.scale
    hand = _right_hand(side, s)
    if side == "left":
        hand = _mirror(hand)
    L = FOREARM_LEN * s
    fore = _Body(f"{side}_forearm", (0, 0, 0))
    fore.geoms.append(_capsule((0, 0, 0.0), (0, 0, 0.55 * L), 0.034 * s, "skin"))
    fore.geoms.append(_capsule((0, 0, 0.45 * L), (0, 0, L - 0.022 * s), 0.0255 * s, "skin"))
    fore.geoms.append(_ellipsoid((0, 0, L - 0.030 * s), (0.030 * s, 0.022 * s, 0.035 * s), "skin"))
    cuff = L - look.sleeve_gap
    if cuff > 0.02:
        r = look.sleeve_radius * s
        fore.geoms.append({"type": "cylinder", "fromto": np.r_[0, 0, -0.04, 0, 0, cuff], "size": [r], "material": "sleeve"})
    upper = _Body(f"{side}_upperarm", (0, 0, 0))
    upper.geoms.append(_capsule((0, 0, 0.0), (0, 0, UPPERARM_LEN * s), 0.044 * s, "sleeve"))
    return "\n".join(_body_xml(b, side, mocap=True) for b in (hand, fore, upper))


# --- finger synergies ---------------------------------------------------------------

#: Hand shapes: (open pose, closed pose), each {joint: angle} (missing = 0).
#: A pose vector is open + c * (closed - open) per digit, c in [0, 1] the digit's closure.
#: The thumb angles were fitted (least squares on the thumb-tip position) to tip
#: targets in the wrist frame: relaxed beside the index, over the curled index in a
#: fist, spread for a wrap, meeting the index tip in a pinch.


def _fingers(mcp, pip, dip, **extra) -> dict:
    d = {}
    for f, a, b, c in zip(FINGERS, mcp, pip, dip):
        d.update({f"{f}_mcp": a, f"{f}_pip": b, f"{f}_dip": c})
    d.update(extra)
    return d


def _thumb_q(abd, cmc, mcp, ip) -> dict:
    return {"thumb_abd": abd, "thumb_cmc": cmc, "thumb_mcp": mcp, "thumb_ip": ip}


_T_REST = _thumb_q(-0.60, 0.07, 0.47, 0.69)
_T_FIST = _thumb_q(-0.04, 0.23, 1.11, 1.11)
_T_WRAP_OPEN = _thumb_q(0.27, -0.06, 0.02, 0.0)
_T_PINCH_OPEN = _thumb_q(0.24, -0.49, 0.74, 0.53)
_T_PINCH = _thumb_q(0.44, 0.01, 0.70, 0.35)
_T_POINT = _thumb_q(0.22, 0.06, 1.12, 1.12)

_RELAX = _fingers((0.25, 0.30, 0.35, 0.42), (0.35, 0.40, 0.45, 0.50), (0.20, 0.22, 0.25, 0.28), **_T_REST)
_FIST = _fingers((1.45,) * 4, (1.60,) * 4, (1.10,) * 4, **_T_FIST)

SHAPES: dict[str, tuple[dict, dict]] = {
    # relaxed hand; closure curls it a little more
    "relaxed": (_RELAX, _fingers((0.55,) * 4, (0.55,) * 4, (0.30,) * 4, **_T_REST)),
    # cylindrical power grasp (cups, bottles): wide open -> fist, stopped by the object
    "wrap": (_fingers((0.22, 0.22, 0.25, 0.28), (0.30,) * 4, (0.15,) * 4, index_abd=0.08, little_abd=-0.12,
                      ring_abd=-0.04, **_T_WRAP_OPEN),
             _FIST),
    # top precision grasp (blocks, boxes): fingers curl down in front, the thumb opposes
    "pinch": (_fingers((0.25,) * 4, (0.20,) * 4, (0.10,) * 4, **_T_PINCH_OPEN),
              _fingers((0.85, 0.95, 1.0, 1.05), (0.90,) * 4, (0.45,) * 4, **_T_PINCH)),
    # fingers hooked round a drawer handle, thumb relaxed
    "hook": (_fingers((0.15,) * 4, (0.25,) * 4, (0.15,) * 4, **_T_REST),
             _fingers((0.55,) * 4, (1.55,) * 4, (1.05,) * 4, **_T_REST)),
    # pointing: index straight, the others curled in, the thumb over them
    "point": (_RELAX, _fingers((0.05, 1.45, 1.45, 1.45), (0.08, 1.65, 1.65, 1.65), (0.05, 1.10, 1.10, 1.10),
                               **_T_POINT)),
    # flat pushing hand: fingers together and nearly straight
    "flat": (_RELAX, _fingers((0.12,) * 4, (0.12,) * 4, (0.08,) * 4, index_abd=-0.03, little_abd=0.05,
                              **_thumb_q(-0.45, 0.05, 0.25, 0.30))),
}


def shape_vectors(name: str) -> tuple[np.ndarray, np.ndarray]:
    o, c = SHAPES[name]
    a = np.array([o.get(j, 0.0) for j in JOINTS])
    b = np.array([c.get(j, 0.0) for j in JOINTS])
    return a, b


def digit_of(joint: str) -> int:
    return DIGITS.index(joint.split("_")[0])


DIGIT_OF_JOINT = np.array([digit_of(j) for j in JOINTS])


def pose_vector(shape: str, closure) -> np.ndarray:
    """Joint angles for `shape` at `closure` (a scalar, or one value per digit: index..little, thumb)."""
    a, b = shape_vectors(shape)
    c = np.broadcast_to(np.asarray(closure, dtype=np.float64), (5,))
    return a + c[DIGIT_OF_JOINT] * (b - a)
