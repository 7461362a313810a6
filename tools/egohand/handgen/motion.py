"""Scripted motion: segments of minimum-jerk wrist and finger trajectories.

A task script is a generator of `Segment`s. Each segment has a phase name
(what the frames it covers are labelled and narrated as), a length in
environment steps and, per hand, a path from the hand's state when the
segment starts to a goal state. The generator runs between segments, so it
can read the simulator (where did the object end up?) and switch welds on
or off before it plans the next one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .geom import min_jerk, slerp_mat
from .scene import CONTROL_DT
from .sim import HandState

#: Mean wrist speed (m/s), turning speed (rad/s) and finger speed (rad/s) of a motion at tempo 1.
WRIST_SPEED = 0.30
TURN_SPEED = 2.2
FINGER_SPEED = 4.0


class PlanError(RuntimeError):
    """The scene does not allow the script (no contact found, unreachable...)."""


@dataclass
class Segment:
    phase: str
    steps: int
    paths: dict  # side -> callable(a in [0, 1]) -> HandState
    attention: np.ndarray | None = None
    #: called once before the segment's first step
    on_start: Callable | None = None
    info: dict = field(default_factory=dict)


def path_between(a: HandState, b: HandState, arc: float = 0.0):
    """Minimum-jerk path from a to b; `arc` lifts its middle by that many metres."""
    up = np.array([0, 0, 1.0])

    def f(s: float) -> HandState:
        m = min_jerk(s)
        pos = a.pos + (b.pos - a.pos) * m + up * (arc * np.sin(np.pi * m))
        return HandState(pos, slerp_mat(a.R, b.R, m), a.q + (b.q - a.q) * m)

    return f


def hold_path(a: HandState):
    return lambda s: a


def duration_steps(a: HandState, b: HandState, tempo: float, speed: float = 1.0, min_time: float = 0.25) -> int:
    dp = float(np.linalg.norm(b.pos - a.pos))
    c = np.clip((np.trace(a.R.T @ b.R) - 1) / 2, -1, 1)
    dang = float(np.arccos(c))
    dq = float(np.max(np.abs(b.q - a.q))) if len(a.q) else 0.0
    t = max(min_time, dp / (WRIST_SPEED * speed) + dang / TURN_SPEED, dq / FINGER_SPEED)
    return max(2, int(round(t * tempo / CONTROL_DT)))
