"""The best of several runs by a figure their evaluations give on the val
split (choose on val): the run whose `eval.json` has the highest KEY, its
FILE copied to OUT with an `eval.json` naming every candidate's figure.

    python -m train.pick --key best_iou_mean --file stage1.safetensors --out DIR RUN [RUN ...]

The recipe's joint chain picks its Stage I this way: the head round with
and without the input actions (`train.model.stage1.head [--with-actions]`),
scored on the same val windows.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path


def figure(run: Path, key: str) -> float:
    p = run / "eval.json"
    if not p.exists():
        raise SystemExit(f"{run}: no eval.json (run it first)")
    v = json.loads(p.read_text())
    for part in key.split("."):
        if not isinstance(v, dict) or part not in v:
            raise SystemExit(f"{p}: no {key!r}")
        v = v[part]
    if not isinstance(v, (int, float)):
        raise SystemExit(f"{p}: {key!r} is {v!r}, not a number")
    return float(v)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="the candidates' run folders")
    p.add_argument("--key", required=True, help="the figure in each run's eval.json (a.b for nested); higher wins")
    p.add_argument("--file", required=True, help="the file of the winning run to copy")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    scores = [(figure(r, a.key), i, r) for i, r in enumerate(a.runs)]
    for r in a.runs:
        if not (r / a.file).exists():
            raise SystemExit(f"{r}: no {a.file}")
    best, _, run = max(scores, key=lambda s: (s[0], -s[1]))  # a tie goes to the first named
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "eval.json").write_text(json.dumps({"key": a.key, "chosen": str(run), a.key: best,
                                                 "candidates": {str(r): s for s, _, r in scores}}, indent=1) + "\n")
    shutil.copyfile(run / a.file, a.out / (a.file + ".part"))  # the file last: its presence means done
    (a.out / (a.file + ".part")).replace(a.out / a.file)
    print(f"{a.key}: " + ", ".join(f"{r.name} {s:.4f}" for s, _, r in scores) + f"; chosen {run.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
