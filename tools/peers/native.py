"""onnxruntime beside egopm, natively, one thread, interleaved rounds: Stage II's
UNet and decoder and Stage I's narration step.

    python -m tools.peers.native --dir DIR --egopm BIN [--stage1 FILE] [--stage2 FILE] [--rounds 8] [--runs 30]

DIR holds `python -m tools.peers.export`'s files. Each round times egopm
(`egopm bench --modules`, a fresh process: warm-ups, then the median of
--runs) and then onnxruntime (one session a module, made once, one intra-op
and one inter-op thread, every graph optimization; warm-ups, then the
median of --runs) on the same inputs; the figure of each is the median of
its rounds' medians, and the ratio (onnxruntime's time over egopm's) the
median of the rounds' ratios. The outputs of both are checked against PyTorch's
(max abs diff <= 1e-4). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from safetensors.numpy import load_file

from train import ROOT

TOLERANCE = 1e-4
FEEDS = {"unet": ["z_t", "t", "cond", "z_last", "maps"], "decoder": ["z", "last", "z_last"],
         "narration": ["x", "past_k", "past_v"]}


def sessions(d: Path) -> dict:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return {m: ort.InferenceSession(str(d / f"{m}.onnx"), so, providers=["CPUExecutionProvider"]) for m in FEEDS}


def time_ort(sess: dict, inputs: dict, warmup: int, runs: int) -> dict:
    feeds = {m: {k: inputs[f"{m}.{k}"] for k in ks} for m, ks in FEEDS.items()}
    out = {}
    for m, s in sess.items():
        ts = []
        for i in range(warmup + runs):
            t0 = time.perf_counter()
            s.run(None, feeds[m])
            if i >= warmup:
                ts.append((time.perf_counter() - t0) * 1e3)
        out[m] = statistics.median(ts)
    return out


def max_diffs(sess: dict, inputs: dict) -> dict:
    return {m: float(np.abs(s.run(None, {k: inputs[f"{m}.{k}"] for k in FEEDS[m]})[0] - inputs[f"{m}.out"]).max())
            for m, s in sess.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", type=Path, required=True)
    p.add_argument("--egopm", required=True, help="the egopm binary")
    p.add_argument("--stage1", type=Path, default=ROOT / "assets/student/stage1.safetensors")
    p.add_argument("--stage2", type=Path, default=ROOT / "assets/student/stage2.safetensors")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    a = p.parse_args(argv)
    inputs = load_file(str(a.dir / "inputs.safetensors"))
    sess = sessions(a.dir)
    ort_diff = max_diffs(sess, inputs)
    rounds = {"egopm": [], "onnxruntime": []}
    for r in range(a.rounds):
        line = subprocess.run([a.egopm, "bench", "--modules", str(a.dir / "inputs.safetensors"), "--stage1", str(a.stage1),
                               "--stage2", str(a.stage2),
                               "--threads", "1", "--warmup", str(a.warmup), "--runs", str(a.runs), "--json"],
                              check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        e = json.loads(line)
        rounds["egopm"].append({m: e[m] for m in FEEDS})
        rounds["onnxruntime"].append(time_ort(sess, inputs, a.warmup, a.runs))
        o = rounds["onnxruntime"][-1]
        print(f"round {r + 1}/{a.rounds}: egopm " + " / ".join(f"{e[m]:.3f}" for m in FEEDS) + " ms, onnxruntime "
              + " / ".join(f"{o[m]:.3f}" for m in FEEDS) + " ms (" + " / ".join(FEEDS) + ")", file=sys.stderr)
    med = {k: {m: statistics.median(x[m] for x in v) for m in FEEDS} for k, v in rounds.items()}
    # the machine's speed drifts between rounds: the ratio of each round, then their median
    ratio = {m: statistics.median(o[m] / e[m] for e, o in zip(rounds["egopm"], rounds["onnxruntime"])) for m in FEEDS}
    diffs = {"egopm": {m: e[f"{m}_max_diff"] for m in FEEDS}, "onnxruntime": ort_diff}
    ok = all(d <= TOLERANCE for v in diffs.values() for d in v.values())
    print(json.dumps({"where": "native", "threads": 1, "rounds": a.rounds, "runs": a.runs, "ms": med, "max_diff": diffs,
                      "outputs_agree": ok, "onnxruntime": ort.__version__,
                      "ratio": ratio}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
