"""The on-disk format every generator writes: safetensors shards plus one
JSON manifest (docs/DATA.md). A shard holds whole episodes of one task and
one split, its tensors indexed by frame (all episodes concatenated):
rgb_64, rgb_128 (absent if not in the resolutions), boxes (n, 2, 4),
box_count, ee_xyz, gripper, action, phase, env_step; what each means in a
domain is that generator's `shards` docstring. The header's
`__metadata__` has one key, `egopm`, a JSON object with `format_version`,
`generator_version`, `split`, `task` and `episodes` (per episode its id,
domain, seed, instruction, success, first successful step,
`frame_start`/`n_frames` into the tensors and one narration per frame, plus
what the domain adds).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import save

FORMAT_VERSION = 1
RESOLUTIONS = (64, 128)
TENSORS = ("boxes", "box_count", "ee_xyz", "gripper", "action", "phase", "env_step")


def episode_id(split: str, task: str, seed: int) -> str:
    return f"{split}/{task}/{seed}"


def episode_meta(split: str, task: str, domain: str, ep, instruction: str, start: int) -> dict:
    """The metadata every domain writes for an episode starting at frame `start`."""
    return {
        "id": episode_id(split, task, ep.seed),
        "domain": domain,
        "task": task,
        "seed": ep.seed,
        "instruction_index": ep.instruction_index,
        "instruction": instruction,
        "success": ep.success,
        "first_success_step": ep.first_success_step,
        "env_steps": ep.env_steps,
        "frame_start": start,
        "n_frames": ep.n_frames,
        "narrations": ep.narrations,
    }


def shard_bytes(split: str, task: str, episodes: list, metas: list[dict], generator_version: str,
                max_boxes: int, resolutions=RESOLUTIONS) -> bytes:
    """Serialize episodes (all of `task`) and their metadata into one shard's bytes."""
    if not episodes:
        raise ValueError("a shard needs at least one episode")
    for ep in episodes:
        if ep.task != task:
            raise ValueError(f"episode of {ep.task!r} in a {task!r} shard")

    def cat(name: str) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate([getattr(e, name) for e in episodes]))

    tensors = {name: cat(name) for name in TENSORS}
    for r in resolutions:
        tensors[f"rgb_{r}"] = cat(f"rgb_{r}")
    assert tensors["boxes"].shape[1:] == (max_boxes, 4)
    meta = {"format_version": FORMAT_VERSION, "generator_version": generator_version, "split": split, "task": task,
            "episodes": metas}
    return save(tensors, metadata={"egopm": json.dumps(meta, separators=(",", ":"))})


def frame_starts(episodes: list) -> list[int]:
    """Each episode's first frame in the shard's tensors."""
    out, start = [], 0
    for ep in episodes:
        out.append(start)
        start += ep.n_frames
    return out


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


def downsample(img128: np.ndarray) -> np.ndarray:
    """(128, 128, 3) uint8 -> (64, 64, 3) uint8 by 2x2 means, rounded half up."""
    h, w, c = img128.shape
    s = img128.astype(np.uint16).reshape(h // 2, 2, w // 2, 2, c).sum(axis=(1, 3))
    return ((s + 2) // 4).astype(np.uint8)


RENDER_SIZE = 128  # rendered resolution; the 64x64 frames are its 2x2 means
SHADOW_SIZE = 1024
OFFSAMPLES = 0  # no multisample anti-aliasing (several times faster)


def render_settings(camera: str, rotate_180: bool, **extra) -> dict:
    """The render settings a manifest records (every generator renders so)."""
    return {"camera": camera, "rotate_180": rotate_180, "render_size": RENDER_SIZE,
            "downsample": "2x2 mean of the 128x128 render, rounded half up", "offsamples": OFFSAMPLES,
            "shadowsize": SHADOW_SIZE, "shadows": True, "sites_hidden": True, **extra}


@dataclass
class EpisodeConfig:
    """How an episode is run and what of it is stored."""

    #: A frame is stored every `frame_skip` environment steps (step 0 included).
    frame_skip: int = 4
    #: Stored frames kept after the first successful step.
    post_success_frames: int = 3
    #: Environment steps before an unsuccessful episode is cut.
    max_env_steps: int = 500
