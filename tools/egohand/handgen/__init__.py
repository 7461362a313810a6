"""Ego-hand episode generator for egopm: human hands on a tabletop, seen from the head.

Builds a MuJoCo scene per episode (a table with varied textures and lights,
cups, bowls, boxes, bottles, a drawer unit, and one or two hands with
forearms made of primitives), runs a scripted task with phases, renders the
head camera, labels every stored frame with the hand boxes (right, left),
the right wrist position and grasp state, the phase and a narration, and
writes the same safetensors shards and manifest as tools/metaworld.
"""

import sys
from pathlib import Path

# the generators' shared code (tools/episodes: the shard format, the command-line driver)
if str(Path(__file__).resolve().parents[2]) not in sys.path:
    sys.path.append(str(Path(__file__).resolve().parents[2]))

from episodes.shards import FORMAT_VERSION  # noqa: E402  (the same as tools/metaworld's)

#: Version of this generator. Episodes with the same seed and the same
#: generator version are byte-identical.
GENERATOR_VERSION = "egohand-1.0.0"
