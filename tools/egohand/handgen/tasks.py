"""The ego-hand tasks: scene layouts, scripts with phases, success from the simulator state.

Each task is a `TaskSpec`: instruction templates (the first canonical, the
rest paraphrases), its phases in order with a narration template per phase
(Ego4D style: "the right hand picks up the blue cup"), the hands it uses, a
layout sampler, a script (a generator of motion segments, see motion.py) and
a success test that reads only the simulator state. Templates name the
episode's objects by colour and kind: {obj} (the object moved), {target}
(where it goes) and {drawer}.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from .geom import rot_axis, unit
from .hand import pose_vector
from .motion import PlanError, Segment, duration_steps, path_between
from .plan import Planner, palm_down_R, sgn, side_grasp_R
from .scene import COLOURS, CONTROL_DT, DrawerSpec, ObjSpec, distinct_colours, jitter_rgb, place_objects, sample_object
from .sim import HandState, Sim

#: Every phase name, in a fixed order; shards store a frame's phase as an index here.
PHASES = [
    "reach",  # the hand moves to the object (or handle, or the side it will push from)
    "touch",  # the index finger closes the last centimetres onto the object
    "grasp",  # the fingers close round the object or handle
    "lift",  # the held object is lifted off the table
    "carry",  # the held object is moved to where it goes
    "place",  # the held object is lowered into place
    "release",  # the fingers open and the hand pulls back
    "push",  # the hand pushes the object (or the drawer) along the table
    "pull",  # the hand pulls the drawer open
    "pour",  # the hand tilts the cup and the marbles fall out
    "left_reach",  # the left hand moves to the drawer handle
    "left_grasp",  # the left hand hooks its fingers on the handle
    "left_pull",  # the left hand pulls the drawer open and holds it
    "done",  # the task has succeeded
]
PHASE_INDEX = {p: i for i, p in enumerate(PHASES)}

GENERIC_WORDS = {"obj": "object", "target": "target", "drawer": "drawer"}


class Ctx:
    """What a script sees: the simulator, a planner and the episode's sampled choices."""

    def __init__(self, sim: Sim, scene, roles: dict, rng: np.random.Generator):
        self.sim = sim
        self.scene = scene
        self.plan = Planner(sim)
        self.roles = roles
        self.rng = rng
        self.tempo = float(rng.uniform(0.85, 1.15))
        self.flags: dict = {}

    def now(self, side: str) -> HandState:
        return self.sim.hand[side].copy()

    def obstacles(self, exclude=()) -> list:
        """Collision geoms of every object and the drawer unit (bar those named)."""
        out = []
        for o in self.scene.objects:
            if o.name not in exclude and o.name not in self.sim.held.values():
                out += list(self.col(o.name))
        if self.scene.drawer is not None and "drawer" not in exclude:
            out += list(self.sim.geoms_of_body("cabinet"))
        return out

    def clear_arc(self, side: str, a: HandState, b: HandState, arc: float, avoid, gap=0.006) -> float:
        """The smallest arc height (from `arc` up, in 3 cm steps) whose path keeps the hand `gap`
        clear of the `avoid` geoms (the end points excepted)."""
        if not len(avoid):
            return arc
        self.plan.sync()
        for extra in (0.0, 0.03, 0.06, 0.09, 0.12):
            f = path_between(a, b, arc + extra)
            if all(self._clear(side, f(s), avoid, gap) for s in np.linspace(0.1, 0.9, 9)):
                return arc + extra
        return arc + 0.12

    def _clear(self, side, st, avoid, gap) -> bool:
        self.plan.put(side, st)
        return self.plan.dist(self.plan.all_geoms[side], avoid) > gap

    def move(self, side: str, phase: str, goal: HandState, speed=1.0, arc=0.0, min_time=0.25,
             attention=None, also: dict | None = None, on_start=None, avoid=None) -> Segment:
        a = self.now(side)
        if avoid is not None:
            arc = self.clear_arc(side, a, goal, arc, avoid)
        steps = duration_steps(a, goal, self.tempo, speed, min_time)
        paths = {side: path_between(a, goal, arc)}
        for s2, g2 in (also or {}).items():
            b = self.now(s2)
            steps = max(steps, duration_steps(b, g2, self.tempo, speed, min_time))
            paths[s2] = path_between(b, g2)
        att = goal.pos if attention is None else attention
        return Segment(phase, steps, paths, np.asarray(att, dtype=np.float64), on_start)

    def hold(self, phase: str, seconds: float, attention=None) -> Segment:
        steps = max(1, int(round(seconds * self.tempo / CONTROL_DT)))
        return Segment(phase, steps, {}, None if attention is None else np.asarray(attention))

    def col(self, name: str) -> np.ndarray:
        g = self.sim.geoms_of_body(name, group=3)
        return g if len(g) else self.sim.geoms_of_body(name)

    def pose(self, name: str):
        return self.sim.body_pose(name)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    instructions: list
    phases: list
    narrations: dict
    hands: tuple
    layout: Callable = field(repr=False)
    script: Callable = field(repr=False)
    success: Callable = field(repr=False)

    def fill(self, template: str, words: dict) -> str:
        return template.format(**words)


# --- shared layout pieces --------------------------------------------------------------

REGION = (-0.17, 0.20, -0.03, 0.22)  # x0, x1, y0, y1 where objects stand
REST = {"right": (0.15, -0.12), "left": (-0.15, -0.12)}  # resting wrists
GRASP_KINDS = ("cup", "mug", "bottle", "box", "block")
DISTRACTOR_KINDS = ("cup", "mug", "box", "block", "bowl")


def rest_keepout(hands=("right",)):
    """Circles round the resting hands (wrist to fingertips) that objects keep out of."""
    return [(REST[s][0] - sgn(s) * 0.03, REST[s][1] + 0.08, 0.085) for s in hands]


def corridor_free(o: ObjSpec, others, side="right", width=0.09, length=0.17) -> bool:
    """Nothing stands in the strip a side grasp comes in through (the object's right for the right hand)."""
    s = sgn(side)
    for q in others:
        if q is o:
            continue
        dx, dy = (q.pos[0] - o.pos[0]) * s, q.pos[1] - o.pos[1]
        if 0 < dx < length + q.footprint and abs(dy) < width + q.footprint:
            return False
    return True


def add_distractors(rng, objs, n, kinds=DISTRACTOR_KINDS, region=REGION, keep=None, hands=("right",)):
    used = {o.colour for o in objs}
    out = []
    for k in range(n):
        kind = str(rng.choice(kinds))
        colour = distinct_colours(rng, 1, exclude=used)[0]
        used.add(colour)
        out.append(sample_object(rng, f"dist{k}", kind, colour))
    keep_out = [(o.pos[0], o.pos[1], o.footprint + 0.02) for o in objs] + rest_keepout(hands) + (keep or [])
    if not place_objects(rng, out, region, keep_out):
        return None
    return out


# --- grasps -----------------------------------------------------------------------------


def side_wrap(ctx: Ctx, side: str, name: str, yaw_pref: float, tilt=0.45, frac=0.55) -> tuple[HandState, HandState, HandState]:
    """(pre-grasp, open at the object, closed) states for a thumb-up side grasp of an upright object."""
    o = ctx.scene.obj(name)
    p_o, R_o = ctx.pose(name)
    yaw_o = float(np.arctan2(R_o[1, 0], R_o[0, 0]))
    s = ctx.scene.looks[side].scale
    if o.half[0] > 0:
        # align the palm with a face: palm normal = -sgn*(cos psi, sin psi)
        cands = [yaw_o + k * np.pi / 2 for k in range(-4, 5)]
        psi = min(cands, key=lambda c: abs(((c - yaw_pref + np.pi) % (2 * np.pi)) - np.pi))
        k = int(round((psi - yaw_o) / (np.pi / 2)))
        rho = o.half[0] if k % 2 == 0 else o.half[1]
        psi = yaw_pref + (((psi - yaw_pref + np.pi) % (2 * np.pi)) - np.pi)
        h = o.top
    else:
        psi, h = yaw_pref, o.height
        rho = o.radius
    zg = p_o[2] + float(np.clip(frac * h, 0.046 * s, h - 0.018))
    if o.kind in ("cup", "mug"):
        rb = o.radius * 0.88
        rho = rb + (o.radius - rb) * (zg - p_o[2]) / o.height
    R = side_grasp_R(side, psi, tilt)
    q_open = pose_vector("wrap", 0.0)
    ph = np.array([0.070 * s, 0.0, -(0.0155 * s + rho)])
    centre = np.array([p_o[0], p_o[1], zg])
    start = HandState(centre - R @ ph + R[:, 2] * 0.06, R, q_open)
    col = ctx.col(name)
    at = ctx.plan.slide_to_contact(side, start, -R[:, 2], col, gap=0.002)
    if at is None:
        raise PlanError(f"no contact sliding the {side} hand onto {name}")
    at = ctx.plan.clear_of(side, at, [ctx.sim.table_geom], min_gap=0.004)
    c = ctx.plan.close_on(side, at, "wrap", col, margin=0.0015)
    closed = HandState(at.pos, R, pose_vector("wrap", c))
    pre = HandState(at.pos + R[:, 2] * 0.055 - R[:, 0] * 0.02 + np.array([0, 0, 0.03]), R, q_open)
    return pre, at, closed


def top_wrap(ctx: Ctx, side: str, name: str, yaw_pref: float, pitch: float) -> tuple[HandState, HandState, HandState]:
    """(pre-grasp, open at the object, closed) for a grasp from above of a box or block: palm
    over its top, fingers curled round its far face, the thumb on its near face."""
    o = ctx.scene.obj(name)
    p_o, R_o = ctx.pose(name)
    yaw_o = float(np.arctan2(R_o[1, 0], R_o[0, 0]))
    cands = [yaw_o + k * np.pi / 2 for k in range(-4, 5)]
    yaw = min(cands, key=lambda c: abs(((c - yaw_pref + np.pi) % (2 * np.pi)) - np.pi))
    k = int(round((yaw - yaw_o) / (np.pi / 2)))
    depth = o.half[1] if k % 2 == 0 else o.half[0]  # half extent along the fingers
    yaw = yaw_pref + (((yaw - yaw_pref + np.pi) % (2 * np.pi)) - np.pi)
    s = ctx.scene.looks[side].scale
    R = palm_down_R(yaw, pitch)
    q_open = pose_vector("wrap", 0.0)
    # the top face's centre sits 4 mm under the palm, its near edge under the thumb's reach
    ph = np.array([0.078 * s + depth, 0.004 * s * sgn(side), -(0.0155 * s + 0.004)])
    top = p_o + np.array([0, 0, o.top])
    at = HandState(top - R @ ph, R, q_open)
    col = ctx.col(name)
    ctx.plan.sync()
    ctx.plan.put(side, at)
    if ctx.plan.dist(ctx.plan.all_geoms[side], col) < 0.001:
        at = ctx.plan.clear_of(side, at, col, min_gap=0.002)
    c = ctx.plan.close_on(side, at, "wrap", col, margin=0.0015)
    closed = HandState(at.pos, R, pose_vector("wrap", c))
    pre = HandState(at.pos + np.array([0, 0, 0.06]) - R[:, 0] * 0.02, R, q_open)
    return pre, at, closed


def carry_goal(ctx: Ctx, side: str, name: str, target_xyz, dyaw: float = 0.0) -> HandState:
    """Hand state that puts the held object's origin (its bottom centre) at target_xyz."""
    ph, Rh = ctx.pose(f"{side}_hand")
    po, Ro = ctx.pose(name)
    rel = Rh.T @ (po - ph)
    Rf = rot_axis([0, 0, 1], dyaw) @ Rh
    cur = ctx.now(side)
    return HandState(np.asarray(target_xyz) - Rf @ rel, Rf, cur.q)


def lift_goal(ctx: Ctx, side: str, dz: float, back: float = 0.02) -> HandState:
    cur = ctx.now(side)
    return HandState(cur.pos + np.array([0, -back, dz]), cur.R, cur.q)


def withdraw_goal(ctx: Ctx, side: str, away, up=0.04, shape="relaxed") -> HandState:
    cur = ctx.now(side)
    return HandState(cur.pos + np.asarray(away) + np.array([0, 0, up]), cur.R, pose_vector(shape, 0.0))


def upright(R) -> bool:
    return float(R[2, 2]) > 0.95


def grasp_yaw(ctx: Ctx, side="right") -> float:
    """Finger direction of a side grasp: forward, turned a little outward or inward."""
    return float(sgn(side) * ctx.rng.uniform(-0.55, -0.15))


def pick_and_move(ctx: Ctx, side: str, name: str, dest_xyz, carry_phase="carry", lift=0.10, dyaw=0.0,
                  place_phase="place", above=0.05, grasp=None) -> Iterator[Segment]:
    """reach, grasp, lift, carry, place: the object's bottom ends at dest_xyz (+ 4 mm)."""
    pre, at, closed = grasp if grasp is not None else side_wrap(ctx, side, name, grasp_yaw(ctx, side))
    yield ctx.move(side, "reach", pre, arc=0.04, attention=ctx.pose(name)[0], avoid=ctx.obstacles())
    yield ctx.move(side, "reach", at, speed=0.5, attention=ctx.pose(name)[0], avoid=ctx.obstacles((name,)))
    yield ctx.move(side, "grasp", closed, min_time=0.3)
    ctx.sim.attach(side, name)
    yield ctx.move(side, "lift", lift_goal(ctx, side, lift), speed=0.7)
    dest = np.asarray(dest_xyz, dtype=np.float64) + np.array([0, 0, 0.004])
    goal = carry_goal(ctx, side, name, dest, dyaw)
    over = HandState(goal.pos + np.array([0, 0, above]), goal.R, goal.q)
    yield ctx.move(side, carry_phase, over, arc=0.02, attention=dest)
    yield ctx.move(side, place_phase, goal, speed=0.45, attention=dest)


def release(ctx: Ctx, side: str, phase="release", from_above=False) -> Iterator[Segment]:
    """Let go and pull back: sideways off a side grasp, straight up off a grasp from above
    (the fingers opening only half way, so they stay clear of what is round the object)."""
    ctx.sim.detach(side)
    cur = ctx.now(side)
    if from_above:
        half = HandState(cur.pos + np.array([0, 0, 0.015]), cur.R, 0.5 * (cur.q + pose_vector("wrap", 0.0)))
        yield ctx.move(side, phase, half, min_time=0.25)
        yield ctx.move(side, phase, withdraw_goal(ctx, side, -cur.R[:, 0] * 0.02, up=0.07))
        return
    opened = HandState(cur.pos, cur.R, pose_vector("wrap", 0.0))
    yield ctx.move(side, phase, opened, min_time=0.25)
    yield ctx.move(side, phase, withdraw_goal(ctx, side, cur.R[:, 2] * 0.05, up=0.04))


def at_rest(ctx: Ctx, name: str) -> bool:
    return ctx.sim.body_vel(name) < 0.03


def not_held(ctx: Ctx, name: str) -> bool:
    return all(v != name for v in ctx.sim.held.values())


# --- reach-touch -------------------------------------------------------------------------


def layout_touch(rng):
    kind = str(rng.choice(("cup", "mug", "bottle", "box", "block", "bowl")))
    colour = distinct_colours(rng, 1)[0]
    o = sample_object(rng, "obj", kind, colour)
    if not place_objects(rng, [o], (-0.12, 0.20, -0.05, 0.15), rest_keepout()):
        return None
    ds = add_distractors(rng, [o], int(rng.integers(1, 4)))
    if ds is None:
        return None
    return {"objects": [o] + ds, "roles": {"obj": "obj"}, "words": {"obj": o.words}}


def _index_tip_local(ctx: Ctx, side: str, q) -> np.ndarray:
    """The index fingertip in the wrist frame for finger pose q."""
    ctx.plan.sync()
    return ctx.plan.point(side, HandState(np.zeros(3), np.eye(3), q), "index_3", [0.021 * ctx.scene.looks[side].scale, 0, 0])


def script_touch(ctx: Ctx):
    side = "right"
    o = ctx.scene.obj("obj")
    p_o, _ = ctx.pose("obj")
    q = pose_vector("point", 1.0)
    tip = _index_tip_local(ctx, side, q)
    hand0 = ctx.now(side).pos
    dxy = unit(np.r_[p_o[:2] - hand0[:2], 0.0])
    yaw = float(np.arctan2(-dxy[0], dxy[1]))
    if o.kind in ("box", "block", "bowl"):
        # touch the top (the rim of a bowl, on the near side), finger pitched down
        R = palm_down_R(yaw, float(ctx.rng.uniform(0.7, 0.95)))
        if o.kind == "bowl":
            target = p_o + np.r_[-dxy[:2] * (o.radius - 0.006), o.height]
        else:
            target = p_o + np.array([0, 0, o.top])
    else:
        R = palm_down_R(yaw, float(ctx.rng.uniform(0.2, 0.4)))
        target = p_o + np.r_[-dxy[:2] * o.radius, float(ctx.rng.uniform(0.5, 0.7)) * o.height]
    start = HandState(target - R @ tip - R[:, 0] * 0.05, R, q)
    at = ctx.plan.slide_to_contact(side, start, R[:, 0], ctx.col("obj"), gap=0.0015,
                                   hand_geoms=ctx.plan.index_tip[side])
    if at is None:
        raise PlanError("the index finger does not reach the object")
    # nothing else of the hand may touch first
    ctx.plan.sync()
    ctx.plan.put(side, at)
    if ctx.plan.dist(ctx.plan.all_geoms[side], ctx.col("obj")) < 0.0012:
        raise PlanError("the hand hits the object before the fingertip")
    yield ctx.move(side, "reach", start, arc=0.03, attention=target, avoid=ctx.obstacles())
    yield ctx.move(side, "touch", at, speed=0.35, attention=target)
    yield ctx.hold("touch", 0.3)


def success_touch(ctx: Ctx) -> bool:
    p = ctx.plan
    p.sync()
    return p.dist(p.index_tip["right"], ctx.col("obj")) < 0.004


# --- pick-place ----------------------------------------------------------------------------


def layout_pick_place(rng):
    kind = str(rng.choice(GRASP_KINDS))
    tkind = str(rng.choice(("plate", "mat")))
    c1, c2 = distinct_colours(rng, 2)
    o = sample_object(rng, "obj", kind, c1)
    t = sample_object(rng, "target", tkind, c2)
    for _ in range(50):
        if not place_objects(rng, [o, t], REGION, rest_keepout(), gap=0.04):
            return None
        if np.hypot(o.pos[0] - t.pos[0], o.pos[1] - t.pos[1]) > 0.16 and corridor_free(o, [t]):
            break
    else:
        return None
    ds = add_distractors(rng, [o, t], int(rng.integers(0, 3)))
    if ds is None or not corridor_free(o, ds) or not all(
            np.hypot(d.pos[0] - t.pos[0], d.pos[1] - t.pos[1]) > d.footprint + t.footprint + 0.08 for d in ds):
        return None
    return {"objects": [o, t] + ds, "roles": {"obj": "obj", "target": "target"},
            "words": {"obj": o.words, "target": t.words}}


def _target_top(ctx: Ctx) -> float:
    t = ctx.scene.obj("target")
    return t.height if t.kind == "plate" else 0.0


def script_pick_place(ctx: Ctx):
    side = "right"
    pt, _ = ctx.pose("target")
    jitter = ctx.rng.uniform(-0.01, 0.01, 2)
    dest = np.array([pt[0] + jitter[0], pt[1] + jitter[1], _target_top(ctx) + 0.0005])
    yield from pick_and_move(ctx, side, "obj", dest, dyaw=float(ctx.rng.uniform(-0.15, 0.15)))
    yield from release(ctx, side)


def _on_target(ctx: Ctx, name: str, margin=0.008) -> bool:
    t = ctx.scene.obj("target")
    pt, Rt = ctx.pose("target")
    po, Ro = ctx.pose(name)
    rel = Rt.T @ (po - pt)
    if t.kind == "plate":
        inside = np.hypot(rel[0], rel[1]) < t.radius - margin
    else:
        inside = abs(rel[0]) < t.half[0] - margin and abs(rel[1]) < t.half[1] - margin
    return inside and abs(po[2] - _target_top(ctx)) < 0.012 and upright(Ro)


def success_pick_place(ctx: Ctx) -> bool:
    return not_held(ctx, "obj") and _on_target(ctx, "obj") and at_rest(ctx, "obj")


# --- push -----------------------------------------------------------------------------------


def layout_push(rng):
    c1, c2 = distinct_colours(rng, 2)
    o = sample_object(rng, "obj", str(rng.choice(("box", "block"))), c1)
    t = sample_object(rng, "target", "mat", c2)
    for _ in range(200):
        o.pos = (float(rng.uniform(-0.10, 0.14)), float(rng.uniform(-0.02, 0.08)))
        ang = float(rng.uniform(-0.75, 0.75))  # push direction from +y
        dist = float(rng.uniform(0.10, 0.15))
        t.pos = (o.pos[0] - np.sin(ang) * dist, o.pos[1] + np.cos(ang) * dist)
        if REGION[0] + 0.08 < t.pos[0] < REGION[1] - 0.08 and t.pos[1] < REGION[3]:
            if all(np.hypot(o.pos[0] - x, o.pos[1] - y) > r + o.footprint + 0.04 for x, y, r in rest_keepout()):
                break
    else:
        return None
    o.yaw = float(ang + rng.uniform(-0.2, 0.2))
    t.yaw = float(ang + rng.uniform(-0.3, 0.3))
    # keep the push lane (object to target, and the hand behind it) clear
    lane = [(o.pos[0] + (t.pos[0] - o.pos[0]) * f, o.pos[1] + (t.pos[1] - o.pos[1]) * f, 0.07) for f in (0.5, 1.0)]
    lane.append((o.pos[0] + np.sin(ang) * 0.1, o.pos[1] - np.cos(ang) * 0.1, 0.07))
    ds = add_distractors(rng, [o, t], int(rng.integers(0, 3)), keep=lane)
    if ds is None:
        return None
    return {"objects": [o, t] + ds, "roles": {"obj": "obj", "target": "target"},
            "words": {"obj": o.words, "target": t.words}}


def script_push(ctx: Ctx):
    side = "right"
    o = ctx.scene.obj("obj")
    p_o, R_o = ctx.pose("obj")
    pt, _ = ctx.pose("target")
    d = unit(np.r_[pt[:2] - p_o[:2], 0.0])
    yaw = float(np.arctan2(-d[0], d[1]))
    R = palm_down_R(yaw, float(ctx.rng.uniform(0.45, 0.6)))
    q = pose_vector("flat", 1.0)
    s = ctx.scene.looks[side].scale
    # the middle finger's pad meets the object's back face at 40% of its height
    pad = ctx.plan.point(side, HandState(np.zeros(3), np.eye(3), q), "middle_2", [0.014 * s, 0, -0.008 * s])
    contact = p_o - d * (o.footprint + 0.05) + np.array([0, 0, 0.4 * o.top])
    start = HandState(contact - R @ pad, R, q)
    start = ctx.plan.clear_of(side, start, [ctx.sim.table_geom], min_gap=0.005)
    at = ctx.plan.slide_to_contact(side, start, d, ctx.col("obj"), gap=0.005)
    if at is None:
        raise PlanError("the pushing hand does not meet the object")
    pre = HandState(at.pos - d * 0.05 + np.array([0, 0, 0.03]), R, q)
    yield ctx.move(side, "reach", pre, arc=0.04, attention=p_o, avoid=ctx.obstacles())
    yield ctx.move(side, "reach", at, speed=0.5, attention=p_o, avoid=ctx.obstacles(("obj",)))
    dist = float(np.linalg.norm((pt - p_o)[:2]))
    goal = HandState(at.pos + d * dist, R, q)
    yield ctx.move(side, "push", goal, speed=0.55, attention=pt, on_start=lambda: ctx.sim.attach(side, "obj"))
    ctx.sim.detach(side)
    yield ctx.move(side, "push", withdraw_goal(ctx, side, -d * 0.05, up=0.04))


def success_push(ctx: Ctx) -> bool:
    return not_held(ctx, "obj") and _on_target(ctx, "obj", margin=0.01) and at_rest(ctx, "obj")


# --- drawers --------------------------------------------------------------------------------


def sample_drawer(rng, q0: float) -> DrawerSpec:
    colour = str(rng.choice(("white", "blue", "green", "red", "yellow", "teal", "black")))
    base = COLOURS[colour] if colour != "black" else (0.22, 0.22, 0.24)
    width = float(rng.uniform(0.30, 0.36))
    travel = float(rng.uniform(0.12, 0.15))
    return DrawerSpec(
        pos=(float(rng.uniform(-0.06, 0.08)), float(rng.uniform(0.16, 0.20))),
        yaw=float(rng.uniform(-0.25, 0.25)),
        width=width, depth=float(rng.uniform(0.25, 0.28)), height=float(rng.uniform(0.13, 0.16)),
        travel=travel, q0=q0 * travel, colour=colour, rgb=jitter_rgb(rng, base, 0.04),
        handle_rgb=(0.75, 0.75, 0.78) if rng.uniform() < 0.6 else (0.12, 0.12, 0.12),
    )


def layout_drawer(rng, q0):
    dr = sample_drawer(rng, q0)
    keep = [(dr.pos[0], dr.pos[1] + 0.05, 0.22), (dr.pos[0], dr.pos[1] - 0.12, 0.12)]
    ds = add_distractors(rng, [], int(rng.integers(0, 3)), kinds=("cup", "mug", "box", "block"),
                         region=(-0.22, 0.26, -0.08, 0.08), keep=keep)
    if ds is None:
        return None
    return {"objects": ds, "drawer": dr, "roles": {}, "words": {"drawer": f"{dr.colour} drawer"}}


def layout_drawer_open(rng):
    return layout_drawer(rng, float(rng.uniform(0.0, 0.15)))


def layout_drawer_close(rng):
    lay = layout_drawer(rng, float(rng.uniform(0.8, 1.0)))
    if lay is None:
        return None
    dr = lay["drawer"]
    dr.pos = (dr.pos[0], float(rng.uniform(0.16, 0.27)))
    # the pulled-out drawer and its handle stay clear of the resting hand
    x, y, r = rest_keepout()[0]
    front = np.array(dr.pos) + np.array([np.sin(dr.yaw), -np.cos(dr.yaw)]) * (dr.q0 + 0.035)
    half_w = dr.width / 2
    near = np.clip(x - front[0], -half_w, half_w)
    if np.hypot(front[0] + near - x, front[1] - y) < r + 0.02 or front[1] < y + r + 0.01:
        return None
    return lay


def _drawer_axes(ctx: Ctx):
    yaw = ctx.scene.drawer.yaw
    opening = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    return opening, -opening


def handle_hook(ctx: Ctx, side: str) -> tuple[HandState, HandState, HandState]:
    """(pre, open at the handle, hooked) for hooking the fingers over the drawer handle."""
    opening, inward = _drawer_axes(ctx)
    m, d = ctx.sim.model, ctx.sim.data
    sid = m.site("handle").id
    bar = d.site_xpos[sid].copy()
    yaw_in = float(np.arctan2(-inward[0], inward[1])) + sgn(side) * float(ctx.rng.uniform(0.0, 0.12))
    R = palm_down_R(yaw_in, float(ctx.rng.uniform(0.45, 0.6)))
    s = ctx.scene.looks[side].scale
    q_open = pose_vector("hook", 0.0)
    # the bar lies under the middle phalanges of the index and middle fingers
    ph = np.array([0.118 * s, 0.012 * s * sgn(side), -0.032 * s])
    at = HandState(bar - R @ ph, R, q_open)
    handle = [m.geom("handle").id]
    ctx.plan.sync()
    ctx.plan.put(side, at)
    drawer_geoms = ctx.sim.geoms_of_body("drawer")
    if ctx.plan.dist(ctx.plan.all_geoms[side], drawer_geoms) < 0.001:
        # back off toward the person until clear
        st = at.copy()
        for _ in range(20):
            st.pos = st.pos + opening * 0.003 + np.array([0, 0, 0.002])
            ctx.plan.put(side, st)
            if ctx.plan.dist(ctx.plan.all_geoms[side], drawer_geoms) >= 0.001:
                break
        at = st
    c = ctx.plan.close_on(side, at, "hook", handle, margin=0.0015)
    c[4] = 0.0  # the thumb stays relaxed
    hooked = HandState(at.pos, R, pose_vector("hook", c))
    pre = HandState(at.pos + opening * 0.04 + np.array([0, 0, 0.05]), R, q_open)
    return pre, at, hooked


def script_drawer_open(ctx: Ctx):
    side = "right"
    opening, _ = _drawer_axes(ctx)
    pre, at, hooked = handle_hook(ctx, side)
    yield ctx.move(side, "reach", pre, arc=0.04, avoid=ctx.obstacles())
    yield ctx.move(side, "reach", at, speed=0.5, avoid=ctx.obstacles(("drawer",)))
    yield ctx.move(side, "grasp", hooked, min_time=0.3)
    dr = ctx.scene.drawer
    pull = dr.travel * 0.96 - ctx.sim.drawer_opening()
    goal = HandState(hooked.pos + opening * pull, hooked.R, hooked.q)
    yield ctx.move(side, "pull", goal, speed=0.55, on_start=lambda: ctx.sim.hook_drawer(side))
    ctx.sim.unhook_drawer()
    cur = ctx.now(side)
    yield ctx.move(side, "release", HandState(cur.pos, cur.R, pose_vector("hook", 0.0)), min_time=0.25)
    yield ctx.move(side, "release", withdraw_goal(ctx, side, opening * 0.04, up=0.05))


def success_drawer_open(ctx: Ctx) -> bool:
    return ctx.sim.drawer_follow is None and ctx.sim.drawer_opening() >= 0.85 * ctx.scene.drawer.travel


def script_drawer_close(ctx: Ctx):
    side = "right"
    opening, inward = _drawer_axes(ctx)
    m, d = ctx.sim.model, ctx.sim.data
    dr = ctx.scene.drawer
    bar = d.site_xpos[m.site("handle").id].copy()
    yaw_in = float(np.arctan2(-inward[0], inward[1])) + float(ctx.rng.uniform(0.0, 0.2))
    R = palm_down_R(yaw_in, float(ctx.rng.uniform(0.45, 0.6)))
    q = pose_vector("flat", 1.0)
    s = ctx.scene.looks[side].scale
    pad = ctx.plan.point(side, HandState(np.zeros(3), np.eye(3), q), "middle_2", [0.014 * s, 0, -0.008 * s])
    # the front panel, between the handle and its top edge
    hi = (dr.height - 2 * 0.012) / 2 - 0.003
    contact = bar + opening * 0.06 + np.array([0, 0, 0.6 * hi])
    start = HandState(contact - R @ pad, R, q)
    at = ctx.plan.slide_to_contact(side, start, inward, ctx.sim.geoms_of_body("drawer"), gap=0.004)
    if at is None:
        raise PlanError("the hand does not meet the drawer front")
    pre = HandState(at.pos + opening * 0.05 + np.array([0, 0, 0.03]), R, q)
    yield ctx.move(side, "reach", pre, arc=0.04, avoid=ctx.obstacles())
    yield ctx.move(side, "reach", at, speed=0.5, avoid=ctx.obstacles(("drawer",)))
    goal = HandState(at.pos + inward * (ctx.sim.drawer_opening() + 0.004), R, q)
    yield ctx.move(side, "push", goal, speed=0.55, on_start=lambda: ctx.sim.hook_drawer(side))
    ctx.sim.unhook_drawer()
    yield ctx.move(side, "push", withdraw_goal(ctx, side, opening * 0.05, up=0.04))


def success_drawer_close(ctx: Ctx) -> bool:
    return ctx.sim.drawer_follow is None and ctx.sim.drawer_opening() <= 0.01 * ctx.scene.drawer.travel + 1e-4


# --- pour ------------------------------------------------------------------------------------


def layout_pour(rng):
    c1, c2, c3 = distinct_colours(rng, 3)
    o = sample_object(rng, "obj", str(rng.choice(("cup", "mug"))), c1)
    b = sample_object(rng, "target", "bowl", c2)
    b.movable = False  # the bowl stands still while the cup is tipped over it
    for _ in range(200):
        b.pos = (float(rng.uniform(-0.10, 0.06)), float(rng.uniform(-0.02, 0.14)))
        gapx = float(rng.uniform(0.17, 0.23))
        o.pos = (b.pos[0] + gapx, b.pos[1] + float(rng.uniform(-0.06, 0.04)))
        if o.pos[0] < REGION[1] - o.radius and all(
                np.hypot(o.pos[0] - x, o.pos[1] - y) > r + o.footprint + 0.03 for x, y, r in rest_keepout()):
            break
    else:
        return None
    ds = add_distractors(rng, [o, b], int(rng.integers(0, 2)), kinds=("box", "block", "cup"))
    if ds is None or not corridor_free(o, ds):
        return None
    marble = COLOURS[c3]
    return {"objects": [o, b] + ds, "roles": {"obj": "obj", "target": "target"},
            "words": {"obj": o.words, "target": b.words}, "marbles": 6,
            "marble_radius": float(rng.uniform(0.0075, 0.0085)), "marble_rgb": jitter_rgb(rng, marble, 0.04),
            "marble_cup": "obj"}


def script_pour(ctx: Ctx):
    side = "right"
    o = ctx.scene.obj("obj")
    b = ctx.scene.obj("target")
    pre, at, closed = side_wrap(ctx, side, "obj", float(ctx.rng.uniform(-0.45, -0.15)), frac=0.5)
    yield ctx.move(side, "reach", pre, arc=0.04, attention=ctx.pose("obj")[0], avoid=ctx.obstacles())
    yield ctx.move(side, "reach", at, speed=0.5, avoid=ctx.obstacles(("obj",)))
    yield ctx.move(side, "grasp", closed, min_time=0.3)
    ctx.sim.attach(side, "obj")
    yield ctx.move(side, "lift", lift_goal(ctx, side, 0.10, back=0.0), speed=0.6)
    # the pour pose: tilted about the fingers' axis so the cup's mouth is over the bowl
    ph, Rh = ctx.pose(f"{side}_hand")
    po, Ro = ctx.pose("obj")
    rel_p, rel_R = Rh.T @ (po - ph), Rh.T @ Ro
    mouth_local = rel_p + rel_R @ np.array([0, 0, o.height])
    pb, _ = ctx.pose("target")
    ang = -sgn(side) * float(ctx.rng.uniform(1.85, 2.05))
    x_axis = Rh[:, 0]
    Rp = rot_axis(x_axis, ang) @ Rh
    mouth_goal = pb + np.array([0.012, 0.0, b.height + 0.045])
    wrist = mouth_goal - Rp @ mouth_local
    upright_goal = HandState(wrist, Rh, ctx.now(side).q)
    yield ctx.move(side, "carry", upright_goal, arc=0.02, attention=pb)
    tilt = HandState(wrist, Rp, ctx.now(side).q)
    yield ctx.move(side, "pour", tilt, speed=0.6, min_time=0.7, attention=pb)
    yield ctx.hold("pour", 1.2, attention=pb)


def marbles_in(ctx: Ctx, container: str, inner: float, height: float) -> int:
    pc, Rc = ctx.pose(container)
    n = 0
    for k in range(ctx.scene.marbles):
        p, _ = ctx.pose(f"marble{k}")
        rel = Rc.T @ (p - pc)
        if np.hypot(rel[0], rel[1]) < inner and -0.005 < rel[2] < height:
            n += 1
    return n


def success_pour(ctx: Ctx) -> bool:
    b = ctx.scene.obj("target")
    need = int(np.ceil(0.75 * ctx.scene.marbles))
    return marbles_in(ctx, "target", b.radius - 0.004, b.height) >= need


# --- stack -------------------------------------------------------------------------------------


def layout_stack(rng):
    c1, c2 = distinct_colours(rng, 2)
    a = sample_object(rng, "obj", "block", c1)
    bkind = str(rng.choice(("block", "box")))
    b = sample_object(rng, "target", bkind, c2)
    for _ in range(50):
        if not place_objects(rng, [a, b], REGION, rest_keepout(), gap=0.05):
            return None
        if np.hypot(a.pos[0] - b.pos[0], a.pos[1] - b.pos[1]) > 0.14 and corridor_free(a, [b]):
            break
    else:
        return None
    ds = add_distractors(rng, [a, b], int(rng.integers(0, 3)))
    if ds is None or not corridor_free(a, ds) or not all(
            np.hypot(d.pos[0] - b.pos[0], d.pos[1] - b.pos[1]) > d.footprint + b.footprint + 0.08 for d in ds):
        return None
    return {"objects": [a, b] + ds, "roles": {"obj": "obj", "target": "target"},
            "words": {"obj": a.words, "target": b.words}}


def script_stack(ctx: Ctx):
    side = "right"
    b = ctx.scene.obj("target")
    pb, Rb = ctx.pose("target")
    # keep the block's yaw close to the base's so the stack looks deliberate
    pa, Ra = ctx.pose("obj")
    dyaw = float(((np.arctan2(Rb[1, 0], Rb[0, 0]) - np.arctan2(Ra[1, 0], Ra[0, 0]) + np.pi / 4) % (np.pi / 2)) - np.pi / 4)
    dest = np.array([pb[0], pb[1], pb[2] + b.top])
    above = ctx.rng.uniform() < 0.5  # half the time the block is taken from above
    grasp = top_wrap(ctx, side, "obj", float(ctx.rng.uniform(-0.1, 0.35)), float(ctx.rng.uniform(0.3, 0.5))) \
        if above else None
    yield from pick_and_move(ctx, side, "obj", dest, lift=0.11, dyaw=float(np.clip(dyaw, -0.3, 0.3)), grasp=grasp)
    yield from release(ctx, side, from_above=above)


def success_stack(ctx: Ctx) -> bool:
    a, b = ctx.scene.obj("obj"), ctx.scene.obj("target")
    pa, Ra = ctx.pose("obj")
    pb, _ = ctx.pose("target")
    centred = np.hypot(pa[0] - pb[0], pa[1] - pb[1]) < 0.5 * min(b.half[0], b.half[1])
    level = -0.004 < pa[2] - (pb[2] + b.top) < 0.010
    return not_held(ctx, "obj") and centred and level and upright(Ra) and at_rest(ctx, "obj")


# --- drawer-place (two hands) -----------------------------------------------------------------


def layout_drawer_place(rng):
    dr = sample_drawer(rng, float(rng.uniform(0.0, 0.1)))
    dr.pos = (float(rng.uniform(-0.13, -0.06)), float(rng.uniform(0.18, 0.21)))
    dr.yaw = float(rng.uniform(-0.1, 0.25))
    c = distinct_colours(rng, 1, exclude=(dr.colour,))[0]
    o = sample_object(rng, "obj", str(rng.choice(("block", "box"))), c)
    if o.kind == "box":
        o.half = (o.half[0], min(o.half[1], 0.036), min(o.half[2], 0.034))
    # beside the drawer's right side, level with the part that will be pulled out, so the
    # object is carried in sideways over the drawer's low side wall
    c, sn = np.cos(dr.yaw), np.sin(dr.yaw)
    for _ in range(100):
        xl = dr.width / 2 + o.footprint + float(rng.uniform(0.04, 0.09))
        yl = float(rng.uniform(-0.11, -0.04))
        o.pos = (dr.pos[0] + c * xl - sn * yl, dr.pos[1] + sn * xl + c * yl)
        if o.pos[0] < 0.22 and all(np.hypot(o.pos[0] - x, o.pos[1] - y) > r + o.footprint + 0.01
                                   for x, y, r in rest_keepout(("right", "left"))):
            break
    else:
        return None
    keep = [(dr.pos[0], dr.pos[1] + 0.05, 0.22), (dr.pos[0], dr.pos[1] - 0.12, 0.12)]
    ds = add_distractors(rng, [o], int(rng.integers(0, 2)), kinds=("cup", "mug", "box"),
                         region=(-0.24, 0.0, -0.08, 0.06), keep=keep, hands=("right", "left"))
    if ds is None or not corridor_free(o, ds):
        return None
    return {"objects": [o] + ds, "drawer": dr, "roles": {"obj": "obj"},
            "words": {"obj": o.words, "drawer": f"{dr.colour} drawer"}}


def script_drawer_place(ctx: Ctx):
    opening, inward = _drawer_axes(ctx)
    dr = ctx.scene.drawer
    pre, at, hooked = handle_hook(ctx, "left")
    yield ctx.move("left", "left_reach", pre, arc=0.04, avoid=ctx.obstacles())
    yield ctx.move("left", "left_reach", at, speed=0.5, avoid=ctx.obstacles(("drawer",)))
    yield ctx.move("left", "left_grasp", hooked, min_time=0.3)
    pull = dr.travel * 0.96 - ctx.sim.drawer_opening()
    goal = HandState(hooked.pos + opening * pull, hooked.R, hooked.q)
    yield ctx.move("left", "left_pull", goal, speed=0.55, on_start=lambda: ctx.sim.hook_drawer("left"))
    # the right hand puts the object in the open part of the drawer, right of centre
    m, d = ctx.sim.model, ctx.sim.data
    pc, Rc = ctx.pose("drawer")
    o = ctx.scene.obj("obj")
    t = 0.012
    q = ctx.sim.drawer_opening()
    y_local = -q + t + 0.5 * (q - t)  # the middle of what was pulled out, in the cabinet frame
    y_local = max(y_local, -q + t + o.footprint + 0.012)
    x_local = float(ctx.rng.uniform(0.035, 0.055))
    pcab, Rcab = ctx.pose("cabinet")
    inside = d.site_xpos[m.site("drawer_inside").id]
    dest = pcab + Rcab @ np.array([x_local, y_local, 0.0])
    dest[2] = inside[2] + 0.003 + 0.0005
    # from above, so the palm stays clear of the drawer's front panel
    grasp = top_wrap(ctx, "right", "obj", float(ctx.rng.uniform(-0.1, 0.35)) + dr.yaw,
                     float(ctx.rng.uniform(0.45, 0.6)))
    hi = (dr.height - 2 * t) / 2 - 0.003
    wall_top = t + 0.005 + 2 * 0.62 * hi  # the drawer's side walls (scene.drawer_xml)
    yield from pick_and_move(ctx, "right", "obj", dest, lift=float(wall_top + 0.03),
                             dyaw=float(ctx.rng.uniform(-0.1, 0.1)), above=float(wall_top + 0.02 - dest[2]), grasp=grasp)
    yield from release(ctx, "right", from_above=True)


def success_drawer_place(ctx: Ctx) -> bool:
    m, d = ctx.sim.model, ctx.sim.data
    sid = m.site("drawer_inside").id
    c, R = d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)
    half = m.site_size[sid]
    po, Ro = ctx.pose("obj")
    rel = R.T @ (po - c)
    inside = abs(rel[0]) < half[0] and abs(rel[1]) < half[1] and -0.01 < rel[2] < 0.02
    return not_held(ctx, "obj") and inside and upright(Ro) and at_rest(ctx, "obj") and \
        ctx.sim.drawer_opening() > 0.6 * ctx.scene.drawer.travel


# --- the task list -------------------------------------------------------------------------------

_PICK = {
    "reach": "the right hand reaches for the {obj}",
    "grasp": "the right hand grasps the {obj}",
    "lift": "the right hand picks up the {obj}",
}

TASKS: list[TaskSpec] = [
    TaskSpec(
        "reach-touch",
        ["touch the {obj}", "reach out and touch the {obj}", "put a finger on the {obj}", "tap the {obj} with your finger"],
        ["reach", "touch", "done"],
        {"reach": "the right hand reaches toward the {obj}",
         "touch": "the right index finger touches the {obj}",
         "done": "the right hand rests a finger on the {obj}"},
        ("right",), layout_touch, script_touch, success_touch),
    TaskSpec(
        "pick-place",
        ["put the {obj} on the {target}", "pick up the {obj} and place it on the {target}",
         "move the {obj} onto the {target}", "take the {obj} and set it down on the {target}"],
        ["reach", "grasp", "lift", "carry", "place", "release", "done"],
        {**_PICK,
         "carry": "the right hand carries the {obj} to the {target}",
         "place": "the right hand puts the {obj} down on the {target}",
         "release": "the right hand lets go of the {obj}",
         "done": "the right hand pulls back from the {obj} on the {target}"},
        ("right",), layout_pick_place, script_pick_place, success_pick_place),
    TaskSpec(
        "push",
        ["push the {obj} onto the {target}", "slide the {obj} over to the {target}",
         "push the {obj} across the table onto the {target}", "nudge the {obj} onto the {target}"],
        ["reach", "push", "done"],
        {"reach": "the right hand moves behind the {obj}",
         "push": "the right hand pushes the {obj} toward the {target}",
         "done": "the right hand stops with the {obj} on the {target}"},
        ("right",), layout_push, script_push, success_push),
    TaskSpec(
        "drawer-open",
        ["open the drawer", "pull the drawer open", "pull out the {drawer}", "slide the {drawer} open"],
        ["reach", "grasp", "pull", "release", "done"],
        {"reach": "the right hand reaches for the handle of the {drawer}",
         "grasp": "the right hand hooks its fingers round the drawer handle",
         "pull": "the right hand pulls the {drawer} open",
         "release": "the right hand lets go of the drawer handle",
         "done": "the right hand rests beside the open {drawer}"},
        ("right",), layout_drawer_open, script_drawer_open, success_drawer_open),
    TaskSpec(
        "drawer-close",
        ["close the drawer", "push the drawer shut", "slide the {drawer} closed", "push the open {drawer} back in"],
        ["reach", "push", "done"],
        {"reach": "the right hand reaches for the front of the {drawer}",
         "push": "the right hand pushes the {drawer} shut",
         "done": "the right hand pulls back from the closed {drawer}"},
        ("right",), layout_drawer_close, script_drawer_close, success_drawer_close),
    TaskSpec(
        "pour",
        ["pour the marbles from the {obj} into the {target}", "empty the {obj} into the {target}",
         "tip the marbles in the {obj} out into the {target}", "pour the {obj} out over the {target}"],
        ["reach", "grasp", "lift", "carry", "pour", "done"],
        {**_PICK,
         "carry": "the right hand brings the {obj} over the {target}",
         "pour": "the right hand pours the marbles from the {obj} into the {target}",
         "done": "the right hand holds the empty {obj} over the {target}"},
        ("right",), layout_pour, script_pour, success_pour),
    TaskSpec(
        "stack",
        ["stack the {obj} on the {target}", "put the {obj} on top of the {target}",
         "place the {obj} onto the {target}", "pile the {obj} on the {target}"],
        ["reach", "grasp", "lift", "carry", "place", "release", "done"],
        {**_PICK,
         "carry": "the right hand carries the {obj} over the {target}",
         "place": "the right hand sets the {obj} on top of the {target}",
         "release": "the right hand lets go of the {obj}",
         "done": "the right hand pulls back from the {obj} stacked on the {target}"},
        ("right",), layout_stack, script_stack, success_stack),
    TaskSpec(
        "drawer-place",
        ["hold the drawer open and put the {obj} inside", "open the {drawer} with the left hand and put the {obj} in it",
         "pull the drawer out with one hand and place the {obj} in it with the other",
         "hold the {drawer} open with the left hand and drop the {obj} into it"],
        ["left_reach", "left_grasp", "left_pull", "reach", "grasp", "lift", "carry", "place", "release", "done"],
        {"left_reach": "the left hand reaches for the handle of the {drawer}",
         "left_grasp": "the left hand grips the drawer handle",
         "left_pull": "the left hand pulls the {drawer} open",
         "reach": "the right hand reaches for the {obj} while the left hand holds the drawer",
         "grasp": "the right hand grasps the {obj}",
         "lift": "the right hand picks up the {obj}",
         "carry": "the right hand carries the {obj} to the open {drawer}",
         "place": "the right hand puts the {obj} into the {drawer}",
         "release": "the right hand lets go of the {obj} in the {drawer}",
         "done": "the left hand holds the {drawer} open with the {obj} inside"},
        ("right", "left"), layout_drawer_place, script_drawer_place, success_drawer_place),
]
TASK_BY_NAME = {t.name: t for t in TASKS}

for _t in TASKS:
    assert set(_t.phases) <= set(PHASES), _t.name
    assert set(_t.narrations) == set(_t.phases), _t.name
    assert _t.phases[-1] == "done"
