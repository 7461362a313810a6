"""The Python bindings against the CLI: the same pipeline, the same numbers.

Needs the `egopm` wheel installed and the release CLI (`EGOPM_BIN`, default
`$CARGO_TARGET_DIR/release/egopm`); `scripts/test.sh` builds both."""

import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import egopm

ROOT = Path(__file__).resolve().parents[3]
ASSETS = ROOT / "assets"
EXAMPLES = json.loads((ASSETS / "examples/examples.json").read_text())["examples"]


def cli() -> Path:
    default = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release/egopm"
    p = Path(os.environ.get("EGOPM_BIN", default))
    if not p.exists():
        pytest.fail(f"the egopm CLI is not at {p}: build it (cargo build --release --bin egopm) or set EGOPM_BIN")
    return p


@pytest.fixture(scope="module")
def model() -> egopm.Model:
    return egopm.Model(ASSETS / "model.json")


def frames_of(ex, size):
    return [egopm.read_frame(ASSETS / "examples" / f, size) for f in ex["frames"]]


def run_cli(ex, out: Path, *extra: str) -> dict:
    frames = [str(ASSETS / "examples" / f) for f in ex["frames"]]
    boxes = ";".join(",".join(str(v) for v in b) for b in ex["boxes"])
    subprocess.run([str(cli()), "predict", "--frames", *frames, "--prompt", ex["prompt"], "--boxes", boxes,
                    "--out", str(out), *extra], cwd=ROOT, check=True, capture_output=True)
    return json.loads((out / "prediction.json").read_text())


@pytest.mark.parametrize("ex", EXAMPLES, ids=[e["id"] for e in EXAMPLES])
def test_same_prediction_as_the_cli(model, ex, tmp_path):
    want = run_cli(ex, tmp_path)
    got = model.predict(frames_of(ex, model.resolution), ex["prompt"], boxes=[[b] for b in ex["boxes"]])
    np.testing.assert_allclose(got["boxes"], np.array(want["boxes"]), atol=1e-6)
    np.testing.assert_allclose(got["robot_state"], np.array(want["robot_state"]), atol=1e-5)
    assert got["narration"] == want["narration"]
    assert got["frames"].shape == (2, model.resolution, model.resolution, 3) and got["frames"].dtype == np.uint8
    for k in range(2):
        drawn = np.asarray(Image.open(tmp_path / f"t{k + 2}.png").convert("RGB"))
        assert np.array_equal(got["frames"][k], drawn), f"t={k + 2} differs from the CLI's frame"


def test_robot_state_as_the_cli(model, tmp_path):
    ex = EXAMPLES[0]
    state = [[0.02, 0.61, 0.18, 0.9], [0.03, 0.62, 0.17, 0.9]]
    want = run_cli(ex, tmp_path, "--robot-state", ";".join(",".join(map(str, s)) for s in state), "--stage2", "none")
    got = model.predict(frames_of(ex, model.resolution), ex["prompt"], boxes=[[b] for b in ex["boxes"]],
                        robot_state=state, draw=False)
    np.testing.assert_allclose(got["robot_state"], np.array(want["robot_state"]), atol=1e-5)
    np.testing.assert_allclose(got["boxes"], np.array(want["boxes"]), atol=1e-6)
    assert got["frames"] is None
    # the robot state is read: without it the predicted state is another
    plain = model.predict(frames_of(ex, model.resolution), ex["prompt"], boxes=[[b] for b in ex["boxes"]], draw=False)
    assert np.abs(plain["robot_state"] - got["robot_state"]).max() > 1e-3


def test_inputs_in_other_forms(model):
    ex = EXAMPLES[1]
    frames = frames_of(ex, model.resolution)
    a = model.predict(frames, ex["prompt"], boxes=[[b] for b in ex["boxes"]], seed=3)
    # one 2xHxWx3 array, one box per frame, frames at twice the size (resized as the CLI resizes)
    b = model.predict(np.stack(frames), ex["prompt"], boxes=ex["boxes"], seed=3)
    np.testing.assert_array_equal(a["frames"], b["frames"])
    assert a["narration"] == b["narration"]
    big = [np.asarray(Image.fromarray(f).resize((2 * f.shape[1], 2 * f.shape[0]), Image.NEAREST)) for f in frames]
    c = model.predict(big, ex["prompt"], boxes=ex["boxes"], seed=3)
    assert c["frames"].shape == a["frames"].shape
    # Stage I alone gives the same t=2 as the whole pipeline (t=3 reads the drawn t=2 there)
    d = model.predict(frames, ex["prompt"], boxes=ex["boxes"], seed=3, draw=False)
    np.testing.assert_allclose(d["boxes"][0], a["boxes"][0], atol=1e-6)
    assert d["narration"][0] == a["narration"][0] and d["frames"] is None


def test_rollout_and_counterfactual_actions_as_the_cli(model, tmp_path):
    ex = EXAMPLES[3]
    want = run_cli(ex, tmp_path, "--rollout", "4", "--action-boxes=-;0.2,0.2,0.4,0.45")
    got = model.predict(frames_of(ex, model.resolution), ex["prompt"], boxes=[[b] for b in ex["boxes"]], states=4,
                        action_boxes=[None, [[0.2, 0.2, 0.4, 0.45]]])
    assert got["frames"].shape == (4, model.resolution, model.resolution, 3)
    np.testing.assert_allclose(got["boxes"], np.array(want["boxes"]), atol=1e-6)
    np.testing.assert_allclose(got["boxes"][1], [0.2, 0.2, 0.4, 0.45], atol=1e-6)
    assert got["narration"] == want["narration"]
    for k in range(4):
        drawn = np.asarray(Image.open(tmp_path / f"t{k + 2}.png").convert("RGB"))
        assert np.array_equal(got["frames"][k], drawn), f"t={k + 2} differs from the CLI's frame"
    with pytest.raises(ValueError, match="states must be between 2 and 16"):
        model.predict(frames_of(ex, 64), ex["prompt"], states=17)


def test_loading_from_bytes_and_files(model):
    m = json.loads((ASSETS / "model.json").read_text())["files"]
    paths = {k: ASSETS / v["path"] for k, v in m.items()}
    by_files = egopm.Model.from_files(paths["stage1"], paths["tokenizer"], paths["stage2"])
    by_bytes = egopm.Model.from_bytes(*(paths[k].read_bytes() for k in ("stage1", "tokenizer", "stage2")))
    stage1_only = egopm.Model.from_bytes(paths["stage1"].read_bytes(), paths["tokenizer"].read_bytes())
    assert not stage1_only.has_stage2 and by_bytes.has_stage2
    ex = EXAMPLES[2]
    outs = [x.predict(frames_of(ex, 64), ex["prompt"], boxes=ex["boxes"]) for x in (model, by_files, by_bytes)]
    for o in outs[1:]:
        np.testing.assert_array_equal(o["frames"], outs[0]["frames"])
    assert stage1_only.predict(frames_of(ex, 64), ex["prompt"])["frames"] is None


def test_errors_carry_the_library_messages(model, tmp_path):
    f = [np.zeros((64, 64, 3), np.uint8)] * 2
    with pytest.raises(ValueError, match="not normalized"):
        model.predict(f, "open the drawer", boxes=[[0.1, 0.1, 1.5, 0.2]] * 2)
    with pytest.raises(ValueError, match="x0 > x1"):
        model.predict(f, "open the drawer", boxes=[[0.5, 0.1, 0.2, 0.2]] * 2)
    with pytest.raises(ValueError, match="exactly two"):
        model.predict(f * 3, "open the drawer")
    with pytest.raises(ValueError, match="uint8"):
        model.predict([np.zeros((64, 64, 3), np.float32)] * 2, "open the drawer")
    with pytest.raises(ValueError, match="channels|RGB"):
        model.predict([np.zeros((64, 64), np.uint8)[..., None]] * 2, "open the drawer")
    with pytest.raises(ValueError, match="not finite"):
        model.predict(f, "open the drawer", robot_state=[[float("nan"), 0, 0, 0]] * 2)
    with pytest.raises(ValueError, match="steps must be between"):
        model.predict(f, "open the drawer", steps=0)
    with pytest.raises(ValueError, match="temperature"):
        model.predict(f, "open the drawer", temperature=-1)
    with pytest.raises(OSError):
        egopm.Model(tmp_path / "nothing.json")
    # a file changed since the manifest was written is refused with its hash
    shutil.copytree(ASSETS / "student", tmp_path / "student")
    shutil.copy(ASSETS / "tokenizer.json", tmp_path / "tokenizer.json")
    shutil.copy(ASSETS / "model.json", tmp_path / "model.json")
    with open(tmp_path / "student/stage2.safetensors", "r+b") as fh:
        fh.seek(-1, 2)
        fh.write(b"\x00")
    with pytest.raises(ValueError, match="SHA-256"):
        egopm.Model(tmp_path / "model.json")
    with pytest.raises(ValueError, match="stage1"):
        egopm.Model.from_bytes(b"not a weight file", (ASSETS / "tokenizer.json").read_bytes())


def test_predict_releases_the_gil(model):
    ex = EXAMPLES[0]
    frames = frames_of(ex, 64)
    count, stop = [0], threading.Event()

    def spin():
        while not stop.is_set():
            count[0] += 1

    t = threading.Thread(target=spin)
    t.start()
    try:
        for _ in range(3):
            model.predict(frames, ex["prompt"], boxes=ex["boxes"])
        before = count[0]
        model.predict(frames, ex["prompt"], boxes=ex["boxes"])
        during = count[0] - before
    finally:
        stop.set()
        t.join()
    # a predict that held the GIL would let the other thread run only at its
    # switch interval; released, it counts all through the prediction
    assert during > 10_000, f"the other thread counted {during} during a prediction"


def test_two_threads_predict_at_once(model):
    ex = EXAMPLES[0]
    frames = frames_of(ex, 64)
    want = model.predict(frames, ex["prompt"], boxes=ex["boxes"], seed=5)
    got = [None, None]

    def one(k):
        got[k] = model.predict(frames, ex["prompt"], boxes=ex["boxes"], seed=5)

    ts = [threading.Thread(target=one, args=(k,)) for k in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for g in got:
        np.testing.assert_array_equal(g["frames"], want["frames"])
