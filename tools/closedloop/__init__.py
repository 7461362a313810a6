"""Ego-PM as a policy: closed-loop episodes on Meta-World's MT10 tasks.

At every state (every `STRIDE` environment steps, the dataset's window
stride) a policy sees what Stage I sees in the dataset: the last two frames
(the dataset's camera and rendering), the instruction and the past gripper
boxes and robot states; it predicts the next state, and a proportional
controller (`control.py`) drives the arm toward the predicted end-effector
position and gripper opening until the task succeeds or 500 steps pass.

    python -m tools.closedloop --policy student --episodes 15 --out DIR
    python -m tools.closedloop --domain ego-hand ...   # the ego-hand tasks, the right wrist driven (egohand.py)

(`python -m tools.closedloop --help`; the table and strips: docs/RESULTS.md,
"Closed loop").
"""

import sys
from pathlib import Path

_TOOLS = Path(__file__).resolve().parents[1]
for p in (_TOOLS, _TOOLS / "metaworld", _TOOLS / "egohand"):  # episodes (shared), mwgen, handgen (the datasets' scenes)
    if str(p) not in sys.path:
        sys.path.append(str(p))

#: Environment steps between two states (the dataset's window stride: `WindowSpec::stride_steps`).
STRIDE = 8
#: Environment steps before an episode counts as failed (Meta-World's `max_path_length`).
MAX_STEPS = 500
