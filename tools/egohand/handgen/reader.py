"""Reading a generated dataset back, with the checks the Rust reader
(crate/src/data/{manifest,shard}.rs) makes, for the tests, stats and sheets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from . import FORMAT_VERSION
from .shards import read_header


class FormatError(ValueError):
    pass


def load_manifest(data: Path) -> dict:
    m = json.loads((Path(data) / "manifest.json").read_text())
    if m.get("format") != "egopm-episodes":
        raise FormatError("not an egopm episode manifest")
    if m.get("format_version") != FORMAT_VERSION:
        raise FormatError(f"format_version {m.get('format_version')} != {FORMAT_VERSION}")
    for key in ("generator_version", "domain", "render", "resolutions", "max_boxes", "episode", "phases",
                "tasks", "splits", "counts", "shards"):
        if key not in m:
            raise FormatError(f"manifest lacks {key!r}")
    for key in ("camera", "rotate_180", "render_size"):
        if key not in m["render"]:
            raise FormatError(f"render lacks {key!r}")
    if 64 not in m["resolutions"] or m["max_boxes"] < 1 or m["episode"]["frame_skip"] < 1:
        raise FormatError("bad resolutions, max_boxes or frame_skip")
    tasks = {t["name"]: t for t in m["tasks"]}
    for t in m["tasks"]:
        if not t["instructions"] or any(not i.strip() for i in t["instructions"]):
            raise FormatError(f"task {t['name']} needs non-empty instructions")
    counts: dict = {}
    for s in m["shards"]:
        if s["task"] not in tasks or s["split"] not in m["splits"]:
            raise FormatError(f"shard {s['file']} names an unknown task or split")
        sp = m["splits"][s["split"]]
        if len(s["seeds"]) != s["episodes"] or any(not sp["seed_start"] <= x < sp["seed_end"] for x in s["seeds"]):
            raise FormatError(f"shard {s['file']}: seeds do not match")
        c = counts.setdefault(s["split"], {"episodes": 0, "frames": 0})
        c["episodes"] += s["episodes"]
        c["frames"] += s["frames"]
    if counts != m["counts"]:
        raise FormatError(f"counts {m['counts']} disagree with the shards {counts}")
    ranges = sorted((v["seed_start"], v["seed_end"]) for v in m["splits"].values())
    for a, b in zip(ranges, ranges[1:]):
        if a[1] > b[0]:
            raise FormatError("splits share seeds")
    return m


def load_shard(data: Path, info: dict, manifest: dict) -> tuple[dict, dict]:
    """(tensors, metadata) of one shard, checked like crate/src/data/shard.rs."""
    path = Path(data) / info["file"]
    if path.stat().st_size != info["bytes"]:
        raise FormatError(f"{info['file']}: size differs from the manifest")
    _, meta = read_header(path)
    if meta["format_version"] != FORMAT_VERSION:
        raise FormatError("shard format_version")
    t = load_file(str(path))
    n = 0
    for ep in meta["episodes"]:
        if ep["frame_start"] != n or ep["n_frames"] == 0 or len(ep["narrations"]) != ep["n_frames"]:
            raise FormatError(f"episode {ep['id']} does not tile the frames")
        if ep["task"] != meta["task"]:
            raise FormatError("episode of another task")
        n += ep["n_frames"]
    want = {"boxes": (np.float32, (n, manifest["max_boxes"], 4)), "box_count": (np.uint8, (n,)),
            "ee_xyz": (np.float32, (n, 3)), "gripper": (np.float32, (n,)), "action": (np.float32, (n, 4)),
            "phase": (np.uint8, (n,)), "env_step": (np.int32, (n,))}
    for r in manifest["resolutions"]:
        want[f"rgb_{r}"] = (np.uint8, (n, r, r, 3))
    for k, (dt, shape) in want.items():
        if k not in t or t[k].dtype != dt or t[k].shape != shape:
            raise FormatError(f"{info['file']}: tensor {k} is not {dt.__name__}{shape}")
    b = t["boxes"]
    for i in range(n):
        c = int(t["box_count"][i])
        if c > manifest["max_boxes"]:
            raise FormatError("box_count > max_boxes")
        bb = b[i, :c]
        if not (np.isfinite(bb).all() and (bb >= -1e-4).all() and (bb <= 1 + 1e-4).all()
                and (bb[:, 2] >= bb[:, 0]).all() and (bb[:, 3] >= bb[:, 1]).all()):
            raise FormatError(f"frame {i}: not a normalized xyxy box")
    if int(t["phase"].max(initial=0)) >= len(manifest["phases"]):
        raise FormatError("phase index out of range")
    return t, meta


def episodes(data: Path, split: str | None = None):
    """Yield (manifest, shard info, tensors, episode meta) for every episode."""
    m = load_manifest(data)
    for info in m["shards"]:
        if split is not None and info["split"] != split:
            continue
        t, meta = load_shard(data, info, m)
        for ep in meta["episodes"]:
            yield m, info, t, ep
