"""The generator end to end: CLI, resume, manifest, and the committed subset."""

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
GENERATE = HERE.parent / "generate.py"
SUBSET = HERE.parents[2] / "assets" / "episodes"


def run(*args):
    return subprocess.run([sys.executable, str(GENERATE), *args], capture_output=True, text=True, timeout=600)


def test_generate_resume_and_match_the_committed_subset(tmp_path):
    out = tmp_path / "data"
    args = ["--out", str(out), "--splits", "test", "--test", "2", "--tasks", "reach,push",
            "--resolutions", "64", "--episodes-per-shard", "2", "--workers", "2"]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    assert "2 to write (4 episodes)" in r.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert m["format_version"] == 1 and m["counts"]["test"]["episodes"] == 4
    assert [s["file"] for s in m["shards"]] == ["test/reach-000.safetensors", "test/push-000.safetensors"]
    assert m["splits"]["test"] == {"seed_start": 200000, "seed_end": 200002, "episodes_per_task": 2}
    assert m["versions"] == {"metaworld": "3.1.1", "mujoco": "3.3.0"}

    # the same seeds in another process give the committed subset's bytes
    for name in ("reach-000.safetensors", "push-000.safetensors"):
        assert (out / "test" / name).read_bytes() == (SUBSET / "test" / name).read_bytes(), name

    # a second run resumes: nothing left to write
    r = run(*args)
    assert r.returncode == 0 and "2 already done, 0 to write" in r.stdout, r.stdout

    # other settings into the same directory are refused
    r = run(*args[:-4], "--episodes-per-shard", "1")
    assert r.returncode == 2 and "other settings" in r.stderr


def test_bad_arguments_are_refused():
    assert "unknown task" in run("--tasks", "juggle").stderr
    assert "must include 64" in run("--resolutions", "128").stderr
    assert "unknown split" in run("--splits", "holdout").stderr
