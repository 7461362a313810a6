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

from episodes.shards import RESOLUTIONS, episode_id, episode_meta, frame_starts, read_header, write_atomic  # noqa: F401
from episodes.shards import shard_bytes as _shard_bytes

from . import GENERATOR_VERSION
from .episode import MAX_BOXES, Episode

DOMAIN = "ego-hand"


def shard_bytes(split: str, task: str, episodes: list[Episode], resolutions=RESOLUTIONS) -> bytes:
    """Serialize episodes (all of `task`) into one shard's bytes."""
    metas = [{**episode_meta(split, task, DOMAIN, ep, ep.instruction, start),
              "hands": list(ep.hands), "words": ep.words, "attempt": ep.attempt}
             for ep, start in zip(episodes, frame_starts(episodes))]
    return _shard_bytes(split, task, episodes, metas, GENERATOR_VERSION, MAX_BOXES, resolutions)
