#!/usr/bin/env python3
"""Generate the ego-hand episode dataset for egopm (human hands seen from the head).

    python tools/egohand/generate.py [--out DIR]

writes DIR/manifest.json and DIR/{train,val,test}/<task>-NNN.safetensors,
where DIR is --out, else $EGOPM_EGOHAND_DATA, else ~/.cache/egopm/data-egohand.
Shards that already exist with the right seeds are kept, so an interrupted
run resumes where it stopped. One process per worker (default: every core),
each with one software-rendering thread. The format is tools/metaworld's
(same tensors, same manifest keys), with domain "ego-hand".
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from handgen import FORMAT_VERSION, GENERATOR_VERSION  # noqa: E402
from handgen.episode import ACTION_SCALE, MAX_BOXES, EpisodeConfig  # noqa: E402
from handgen.scene import COLOURS, CONTROL_DT  # noqa: E402
from handgen.tasks import GENERIC_WORDS, PHASES, TASK_BY_NAME, TASKS  # noqa: E402

#: First seed of each split; the k-th episode of a task in a split has seed
#: SEED_BASE[split] + k, so splits never share a seed while counts stay below
#: SEED_SPAN.
SEED_BASE = {"train": 0, "val": 100_000, "test": 200_000}
SEED_SPAN = 100_000
SPLITS = ("test", "val", "train")  # generation order: evaluation splits first


def default_data_dir() -> Path:
    env = os.environ.get("EGOPM_EGOHAND_DATA")
    return Path(env) if env else Path.home() / ".cache" / "egopm" / "data-egohand"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None,
                   help="data dir (default $EGOPM_EGOHAND_DATA or ~/.cache/egopm/data-egohand)")
    p.add_argument("--train", type=int, default=345, help="train episodes per task (default 345)")
    p.add_argument("--val", type=int, default=15, help="val episodes per task (default 15)")
    p.add_argument("--test", type=int, default=15, help="test episodes per task (default 15)")
    p.add_argument("--splits", default="train,val,test", help="splits to generate (default all)")
    p.add_argument("--tasks", default=",".join(t.name for t in TASKS), help="comma-separated ego-hand tasks")
    p.add_argument("--episodes-per-shard", type=int, default=30)
    p.add_argument("--resolutions", default="64,128", help="frame sizes stored (64 always; 128 optional)")
    p.add_argument("--frame-skip", type=int, default=4, help="store a frame every N env steps")
    p.add_argument("--post-success-frames", type=int, default=3)
    p.add_argument("--max-env-steps", type=int, default=500, help="steps (40 a second) before a failed episode is cut")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = p.parse_args(argv)
    a.out = a.out or default_data_dir()
    a.splits = [s for s in a.splits.split(",") if s]
    a.tasks = [t for t in a.tasks.split(",") if t]
    a.resolutions = sorted({int(r) for r in a.resolutions.split(",") if r})
    for s in a.splits:
        if s not in SEED_BASE:
            p.error(f"unknown split {s!r}; use train, val, test")
        if not 0 <= getattr(a, s) < SEED_SPAN:
            p.error(f"--{s} must be in [0, {SEED_SPAN})")
    for t in a.tasks:
        if t not in TASK_BY_NAME:
            p.error(f"unknown task {t!r}; tasks: {', '.join(TASK_BY_NAME)}")
    if 64 not in a.resolutions or not set(a.resolutions) <= {64, 128}:
        p.error("--resolutions must include 64 and may add 128")
    if a.episodes_per_shard < 1 or a.frame_skip < 1 or a.workers < 1 or a.post_success_frames < 1:
        p.error("--episodes-per-shard, --frame-skip, --post-success-frames and --workers must be >= 1")
    if not 1 <= a.max_env_steps <= 2000:
        p.error("--max-env-steps must be in 1..2000")
    return a


def plan(a: argparse.Namespace) -> list[dict]:
    """Every shard to write: split, task, file name and seeds."""
    jobs = []
    for split in SPLITS:
        if split not in a.splits:
            continue
        n = getattr(a, split)
        for task in a.tasks:
            seeds = [SEED_BASE[split] + k for k in range(n)]
            for i in range(0, n, a.episodes_per_shard):
                jobs.append(
                    {
                        "split": split,
                        "task": task,
                        "file": f"{split}/{task}-{i // a.episodes_per_shard:03d}.safetensors",
                        "seeds": seeds[i : i + a.episodes_per_shard],
                    }
                )
    return jobs


def episode_config(a: argparse.Namespace) -> EpisodeConfig:
    return EpisodeConfig(a.frame_skip, a.post_success_frames, a.max_env_steps)


def generation_settings(a: argparse.Namespace) -> dict:
    """What must agree for a resumed run to reuse existing shards (and for the
    manifest, written from this run's plan, to list every shard in the dir)."""
    return {
        "generator_version": GENERATOR_VERSION,
        "episode": asdict(episode_config(a)),
        "resolutions": a.resolutions,
        "episodes_per_shard": a.episodes_per_shard,
        "splits": {s: getattr(a, s) for s in SPLITS if s in a.splits},
        "tasks": a.tasks,
    }


# --- worker side ----------------------------------------------------------

_RUNNERS: dict = {}
_CFG: EpisodeConfig | None = None


def _worker_init(cfg: EpisodeConfig) -> None:
    global _CFG
    _CFG = cfg


def _run_job(job: dict) -> dict:
    from handgen.episode import EpisodeRunner
    from handgen.shards import shard_bytes, write_atomic

    t0 = time.time()
    runner = _RUNNERS.get(job["task"])
    if runner is None:
        runner = _RUNNERS[job["task"]] = EpisodeRunner(TASK_BY_NAME[job["task"]])
    eps = [runner.run(seed, _CFG) for seed in job["seeds"]]
    data = shard_bytes(job["split"], job["task"], eps, job["resolutions"])
    write_atomic(Path(job["out"]) / job["file"], data)
    return {"file": job["file"], "episodes": len(eps), "frames": sum(e.n_frames for e in eps),
            "seconds": time.time() - t0}


def _existing_ok(out: Path, job: dict) -> bool:
    from handgen.shards import read_header

    path = out / job["file"]
    if not path.exists():
        return False
    try:
        _, meta = read_header(path)
    except Exception:
        return False
    return (
        meta.get("generator_version") == GENERATOR_VERSION
        and [e["seed"] for e in meta["episodes"]] == job["seeds"]
    )


def write_manifest(a: argparse.Namespace, jobs: list[dict]) -> dict:
    import mujoco
    from handgen.render import render_settings
    from handgen.shards import DOMAIN, read_header

    shards, counts = [], {}
    for job in jobs:
        path = a.out / job["file"]
        _, meta = read_header(path)
        eps = meta["episodes"]
        frames = sum(e["n_frames"] for e in eps)
        shards.append(
            {
                "file": job["file"],
                "split": job["split"],
                "task": job["task"],
                "episodes": len(eps),
                "frames": frames,
                "bytes": path.stat().st_size,
                "seeds": [e["seed"] for e in eps],
            }
        )
        c = counts.setdefault(job["split"], {"episodes": 0, "frames": 0})
        c["episodes"] += len(eps)
        c["frames"] += frames
    manifest = {
        "format": "egopm-episodes",
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "domain": DOMAIN,
        "benchmark": "ego-hand: a simulated first-person tabletop with human hands (MuJoCo), scripted tasks",
        "versions": {"mujoco": mujoco.__version__},
        "render": render_settings(),
        "resolutions": a.resolutions,
        "max_boxes": MAX_BOXES,
        "box_slots": ["right", "left"],
        "control_dt": CONTROL_DT,
        "robot_state": {
            "ee_xyz": "right wrist position, world frame, metres (table top z = 0, the person at -y, x to their right)",
            "gripper": "right hand grasp state: 0 open hand .. 1 fist (mean finger flexion of the grasp synergy)",
        },
        "action": f"right wrist motion over the step / {ACTION_SCALE} m, clipped to [-1, 1], and the grasp "
                  "command 2 * (target grasp state) - 1",
        "episode": asdict(episode_config(a)),
        "settings": generation_settings(a),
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
        "splits": {
            s: {"seed_start": SEED_BASE[s], "seed_end": SEED_BASE[s] + getattr(a, s), "episodes_per_task": getattr(a, s)}
            for s in SPLITS
            if s in a.splits
        },
        "counts": counts,
        "shards": shards,
    }
    tmp = a.out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, a.out / "manifest.json")
    return manifest


def _fmt(sec: float) -> str:
    sec = int(sec)
    return f"{sec // 3600}h{sec % 3600 // 60:02d}m" if sec >= 3600 else f"{sec // 60}m{sec % 60:02d}s"


def main(argv=None) -> int:
    a = parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    settings_path = a.out / "generation.json"
    settings = generation_settings(a)
    if settings_path.exists():
        old = json.loads(settings_path.read_text())
        if old != settings:
            print(f"error: {a.out} holds data generated with other settings:\n  {old}\n"
                  f"now:\n  {settings}\nuse another --out or delete that directory", file=sys.stderr)
            return 2
    else:
        settings_path.write_text(json.dumps(settings, indent=1) + "\n")

    jobs = plan(a)
    todo = [j for j in jobs if not _existing_ok(a.out, j)]
    total_eps = sum(len(j["seeds"]) for j in todo)
    print(f"{len(jobs)} shards in {a.out}: {len(jobs) - len(todo)} already done, "
          f"{len(todo)} to write ({total_eps} episodes) on {a.workers} worker(s)", flush=True)
    for j in todo:
        j["out"] = str(a.out)
        j["resolutions"] = a.resolutions
    t0, done_eps = time.time(), 0
    if todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(a.workers, len(todo)), initializer=_worker_init, initargs=(episode_config(a),)) as pool:
            for k, r in enumerate(pool.imap_unordered(_run_job, todo), 1):
                done_eps += r["episodes"]
                el = time.time() - t0
                eta = el / done_eps * (total_eps - done_eps)
                print(f"[{k:4d}/{len(todo)}] {r['file']:44s} {r['episodes']:3d} eps {r['frames']:5d} frames "
                      f"{r['seconds']:6.1f}s | elapsed {_fmt(el)} eta {_fmt(eta)}", flush=True)
    m = write_manifest(a, jobs)
    print(f"manifest: {a.out / 'manifest.json'}  " +
          ", ".join(f"{s}: {c['episodes']} episodes / {c['frames']} frames" for s, c in m["counts"].items()),
          flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    code = main()
    sys.stdout.flush()
    os._exit(code)  # skip EGL's noisy teardown at interpreter exit
