"""The on-disk format: safetensors shards plus one JSON manifest.

A shard holds whole episodes of one task and one split. Its tensors are
indexed by frame (all episodes of the shard concatenated, `n` frames):

| tensor      | dtype | shape              | meaning                                          |
|-------------|-------|--------------------|--------------------------------------------------|
| rgb_64      | U8    | (n, 64, 64, 3)     | frame, 2x2 mean of rgb_128                       |
| rgb_128     | U8    | (n, 128, 128, 3)   | frame as rendered (absent if not in resolutions) |
| boxes       | F32   | (n, 2, 4)          | hand boxes, normalized xyxy; rows >= count are 0 |
| box_count   | U8    | (n,)               | boxes in use (0, 1 or 2)                         |
| ee_xyz      | F32   | (n, 3)             | end-effector position (`env.tcp_center`)        |
| gripper     | F32   | (n,)               | finger opening, obs[3]                           |
| action      | F32   | (n, 4)             | the expert's action taken from this frame        |
| phase       | U8    | (n,)               | index into the manifest's `phases`               |
| env_step    | I32   | (n,)               | environment step of the frame                    |

The header's `__metadata__` has one key, `egopm`, a JSON object with
`format_version`, `generator_version`, `split`, `task` and `episodes`: per
episode its id, domain, seed, instruction, success, first successful step,
`frame_start`/`n_frames` into the tensors above and one narration per frame.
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
from .tasks import TASK_BY_NAME

DOMAIN = "metaworld"
RESOLUTIONS = (64, 128)


def episode_id(split: str, task: str, seed: int) -> str:
    return f"{split}/{task}/{seed}"


def shard_bytes(split: str, task: str, episodes: list[Episode], resolutions=RESOLUTIONS) -> bytes:
    """Serialize episodes (all of `task`) into one shard's bytes."""
    if not episodes:
        raise ValueError("a shard needs at least one episode")
    spec = TASK_BY_NAME[task]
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
                "instruction": spec.instructions[ep.instruction_index],
                "success": ep.success,
                "first_success_step": ep.first_success_step,
                "env_steps": ep.env_steps,
                "frame_start": start,
                "n_frames": ep.n_frames,
                "narrations": ep.narrations,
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
