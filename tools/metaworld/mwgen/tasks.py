"""The ten MT10 tasks: instructions, the expert's phases and their narrations.

A phase is read from the expert policy's own branch logic: each function below
repeats the `if/elif` conditions of the policy's `_desired_pos` (Meta-World
3.1.1, `metaworld/policies/sawyer_*_v3_policy.py`) on the policy's parsed
observation, so the label says which branch the expert is executing at that
step. Frames at or after the first success are labelled `done`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

#: Every phase name, in a fixed order; shards store a frame's phase as an index
#: into this list (the manifest repeats it).
PHASES = [
    "reach",  # move straight to the target (reach)
    "reach_above",  # move above the object, aligned in the table plane
    "descend",  # lower onto the object / handle
    "grasp",  # close the fingers and wait for the grip
    "carry",  # move the held object toward the goal
    "push",  # push the object / drawer toward the goal
    "pull",  # pull a handle (door, drawer)
    "press",  # press down (button)
    "rise",  # lift clear before moving on (drawer-close)
    "insert",  # slide the held peg into the hole
    "slide",  # slide a window sideways
    "done",  # the task has succeeded; the gripper settles
]
PHASE_INDEX = {name: i for i, name in enumerate(PHASES)}


def _xy(a: np.ndarray) -> np.ndarray:
    return np.asarray(a[:2], dtype=np.float64)


def _dist_xy(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(_xy(a) - _xy(b)))


# --- one function per policy: o_d is the policy's `_parse_obs(obs)` --------


def _phase_reach(o: dict) -> str:
    return "reach"


def _phase_push(o: dict) -> str:
    cur, puck = o["hand_pos"], o["puck_pos"] + np.array([-0.005, 0, 0])
    if _dist_xy(cur, puck) > 0.02:
        return "reach_above"
    if abs(cur[2] - puck[2]) > 0.04:
        return "descend"
    return "push"


def _phase_pick_place(o: dict) -> str:
    cur, puck = o["hand_pos"], o["puck_pos"] + np.array([-0.005, 0, 0])
    if _dist_xy(cur, puck) > 0.02:
        return "reach_above"
    if abs(cur[2] - puck[2]) > 0.05 and puck[-1] < 0.04:
        return "descend"
    if o["gripper_distance_apart"] > 0.73:
        return "grasp"
    return "carry"


def _phase_door_open(o: dict) -> str:
    cur, door = o["hand_pos"], o["door_pos"].copy()
    door[0] -= 0.05
    if _dist_xy(cur, door) > 0.12:
        return "reach_above"
    if abs(cur[2] - door[2]) > 0.04:
        return "descend"
    return "pull"


def _phase_drawer_open(o: dict) -> str:
    cur, drwr = o["hand_pos"], o["drwr_pos"] + np.array([0.0, 0.0, -0.02])
    if _dist_xy(cur, drwr) > 0.06:
        return "reach_above"
    if abs(cur[2] - drwr[2]) > 0.04:
        return "descend"
    return "pull"


def _phase_drawer_close(o: dict) -> str:
    cur, drwr = o["hand_pos"], o["drwr_pos"] + np.array([0.0, 0.0, -0.02])
    if cur[1] > drwr[1]:
        if cur[2] < drwr[2] + 0.23:
            return "rise"
        return "reach_above"
    if abs(cur[2] - drwr[2]) > 0.04:
        return "descend"
    return "push"


def _phase_button_press_topdown(o: dict) -> str:
    if _dist_xy(o["hand_pos"], o["button_pos"]) > 0.04:
        return "reach_above"
    return "press"


def _phase_peg_insert_side(o: dict) -> str:
    cur, peg = o["hand_pos"], o["peg_pos"]
    hole = np.array([-0.35, o["goal_pos"][1], 0.16])
    if _dist_xy(cur, peg) > 0.04:
        return "reach_above"
    if abs(cur[2] - peg[2]) > 0.025:
        return "descend"
    if np.linalg.norm(peg[1:] - hole[1:]) > 0.03:
        return "carry"
    return "insert"


def _window_phase(o: dict, dx: float) -> str:
    cur, wndw = o["hand_pos"], o["wndw_pos"] + np.array([dx, -0.03, -0.08])
    if _dist_xy(cur, wndw) > 0.04:
        return "reach_above"
    if abs(cur[2] - wndw[2]) > 0.02:
        return "descend"
    return "slide"


def _phase_window_open(o: dict) -> str:
    return _window_phase(o, -0.03)


def _phase_window_close(o: dict) -> str:
    return _window_phase(o, +0.03)


@dataclass(frozen=True)
class TaskSpec:
    """One MT10 task as the dataset describes it."""

    #: MT10 name without the version suffix, e.g. "pick-place".
    name: str
    #: Natural-language instructions; the first is canonical, the rest are
    #: paraphrases. An episode's prompt is one of them, picked by its seed.
    instructions: list[str]
    #: Phases the expert goes through, in order (a subset of PHASES).
    phases: list[str]
    #: Narration sentence for each phase, egocentric-narration style.
    narrations: dict[str, str]
    #: The policy-branch reader for this task.
    phase_of: Callable[[dict], str] = field(repr=False)

    @property
    def env_name(self) -> str:
        return f"{self.name}-v3-goal-observable"

    @property
    def policy_name(self) -> str:
        return f"{self.name}-v3"


TASKS: list[TaskSpec] = [
    TaskSpec(
        "reach",
        [
            "reach for the goal position",
            "move the gripper to the target",
            "bring the hand to the goal point",
            "reach toward the target location",
        ],
        ["reach", "done"],
        {
            "reach": "the gripper reaches toward the goal point",
            "done": "the gripper holds still at the goal point",
        },
        _phase_reach,
    ),
    TaskSpec(
        "push",
        [
            "push the puck to the goal",
            "slide the puck over to the target",
            "push the puck across the table to the goal",
            "nudge the puck to the goal position",
        ],
        ["reach_above", "descend", "push", "done"],
        {
            "reach_above": "the gripper moves above the red puck",
            "descend": "the gripper lowers down behind the red puck",
            "push": "the gripper pushes the puck toward the goal",
            "done": "the gripper stops with the puck at the goal",
        },
        _phase_push,
    ),
    TaskSpec(
        "pick-place",
        [
            "pick up the puck and place it at the goal",
            "grab the puck and put it on the target",
            "lift the puck and move it to the goal",
            "pick the puck up and set it down at the target",
        ],
        ["reach_above", "descend", "grasp", "carry", "done"],
        {
            "reach_above": "the gripper moves above the red puck",
            "descend": "the gripper lowers onto the red puck",
            "grasp": "the gripper closes its fingers on the puck",
            "carry": "the gripper carries the puck to the goal",
            "done": "the gripper holds the puck at the goal",
        },
        _phase_pick_place,
    ),
    TaskSpec(
        "door-open",
        [
            "open the door",
            "swing the door open",
            "pull the door handle to open the door",
            "open the door by its handle",
        ],
        ["reach_above", "descend", "pull", "done"],
        {
            "reach_above": "the gripper moves above the door handle",
            "descend": "the gripper lowers down beside the door handle",
            "pull": "the gripper pulls the door open by its handle",
            "done": "the gripper lets the door rest open",
        },
        _phase_door_open,
    ),
    TaskSpec(
        "drawer-open",
        [
            "open the drawer",
            "pull the drawer out",
            "pull the drawer open by its handle",
            "slide the drawer open",
        ],
        ["reach_above", "descend", "pull", "done"],
        {
            "reach_above": "the gripper moves above the drawer handle",
            "descend": "the gripper lowers onto the drawer handle",
            "pull": "the gripper pulls the drawer open",
            "done": "the gripper rests with the drawer open",
        },
        _phase_drawer_open,
    ),
    TaskSpec(
        "drawer-close",
        [
            "close the drawer",
            "push the drawer shut",
            "slide the drawer closed",
            "push the open drawer back in",
        ],
        ["rise", "reach_above", "descend", "push", "done"],
        {
            "rise": "the gripper rises above the drawer",
            "reach_above": "the gripper moves over the front of the drawer",
            "descend": "the gripper lowers in front of the drawer handle",
            "push": "the gripper pushes the drawer closed",
            "done": "the gripper rests with the drawer shut",
        },
        _phase_drawer_close,
    ),
    TaskSpec(
        "button-press-topdown",
        [
            "press the button from the top",
            "push the button down",
            "press down on the button",
            "hit the button from above",
        ],
        ["reach_above", "press", "done"],
        {
            "reach_above": "the gripper moves above the red button",
            "press": "the gripper presses the button down",
            "done": "the gripper holds the button pressed",
        },
        _phase_button_press_topdown,
    ),
    TaskSpec(
        "peg-insert-side",
        [
            "insert the peg into the hole from the side",
            "pick up the peg and push it into the hole",
            "grab the peg and slide it sideways into the hole",
            "put the peg into the side hole",
        ],
        ["reach_above", "descend", "carry", "insert", "done"],
        {
            "reach_above": "the gripper moves above the green peg",
            "descend": "the gripper lowers onto the peg and grips it",
            "carry": "the gripper carries the peg in front of the hole",
            "insert": "the gripper slides the peg into the hole",
            "done": "the gripper holds the peg in the hole",
        },
        _phase_peg_insert_side,
    ),
    TaskSpec(
        "window-open",
        [
            "open the window",
            "slide the window open",
            "push the window sideways to open it",
            "slide the window pane open",
        ],
        ["reach_above", "descend", "slide", "done"],
        {
            "reach_above": "the gripper moves above the window handle",
            "descend": "the gripper lowers beside the window handle",
            "slide": "the gripper slides the window open",
            "done": "the gripper rests with the window open",
        },
        _phase_window_open,
    ),
    TaskSpec(
        "window-close",
        [
            "close the window",
            "slide the window shut",
            "push the window sideways to close it",
            "slide the window pane closed",
        ],
        ["reach_above", "descend", "slide", "done"],
        {
            "reach_above": "the gripper moves above the window handle",
            "descend": "the gripper lowers beside the window handle",
            "slide": "the gripper slides the window closed",
            "done": "the gripper rests with the window shut",
        },
        _phase_window_close,
    ),
]

TASK_BY_NAME = {t.name: t for t in TASKS}

for _t in TASKS:
    assert set(_t.phases) <= set(PHASES), _t.name
    assert set(_t.narrations) == set(_t.phases), _t.name
