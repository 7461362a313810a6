"""The command line every generator shares: which shards to write (seed
ranges per split, a task per shard), writing them in worker processes with
progress and an ETA, resuming (a shard whose header has the right seeds and
generator version is kept), refusing a directory generated with other
settings, and the manifest. A generator describes itself with a `Generator`
and calls `main(gen)`.
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing as mp
import os
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from episodes.shards import FORMAT_VERSION, read_header, write_atomic

#: First seed of each split; the k-th episode of a task in a split has seed
#: SEED_BASE[split] + k, so splits never share a seed while counts stay below
#: SEED_SPAN.
SEED_BASE = {"train": 0, "val": 100_000, "test": 200_000}
SEED_SPAN = 100_000
SPLITS = ("test", "val", "train")  # generation order: evaluation splits first


@dataclass
class Generator:
    """What a dataset generator plugs into the driver."""

    doc: str  # the command's help text
    domain: str
    generator_version: str
    env_var: str  # the output directory's environment variable
    default_dir: str  # else this directory under ~/.cache/egopm
    tasks: list  # task specs (`.name`, `.instructions`, `.phases`, `.narrations`)
    default_train: int  # train episodes per task
    max_env_steps: tuple[int, str]  # (the limit, why)
    episode_config: type  # EpisodeConfig(frame_skip, post_success_frames, max_env_steps)
    runner: str  # "package.module:Class": Class(task spec).run(seed, config) -> an episode
    shards: str  # "package.module" with shard_bytes(split, task, episodes, resolutions)
    manifest: Callable[[argparse.Namespace], dict]  # the domain's own manifest keys
    ignore_warnings: list = field(default_factory=list)  # messages the workers silence


def default_dir(gen: Generator) -> Path:
    env = os.environ.get(gen.env_var)
    return Path(env) if env else Path.home() / ".cache" / "egopm" / gen.default_dir


def parse_args(gen: Generator, argv=None) -> argparse.Namespace:
    by_name = {t.name: t for t in gen.tasks}
    limit, why = gen.max_env_steps
    p = argparse.ArgumentParser(description=gen.doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None,
                   help=f"data dir (default ${gen.env_var} or ~/.cache/egopm/{gen.default_dir})")
    p.add_argument("--train", type=int, default=gen.default_train,
                   help=f"train episodes per task (default {gen.default_train})")
    p.add_argument("--val", type=int, default=15, help="val episodes per task (default 15)")
    p.add_argument("--test", type=int, default=15, help="test episodes per task (default 15)")
    p.add_argument("--splits", default="train,val,test", help="splits to generate (default all)")
    p.add_argument("--tasks", default=",".join(by_name), help=f"comma-separated {gen.domain} tasks")
    p.add_argument("--episodes-per-shard", type=int, default=30)
    p.add_argument("--resolutions", default="64,128", help="frame sizes stored (64 always; 128 optional)")
    p.add_argument("--frame-skip", type=int, default=4, help="store a frame every N env steps")
    p.add_argument("--post-success-frames", type=int, default=3)
    p.add_argument("--max-env-steps", type=int, default=500, help=f"steps before a failed episode is cut ({why})")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = p.parse_args(argv)
    a.out = a.out or default_dir(gen)
    a.splits = [s for s in a.splits.split(",") if s]
    a.tasks = [t for t in a.tasks.split(",") if t]
    a.resolutions = sorted({int(r) for r in a.resolutions.split(",") if r})
    for s in a.splits:
        if s not in SEED_BASE:
            p.error(f"unknown split {s!r}; use train, val, test")
        if not 0 <= getattr(a, s) < SEED_SPAN:
            p.error(f"--{s} must be in [0, {SEED_SPAN})")
    for t in a.tasks:
        if t not in by_name:
            p.error(f"unknown task {t!r}; {gen.domain} tasks: {', '.join(by_name)}")
    if 64 not in a.resolutions or not set(a.resolutions) <= {64, 128}:
        p.error("--resolutions must include 64 and may add 128")
    if a.episodes_per_shard < 1 or a.frame_skip < 1 or a.workers < 1 or a.post_success_frames < 1:
        p.error("--episodes-per-shard, --frame-skip, --post-success-frames and --workers must be >= 1")
    if not 1 <= a.max_env_steps <= limit:
        p.error(f"--max-env-steps must be in 1..{limit} ({why})")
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
                jobs.append({"split": split, "task": task,
                             "file": f"{split}/{task}-{i // a.episodes_per_shard:03d}.safetensors",
                             "seeds": seeds[i: i + a.episodes_per_shard]})
    return jobs


def episode_config(gen: Generator, a: argparse.Namespace):
    return gen.episode_config(a.frame_skip, a.post_success_frames, a.max_env_steps)


def generation_settings(gen: Generator, a: argparse.Namespace) -> dict:
    """What must agree for a resumed run to reuse existing shards (and for the
    manifest, written from this run's plan, to list every shard in the dir)."""
    return {
        "generator_version": gen.generator_version,
        "episode": asdict(episode_config(gen, a)),
        "resolutions": a.resolutions,
        "episodes_per_shard": a.episodes_per_shard,
        "splits": {s: getattr(a, s) for s in SPLITS if s in a.splits},
        "tasks": a.tasks,
    }


# --- worker side ----------------------------------------------------------

_WORKER: dict = {}


def _load(path: str):
    mod, _, attr = path.partition(":")
    m = importlib.import_module(mod)
    return getattr(m, attr) if attr else m


def _worker_init(runner: str, shards: str, tasks: dict, cfg, ignore: list) -> None:
    for msg in ignore:
        warnings.filterwarnings("ignore", message=msg)
    _WORKER.update(runner=_load(runner), shards=_load(shards), tasks=tasks, cfg=cfg, runners={})


def _run_job(job: dict) -> dict:
    t0 = time.time()
    w = _WORKER
    runner = w["runners"].get(job["task"])
    if runner is None:
        runner = w["runners"][job["task"]] = w["runner"](w["tasks"][job["task"]])
    eps = [runner.run(seed, w["cfg"]) for seed in job["seeds"]]
    data = w["shards"].shard_bytes(job["split"], job["task"], eps, job["resolutions"])
    write_atomic(Path(job["out"]) / job["file"], data)
    return {"file": job["file"], "episodes": len(eps), "frames": sum(e.n_frames for e in eps),
            "seconds": time.time() - t0}


def _existing_ok(gen: Generator, out: Path, job: dict) -> bool:
    path = out / job["file"]
    if not path.exists():
        return False
    try:
        _, meta = read_header(path)
    except Exception:
        return False
    return meta.get("generator_version") == gen.generator_version and [e["seed"] for e in meta["episodes"]] == job["seeds"]


def write_manifest(gen: Generator, a: argparse.Namespace, jobs: list[dict]) -> dict:
    shards, counts = [], {}
    for job in jobs:
        path = a.out / job["file"]
        _, meta = read_header(path)
        eps = meta["episodes"]
        frames = sum(e["n_frames"] for e in eps)
        shards.append({"file": job["file"], "split": job["split"], "task": job["task"], "episodes": len(eps),
                       "frames": frames, "bytes": path.stat().st_size, "seeds": [e["seed"] for e in eps]})
        c = counts.setdefault(job["split"], {"episodes": 0, "frames": 0})
        c["episodes"] += len(eps)
        c["frames"] += frames
    own = gen.manifest(a)  # benchmark, versions, render, … phases, tasks, in the domain's order
    head = {"format": "egopm-episodes", "format_version": FORMAT_VERSION, "generator_version": gen.generator_version,
            "domain": gen.domain}
    manifest = {**head, **own,
                "splits": {s: {"seed_start": SEED_BASE[s], "seed_end": SEED_BASE[s] + getattr(a, s),
                               "episodes_per_task": getattr(a, s)} for s in SPLITS if s in a.splits},
                "counts": counts, "shards": shards}
    tmp = a.out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, a.out / "manifest.json")
    return manifest


def manifest_keys(gen: Generator, a: argparse.Namespace, max_boxes: int) -> dict:
    """The keys every manifest has between the domain's own (`resolutions`, `max_boxes`, `episode`, `settings`)."""
    return {"resolutions": a.resolutions, "max_boxes": max_boxes, "episode": asdict(episode_config(gen, a)),
            "settings": generation_settings(gen, a)}


def _fmt(sec: float) -> str:
    sec = int(sec)
    return f"{sec // 3600}h{sec % 3600 // 60:02d}m" if sec >= 3600 else f"{sec // 60}m{sec % 60:02d}s"


def main(gen: Generator, argv=None) -> int:
    a = parse_args(gen, argv)
    a.out.mkdir(parents=True, exist_ok=True)
    settings_path = a.out / "generation.json"
    settings = generation_settings(gen, a)
    if settings_path.exists():
        old = json.loads(settings_path.read_text())
        if old != settings:
            print(f"error: {a.out} holds data generated with other settings:\n  {old}\n"
                  f"now:\n  {settings}\nuse another --out or delete that directory", file=sys.stderr)
            return 2
    else:
        settings_path.write_text(json.dumps(settings, indent=1) + "\n")
    jobs = plan(a)
    todo = [j for j in jobs if not _existing_ok(gen, a.out, j)]
    total_eps = sum(len(j["seeds"]) for j in todo)
    print(f"{len(jobs)} shards in {a.out}: {len(jobs) - len(todo)} already done, "
          f"{len(todo)} to write ({total_eps} episodes) on {a.workers} worker(s)", flush=True)
    for j in todo:
        j["out"] = str(a.out)
        j["resolutions"] = a.resolutions
    t0, done_eps = time.time(), 0
    if todo:
        ctx = mp.get_context("spawn")
        tasks = {t.name: t for t in gen.tasks}
        init = (gen.runner, gen.shards, tasks, episode_config(gen, a), gen.ignore_warnings)
        with ctx.Pool(min(a.workers, len(todo)), initializer=_worker_init, initargs=init) as pool:
            for k, r in enumerate(pool.imap_unordered(_run_job, todo), 1):
                done_eps += r["episodes"]
                el = time.time() - t0
                eta = el / done_eps * (total_eps - done_eps)
                print(f"[{k:4d}/{len(todo)}] {r['file']:44s} {r['episodes']:3d} eps {r['frames']:5d} frames "
                      f"{r['seconds']:6.1f}s | elapsed {_fmt(el)} eta {_fmt(eta)}", flush=True)
    m = write_manifest(gen, a, jobs)
    print(f"manifest: {a.out / 'manifest.json'}  " +
          ", ".join(f"{s}: {c['episodes']} episodes / {c['frames']} frames" for s, c in m["counts"].items()),
          flush=True)
    return 0


def run(gen: Generator) -> None:
    """`main` as a script's entry: software GL with one thread, and no EGL teardown noise at exit."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    code = main(gen)
    sys.stdout.flush()
    os._exit(code)
