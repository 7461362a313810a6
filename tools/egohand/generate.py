#!/usr/bin/env python3
"""Generate the ego-hand episode dataset for egopm (human hands seen from the head).

    python tools/egohand/generate.py [--out DIR]

writes DIR/manifest.json and DIR/{train,val,test}/<task>-NNN.safetensors,
where DIR is --out, else $EGOPM_EGOHAND_DATA, else ~/.cache/egopm/data-egohand.
Shards that already exist with the right seeds are kept, so an interrupted
run resumes where it stopped. One process per worker (default: every core),
each with one software-rendering thread. The format is tools/metaworld's
(same tensors, same manifest keys), with domain "ego-hand"; the driver
(seed ranges, resume, progress, manifest) is tools/episodes/driver.py.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from handgen import GENERATOR_VERSION  # noqa: E402  (also puts tools/ on the path: tools/episodes)
from handgen.episode import ACTION_SCALE, MAX_BOXES, EpisodeConfig  # noqa: E402
from handgen.scene import COLOURS, CONTROL_DT  # noqa: E402
from handgen.tasks import GENERIC_WORDS, PHASES, TASKS  # noqa: E402

from episodes import driver  # noqa: E402


def manifest(a) -> dict:
    import mujoco
    from handgen.render import render_settings

    keys = driver.manifest_keys(GENERATOR, a, MAX_BOXES)
    return {
        "benchmark": "ego-hand: a simulated first-person tabletop with human hands (MuJoCo), scripted tasks",
        "versions": {"mujoco": mujoco.__version__},
        "render": render_settings(),
        "resolutions": keys["resolutions"],
        "max_boxes": keys["max_boxes"],
        "box_slots": ["right", "left"],
        "control_dt": CONTROL_DT,
        "robot_state": {
            "ee_xyz": "right wrist position, world frame, metres (table top z = 0, the person at -y, x to their right)",
            "gripper": "right hand grasp state: 0 open hand .. 1 fist (mean finger flexion of the grasp synergy)",
        },
        "action": f"right wrist motion over the step / {ACTION_SCALE} m, clipped to [-1, 1], and the grasp "
                  "command 2 * (target grasp state) - 1",
        "episode": keys["episode"],
        "settings": keys["settings"],
        "phases": PHASES,
        "vocabulary": {"colours": list(COLOURS), "words": GENERIC_WORDS},
        "tasks": [
            {
                "name": t.name,
                # with the placeholders filled by generic words; episodes carry their own sentences
                "instructions": [x.format(**GENERIC_WORDS) for x in t.instructions],
                "phases": t.phases,
                "narrations": {k: v.format(**GENERIC_WORDS) for k, v in t.narrations.items()},
                "hands": list(t.hands),
                "instruction_templates": t.instructions,
                "narration_templates": t.narrations,
            }
            for t in TASKS
            if t.name in a.tasks
        ],
    }


GENERATOR = driver.Generator(
    doc=__doc__, domain="ego-hand", generator_version=GENERATOR_VERSION, env_var="EGOPM_EGOHAND_DATA",
    default_dir="data-egohand", tasks=TASKS, default_train=345, max_env_steps=(2000, "steps of 1/40 s"),
    episode_config=EpisodeConfig, runner="handgen.episode:EpisodeRunner", shards="handgen.shards", manifest=manifest)


def default_data_dir() -> Path:
    return driver.default_dir(GENERATOR)


def main(argv=None) -> int:
    return driver.main(GENERATOR, argv)


if __name__ == "__main__":
    driver.run(GENERATOR)
