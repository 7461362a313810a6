"""Writes the window fixture the Rust tests compare against:

    python -m train.data [--data assets/episodes] [--fixtures crate/tests/fixtures/subset_windows.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from train import ROOT
from train.data import Dataset


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Write the window fixture the Rust tests compare against.")
    p.add_argument("--data", type=Path, default=ROOT / "assets/episodes")
    p.add_argument("--fixtures", type=Path, default=ROOT / "crate/tests/fixtures/subset_windows.json")
    a = p.parse_args(argv)
    ds = Dataset(a.data)
    fx = {}
    for stride, mask in [(8, "when_missing"), (16, "when_missing"), (8, "always")]:
        ws = ds.windows(None, stride, mask)
        fx[f"stride{stride}_{mask}"] = [[w.shard, w.episode, *(-1 if f is None else f for f in w.frames)] for w in ws]
    a.fixtures.parent.mkdir(parents=True, exist_ok=True)
    a.fixtures.write_text(json.dumps(fx, separators=(",", ":")) + "\n")
    print(f"{a.fixtures}: " + ", ".join(f"{k} {len(v)}" for k, v in fx.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
