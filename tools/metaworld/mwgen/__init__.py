"""Meta-World MT10 episode generator for egopm.

Runs Meta-World's own scripted expert on each MT10 task, renders the `corner4`
camera, labels every stored frame with the gripper box, end-effector state,
action, the expert's phase and a narration, and writes safetensors shards plus
a JSON manifest that the Rust `egopm::data` module reads.
"""

#: Version of the on-disk format (manifest and shards). The Rust loader refuses
#: any other value. Bump it whenever a tensor, a key or a meaning changes.
FORMAT_VERSION = 1

#: Version of this generator. Episodes with the same seed and the same
#: generator version are byte-identical.
GENERATOR_VERSION = "mwgen-1.1.0"
