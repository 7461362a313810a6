#!/usr/bin/env python3
"""Contact sheets of generated ego-hand episodes: frames tiled with the hand boxes drawn
(right hand yellow, left hand magenta), each captioned with its step and phase, and the
episode's instruction and narrations listed underneath.

    python tools/egohand/sheet.py --data DIR --episode test/pick-place/200000 --out sheet.png
    python tools/egohand/sheet.py --data DIR --per-task --split test --out-dir docs/images

`--per-task` writes egohand-<task>.png for every task (its first `--episodes` episodes of the
split). Frames are shown at `--size` (64 or 128) and the PNG is stored with a 256-colour
palette to stay small.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from generate import default_data_dir  # noqa: E402
from handgen.reader import episodes  # noqa: E402

COLOURS = [(255, 230, 0), (255, 0, 255)]


def draw_episode(m, t, ep, size: int, cols: int, scale: int = 1) -> Image.Image:
    f0, n = ep["frame_start"], ep["n_frames"]
    idx = np.unique(np.linspace(0, n - 1, min(n, cols)).round().astype(int))
    key = f"rgb_{size}" if f"rgb_{size}" in t else "rgb_64"
    S = t[key].shape[1] * scale
    cap = 12
    # narration lines: one per distinct consecutive narration among the shown frames
    narr, last = [], None
    for i in idx:
        s = ep["narrations"][i]
        if s != last:
            narr.append(f"t={int(t['env_step'][f0 + i])}: {s}")
            last = s
    lines = [f"{ep['id']}  \"{ep['instruction']}\"  success={ep['success']}"]
    width_chars = max(40, cols * S // 6)
    for s in narr:
        lines += textwrap.wrap(s, width_chars)
    H = S + cap + 12 * len(lines) + 4
    im = Image.new("RGB", (cols * S, H), (16, 16, 16))
    d = ImageDraw.Draw(im)
    for j, i in enumerate(idx):
        x = j * S
        frame = Image.fromarray(t[key][f0 + i])
        if scale > 1:
            frame = frame.resize((S, S), Image.NEAREST)
        im.paste(frame, (x, 0))
        for b in range(int(t["box_count"][f0 + i])):
            bb = t["boxes"][f0 + i, b] * S
            d.rectangle([x + bb[0], bb[1], x + bb[2] - 1, bb[3] - 1], outline=COLOURS[b])
        ph = m["phases"][int(t["phase"][f0 + i])]
        d.text((x + 2, S + 1), f"{int(t['env_step'][f0 + i])} {ph}", fill=(230, 230, 230))
    for k, s in enumerate(lines):
        d.text((3, S + cap + 2 + 12 * k), s, fill=(200, 200, 200) if k else (255, 255, 255))
    return im


def stack(images) -> Image.Image:
    W = max(i.width for i in images)
    out = Image.new("RGB", (W, sum(i.height for i in images) + 2 * (len(images) - 1)), (60, 60, 60))
    y = 0
    for i in images:
        out.paste(i, (0, y))
        y += i.height + 2
    return out


def save_small(im: Image.Image, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    im.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--episode", help="an episode id, split/task/seed")
    p.add_argument("--per-task", action="store_true")
    p.add_argument("--split", default="test")
    p.add_argument("--episodes", type=int, default=2, help="episodes per task sheet")
    p.add_argument("--cols", type=int, default=8)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--scale", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("sheet.png"))
    p.add_argument("--out-dir", type=Path, default=Path("."))
    a = p.parse_args(argv)
    data = a.data or default_data_dir()
    if a.episode:
        split = a.episode.split("/")[0]
        for m, info, t, ep in episodes(data, split):
            if ep["id"] == a.episode:
                save_small(draw_episode(m, t, ep, a.size, a.cols, a.scale), a.out)
                print(a.out)
                return 0
        print(f"no episode {a.episode}", file=sys.stderr)
        return 1
    if a.per_task:
        by_task: dict = {}
        for m, info, t, ep in episodes(data, a.split):
            lst = by_task.setdefault(ep["task"], [])
            if len(lst) < a.episodes:
                lst.append(draw_episode(m, t, ep, a.size, a.cols, a.scale))
        for task, ims in by_task.items():
            path = a.out_dir / f"egohand-{task}.png"
            save_small(stack(ims), path)
            print(f"{path} ({path.stat().st_size // 1024} KB)")
        return 0
    p.error("give --episode or --per-task")
    return 2


if __name__ == "__main__":
    sys.exit(main())
