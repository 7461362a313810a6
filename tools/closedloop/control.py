"""The controller that turns a predicted state into Meta-World actions.

A predicted state is the end-effector position (`env.tcp_center`, metres)
and the gripper opening (`obs[3]`: 1 open, about 0.3 closed on nothing)
`STRIDE` steps ahead. Each environment step the arm is driven toward it:

    a_xyz = clip(KP · (target_xyz − tcp_center), −1, 1)
    a_grip = +1 (close) if target_opening < GRIP_CLOSE else −1 (open)

Meta-World moves the mocap by a_xyz / 100 metres a step, so KP = 10 closes
a tenth of the gap a step (57% of it over the 8 steps to the next state);
the experts themselves use proportional gains of 10 to 25 and the same
clipping. The gains are chosen on val episodes (`python -m tools.closedloop
--split val --kp …`); GRIP_CLOSE sits between the open gripper (1.0) and a
closing one (below 0.9 one step into a close).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Gains:
    kp: float = 10.0
    grip_close: float = 0.85

    def action(self, target: np.ndarray, tcp: np.ndarray) -> np.ndarray:
        """target (4,): xyz and opening; tcp (3,) -> the action (4,), clipped to [-1, 1]."""
        a = np.empty(4, np.float32)
        a[:3] = np.clip(self.kp * (np.asarray(target[:3], np.float64) - tcp), -1.0, 1.0)
        a[3] = 1.0 if target[3] < self.grip_close else -1.0
        return a
