"""Contact strips: for each task a success and a failure, a frame every few
states with the actual gripper box (green; ego-hand: the right hand's, the
left hand's in cyan) and the one predicted for that state at the state
before (magenta), and the narration predicted there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

CELL = 128
COLUMNS = 8
LABEL = 14
TEXT = 22


def _box(d: ImageDraw.ImageDraw, b, x0: int, colour) -> None:
    if b is None:
        return
    b = np.asarray(b) * CELL
    # a model's box may come with its corners swapped (the blind model's): drawn as the rectangle they span
    (l, r), (t, u) = sorted((b[0], b[2])), sorted((b[1], b[3]))
    d.rectangle([x0 + l, LABEL + t, x0 + r, LABEL + u], outline=colour, width=2)


def row(result: dict, trace) -> Image.Image:
    n = len(trace.frames)
    pick = sorted({round(i * (n - 1) / max(COLUMNS - 1, 1)) for i in range(min(COLUMNS, n))})
    img = Image.new("RGB", (COLUMNS * CELL, LABEL + CELL + TEXT), "white")
    d = ImageDraw.Draw(img)
    verdict = f"success at step {result['success_step']}" if result["success"] else f"failure ({result['steps']} steps)"
    d.text((2, 1), f"{result['task']}  seed {result['seed']}  \"{result['prompt']}\"  {verdict}", fill="black")
    for c, i in enumerate(pick):
        x0 = c * CELL
        img.paste(Image.fromarray(trace.frames[i]).resize((CELL, CELL), Image.NEAREST), (x0, LABEL))
        _box(d, trace.boxes[i], x0, (0, 200, 0))
        for b in (trace.others[i] if trace.others else ()):
            _box(d, b, x0, (0, 200, 230))
        _box(d, trace.predicted[i], x0, (230, 0, 230))
        d.text((x0 + 2, LABEL + 2), f"step {trace.steps[i]}", fill="white")
        words = trace.narrations[i].split()
        d.text((x0 + 2, LABEL + CELL + 1), " ".join(words[:4]), fill="black")
        d.text((x0 + 2, LABEL + CELL + 11), " ".join(words[4:8]), fill="black")
    return img


def draw(traces: dict, tasks: list[str], out: Path) -> None:
    """traces: (task, seed) -> (result, Trace); one success and one failure
    per task (the lowest seeds), where the run has them."""
    rows = []
    for t in tasks:
        mine = sorted((k for k in traces if k[0] == t), key=lambda k: k[1])
        for want in (True, False):
            k = next((k for k in mine if traces[k][0]["success"] == want), None)
            if k is not None:
                rows.append(row(*traces[k]))
    if not rows:
        return
    sheet = Image.new("RGB", (rows[0].width, sum(r.height for r in rows)), "white")
    y = 0
    for r in rows:
        sheet.paste(r, (0, y))
        y += r.height
    sheet.save(out)
