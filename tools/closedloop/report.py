"""The closed loop's per-task table of several runs side by side.

    python -m tools.closedloop.report DIR [RUN ...]

RUN names a run's JSONL in DIR without the extension (default: every
`*-test.jsonl` there, the expert first). Prints a markdown table: success
per task and policy, the mean over tasks, and the tasks each beats the
blind model on.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mwgen.tasks import TASKS  # noqa: F401  (the package puts mwgen on the path)

import tools.closedloop  # noqa: F401

ORDER = ["expert", "student", "teacher", "blind", "constant-velocity"]


def load(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__)
        return 2
    d = Path(argv[0])
    names = argv[1:] or sorted((p.stem for p in d.glob("*-test.jsonl")),
                               key=lambda n: (next((i for i, o in enumerate(ORDER) if n.startswith(o + "-")), 99), n))
    runs = {n: load(d / f"{n}.jsonl") for n in names}
    tasks = [t.name for t in TASKS]
    rate = {n: {t: [r["success"] for r in rs if r["task"] == t] for t in tasks} for n, rs in runs.items()}
    blind = next((n for n in names if n.startswith("blind-")), None)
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
