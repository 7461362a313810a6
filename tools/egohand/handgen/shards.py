"""The on-disk format: the same safetensors shards and manifest as tools/metaworld.

A shard holds whole episodes of one task and one split, tensors indexed by
frame (all episodes of the shard concatenated, `n` frames):

| tensor      | dtype | shape              | meaning here                                              |
|-------------|-------|--------------------|-----------------------------------------------------------|
| rgb_64      | U8    | (n, 64, 64, 3)     | frame, 2x2 mean of rgb_128                                |
| rgb_128     | U8    | (n, 128, 128, 3)   | frame as rendered (absent if not in resolutions)          |
| boxes       | F32   | (n, 2, 4)          | hand boxes, normalized xyxy: row 0 right hand, 1 left     |
| box_count   | U8    | (n,)               | 1 (right hand) or 2 (right and left); rows >= count are 0 |
| ee_xyz      | F32   | (n, 3)             | right wrist position, world frame (m)                     |
| gripper     | F32   | (n,)               | right hand grasp state: 0 open hand .. 1 fist             |
| action      | F32   | (n, 4)             | right wrist motion this step / 0.01 m (clipped to [-1, 1]) and the grasp command (2 * target grasp state - 1) |
| phase       | U8    | (n,)               | index into the manifest's `phases`                        |
| env_step    | I32   | (n,)               | environment step of the frame (40 steps per second)       |

The header's `__metadata__` has one key, `egopm`, a JSON object with
`format_version`, `generator_version`, `split`, `task` and `episodes`: per
episode the keys tools/metaworld writes (id, domain "ego-hand", seed,
instruction, success, first successful step, `frame_start`/`n_frames`,
one narration per frame) plus `hands` (the box slots in use, in order),
`words` (what the templates were filled with) and `attempt` (which layout of
the seed was used).
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
from safetensors.numpy import save

from . import FORMAT_VERSION, GENERATOR_VERSION
from .episode import MAX_BOXES, Episode

DOMAIN = "ego-hand"
RESOLUTIONS = (64, 128)


def episode_id(split: str, task: str, seed: int) -> str:
    return f"{split}/{task}/{seed}"


def shard_bytes(split: str, task: str, episodes: list[Episode], resolutions=RESOLUTIONS) -> bytes:
    """Serialize episodes (all of `task`) into one shard's bytes."""
    if not episodes:
        raise ValueError("a shard needs at least one episode")
    metas, start = [], 0
    for ep in episodes:
        if ep.task != task:
            raise ValueError(f"episode of {ep.task!r} in a {task!r} shard")
        metas.append(
            {
                "id": episode_id(split, task, ep.seed),
                "domain": DOMAIN,
                "task": task,
                "seed": ep.seed,
                "instruction_index": ep.instruction_index,
                "instruction": ep.instruction,
                "success": ep.success,
                "first_success_step": ep.first_success_step,
                "env_steps": ep.env_steps,
                "frame_start": start,
                "n_frames": ep.n_frames,
                "narrations": ep.narrations,
                "hands": list(ep.hands),
                "words": ep.words,
                "attempt": ep.attempt,
            }
        )
        start += ep.n_frames

    def cat(name: str) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate([getattr(e, name) for e in episodes]))

    tensors = {
        "boxes": cat("boxes"),
        "box_count": cat("box_count"),
        "ee_xyz": cat("ee_xyz"),
        "gripper": cat("gripper"),
        "action": cat("action"),
        "phase": cat("phase"),
        "env_step": cat("env_step"),
    }
    for r in resolutions:
        tensors[f"rgb_{r}"] = cat(f"rgb_{r}")
    assert tensors["boxes"].shape[1:] == (MAX_BOXES, 4)
    meta = {
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "split": split,
        "task": task,
        "episodes": metas,
    }
    return save(tensors, metadata={"egopm": json.dumps(meta, separators=(",", ":"))})


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def read_header(path: Path) -> tuple[dict, dict]:
    """(tensor table, egopm metadata) from a shard's header, without reading tensors."""
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise ValueError(f"{path}: too short for a safetensors header")
        (n,) = struct.unpack("<Q", raw)
        header = json.loads(f.read(n))
    meta = json.loads(header.pop("__metadata__")["egopm"])
    return header, meta
