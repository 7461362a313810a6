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

from episodes.shards import RESOLUTIONS, episode_id, episode_meta, frame_starts, read_header, write_atomic  # noqa: F401
from episodes.shards import shard_bytes as _shard_bytes

from . import GENERATOR_VERSION
from .episode import MAX_BOXES, Episode
from .tasks import TASK_BY_NAME

DOMAIN = "metaworld"


def shard_bytes(split: str, task: str, episodes: list[Episode], resolutions=RESOLUTIONS) -> bytes:
    """Serialize episodes (all of `task`) into one shard's bytes."""
    spec = TASK_BY_NAME[task]
    metas = [episode_meta(split, task, DOMAIN, ep, spec.instructions[ep.instruction_index], start)
             for ep, start in zip(episodes, frame_starts(episodes))]
    return _shard_bytes(split, task, episodes, metas, GENERATOR_VERSION, MAX_BOXES, resolutions)
