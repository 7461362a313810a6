"""The episode dataset on the training side: the Python mirror of
`crate/src/data` (manifest, shards, CoSMo windows with the `[MASK]` state).

The window rule is the Rust one (`WindowSpec::windows_of`): four states
t = 0..3, one every `stride_steps` environment steps; t = 1 runs over every
frame that leaves room for t = 3 in the episode; t = 0 is `None` (the
`[MASK]` state, paper Appendix II / Algorithm 1) where it would fall before
the episode, or always with `mask="always"`. `crate/tests/fixtures/
subset_windows.json` (written by `python -m train.data`) pins that
both sides cut the same windows from `assets/episodes`.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

FORMAT_VERSION = 1


def default_data() -> Path:
    """The dataset directory: $EGOPM_DATA, else ~/.cache/egopm/data (docs/DATA.md)."""
    env = os.environ.get("EGOPM_DATA")
    return Path(env) if env else Path.home() / ".cache/egopm/data"


def shard_episodes(path: Path) -> list[dict]:
    """Episode metadata of a shard, from its header only."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    meta = json.loads(header["__metadata__"]["egopm"])
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {meta.get('format_version')}, this code reads {FORMAT_VERSION}")
    return meta["episodes"]


@dataclass(frozen=True)
class Window:
    shard: int
    episode: int
    frames: tuple  # (t0 | None, t1, t2, t3): frame indices in the shard

    @property
    def masked(self) -> bool:
        return self.frames[0] is None


def windows_of(episodes: list[dict], shard: int, frame_skip: int, stride_steps: int = 8,
               mask: str = "when_missing") -> list[Window]:
    if stride_steps <= 0 or stride_steps % frame_skip:
        raise ValueError(f"window stride {stride_steps} env steps is not a positive multiple of the "
                         f"dataset's frame skip ({frame_skip} steps)")
    if mask not in ("when_missing", "always"):
        raise ValueError(f"mask must be 'when_missing' or 'always', not {mask!r}")
    k = stride_steps // frame_skip
    out = []
    for e, ep in enumerate(episodes):
        s = ep["frame_start"]
        for a in range(max(ep["n_frames"] - 2 * k, 0)):
            t0 = None if mask == "always" or a < k else s + a - k
            out.append(Window(shard, e, (t0, s + a, s + a + k, s + a + 2 * k)))
    return out


class Dataset:
    """A dataset directory: the manifest, with shards loaded on demand.

    A joint dataset (`python -m train.data.joint`: both domains, one model)
    is a directory whose manifest names its parts (`"parts": [paths]`,
    relative to it); it reads as the union of theirs: every part's shards
    (each marked with its part's `domain`), its tasks named `domain/task`
    (the domains share task names: pick-place, push, drawer-open…), and
    `episodes(i)` answers with those names."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.manifest = json.loads((self.root / "manifest.json").read_text())
        if self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{self.root / 'manifest.json'}: format version "
                             f"{self.manifest.get('format_version')}, this code reads {FORMAT_VERSION}")
        self.parts = [Dataset(self.root / p) for p in self.manifest.get("parts", [])]
        if self.parts:
            self.manifest = joint_manifest(self.manifest, self.parts, self.root)
        self.frame_skip = self.manifest["episode"]["frame_skip"]
        # shard -> the task-name prefix of its part's domain (joint datasets)
        self._prefix = [s.get("domain", "") + "/" if self.parts else "" for s in self.manifest["shards"]]

    def episodes(self, i: int) -> list[dict]:
        """Shard i's episode metadata, task names as this dataset's manifest names them."""
        eps = shard_episodes(self.shard_path(i))
        if self._prefix[i]:
            eps = [{**e, "task": self._prefix[i] + e["task"]} for e in eps]
        return eps

    def domain_of(self, i: int) -> str:
        """The domain of shard i's episodes."""
        return self.manifest["shards"][i].get("domain", self.manifest.get("domain", ""))

    def shards(self, split: str | None = None) -> list[int]:
        return [i for i, s in enumerate(self.manifest["shards"]) if split is None or s["split"] == split]

    def shard_path(self, i: int) -> Path:
        return self.root / self.manifest["shards"][i]["file"]

    def load_shard(self, i: int) -> dict[str, np.ndarray]:
        return load_file(str(self.shard_path(i)))

    def windows(self, split: str | None = None, stride_steps: int = 8, mask: str = "when_missing") -> list[Window]:
        out = []
        for i in self.shards(split):
            out += windows_of(self.episodes(i), i, self.frame_skip, stride_steps, mask)
        return out


def joint_manifest(own: dict, parts: list, root: Path) -> dict:
    """The union of the parts' manifests (see `Dataset`): shards with paths
    relative to `root` and their domain, tasks named `domain/task`, counts
    summed, the generator versions joined."""
    skips = {p.frame_skip for p in parts}
    if len(skips) != 1:
        raise ValueError(f"{root}: the parts store frames every {sorted(skips)} env steps; a joint dataset needs one")
    domains = [p.manifest.get("domain", p.root.name) for p in parts]
    if len(set(domains)) != len(domains):
        raise ValueError(f"{root}: two parts of the same domain {domains}")
    m = {k: v for k, v in parts[0].manifest.items() if k not in ("shards", "tasks", "counts", "splits")}
    m.update(own)
    m.update(domain="joint", domains=domains, generator_version="+".join(p.manifest["generator_version"] for p in parts),
             resolutions=sorted(set.intersection(*(set(p.manifest["resolutions"]) for p in parts))))
    m["tasks"] = [{**t, "name": f"{d}/{t['name']}", "domain": d} for p, d in zip(parts, domains) for t in p.manifest["tasks"]]
    m["shards"], m["counts"] = [], {}
    for p, d in zip(parts, domains):
        rel = os.path.relpath(p.root, root)
        for sh in p.manifest["shards"]:
            m["shards"].append({**sh, "file": os.path.join(rel, sh["file"]), "domain": d})
        for split, c in p.manifest["counts"].items():
            acc = m["counts"].setdefault(split, {"episodes": 0, "frames": 0})
            acc["episodes"] += c["episodes"]
            acc["frames"] += c["frames"]
    return m
