"""The closed loop's per-task table of several runs side by side.

    python -m tools.closedloop.report DIR [RUN ...]

RUN names a run's JSONL in DIR without the extension (default: every
`*-test.jsonl` there, the expert first). Prints a markdown table: success
per task and policy, the mean over tasks, and the tasks each beats the
blind model on. Runs of the ego-hand domain (`ego-hand-…`) are tabled over
its tasks, the others over MT10's; give one domain's runs at a time.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import tools.closedloop  # noqa: F401  (puts mwgen and handgen on the path)

ORDER = ["expert", "expert-tracked", "student", "teacher", "blind", "constant-velocity"]
EGO = "ego-hand-"


def policy_of(name: str) -> str:
    return name.removeprefix(EGO)


def rank(name: str) -> tuple:
    p = policy_of(name)
    return (max((i for i, o in enumerate(ORDER) if p.startswith(o + "-")), default=99), name)


def load(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__)
        return 2
    d = Path(argv[0])
    names = argv[1:] or sorted((p.stem for p in d.glob("*-test.jsonl")), key=rank)
    ego = {n.startswith(EGO) for n in names}
    if len(ego) > 1:
        print("give the runs of one domain at a time (ego-hand-… or the Meta-World ones)", file=sys.stderr)
        return 2
    if True in ego:
        from handgen.tasks import TASKS
    else:
        from mwgen.tasks import TASKS
    runs = {n: load(d / f"{n}.jsonl") for n in names}
    tasks = [t.name for t in TASKS]
    rate = {n: {t: [r["success"] for r in rs if r["task"] == t] for t in tasks} for n, rs in runs.items()}
    blind = next((n for n in names if policy_of(n).startswith("blind-")), None)
    print("| task | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for t in tasks:
        cells = [f"{100 * sum(v) / len(v):.0f}% ({len(v)})" if (v := rate[n][t]) else "-" for n in names]
        print(f"| {t} | " + " | ".join(cells) + " |")
    means = []
    for n in names:
        rs = [sum(v) / len(v) for v in rate[n].values() if v]
        means.append(f"**{100 * sum(rs) / max(len(rs), 1):.1f}%**")
    print("| **mean of tasks** | " + " | ".join(means) + " |")
    if blind:
        def better(n):
            return sum(1 for t in tasks if rate[n][t] and rate[blind][t] and
                       sum(rate[n][t]) / len(rate[n][t]) > sum(rate[blind][t]) / len(rate[blind][t]))
        print("| tasks above the blind model | " + " | ".join(str(better(n)) if n != blind else "-" for n in names) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
