"""The peer benchmark's native half on the shipped student: the export
catches the real inputs, and egopm and onnxruntime both reproduce PyTorch's
outputs on them (one short round; the timings are scripts/bench.sh --peers's)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from train import ROOT

BIN = os.environ.get("EGOPM_BIN")


@pytest.mark.skipif(not BIN, reason="needs EGOPM_BIN (scripts/test.sh sets it)")
def test_export_and_one_round_agree(tmp_path: Path):
    model = json.loads((ROOT / "assets/model.json").read_text())["files"]
    for name in ("stage1", "stage2"):
        subprocess.run([BIN, "quantize", "--weights", str(ROOT / "assets" / model[name]["path"]), "--dtype", "f32",
                        "--out", str(tmp_path / f"{name}-f32.safetensors")], check=True, capture_output=True)
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], check=True, capture_output=True, text=True, cwd=ROOT)
    run("tools.peers.export", "--stage1", str(tmp_path / "stage1-f32.safetensors"), "--stage2",
        str(tmp_path / "stage2-f32.safetensors"), "--out", str(tmp_path))
    for f in ("unet.onnx", "decoder.onnx", "inputs.safetensors"):
        assert (tmp_path / f).stat().st_size > 0
    out = run("tools.peers.native", "--dir", str(tmp_path), "--egopm", BIN, "--stage2",
              str(ROOT / "assets" / model["stage2"]["path"]), "--rounds", "1", "--runs", "2", "--warmup", "1").stdout
    r = json.loads(out.strip().splitlines()[-1])
    assert r["outputs_agree"], r["max_diff"]
    for side in ("egopm", "onnxruntime"):
        assert all(0 < v < 1e-4 for v in r["max_diff"][side].values()), r["max_diff"]
        assert all(v > 0 for v in r["ms"][side].values())
