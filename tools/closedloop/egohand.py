"""One closed-loop episode on an ego-hand task (tools/egohand): a policy
drives the right hand's wrist.

The hand domain has no robot controller to reuse: its episodes are scripts
(`handgen.tasks`), generators of motion segments that plan each motion from
where the hands are when it starts, give the hand its orientation and finger
pose, and say when a grasp takes hold (`Sim.attach`, `Sim.hook_drawer`) and
lets go. In the closed loop the script still runs as in generation, as the
hand's motor program, but the right wrist goes where the policy says: every
environment step it moves toward the predicted wrist position by the robot
domain's controller, `clip(KP · (target − wrist), −1, 1)` times the dataset's
`ACTION_SCALE` (1 cm a step, as Meta-World's mocap moves), so the wrist
position is the policy's and only the orientation and the fingers are the
script's. A grasp holds only where the hand really is at what it grasps:
when the script takes hold of an object, the grasp stays pending until the
hand's geoms are within `GRASP_REACH` of the object's; when it hooks the
drawer (its handle, or its front to push it shut), until the wrist is within
`GRASP_REACH` of where the script's wrist was when it hooked (the generator's
hook is kinematic and its fingers close up to 4 cm from the bar: tools/egohand
README, "Known flaws"); a grasp is let go when the script opens the hand.
The policy's predicted grasp state does not gate it: it is how closed the
four fingers are, which while holding is 0.1-0.4 of a fist depending on the
object's size and while reaching 0-0.5 (the test split's 5th percentiles and
medians per phase), so no threshold of it says "holding".

The left hand of the two-handed task follows its script (the dataset's robot
state is the right wrist's: it is what the policies predict). Success is the
task's own test on the simulator state; a script that cannot plan from where
the policy put the hand ends the episode as a failure (`"error"` in the row).
The scripted expert (`policy` None) is the generator itself: its wrist
follows the script and no grasp is gated, so its success is the dataset's.
`TrackScript` is that expert through the controller and the grasp rules (its
"prediction", every step, is where the script puts the wrist and how closed
its fingers are): the most a policy can get from this harness.
"""

from __future__ import annotations

import numpy as np

from handgen.episode import ACTION_SCALE, EpisodeConfig, EpisodeRunner, Script, grasp_state
from handgen.hand import pose_vector
from handgen.motion import PlanError
from handgen.render import Camera, FrameRenderer, HandGeometry, hand_box
from handgen.sim import HandState
from handgen.tasks import TASK_BY_NAME, TASKS

from .control import Gains
from .episode import Replanner
from .policies import Policy, Prediction, State

TASK_NAMES = [t.name for t in TASKS]
#: Environment steps (1/40 s) before an episode counts as failed (the generator's `max_env_steps`).
MAX_STEPS = 2000
#: How near (m) the hand's geoms must be to an object's for a grasp to hold (a scripted grasp closes
#: the fingers to 1.5 mm of it).
GRASP_REACH = 0.01


def prompt_of(task: str, seed: int, words: dict) -> str:
    spec = TASK_BY_NAME[task]
    return spec.fill(spec.instructions[seed % len(spec.instructions)], words)  # as the dataset's episodes


class Grasps:
    """The script's grasps of the right hand, gated by where the hand is (see the module's docs).
    Installed over the simulator's attach/detach/hook/unhook."""

    def __init__(self, sim, ctx):
        self.sim, self.plan = sim, ctx.plan
        self._attach, self._detach = sim.attach, sim.detach
        self._hook, self._unhook = sim.hook_drawer, sim.unhook_drawer
        sim.attach, sim.detach, sim.hook_drawer, sim.unhook_drawer = self.attach, self.detach, self.hook, self.unhook
        self.pending = None  # ("object", name) or ("drawer", wrist): what the script has grasped and the hand not yet
        self.script_wrist = None  # where the script's right wrist is this step (set by the loop)
        self.taken = 0  # grasps that took hold

    def attach(self, side: str, obj: str):
        if side != "right":
            return self._attach(side, obj)
        self.pending = ("object", obj)
        self.update()

    def detach(self, side: str):
        if side == "right":
            self.pending = None
        self._detach(side)

    def hook(self, side: str):
        if side != "right":
            return self._hook(side)
        self.pending = ("drawer", self.script_wrist.copy())
        self.update()

    def unhook(self):
        if self.pending and self.pending[0] == "drawer":
            self.pending = None
        if self.sim.drawer_follow is not None:
            self._unhook()

    def near(self, geoms) -> bool:
        self.plan.sync()
        return self.plan.dist(self.plan.all_geoms["right"], geoms) < GRASP_REACH

    def update(self) -> None:
        """Once a step: a pending grasp takes hold where the hand is at it."""
        if self.pending is None:
            return
        kind, what = self.pending
        if kind == "drawer":
            at = np.linalg.norm(self.sim.hand["right"].pos - what) < GRASP_REACH
        else:
            at = self.near(self.sim.geoms_of_body(what))
        if at:
            if kind == "drawer":
                self._hook("right")
            else:
                self._attach("right", what)
            self.pending = None
            self.taken += 1


class TrackScript(Policy):
    """The scripted expert through the controller and the grasp rules (see the module's docs): its
    prediction, every step, is the script's own wrist and grasp state, which `HandEpisode.run` reads
    (it sees no frames)."""

    name = "expert-tracked"


class HandEpisode:
    """Closed-loop episodes of one ego-hand task; the layout of a seed is the one its dataset episode has
    (the first of the generator's attempts whose script succeeds in view)."""

    def __init__(self, task: str):
        self.spec = TASK_BY_NAME[task]
        self.runner = EpisodeRunner(self.spec, render=False)

    def attempt(self, seed: int) -> int:
        return self.runner.run(seed, EpisodeConfig()).attempt

    def observe(self, sim, frames, cam, geoms, step: int, open_q, closed_q) -> State:
        boxes = [hand_box(sim.model, sim.data, cam, geoms[s]) for s in ("right", "left") if s in geoms]
        cur = sim.hand["right"]
        return State(frames.rgb(sim.data), boxes[0], cur.pos.copy(), grasp_state(cur.q, open_q, closed_q), step,
                     others=boxes[1:])

    def run(self, seed: int, policy: Policy | None, gains: Gains, replan: str = "state", trace: bool = False) -> dict:
        """One episode (`policy` None: the scripted expert) -> its row (as `episode.run`'s, with the grasps)."""
        spec = self.spec
        attempt = self.attempt(seed)
        scene, sim, ctx, words = self.runner.setup(seed, attempt)
        prompt = prompt_of(spec.name, seed, words)
        grasps = Grasps(sim, ctx) if policy is not None else None
        if policy is not None:
            policy.reset(spec.name, TASK_NAMES.index(spec.name), prompt)
        frames = FrameRenderer(sim.model)
        cam = Camera.of(sim.model)
        geoms = {s: HandGeometry(sim.model, sim.geoms_of_body(f"{s}_hand")) for s in scene.hands}
        open_q, closed_q = pose_vector("wrap", 0.0), pose_vector("wrap", 1.0)
        # the tracker predicts from the script, not from what it sees: no replanning points of its own
        tracker = policy if isinstance(policy, TrackScript) else None
        rp = Replanner(None if tracker else policy, replan, trace)
        script = Script(spec, ctx, sim)
        intent = sim.hand["right"].copy()  # the script's pose of the right hand (it holds it between its motions)
        success_step, error, step = -1, None, 0
        try:
            for step in range(MAX_STEPS):
                if grasps is not None:
                    grasps.script_wrist = intent.pos  # a hook started by this step's segment is at the pose before it
                targets = script.targets()
                intent = targets.get("right", intent)
                if rp.wants(step):
                    rp.see(step, self.observe(sim, frames, cam, geoms, step, open_q, closed_q))
                pred = rp.pred
                if tracker is not None:  # where the script puts the wrist this step, how closed its fingers are
                    pred = Prediction(np.r_[intent.pos, grasp_state(intent.q, open_q, closed_q)], None)
                if policy is not None:
                    now = sim.hand["right"]
                    move = gains.action(pred.target, now.pos)[:3].astype(np.float64) * ACTION_SCALE
                    targets["right"] = HandState(now.pos + move, intent.R, intent.q)  # the script's orientation, fingers
                    grasps.update()
                sim.step(targets)
                script.advance()
                if spec.success(ctx):
                    success_step = step + 1
                    break
        except PlanError as e:
            error = f"the script could not plan from where the hand was: {e}"
        finally:
            frames.close()
        out = {"task": spec.name, "seed": seed, "prompt": prompt, "success": success_step >= 0, "steps": step + 1,
               "success_step": success_step, "predictions": rp.n_pred, "attempt": attempt, "phase": script.phase}
        if grasps is not None:
            out.update(grasps_taken=grasps.taken, grasp_pending=grasps.pending is not None)
        if error:
            out["error"] = error
        if trace:
            out["trace"] = rp.tr
        return out
