"""Meta-World MT10 episode generator for egopm.

Runs Meta-World's own scripted expert on each MT10 task, renders the `corner4`
camera, labels every stored frame with the gripper box, end-effector state,
action, the expert's phase and a narration, and writes safetensors shards plus
a JSON manifest that the Rust `egopm::data` module reads.
"""

import sys
from pathlib import Path

# the generators' shared code (tools/episodes: the shard format, the command-line driver)
if str(Path(__file__).resolve().parents[2]) not in sys.path:
    sys.path.append(str(Path(__file__).resolve().parents[2]))

from episodes.shards import FORMAT_VERSION  # noqa: E402  (the Rust loader refuses any other)

#: Version of this generator. Episodes with the same seed and the same
#: generator version are byte-identical.
GENERATOR_VERSION = "mwgen-1.1.0"
