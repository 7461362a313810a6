"""The training recipe end to end (`python -m train.recipe --config smoke`):
every stage for a few steps on the committed subset, each evaluated,
then a second run that finds everything done. The stages that need the
Rust CLI run when EGOPM_BIN names it and are skipped otherwise."""

import json
import os
import time

from train import recipe
from train.io.weights import load_weights


def test_smoke_recipe_runs_every_stage_and_resumes(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("EGOPM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    egopm = os.environ.get("EGOPM_BIN", "none")
    args = ["--config", "smoke", "--out", str(out), *(["--no-egopm"] if egopm == "none" else ["--egopm", egopm])]
    assert recipe.main(args) == 0
    rep = json.loads((out / "report.json").read_text())
    stages = recipe.plan(recipe.config("smoke", None), out)
    for st in stages:
        if st.optional:
            assert st.name not in rep["stages"]
            continue
        r = rep["stages"][st.name]
        if st.egopm and egopm == "none":
            assert r["status"] == "skipped (no egopm)"
            continue
        assert r["status"] == "done", st.name
        assert all(os.path.exists(p) for p in st.outputs), st.name
        if st.val is not None:
            assert r["val"] and "failed" not in r["val"] and "missing" not in r["val"], (st.name, r["val"])
    assert rep["stages"]["tokenizer"]["val"]["same_as_shipped"]
    assert "| composite-10 |" in (out / "report.md").read_text()
    # what the chain makes is the shipped student's kind: Stage I with the shorter prefix, a 1-step Stage II
    # with the narrower composite decoder
    _, s1 = load_weights(out / "student-stage1-p4m/stage1.safetensors", "stage1")
    _, s2 = load_weights(out / "student/stage2-f32.safetensors", "stage2")
    assert s1["vision_pool"] == 4 and s1["mask_prompt_pad"] and s1["layers"] == 1
    assert s2["steps"] == 1 and s2["vae"]["composite"] and s2["vae"]["dec_channels"] == [4, 8, 0]
    assert s2["scheduler"]["prediction"] == "sample"

    capsys.readouterr()
    t0 = time.time()
    assert recipe.main(args) == 0  # everything done: skipped
    printed = capsys.readouterr().out
    assert printed.count("done before, skipped") == sum(1 for s in stages if not s.optional and not s.egopm)
    assert time.time() - t0 < 60
