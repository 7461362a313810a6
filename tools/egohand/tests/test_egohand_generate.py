"""The generator end to end: CLI, resume, manifest round trip, and the committed subset."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handgen.reader import episodes, load_manifest

HERE = Path(__file__).resolve().parent
GENERATE = HERE.parent / "generate.py"
SUBSET = HERE.parents[2] / "assets" / "episodes-egohand"


def run(*args):
    return subprocess.run([sys.executable, str(GENERATE), *args], capture_output=True, text=True, timeout=900)


# EGOHAND_TEST_WORKERS=1 keeps the run to one rendering process (on a shared machine)
ARGS = ["--splits", "test", "--test", "2", "--tasks", "reach-touch,push", "--resolutions", "64",
        "--episodes-per-shard", "2", "--workers", os.environ.get("EGOHAND_TEST_WORKERS", "2")]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("egohand") / "data"
    r = run("--out", str(out), *ARGS)
    assert r.returncode == 0, r.stderr
    assert "2 to write (4 episodes)" in r.stdout
    return out, r


def test_manifest_round_trip(generated):
    out, _ = generated
    m = load_manifest(out)  # the checks crate/src/data/manifest.rs makes
    assert m["format"] == "egopm-episodes" and m["format_version"] == 1 and m["domain"] == "ego-hand"
    assert m["generator_version"].startswith("egohand-")
    assert m["render"]["camera"] == "head" and m["render"]["rotate_180"] is False
    assert m["counts"]["test"]["episodes"] == 4
    assert [s["file"] for s in m["shards"]] == ["test/reach-touch-000.safetensors", "test/push-000.safetensors"]
    assert m["splits"]["test"] == {"seed_start": 200000, "seed_end": 200002, "episodes_per_task": 2}
    assert m["versions"] == {"mujoco": "3.3.0"}
    assert m["max_boxes"] == 2 and m["box_slots"] == ["right", "left"]
    assert m["episode"] == {"frame_skip": 4, "post_success_frames": 3, "max_env_steps": 500}
    for t in m["tasks"]:
        assert all("{" not in s for s in t["instructions"] + list(t["narrations"].values()))
    n = 0
    for m2, info, t, ep in episodes(out):  # the checks crate/src/data/shard.rs makes
        n += 1
        assert ep["domain"] == "ego-hand" and ep["hands"] == ["right"]
        assert ep["id"] == f"test/{ep['task']}/{ep['seed']}"
        f0, k = ep["frame_start"], ep["n_frames"]
        assert (t["box_count"][f0:f0 + k] == 1).all()
        assert list(t["env_step"][f0:f0 + k]) == list(range(0, 4 * k, 4))
        assert m["phases"][int(t["phase"][f0 + k - 1])] == "done"
        assert "rgb_128" not in t and t["rgb_64"].dtype == np.uint8
    assert n == 4


def test_resume_and_refusal(generated):
    out, _ = generated
    r = run("--out", str(out), *ARGS)
    assert r.returncode == 0 and "2 already done, 0 to write" in r.stdout, r.stdout
    r = run("--out", str(out), *ARGS[:-4], "--episodes-per-shard", "1")
    assert r.returncode == 2 and "other settings" in r.stderr


def test_bytes_repeat_in_another_process(generated, tmp_path):
    """The same seeds in another process give the same bytes."""
    out, _ = generated
    other = tmp_path / "again"
    r = run("--out", str(other), *ARGS[:-2], "--workers", "1")
    assert r.returncode == 0, r.stderr
    for name in ("reach-touch-000.safetensors", "push-000.safetensors"):
        assert (out / "test" / name).read_bytes() == (other / "test" / name).read_bytes(), name


def test_the_committed_subset_is_regenerated_byte_for_byte(tmp_path):
    """assets/episodes-egohand (one test episode a task, 64x64: the tests' and the gallery's) comes from
    `bash scripts/generate-egohand.sh --out assets/episodes-egohand --splits test --test 1 --resolutions 64
    --episodes-per-shard 1`; two of its tasks, regenerated, give its bytes."""
    out = tmp_path / "subset"
    r = run("--out", str(out), "--splits", "test", "--test", "1", "--resolutions", "64", "--episodes-per-shard", "1",
            "--tasks", "reach-touch,drawer-close", "--workers", "1")
    assert r.returncode == 0, r.stderr
    for name in ("reach-touch-000.safetensors", "drawer-close-000.safetensors"):
        assert (out / "test" / name).read_bytes() == (SUBSET / "test" / name).read_bytes(), name


def test_bad_arguments_are_refused():
    assert "unknown task" in run("--tasks", "juggle").stderr
    assert "must include 64" in run("--resolutions", "128").stderr
    assert "unknown split" in run("--splits", "holdout").stderr
