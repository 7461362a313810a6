"""Writes a joint dataset: a directory whose manifest names other dataset
directories (the domains: Meta-World, ego-hand) and reads as their union
(`train.data.Dataset`), so every trainer trains one model on both.

    python -m train.data.joint --out ~/.cache/egopm/data-joint ~/.cache/egopm/data-metaworld ~/.cache/egopm/data-egohand

Nothing is copied: the parts stay where they are (paths relative to --out).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from train.data import FORMAT_VERSION, Dataset


def write(out: Path, parts: list[Path]) -> Dataset:
    out.mkdir(parents=True, exist_ok=True)
    rel = [os.path.relpath(Path(p).resolve(), out.resolve()) for p in parts]
    manifest = {"format": "egopm-episodes", "format_version": FORMAT_VERSION, "parts": rel}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return Dataset(out)  # checks that the parts join


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("parts", type=Path, nargs="+", help="the datasets to join (two or more)")
    a = p.parse_args(argv)
    if len(a.parts) < 2:
        raise SystemExit("give two or more datasets to join")
    ds = write(a.out, a.parts)
    m = ds.manifest
    print(f"wrote {a.out / 'manifest.json'}: {' + '.join(m['domains'])}, {len(m['tasks'])} tasks, "
          + ", ".join(f"{k} {v['episodes']} episodes / {v['frames']} frames" for k, v in sorted(m["counts"].items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
