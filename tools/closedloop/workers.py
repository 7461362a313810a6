"""The closed loop's worker processes: each builds its policy once and an
environment per task, then runs the episodes it is handed."""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_worker: dict = {}


def init(policy: str, blind: str | None, kp: float, grip_close: float, replan: str, domain: str = "meta-world") -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
    import torch

    torch.set_num_threads(1)
    from tools.closedloop.control import Gains
    from tools.closedloop.policies import make

    if policy == "expert-tracked":
        from tools.closedloop.egohand import TrackScript

        _worker["policy"] = TrackScript()
    else:
        _worker["policy"] = None if policy == "expert" else make(policy, ROOT, Path(blind) if blind else None)
    _worker["gains"] = Gains(kp, grip_close)
    _worker["replan"] = replan
    _worker["domain"] = domain
    _worker["runners"] = {}


def episode(job):
    task, seed, trace = job
    runners = _worker["runners"]
    if _worker["domain"] == "ego-hand":
        from tools.closedloop.egohand import HandEpisode

        if task not in runners:
            runners[task] = HandEpisode(task)
        t = time.time()
        out = runners[task].run(seed, _worker["policy"], _worker["gains"], _worker["replan"], trace=trace)
        out["seconds"] = time.time() - t
        return out
    from mwgen.episode import TaskRunner
    from mwgen.tasks import TASK_BY_NAME
    from tools.closedloop.episode import run

    if task not in runners:
        runners[task] = TaskRunner(TASK_BY_NAME[task])
    t = time.time()
    out = run(runners[task], seed, _worker["policy"], _worker["gains"], _worker["replan"], trace=trace)
    out["seconds"] = time.time() - t
    return out


