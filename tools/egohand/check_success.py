#!/usr/bin/env python3
"""Scripted success of every ego-hand task on a range of seeds, rendering off.

    python tools/egohand/check_success.py [--tasks all] [--seeds 0:40]

Runs each episode as generation does (same layouts, scripts, labels and success
test) but leaves the frames black, and prints per task the successes, which layout
attempts were used, the frames per episode and the failures (seed and last phase).
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from handgen.episode import EpisodeConfig, EpisodeRunner  # noqa: E402
from handgen.tasks import PHASES, TASK_BY_NAME, TASKS  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all")
    p.add_argument("--seeds", default="0:40", help="start:end")
    a = p.parse_args()
    tasks = [t.name for t in TASKS] if a.tasks == "all" else a.tasks.split(",")
    s0, s1 = (int(x) for x in a.seeds.split(":"))
    total = ok_all = 0
    for name in tasks:
        r = EpisodeRunner(TASK_BY_NAME[name], render=False)
        ok, attempts, frames, fails, t0 = 0, collections.Counter(), [], [], time.time()
        for seed in range(s0, s1):
            try:
                ep = r.run(seed, EpisodeConfig())
            except Exception as e:  # a seed with no valid layout counts as a failure
                fails.append((seed, f"error: {e}"))
                continue
            ok += ep.success
            attempts[ep.attempt] += 1
            frames.append(ep.n_frames)
            if not ep.success:
                fails.append((seed, PHASES[ep.phase[-1]]))
        total += s1 - s0
        ok_all += ok
        print(f"{name:14s} success {ok}/{s1 - s0} attempts {dict(sorted(attempts.items()))} "
              f"frames/ep {np.mean(frames) if frames else 0:.1f} {time.time() - t0:.1f}s fails {fails[:8]}", flush=True)
    print(f"all: {ok_all}/{total} episodes succeeded")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)
