"""One closed-loop episode on a Meta-World task, with the dataset's camera,
rendering and labels (`mwgen`: the same env seeding, `corner4` at 128x128
rotated, the gripper box projected from its geoms)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mwgen.episode import TaskRunner
from mwgen.tasks import TASKS, TASK_BY_NAME

from . import MAX_STEPS, STRIDE
from .control import Gains
from .policies import Policy, State

TASK_NAMES = sorted(t.name for t in TASKS)  # the blind model's task order


@dataclass
class Trace:
    """What happened at each replanning point (kept for the strips)."""

    steps: list = field(default_factory=list)
    frames: list = field(default_factory=list)  # (128, 128, 3) uint8 at each state
    boxes: list = field(default_factory=list)  # the actual box (or None)
    others: list = field(default_factory=list)  # the actual boxes of the other slots (ego-hand: the left hand)
    predicted: list = field(default_factory=list)  # the box predicted for this state at the one before (or None)
    narrations: list = field(default_factory=list)


class Replanner:
    """An episode's replanning points: at each state (every STRIDE steps; with replan "step", every
    step) the policy predicts from the state STRIDE steps before and this one; with `trace`, the
    states are kept for the strips with the box predicted for each at the state before."""

    def __init__(self, policy: Policy | None, replan: str, trace: bool):
        self.policy, self.replan, self.trace = policy, replan, trace
        self.tr = Trace()
        self.history: dict[int, State] = {}
        self.pred, self.pending_box, self.n_pred = None, None, 0

    def wants(self, step: int) -> bool:
        """Whether `step` needs an observation (a prediction, or a state of the trace)."""
        at_state = step % STRIDE == 0
        return (self.policy is not None and (at_state or self.replan == "step")) or (self.trace and at_state)

    def see(self, step: int, cur: State) -> None:
        """The observation of a step `wants`: kept, predicted from, traced."""
        at_state = step % STRIDE == 0
        self.history[step] = cur
        self.history.pop(step - (2 * STRIDE if self.replan == "state" else STRIDE + 1), None)  # keep what `prev` needs
        tr = self.tr
        if self.trace and at_state:
            tr.steps.append(step)
            tr.frames.append(cur.rgb128)
            tr.boxes.append(cur.box)
            tr.others.append(list(cur.others))
            tr.predicted.append(self.pending_box)
        if self.policy is not None and (at_state or self.replan == "step"):
            self.pred = self.policy.predict(self.history.get(step - STRIDE), cur)
            self.n_pred += 1
        if self.trace and at_state:
            tr.narrations.append(self.pred.narration if self.pred is not None else "")
            self.pending_box = None if self.pred is None else self.pred.box


def prompt_of(task: str, seed: int) -> str:
    spec = TASK_BY_NAME[task]
    return spec.instructions[seed % len(spec.instructions)]  # as the dataset's episodes pick it


def observe(runner: TaskRunner, obs: np.ndarray, step: int) -> State:
    env = runner.env
    return State(runner.frames.rgb(env.data), runner.box(), np.asarray(env.tcp_center, np.float64).copy(),
                 float(obs[3]), step)


def run(runner: TaskRunner, seed: int, policy: Policy | None, gains: Gains, replan: str = "state",
        trace: bool = False) -> dict:
    """Runs one episode; `policy` None is the scripted expert acting itself.

    replan "state": a prediction at every state (every STRIDE steps), the
    controller steering toward it at every step in between; "step": a new
    prediction at every environment step from the frames now and STRIDE
    steps before."""
    task = runner.spec.name
    obs = runner.reset(seed)
    prompt = prompt_of(task, seed)
    if policy is not None:
        policy.reset(task, TASK_NAMES.index(task), prompt)
    rp = Replanner(policy, replan, trace)
    success_step = -1
    step = 0
    for step in range(MAX_STEPS):
        if rp.wants(step):
            rp.see(step, observe(runner, obs, step))
        pred = rp.pred
        if policy is None:
            action = np.clip(runner.policy.get_action(obs.copy()), -1.0, 1.0).astype(np.float32)
        else:
            action = gains.action(pred.target, np.asarray(runner.env.tcp_center, np.float64))
        obs, _, _, _, info = runner.env.step(action)
        if info.get("success", 0.0) > 0.5:
            success_step = step + 1
            break
    out = {"task": task, "seed": seed, "prompt": prompt, "success": success_step >= 0, "steps": step + 1,
           "success_step": success_step, "predictions": rp.n_pred}
    if trace:
        out["trace"] = rp.tr
    return out
