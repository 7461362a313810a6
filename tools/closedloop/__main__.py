"""Closed-loop success rate of a policy on MT10 episodes (see the package docs).

    python -m tools.closedloop --policy student --split test --episodes 15 --out DIR
    python -m tools.closedloop --domain ego-hand --policy student ...   # the hand tasks (egohand.py)

Episodes are those of the dataset's split (seeds SEED_BASE[split] + k, the
same initial scenes as the split's episodes), run in `--workers` processes
with progress and an ETA. Each finished episode is a line of
DIR/<policy>-<replan>-<split>.jsonl (ego-hand: DIR/ego-hand-<policy>-…),
so a rerun resumes; the per-task table
is printed and written beside it (.md), with a strip of a success and a
failure per task (.png) where `--strips`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import tools.closedloop  # noqa: E402,F401  (puts mwgen and episodes on the path)
from episodes.driver import SEED_BASE  # noqa: E402
from tools.closedloop.control import Gains  # noqa: E402
from tools.closedloop.workers import episode, init  # noqa: E402

POLICIES = ("student", "teacher", "blind", "constant-velocity", "expert", "expert-tracked")

def table(rows: list[dict], tasks: list[str]) -> str:
    lines = ["| task | episodes | success | mean steps (successes) |", "|---|---|---|---|"]
    rates = []
    for t in tasks:
        r = [x for x in rows if x["task"] == t]
        if not r:
            continue
        ok = [x for x in r if x["success"]]
        rates.append(len(ok) / len(r))
        steps = f"{sum(x['success_step'] for x in ok) / len(ok):.0f}" if ok else "-"
        lines.append(f"| {t} | {len(r)} | {100 * len(ok) / len(r):.0f}% | {steps} |")
    n_ok = sum(x["success"] for x in rows)
    lines.append(f"| **all** (mean of tasks) | {len(rows)} | **{100 * sum(rates) / max(len(rates), 1):.1f}%** "
                 f"({n_ok}/{len(rows)}) | |")
    return "\n".join(lines)


def task_names(domain: str) -> list[str]:
    if domain == "ego-hand":
        from handgen.tasks import TASKS
    else:
        from mwgen.tasks import TASKS
    return [t.name for t in TASKS]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domain", default="meta-world", choices=("meta-world", "ego-hand"),
                   help="Meta-World's MT10 arm (default) or the ego-hand tasks, the right wrist driven (egohand.py)")
    p.add_argument("--policy", default="student", choices=POLICIES)
    p.add_argument("--split", default="test", choices=sorted(SEED_BASE))
    p.add_argument("--episodes", type=int, default=15, help="episodes per task (default 15)")
    p.add_argument("--first", type=int, default=0, help="first episode index within the split (default 0)")
    p.add_argument("--tasks", default=None, help="comma-separated (default: every task of the domain)")
    p.add_argument("--replan", default="state", choices=("state", "step"),
                   help="predict at every state (every 8 steps; default) or at every environment step")
    p.add_argument("--kp", type=float, default=Gains.kp, help=f"the controller's position gain (default {Gains.kp:g}, chosen on val)")
    p.add_argument("--grip-close", type=float, default=Gains.grip_close,
                   help=f"close the gripper below this predicted opening (default {Gains.grip_close:g}, chosen on val)")
    p.add_argument("--blind", default=None, help="the blind model (default $EGOPM_CACHE/runs/blind-state/blind_state.pt; "
                   "ego-hand: …/runs/blind-egohand/blind_state.pt, `python -m tools.closedloop.blind --data EGOHAND --out …`)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--strips", action="store_true", help="also draw a success and a failure per task")
    p.add_argument("--out", type=Path, default=Path.home() / ".cache/egopm/closedloop")
    a = p.parse_args(argv)
    names = task_names(a.domain)
    if a.policy == "expert-tracked" and a.domain != "ego-hand":
        p.error("expert-tracked is the ego-hand script through the hand's controller: give --domain ego-hand")
    tasks = names if a.tasks is None else [t for t in a.tasks.split(",") if t]
    bad = [t for t in tasks if t not in names]
    if bad:
        p.error(f"unknown tasks {bad}; {a.domain} has {names}")
    if a.domain == "ego-hand" and a.blind is None and a.policy == "blind":
        from tools.closedloop.blind import default_path

        a.blind = str(default_path("ego-hand"))
    a.out.mkdir(parents=True, exist_ok=True)
    tag = ("ego-hand-" if a.domain == "ego-hand" else "") + f"{a.policy}-{a.replan}-{a.split}" + (
        "" if (a.kp, a.grip_close) == (Gains.kp, Gains.grip_close) else f"-kp{a.kp:g}-g{a.grip_close:g}")
    path = a.out / f"{tag}.jsonl"
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            done[(r["task"], r["seed"])] = r
    seeds = [SEED_BASE[a.split] + a.first + k for k in range(a.episodes)]
    want = [(t, s) for s in seeds for t in tasks]  # seed by seed: a stopped run has covered every task alike
    jobs = [(t, s, a.strips) for t, s in want if (t, s) not in done]
    print(f"{a.policy} ({a.replan} replanning, kp {a.kp:g}): {len(want)} episodes of {a.split}, {len(done)} done before, "
          f"{len(jobs)} to run in {a.workers} processes", flush=True)
    traces: dict = {}
    t0 = time.time()
    if jobs:
        ctx = mp.get_context("spawn")
        with ctx.Pool(a.workers, initializer=init, initargs=(a.policy, a.blind, a.kp, a.grip_close, a.replan, a.domain)) as pool, \
                open(path, "a") as f:
            for i, r in enumerate(pool.imap_unordered(episode, jobs), 1):
                tr = r.pop("trace", None)
                if tr is not None:
                    traces[(r["task"], r["seed"])] = (r, tr)
                f.write(json.dumps(r) + "\n")
                f.flush()
                done[(r["task"], r["seed"])] = r
                el = time.time() - t0
                print(f"[{i}/{len(jobs)}] {r['task']} {r['seed']}: {'success' if r['success'] else 'failure'} "
                      f"in {r['steps']} steps ({r['seconds']:.1f} s); elapsed {el:.0f} s, eta {el / i * (len(jobs) - i):.0f} s",
                      flush=True)
    rows = sorted((done[k] for k in want if k in done), key=lambda r: (tasks.index(r["task"]), r["seed"]))
    md = table(rows, tasks)
    print(md)
    (a.out / f"{tag}.md").write_text(f"`python -m tools.closedloop {' '.join(argv)}`\n\n{md}\n")
    if a.strips and traces:
        from tools.closedloop.strips import draw

        out = a.out / f"{tag}.png"
        draw(traces, tasks, out)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
