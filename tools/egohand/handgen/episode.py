"""One scripted episode: a sampled scene, the task's script, stored frames and labels.

Step semantics follow tools/metaworld: at environment step k the frame is
rendered and labelled *before* the step's motion, a frame is stored every
`frame_skip` steps (step 0 included), `done` labels every frame from the
first successful step on, and the episode ends `post_success_frames` stored
frames after it (or at `max_env_steps`).

If a sampled layout cannot be scripted (no contact found) or a hand the task
uses leaves the view in a stored frame, the layout is drawn again from the
same seed's generator (`attempt` 1, 2, ...), so every episode keeps its box
slots meaningful: slot 0 is the right hand in every frame, slot 1 the left
hand in every frame of a two-handed task.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from episodes.shards import EpisodeConfig  # noqa: F401  (how an episode is run and stored)

from .hand import pose_vector
from .motion import PlanError
from .plan import rest_state
from .render import Camera, FrameRenderer, HandGeometry, downsample, hand_box
from .scene import Scene, build_xml, sample_head, sample_look
from .sim import Sim, head_rotation, shoulder_positions
from .tasks import PHASE_INDEX, PHASES, REST, Ctx, TaskSpec

MAX_BOXES = 2  # slot 0: right hand, slot 1: left hand
MAX_ATTEMPTS = 12
ACTION_SCALE = 0.01  # m per environment step for an action of 1 (as Meta-World's)


class EpisodeError(RuntimeError):
    pass


@dataclass
class Episode:
    task: str
    seed: int
    attempt: int
    instruction_index: int
    instruction: str
    success: bool
    first_success_step: int
    env_steps: int
    hands: tuple
    words: dict
    rgb_128: np.ndarray
    rgb_64: np.ndarray
    boxes: np.ndarray  # (n, 2, 4) f32: slot 0 right hand, slot 1 left hand
    box_count: np.ndarray  # (n,) u8
    ee_xyz: np.ndarray  # (n, 3) f32: right wrist position (world, m)
    gripper: np.ndarray  # (n,) f32: right hand grasp state, 0 open .. 1 closed
    action: np.ndarray  # (n, 4) f32: right wrist motion / ACTION_SCALE (clipped) and grasp command in [-1, 1]
    phase: np.ndarray  # (n,) u8
    env_step: np.ndarray  # (n,) i32
    narrations: list

    @property
    def n_frames(self) -> int:
        return int(self.rgb_64.shape[0])


def task_seed(task: str) -> int:
    return zlib.crc32(task.encode())


def in_view(head, pts) -> bool:
    """Whether world points project well inside the first frame (before head motion)."""
    R = head_rotation(head.yaw, head.pitch, head.roll)
    pc = (np.asarray(pts) - np.asarray(head.eye)) @ R
    depth = -pc[:, 2]
    if np.any(depth <= 0.05):
        return False
    f = 0.5 / np.tan(np.deg2rad(head.fovy) / 2)
    u = 0.5 + f * pc[:, 0] / depth
    v = 0.5 - f * pc[:, 1] / depth
    return bool(np.all((u > 0.07) & (u < 0.93) & (v > 0.05) & (v < 0.93)))


def build_scene(spec: TaskSpec, seed: int, attempt: int):
    """Sample a scene for (task, seed, attempt). Deterministic."""
    rng = np.random.default_rng([seed, task_seed(spec.name), attempt])
    for _ in range(200):
        look = sample_look(rng)
        head = sample_head(rng)
        lay = spec.layout(rng)
        if lay is None:
            continue
        objs = lay["objects"]
        pts = [(o.pos[0], o.pos[1], 0.5 * o.top) for o in objs]
        if lay.get("drawer") is not None:
            dr = lay["drawer"]
            pts.append((dr.pos[0], dr.pos[1], dr.height))
        rest = {}
        for side in spec.hands:
            x, y = REST[side]
            rest[side] = (np.array([x + rng.uniform(-0.02, 0.02), y + rng.uniform(-0.02, 0.02), 0.04]),
                          float((1 if side == "right" else -1) * rng.uniform(0.15, 0.4)))
            pts.append(rest[side][0] + np.array([0, 0.06, 0]))
        if not in_view(head, pts):
            continue
        # the hands start away from what they go for: a reach is a reach
        role = [o for o in objs if o.name in lay["roles"].values()]
        if any(np.hypot(o.pos[0] - p[0][0], o.pos[1] - p[0][1]) < 0.15 + o.footprint for o in role for p in rest.values()):
            continue
        break
    else:
        raise EpisodeError(f"{spec.name} seed {seed}: no layout in view")
    for o in objs:
        if o.kind == "mug" and o.name == lay["roles"].get("obj"):
            o.yaw = float(np.pi + rng.uniform(-0.5, 0.5))  # the handle away from the grasping fingers
    scene = Scene(seed=seed, hands=spec.hands, looks={s: look for s in spec.hands}, head=head, objects=objs,
                  drawer=lay.get("drawer"), marbles=lay.get("marbles", 0), marble_radius=lay.get("marble_radius", 0.0),
                  marble_rgb=lay.get("marble_rgb", (0, 0, 0)), marble_cup=lay.get("marble_cup"), rest=rest)
    scene.shoulders = shoulder_positions(scene)
    build_xml(scene, rng)
    return scene, lay["roles"], lay["words"], rng


class Script:
    """A task's script stepped one environment step at a time: `targets()` gives the hands' poses at
    the end of this step, starting the next segment where one ends (the script may plan on the
    current state there; once it is done, a hold of its last phase); `advance()` after the step."""

    def __init__(self, spec: TaskSpec, ctx: Ctx, sim: Sim):
        self.gen, self.ctx, self.sim = spec.script(ctx), ctx, sim
        self.seg, self.k, self.phase = None, 0, spec.phases[0]

    def targets(self) -> dict:
        while self.seg is None or self.k >= self.seg.steps:
            try:
                self.seg = next(self.gen)
            except StopIteration:
                self.seg = self.ctx.hold(self.phase, 1e6)
            self.k = 0
            if self.seg.on_start is not None:
                self.seg.on_start()
            if self.seg.attention is not None:
                self.sim.attention = self.seg.attention
        self.phase = self.seg.phase
        return {s: p((self.k + 1) / self.seg.steps) for s, p in self.seg.paths.items()}

    def advance(self) -> None:
        self.k += 1


class EpisodeRunner:
    """Runs seeded episodes of one task (each in its own freshly built model).

    With `render=False` frames are left black (for quick checks of the scripts'
    success; labels are computed as usual)."""

    def __init__(self, spec: TaskSpec, render: bool = True, on_frame=None):
        self.spec = spec
        self.render = render
        #: called at every stored frame as on_frame(sim, frames, boxes, step) (used by the box checks)
        self.on_frame = on_frame

    def setup(self, seed: int, attempt: int):
        """Scene, simulator and context for an attempt, hands at rest, objects settled."""
        scene, roles, words, rng = build_scene(self.spec, seed, attempt)
        sim = Sim(scene)
        ctx = Ctx(sim, scene, roles, rng)
        for side in scene.hands:
            pos, yaw = scene.rest[side]
            st = rest_state(side, pos, yaw)
            st = ctx.plan.clear_of(side, st, [sim.table_geom], min_gap=0.002)
            st.pos[2] = max(st.pos[2], 0.02)
            sim.set_hand_now(side, st)
        sim.set_head_now()
        sim.settle(30)
        return scene, sim, ctx, words

    def run(self, seed: int, cfg: EpisodeConfig) -> Episode:
        last = None
        for attempt in range(MAX_ATTEMPTS):
            try:
                return self._run(seed, attempt, cfg)
            except (PlanError, _Invalid) as e:
                last = e
        raise EpisodeError(f"{self.spec.name} seed {seed}: {MAX_ATTEMPTS} layouts failed, last: {last}")

    def _run(self, seed: int, attempt: int, cfg: EpisodeConfig) -> Episode:
        spec = self.spec
        scene, sim, ctx, words = self.setup(seed, attempt)
        frames = FrameRenderer(sim.model) if self.render else None
        try:
            return self._loop(seed, attempt, cfg, scene, sim, ctx, words, frames)
        finally:
            if frames is not None:
                frames.close()

    def _loop(self, seed, attempt, cfg, scene, sim, ctx, words, frames) -> Episode:
        spec = self.spec
        cam = Camera.of(sim.model)
        hand_geoms = {s: HandGeometry(sim.model, sim.geoms_of_body(f"{s}_hand")) for s in scene.hands}
        script = Script(spec, ctx, sim)
        rows = {n: [] for n in ("rgb", "box", "cnt", "ee", "grip", "act", "phase", "step")}
        first_success, done_frames, step = -1, 0, 0
        closed_q = {s: pose_vector("wrap", 1.0) for s in scene.hands}
        open_q = {s: pose_vector("wrap", 0.0) for s in scene.hands}
        while True:
            targets = script.targets()
            phase = "done" if first_success >= 0 else script.phase
            if step % cfg.frame_skip == 0:
                boxes = np.zeros((MAX_BOXES, 4), np.float32)
                for i, s in enumerate(("right", "left")):
                    if s in scene.hands:
                        b = hand_box(sim.model, sim.data, cam, hand_geoms[s])
                        if b is None:
                            raise _Invalid(f"{s} hand out of view at step {step}")
                        boxes[i] = b
                if self.on_frame is not None:
                    self.on_frame(sim, frames, boxes, step)
                rows["rgb"].append(frames.rgb(sim.data) if frames is not None else np.zeros((128, 128, 3), np.uint8))
                rows["box"].append(boxes)
                rows["cnt"].append(len(scene.hands))
                cur = sim.hand["right"]
                rows["ee"].append(cur.pos.astype(np.float32))
                rows["grip"].append(np.float32(grasp_state(cur.q, open_q["right"], closed_q["right"])))
                tgt = targets.get("right", cur)
                dp = np.clip((tgt.pos - cur.pos) / ACTION_SCALE, -1, 1)
                g = grasp_state(tgt.q, open_q["right"], closed_q["right"]) * 2 - 1
                rows["act"].append(np.r_[dp, g].astype(np.float32))
                rows["phase"].append(PHASE_INDEX[phase])
                rows["step"].append(step)
                done_frames += phase == "done"
                if phase == "done" and done_frames >= cfg.post_success_frames:
                    break
            if step >= cfg.max_env_steps:
                break
            sim.step(targets)
            script.advance()
            step += 1
            if first_success < 0 and spec.success(ctx):
                first_success = step
        n = len(rows["rgb"])
        rgb128 = np.stack(rows["rgb"])
        phase = np.array(rows["phase"], np.uint8)
        idx = seed % len(spec.instructions)
        return Episode(
            task=spec.name, seed=seed, attempt=attempt, instruction_index=idx,
            instruction=spec.fill(spec.instructions[idx], words),
            success=first_success >= 0, first_success_step=first_success, env_steps=step,
            hands=tuple(scene.hands), words=dict(words),
            rgb_128=rgb128, rgb_64=np.stack([downsample(x) for x in rgb128]),
            boxes=np.stack(rows["box"]).astype(np.float32), box_count=np.array(rows["cnt"], np.uint8),
            ee_xyz=np.stack(rows["ee"]).astype(np.float32), gripper=np.array(rows["grip"], np.float32),
            action=np.stack(rows["act"]).astype(np.float32), phase=phase,
            env_step=np.array(rows["step"], np.int32),
            narrations=[spec.fill(spec.narrations[PHASES[p]] if PHASES[p] in spec.narrations else "", words)
                        for p in phase],
        )


class _Invalid(RuntimeError):
    pass


def grasp_state(q, q_open, q_closed) -> float:
    """How closed the fingers are, 0 (open hand) to 1 (fist), from the four fingers' flexion."""
    idx = slice(0, 16)
    span = q_closed[idx] - q_open[idx]
    w = np.abs(span) > 1e-6
    v = (np.asarray(q)[idx][w] - q_open[idx][w]) / span[w]
    return float(np.clip(v.mean(), 0.0, 1.0))
