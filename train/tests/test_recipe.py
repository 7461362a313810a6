"""The training recipe end to end (`python -m train.recipe --config smoke`):
every stage for a few steps on the committed subset, each evaluated,
then a second run that finds everything done. The stages that need the
Rust CLI run when EGOPM_BIN names it and are skipped otherwise."""

import json
import os
import time
from pathlib import Path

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


def test_joint_smoke_recipe_chains_both_domains_and_resumes(tmp_path, monkeypatch, capsys):
    """The joint chain (`--config joint-smoke`): both committed subsets joined, every stage a few
    steps, each with its figures on the split it is chosen on, and what it makes is what the
    chain needs next: a flow teacher, Stage I files with whole narrations, the student's one-block
    Φ_V under its Stage I, the adversarial round keeping the autoencoder's encoder."""
    import torch

    monkeypatch.setenv("EGOPM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    args = ["--config", "joint-smoke", "--out", str(out), "--no-egopm"]
    assert recipe.main(args) == 0
    rep = json.loads((out / "report.json").read_text())
    stages = recipe.plan(recipe.config("joint-smoke", None), out)
    assert [s.name for s in stages][:3] == ["joint-data", "tokenizer", "clip"]
    for st in stages:
        r = rep["stages"][st.name]
        if st.egopm:
            assert r["status"] == "skipped (no egopm)", st.name
            continue
        assert r["status"] == "done" and all(os.path.exists(p) for p in st.outputs), st.name
        if st.val is not None:
            assert r["val"] and "failed" not in r["val"] and "missing" not in r["val"], (st.name, r["val"])
    # Stage I is the better head round on val; the teacher reads it, with guidance chosen on val
    chosen = json.loads((out / "stage1-pick/eval.json").read_text())
    assert chosen["chosen"] in (str(out / "stage1-head"), str(out / "stage1-head-actions"))
    assert chosen["best_iou_mean"] == max(chosen["candidates"].values())
    assert (out / "stage1-pick/stage1.safetensors").read_bytes() == (Path(chosen["chosen"]) / "stage1.safetensors").read_bytes()
    _, with_actions = load_weights(out / "stage1-head-actions/stage1.safetensors", "stage1")
    assert with_actions["act_dec_actions"]
    grid = json.loads((out / "teacher-guidance/grid.json").read_text())
    assert len(grid["grid"]) == 4 and grid["psnr_changed"] == max(r["psnr_changed"] for r in grid["grid"])
    _, guided = load_weights(out / "teacher-guidance/stage2.safetensors", "stage2")
    assert (guided["guidance_action"], guided["guidance_text"]) == (grid["action"], grid["text"])
    # the student: N steps, no guidance passes of its own, the composite decoder and the student's encoder
    st2, s2 = load_weights(out / "student/stage2-f32.safetensors", "stage2")
    enc, _ = load_weights(out / "student-encoder/vae.safetensors", "vae")
    assert s2["steps"] == 2 and s2["guidance_action"] == s2["guidance_text"] == 1.0
    assert s2["vae"]["composite"] and s2["vae"]["dec_channels"] == [4, 4, 4, 0]
    assert all(torch.equal(st2[f"vae.{k}"], v) for k, v in enc.items() if k.startswith("encoder."))
    parts = json.loads((out / "data-joint/manifest.json").read_text())["parts"]
    assert [os.path.basename(p) for p in parts] == ["episodes", "episodes-egohand"]
    assert set(rep["stages"]["vae-hd-wide"]["val"]["domains"]) == {"metaworld", "ego-hand"}
    _, flow = load_weights(out / "teacher-flow/stage2.safetensors", "stage2")
    assert flow["scheduler"]["prediction"] == "flow"
    _, head = load_weights(out / "stage1-head/stage1.safetensors", "stage1")
    _, student = load_weights(out / "student-stage1-head/stage1.safetensors", "stage1")
    _, vision = load_weights(out / "student-vision/clip.safetensors", "clip")
    assert head["max_narration_tokens"] == student["max_narration_tokens"] == 32
    assert student["vision_pool"] == 4 and student["mask_prompt_pad"] and vision["vision_layers"] == 1
    assert student["clip"]["vision_layers"] == 1
    wide, _ = load_weights(out / "vae-hd-wide/vae.safetensors", "vae")
    gan, _ = load_weights(out / "vae-hd-gan/vae.safetensors", "vae")
    enc = [k for k in wide if k.startswith("enc")]
    assert enc and all(torch.equal(wide[k], gan[k]) for k in enc), "the adversarial round changed the encoder"
    assert any(not torch.equal(wide[k], gan[k]) for k in wide if k.startswith("dec"))

    capsys.readouterr()
    assert recipe.main(args) == 0  # everything done: skipped
    assert capsys.readouterr().out.count("done before, skipped") == sum(1 for s in stages if not s.egopm)
