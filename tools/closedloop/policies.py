"""What drives the arm: Ego-PM (through the `egopm` Python bindings), the
blind box-and-state model, constant velocity, and the scripted expert.

Every policy but the expert answers `predict(prev, cur)`: the states at
the last two replanning points (`prev` None at an episode's first, the
paper's `[MASK]` state) -> the predicted next state (`Prediction`), which
the controller of `control.py` drives toward.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mwgen.render import downsample


@dataclass
class State:
    """What the policy may see of one state (the dataset's labels of a frame)."""

    rgb128: np.ndarray  # (128, 128, 3) uint8, the dataset's rendering
    box: np.ndarray | None  # gripper box (the right hand's in ego-hand), normalized xyxy (None: out of view)
    ee: np.ndarray  # (3,) env.tcp_center (ego-hand: the right wrist)
    grip: float  # obs[3] (ego-hand: the right hand's grasp state, 0 open .. 1 closed)
    step: int  # environment step
    others: list = field(default_factory=list)  # the boxes of the dataset's other slots (ego-hand: the left hand)


@dataclass
class Prediction:
    target: np.ndarray  # (4,) end-effector xyz and gripper opening, STRIDE steps on
    box: np.ndarray | None  # the predicted gripper box of that state
    narration: str = ""


class Policy:
    name = "policy"

    def reset(self, task: str, task_index: int, prompt: str) -> None:
        self.task, self.task_index, self.prompt = task, task_index, prompt

    def predict(self, prev: State | None, cur: State) -> Prediction:
        raise NotImplementedError


class EgoPM(Policy):
    """Stage I of an egopm model (Stage II is not needed to act: `draw=False`)."""

    def __init__(self, name: str, model):
        self.name, self.model = name, model

    def frame(self, s: State) -> np.ndarray:
        return s.rgb128 if self.model.resolution == 128 else downsample(s.rgb128)

    def predict(self, prev: State | None, cur: State) -> Prediction:
        p = prev or cur
        boxes = [[] if s.box is None else [b.tolist() for b in (s.box, *s.others) if b is not None] for s in (p, cur)]
        states = [[*map(float, s.ee), float(s.grip)] for s in (p, cur)]
        out = self.model.predict([self.frame(p), self.frame(cur)], self.prompt, boxes=boxes, robot_state=states,
                                 first_masked=prev is None, draw=False)
        return Prediction(np.asarray(out["robot_state"][0], np.float64), np.asarray(out["boxes"][0]), out["narration"][0])


class ConstantVelocity(Policy):
    """The next state is the last one moved on as from the one before (no move at the first)."""

    name = "constant-velocity"

    def predict(self, prev: State | None, cur: State) -> Prediction:
        s1 = np.array([*cur.ee, cur.grip])
        s0 = s1 if prev is None else np.array([*prev.ee, prev.grip])
        box = None
        if cur.box is not None:
            box = np.clip(2 * cur.box - (cur.box if prev is None or prev.box is None else prev.box), 0, 1)
        return Prediction(2 * s1 - s0, box)


class Blind(Policy):
    """The blind box-and-state MLP (`blind.py`): no pixels, no prompt."""

    name = "blind"

    def __init__(self, path: Path):
        from .blind import load

        self.net = load(path)

    def reset(self, task: str, task_index: int, prompt: str) -> None:
        # the task's index in the blind model's own task list (the dataset it was trained on)
        tasks = getattr(self.net, "tasks", None)
        super().reset(task, tasks.index(task) if tasks else task_index, prompt)

    def predict(self, prev: State | None, cur: State) -> Prediction:
        target, box = self.net.predict_state(prev, cur, self.task_index)
        return Prediction(target, box)


def make(name: str, root: Path, blind_path: Path | None = None) -> Policy:
    """A policy by name: `student`, `teacher`, `blind`, `constant-velocity` (`expert` is the env's own)."""
    if name in ("student", "teacher"):
        import egopm

        if name == "student":
            model = egopm.Model(root / "assets/model.json")
        else:  # the Stage I teacher (f32), Stage I alone
            model = egopm.Model.from_files(root / "assets/stage1.safetensors", root / "assets/tokenizer.json")
        return EgoPM(name, model)
    if name == "blind":
        from .blind import default_path

        return Blind(blind_path or default_path())
    if name == "constant-velocity":
        return ConstantVelocity()
    raise ValueError(f"no policy {name!r}: give student, teacher, blind, constant-velocity or expert")
