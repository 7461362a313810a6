"""Grasp and contact planning on a scratch copy of the simulator state.

A probe puts a hand at a candidate pose in a scratch `MjData` (the episode's
own data is untouched), runs kinematics and measures signed distances between
geoms with `mj_geomDistance`. Grasps close each digit until it is about to
touch the object (so fingers wrap round a cup instead of passing through
it), hands are slid along a direction until they touch a surface, and poses
are lifted clear of the table.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .geom import frame, mat2quat, rot_axis, unit
from .hand import DIGITS, pose_vector
from .sim import HandState, Sim

DIST_MAX = 0.2


class Planner:
    def __init__(self, sim: Sim):
        self.sim = sim
        self.m = sim.model
        self.d = mujoco.MjData(sim.model)
        m = self.m
        self.digit_geoms = {}
        self.palm_geoms = {}
        self.all_geoms = {}
        for side in sim.sides:
            self.digit_geoms[side] = [sim.geoms_of_body(f"{side}_{dg}_1") for dg in DIGITS]
            self.palm_geoms[side] = np.array(
                [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(f"{side}_hand").id], dtype=np.int64)
            self.all_geoms[side] = sim.geoms_of_body(f"{side}_hand")
        self.index_tip = {side: sim.geoms_of_body(f"{side}_index_3")[:1] for side in sim.sides}

    def sync(self):
        """Copy the episode's current state into the scratch data."""
        s, d = self.sim.data, self.d
        d.qpos[:] = s.qpos
        d.mocap_pos[:] = s.mocap_pos
        d.mocap_quat[:] = s.mocap_quat
        mujoco.mj_kinematics(self.m, d)

    def put(self, side: str, st: HandState):
        d = self.d
        ih = self.sim.mocap[side][0]
        d.mocap_pos[ih] = st.pos
        d.mocap_quat[ih] = mat2quat(st.R)
        d.qpos[self.sim.qadr[side]] = st.q
        mujoco.mj_kinematics(self.m, d)

    def dist(self, ga, gb) -> float:
        best = DIST_MAX
        for a in ga:
            for b in gb:
                best = min(best, mujoco.mj_geomDistance(self.m, self.d, int(a), int(b), DIST_MAX, None))
        return best

    def point(self, side: str, st: HandState, body: str, local) -> np.ndarray:
        """World position of a point given in a hand body's frame, for a hand state."""
        self.put(side, st)
        b = self.m.body(f"{side}_{body}").id
        return self.d.xpos[b] + self.d.xmat[b].reshape(3, 3) @ np.asarray(local)

    # --- closing the fingers --------------------------------------------------------

    def close_on(self, side: str, st: HandState, shape: str, obj_geoms, margin=0.0015, cmax=1.0) -> np.ndarray:
        """Per-digit closure (index..little, thumb) in [0, cmax]: as far as each digit closes
        before it comes within `margin` of the object's geoms."""
        self.sync()
        c = np.zeros(5)
        for k in range(5):
            lo, hi = 0.0, cmax
            probe = c.copy()
            # walk in steps of 0.1 to find the first contact, then bisect
            step_hit = None
            for v in np.arange(0.1, cmax + 1e-9, 0.1):
                probe[k] = v
                self.put(side, HandState(st.pos, st.R, pose_vector(shape, probe)))
                if self.dist(self.digit_geoms[side][k], obj_geoms) < margin:
                    step_hit = v
                    break
            if step_hit is None:
                c[k] = cmax
                continue
            lo, hi = step_hit - 0.1, step_hit
            for _ in range(6):
                mid = (lo + hi) / 2
                probe[k] = mid
                self.put(side, HandState(st.pos, st.R, pose_vector(shape, probe)))
                if self.dist(self.digit_geoms[side][k], obj_geoms) < margin:
                    hi = mid
                else:
                    lo = mid
            c[k] = lo
        return c

    # --- sliding a hand to a surface --------------------------------------------------

    def slide_to_contact(self, side: str, st: HandState, direction, obj_geoms, gap=0.0015,
                         hand_geoms=None, reach=0.15) -> HandState | None:
        """Move the hand along `direction` (from `st`, which must be clear) until `hand_geoms`
        come within `gap` of the object; None if nothing is touched within `reach`."""
        self.sync()
        hg = self.all_geoms[side] if hand_geoms is None else hand_geoms
        u = unit(direction)

        def d_at(t):
            self.put(side, HandState(st.pos + u * t, st.R, st.q))
            return self.dist(hg, obj_geoms)

        if d_at(0.0) < gap:
            return None
        lo, hi = 0.0, None
        for t in np.arange(0.005, reach + 1e-9, 0.005):
            if d_at(t) < gap:
                hi = t
                break
            lo = t
        if hi is None:
            return None
        for _ in range(12):
            mid = (lo + hi) / 2
            if d_at(mid) < gap:
                hi = mid
            else:
                lo = mid
        return HandState(st.pos + u * lo, st.R, st.q)

    def table_clearance(self, side: str, st: HandState) -> float:
        self.sync()
        self.put(side, st)
        return self.dist(self.all_geoms[side], [self.sim.table_geom])

    def clear_of(self, side: str, st: HandState, geoms, min_gap=0.003, up=(0, 0, 1.0)) -> HandState:
        """Raise the hand (along `up`) until it is `min_gap` clear of `geoms` (the table)."""
        self.sync()
        u = np.asarray(up, dtype=np.float64)
        out = st.copy()
        for _ in range(40):
            self.put(side, out)
            dd = self.dist(self.all_geoms[side], geoms)
            if dd >= min_gap:
                return out
            out.pos = out.pos + u * max(min_gap - dd, 0.001)
        return out


# --- hand orientations ----------------------------------------------------------------


def sgn(side: str) -> float:
    return 1.0 if side == "right" else -1.0


def side_grasp_R(side: str, finger_yaw: float, tilt: float = 0.25) -> np.ndarray:
    """Thumb-up side grasp: fingers horizontal along `finger_yaw` (0 = +y, + = left), palm toward
    the object (to the left of a right hand), pronated by `tilt` so the back of the hand shows."""
    x = np.array([-np.sin(finger_yaw), np.cos(finger_yaw), 0.0])
    y = np.array([0, 0, 1.0]) * sgn(side)  # the thumb (+y right, -y left) points up
    z = np.cross(x, y)
    R = np.stack([x, y, z], axis=1)
    return rot_axis(x, -sgn(side) * tilt) @ R


def palm_down_R(finger_yaw: float, pitch: float) -> np.ndarray:
    """Palm down, fingers along `finger_yaw` and pitched down by `pitch`."""
    f = np.array([-np.sin(finger_yaw), np.cos(finger_yaw), 0.0])
    x = np.cos(pitch) * f + np.sin(pitch) * np.array([0, 0, -1.0])
    return frame(x, [0, 0, 1.0])


def rest_state(side: str, pos, yaw: float) -> HandState:
    R = palm_down_R(yaw, 0.12)
    return HandState(np.asarray(pos, dtype=np.float64), R, pose_vector("relaxed", 0.0))
