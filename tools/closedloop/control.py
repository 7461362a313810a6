"""The controller that turns a predicted state into Meta-World actions.

A predicted state is the end-effector position (`env.tcp_center`, metres)
and the gripper opening (`obs[3]`: 1 open, about 0.3 closed on nothing)
`STRIDE` steps ahead. Each environment step the arm is driven toward it:

    a_xyz = clip(KP · (target_xyz − tcp_center), −1, 1)
    a_grip = +1 (close) if target_opening < GRIP_CLOSE else −1 (open)

Meta-World moves the mocap by a_xyz / 100 metres a step, so KP = 25 closes
a quarter of the gap a step (90% of it over the 8 steps to the next
state); the experts themselves use proportional gains of 10 to 25 and the
same clipping. Both gains were chosen on val (the shipped student, 5
episodes a task, `python -m tools.closedloop --split val --episodes 5 --kp K
--grip-close G`): KP 5 / 10 / 25 / 50 gave 50 / 60 / 66 / 66% success (the
smaller of the tied), GRIP_CLOSE 0.7 / 0.85 / 0.95 at KP 25 gave 64 / 66 / 66%
(the middle one: between the open gripper, 1.0, and one a step into a
close, below 0.9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Gains:
    kp: float = 25.0
    grip_close: float = 0.85

    def action(self, target: np.ndarray, tcp: np.ndarray) -> np.ndarray:
        """target (4,): xyz and opening; tcp (3,) -> the action (4,), clipped to [-1, 1]."""
        a = np.empty(4, np.float32)
        a[:3] = np.clip(self.kp * (np.asarray(target[:3], np.float64) - tcp), -1.0, 1.0)
        a[3] = 1.0 if target[3] < self.grip_close else -1.0
        return a
