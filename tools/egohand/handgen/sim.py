"""The simulated scene at run time: hands by kinematics, grasps by welds, the moving head.

`Sim` owns the compiled model and data of one episode. Each environment step
the script gives every hand a wrist pose (position and rotation matrix), a
finger pose vector (hand.JOINTS) and says which object, if any, it holds;
`step` spreads that over the physics substeps (wrist and fingers
interpolated), solves the arm (shoulder-elbow-wrist, two links) for the
forearm and upper arm, moves the head, and steps MuJoCo.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .geom import cross, frame, mat2quat, rot_axis, unit
from .hand import FOREARM_LEN, JOINTS, UPPERARM_LEN
from .scene import CONTROL_DT, SHOULDER_OFFSET, SUBSTEPS, Scene


class HandState:
    """Where one hand is (or is commanded to be) at the end of a step."""

    def __init__(self, pos, R, q):
        self.pos = np.asarray(pos, dtype=np.float64).copy()
        self.R = np.asarray(R, dtype=np.float64).copy()
        self.q = np.asarray(q, dtype=np.float64).copy()

    def copy(self) -> "HandState":
        return HandState(self.pos, self.R, self.q)


def head_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera frame (columns: right, up, back) looking along yaw (0 = +y, + = left) and pitch (down)."""
    f = np.array([-np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = unit(cross(f, [0, 0, 1]))
    up = cross(right, f)
    Rr = rot_axis(f, roll)
    right, up = Rr @ right, Rr @ up
    return np.stack([right, up, -f], axis=1)


class Sim:
    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = mujoco.MjModel.from_xml_string(scene.xml, scene.assets)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.sides = scene.hands
        self.mocap = {}
        self.qadr = {}
        self.dadr = {}
        for side in self.sides:
            self.mocap[side] = tuple(int(m.body(f"{side}_{p}").mocapid[0]) for p in ("hand", "forearm", "upperarm"))
            self.qadr[side] = np.array([m.joint(f"{side}_{j}").qposadr[0] for j in JOINTS])
            self.dadr[side] = np.array([m.joint(f"{side}_{j}").dofadr[0] for j in JOINTS])
        self.head_mocap = int(m.body("head").mocapid[0])
        self.cam_id = int(m.camera("head").id)
        self.table_geom = int(m.geom("table").id)
        self.welds = {}  # (side, obj) -> eq id
        for side in self.sides:
            for o in scene.objects:
                if o.movable:
                    self.welds[(side, o.name)] = int(m.equality(f"{side}_grab_{o.name}").id)
        self.held = {side: None for side in self.sides}
        self.hand = {}
        self.time = 0.0
        self.steps = 0
        # the drawer follows a hand kinematically while it is hooked on the handle
        self.drawer_q = None
        self.drawer_follow = None  # (side, q at grab, wrist pos at grab, axis)
        if scene.drawer is not None:
            self.drawer_jnt = int(m.joint("drawer").id)
            self.drawer_qadr = int(m.jnt_qposadr[self.drawer_jnt])
            self.drawer_dof = int(m.jnt_dofadr[self.drawer_jnt])
            self.data.qpos[self.drawer_qadr] = scene.drawer.q0
            self.drawer_q = scene.drawer.q0
        self.head_yaw_extra = 0.0
        self.head_pitch_extra = 0.0
        self.attention = None
        mujoco.mj_forward(m, self.data)

    # --- bodies ---------------------------------------------------------------------

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.model.body(name).id
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def body_vel(self, name: str) -> float:
        b = self.model.body(name).id
        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, b, v, 0)
        return float(np.linalg.norm(v[3:]))

    def geoms_of_body(self, name: str, group=None) -> np.ndarray:
        """Geoms of a body's subtree (optionally only of one group)."""
        m = self.model
        root = m.body(name).id
        out = []
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b > 0 and b != root:
                b = int(m.body_parentid[b])
            if b == root and (group is None or m.geom_group[g] == group):
                out.append(g)
        return np.array(out, dtype=np.int64)

    def drawer_opening(self) -> float:
        return float(self.data.qpos[self.drawer_qadr]) if self.scene.drawer is not None else 0.0

    # --- hands --------------------------------------------------------------------

    def _arm(self, side: str, wrist: np.ndarray, R: np.ndarray):
        """Elbow and shoulder positions for a wrist: two links, elbow down and outward."""
        look = self.scene.looks[side]
        a, b = UPPERARM_LEN * look.scale, FOREARM_LEN * look.scale
        S = self.scene.shoulders[side]
        sgn = 1.0 if side == "right" else -1.0
        d = wrist - S
        n = np.linalg.norm(d)
        u = d / n
        pref = np.array([0.5 * sgn, -0.45, -0.75])
        perp = pref - u * (pref @ u)
        perp = perp / np.linalg.norm(perp)
        if n >= a + b - 1e-4:
            E = wrist - u * b
            S = E - u * a
        else:
            n = max(n, abs(a - b) + 1e-3)
            x = (a * a - b * b + n * n) / (2 * n)
            h = np.sqrt(max(a * a - x * x, 0.0))
            E = S + u * x + perp * h
        return E, S

    def _place_hand(self, side: str, pos, R, q, arm: bool = True):
        d = self.data
        ih, ifo, iu = self.mocap[side]
        d.mocap_pos[ih] = pos
        d.mocap_quat[ih] = mat2quat(R)
        d.qpos[self.qadr[side]] = q
        d.qvel[self.dadr[side]] = 0.0
        if arm:
            self._place_arm(side, pos, R)

    def _place_arm(self, side: str, pos, R):
        """Forearm and upper arm for a wrist pose (drawn only: they never collide)."""
        d = self.data
        ih, ifo, iu = self.mocap[side]
        E, S = self._arm(side, pos, R)
        z = unit(pos - E)
        Rf = frame(R[:, 1] - z * (R[:, 1] @ z), z)  # x along the wrist's width
        Rf = np.stack([Rf[:, 0], cross(z, Rf[:, 0]), z], axis=1)
        d.mocap_pos[ifo] = E
        d.mocap_quat[ifo] = mat2quat(Rf)
        zu = unit(E - S)
        Ru = frame(cross(zu, [1.0, 0, 0]) if abs(zu[0]) < 0.9 else [0, 1.0, 0], zu)
        Ru = np.stack([Ru[:, 0], cross(zu, Ru[:, 0]), zu], axis=1)
        d.mocap_pos[iu] = S
        d.mocap_quat[iu] = mat2quat(Ru)

    def set_hand_now(self, side: str, st: HandState):
        """Put a hand somewhere at once (episode start); kinematics updated."""
        self.hand[side] = st.copy()
        self._place_hand(side, st.pos, st.R, st.q)
        mujoco.mj_forward(self.model, self.data)

    # --- grasping -------------------------------------------------------------------

    def attach(self, side: str, obj: str):
        """Weld `obj` to the hand where it is now."""
        m, d = self.model, self.data
        eq = self.welds[(side, obj)]
        ph, Rh = self.body_pose(f"{side}_hand")
        po, Ro = self.body_pose(obj)
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = Rh.T @ (po - ph)
        m.eq_data[eq, 6:10] = mat2quat(Rh.T @ Ro)
        m.eq_data[eq, 10] = 1.0
        d.eq_active[eq] = 1
        self.held[side] = obj

    def detach(self, side: str):
        obj = self.held[side]
        if obj is not None:
            self.data.eq_active[self.welds[(side, obj)]] = 0
        self.held[side] = None

    def hook_drawer(self, side: str):
        dr = self.scene.drawer
        axis = np.array([np.sin(dr.yaw), -np.cos(dr.yaw), 0.0])  # opening direction
        self.drawer_follow = (side, self.drawer_opening(), self.hand[side].pos.copy(), axis)

    def unhook_drawer(self):
        self.drawer_follow = None
        self.drawer_q = self.drawer_opening()

    # --- the head -------------------------------------------------------------------

    def head_pose(self, t: float):
        h = self.scene.head
        yaw = h.yaw + h.pan[0] * np.sin(2 * np.pi * h.pan[1] * t + h.pan[2]) + self.head_yaw_extra
        pitch = h.pitch + h.tilt[0] * np.sin(2 * np.pi * h.tilt[1] * t + h.tilt[2]) + self.head_pitch_extra
        eye = np.array(h.eye, dtype=np.float64)
        eye[2] += h.bob[0] * np.sin(2 * np.pi * h.bob[1] * t + h.bob[2])
        eye[0] += h.sway[0] * np.sin(2 * np.pi * h.sway[1] * t + h.sway[2])
        return eye, head_rotation(yaw, pitch, h.roll)

    def _update_gaze(self):
        """The head turns slowly (time constant 0.6 s) toward the attention point."""
        if self.attention is None:
            return
        h = self.scene.head
        v = np.asarray(self.attention) - np.array(h.eye)
        yaw_t = np.arctan2(-v[0], v[1]) - h.yaw
        pitch_t = np.arctan2(-v[2], np.hypot(v[0], v[1])) - h.pitch
        k = 1 - np.exp(-CONTROL_DT / 0.6)
        self.head_yaw_extra += k * (h.gaze_gain * yaw_t - self.head_yaw_extra)
        self.head_pitch_extra += k * (h.gaze_gain * 0.6 * pitch_t - self.head_pitch_extra)

    # --- stepping -------------------------------------------------------------------

    def step(self, targets: dict):
        """One environment step toward `targets` (side -> HandState at the step's end).

        The wrist (which held objects follow through their welds) and a hooked drawer
        are interpolated over the physics substeps; the fingers, arms and head, which
        touch nothing, are set once, at the step's end."""
        m, d = self.model, self.data
        self._update_gaze()
        moving = []
        for s, t in targets.items():
            a = self.hand[s]
            q0, q1 = mat2quat(a.R), mat2quat(t.R)
            if q0 @ q1 < 0:
                q1 = -q1
            moving.append((s, self.mocap[s][0], a.pos.copy(), t.pos, q0, q1))
        for k in range(1, SUBSTEPS + 1):
            a = k / SUBSTEPS
            for s, ih, p0, p1, q0, q1 in moving:
                d.mocap_pos[ih] = p0 + a * (p1 - p0)
                q = q0 + a * (q1 - q0)
                d.mocap_quat[ih] = q / np.linalg.norm(q)
            if self.drawer_follow is not None:
                side, qd0, pg, axis = self.drawer_follow
                wrist = d.mocap_pos[self.mocap[side][0]]
                qd = float(np.clip(qd0 + (wrist - pg) @ axis, 0.0, self.scene.drawer.travel))
                d.qpos[self.drawer_qadr] = qd
                d.qvel[self.drawer_dof] = 0.0
            elif self.drawer_q is not None:
                d.qpos[self.drawer_qadr] = self.drawer_q
                d.qvel[self.drawer_dof] = 0.0
            mujoco.mj_step(m, d)
        self.time += CONTROL_DT
        self.steps += 1
        for s, t in targets.items():
            self.hand[s] = t.copy()
            self._place_hand(s, t.pos, t.R, t.q)
        eye, Rh = self.head_pose(self.time)
        d.mocap_pos[self.head_mocap] = eye
        d.mocap_quat[self.head_mocap] = mat2quat(Rh)
        mujoco.mj_forward(m, d)

    def set_head_now(self):
        eye, Rh = self.head_pose(self.time)
        self.data.mocap_pos[self.head_mocap] = eye
        self.data.mocap_quat[self.head_mocap] = mat2quat(Rh)
        mujoco.mj_forward(self.model, self.data)

    def settle(self, steps: int = 40):
        """Let the objects come to rest before the episode starts (hands and head held)."""
        for _ in range(steps):
            for _ in range(SUBSTEPS):
                mujoco.mj_step(self.model, self.data)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)


def shoulder_positions(scene: Scene) -> dict:
    eye = np.array(scene.head.eye)
    out = {}
    for side in scene.hands:
        off = SHOULDER_OFFSET * np.array([1.0 if side == "right" else -1.0, 1.0, 1.0]) * scene.looks[side].scale
        out[side] = eye + off
    return out
