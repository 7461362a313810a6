#!/usr/bin/env python3
"""Generate the Meta-World MT10 episode dataset for egopm.

    python tools/metaworld/generate.py [--out DIR]

writes DIR/manifest.json and DIR/{train,val,test}/<task>-NNN.safetensors,
where DIR is --out, else $EGOPM_DATA, else ~/.cache/egopm/data. Shards that
already exist with the right seeds are kept, so an interrupted run resumes
where it stopped. One process per worker (default: every core), each with
one software-rendering thread. The driver (seed ranges, resume, progress,
manifest) is tools/episodes/driver.py, shared with tools/egohand.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from mwgen import GENERATOR_VERSION  # noqa: E402  (also puts tools/ on the path: tools/episodes)
from mwgen.episode import MAX_BOXES, EpisodeConfig  # noqa: E402
from mwgen.tasks import PHASES, TASKS  # noqa: E402

from episodes import driver  # noqa: E402


def manifest(a) -> dict:
    import importlib.metadata

    import mujoco
    from mwgen.render import render_settings

    return {
        "benchmark": "Meta-World MT10 (v3), scripted expert policies",
        "versions": {"metaworld": importlib.metadata.version("metaworld"), "mujoco": mujoco.__version__},
        "render": render_settings(),
        **driver.manifest_keys(GENERATOR, a, MAX_BOXES),
        "phases": PHASES,
        "tasks": [{"name": t.name, "instructions": t.instructions, "phases": t.phases, "narrations": t.narrations}
                  for t in TASKS if t.name in a.tasks],
    }


GENERATOR = driver.Generator(
    doc=__doc__, domain="metaworld", generator_version=GENERATOR_VERSION, env_var="EGOPM_DATA", default_dir="data",
    tasks=TASKS, default_train=270, max_env_steps=(500, "Meta-World's episode limit"), episode_config=EpisodeConfig,
    runner="mwgen.episode:TaskRunner", shards="mwgen.shards", manifest=manifest,
    # Meta-World's experts warn that their gains exceed the [-1, 1] action range; the environment clips, and so do we.
    ignore_warnings=["Constant"])


def main(argv=None) -> int:
    return driver.main(GENERATOR, argv)


if __name__ == "__main__":
    driver.run(GENERATOR)
