import json

import pytest

from train import ROOT
from train import data as D
from train.data.__main__ import main as write_fixture

SUBSET = ROOT / "assets/episodes"


def test_window_fixture_is_current(tmp_path):
    out = tmp_path / "w.json"
    assert write_fixture(["--fixtures", str(out)]) == 0
    assert out.read_text() == (ROOT / "crate/tests/fixtures/subset_windows.json").read_text(), \
        "regenerate: python -m train.data"


def test_windows_mask_t0_before_the_episode_and_follow_the_stride():
    ds = D.Dataset(SUBSET)
    ws = ds.windows("test", 8)
    shard = ds.load_shard(ws[0].shard)
    steps = shard["env_step"]
    in_first = [w for w in ws if w.shard == ws[0].shard]
    assert len(in_first) > 10
    for w in in_first:
        t0, t1, t2, t3 = w.frames
        assert steps[t2] - steps[t1] == 8 and steps[t3] - steps[t2] == 8
        assert t0 is None or steps[t1] - steps[t0] == 8
    first = [w for w in ws if w.shard == 0 and w.episode == 0]
    assert [w.masked for w in first[:3]] == [True, True, False]
    assert first[2].frames[0] == 0
    assert all(w.masked for w in ds.windows("test", 8, "always"))
    total = sum(e["n_frames"] - 4 for i in ds.shards() for e in D.shard_episodes(ds.shard_path(i)))
    assert len(ws) == total == json.loads((ROOT / "crate/tests/fixtures/subset_windows.json").read_text())[
        "stride8_when_missing"].__len__()


def test_bad_stride_and_mask_are_refused():
    ds = D.Dataset(SUBSET)
    with pytest.raises(ValueError, match="multiple"):
        ds.windows(None, 6)
    with pytest.raises(ValueError, match="mask"):
        ds.windows(None, 8, "sometimes")


def other_domain(tmp_path, name="other"):
    """assets/episodes again under another domain name (its shards linked, not copied)."""
    part = tmp_path / name
    (part / "test").mkdir(parents=True)
    m = json.loads((SUBSET / "manifest.json").read_text())
    m["domain"] = name
    (part / "manifest.json").write_text(json.dumps(m))
    for sh in m["shards"]:
        (part / sh["file"]).symlink_to(SUBSET / sh["file"])
    return part


def test_a_joint_dataset_reads_as_its_parts_with_domain_named_tasks(tmp_path):
    from train.data.joint import write

    ds = write(tmp_path / "joint", [SUBSET, other_domain(tmp_path)])
    one = D.Dataset(SUBSET)
    m = ds.manifest
    assert m["domains"] == ["metaworld", "other"] and len(m["tasks"]) == 2 * len(one.manifest["tasks"])
    assert m["tasks"][0]["name"] == "metaworld/" + one.manifest["tasks"][0]["name"]
    assert m["counts"]["test"]["frames"] == 2 * one.manifest["counts"]["test"]["frames"]
    n = len(one.shards("test"))
    assert ds.domain_of(0) == "metaworld" and ds.domain_of(n) == "other"
    assert ds.episodes(n)[0]["task"] == "other/" + one.episodes(0)[0]["task"]
    assert (ds.load_shard(n)["boxes"] == one.load_shard(0)["boxes"]).all()
    assert len(ds.windows("test")) == 2 * len(one.windows("test"))
    # two parts of one domain are refused
    with pytest.raises(ValueError, match="same domain"):
        write(tmp_path / "bad", [SUBSET, SUBSET])


def test_the_split_of_a_joint_dataset_balances_its_domains(tmp_path):
    import numpy as np

    from train.data.joint import write
    from train.model.stage1 import StageOneConfig
    from train.model.stage1.data import Split
    from train.model.clip import PRESETS as CLIPS, VisionEncoder
    from train.model.tokenizer import load

    # a domain with one task only: domain balance gives it half the draws (task balance would give 1/11)
    part = other_domain(tmp_path)
    m = json.loads((part / "manifest.json").read_text())
    keep = [sh for sh in m["shards"] if sh["task"] == m["tasks"][0]["name"]]
    m["shards"], m["counts"] = keep, {"test": {"episodes": sum(s["episodes"] for s in keep),
                                              "frames": sum(s["frames"] for s in keep)}}
    (part / "manifest.json").write_text(json.dumps(m))
    ds = write(tmp_path / "joint", [SUBSET, part])
    cfg = StageOneConfig(clip=CLIPS["tiny"])
    sp = Split(ds, "test", VisionEncoder(CLIPS["tiny"]).eval(), cfg, load(None), "x", log=lambda s: None)
    assert sp.domains == ["metaworld", "other"]
    w = sp.sample(np.random.default_rng(0), 4000)
    other = np.array([sp.task_names[sp.episodes[sp.windows[i][0]]["task"]].startswith("other/") for i in w])
    assert 0.45 < other.mean() < 0.55


def test_a_joint_split_reads_its_parts_features_cached_as_theirs(tmp_path, monkeypatch):
    """Φ_V features of a joint dataset are its parts' in its shard order, each part cached under its own
    key: a model of one domain (the blind baseline) and a model of both (Stage I) compute them once."""
    import numpy as np
    import torch

    from train import cache_dir
    from train.data.joint import write
    from train.model.clip import PRESETS as CLIPS, VisionEncoder
    from train.model.stage1 import StageOneConfig
    from train.model.stage1.data import Split
    from train.model.tokenizer import load

    monkeypatch.setenv("EGOPM_CACHE", str(tmp_path / "cache"))
    ego = ROOT / "assets/episodes-egohand"
    torch.manual_seed(0)
    vision, cfg, tok = VisionEncoder(CLIPS["tiny"]).eval(), StageOneConfig(clip=CLIPS["tiny"]), load(None)
    mw = Split(D.Dataset(SUBSET), "test", vision, cfg, tok, "x", log=lambda s: None)
    cached = sorted((cache_dir() / "features").iterdir())
    joint = Split(write(tmp_path / "joint", [SUBSET, ego]), "test", vision, cfg, tok, "x", log=lambda s: None)
    made = sorted(set((cache_dir() / "features").iterdir()) - set(cached))
    assert len(cached) == 1 and len(made) == 1, "the joint split cached its own copy, or the parts' were not reused"
    hands = Split(D.Dataset(ego), "test", vision, cfg, tok, "x", log=lambda s: None)
    assert sorted((cache_dir() / "features").iterdir()) == sorted([*cached, *made])
    assert torch.equal(joint.feats, torch.cat([mw.feats, hands.feats]))
    assert len(joint.feats) == len(joint.boxes) == len(mw.boxes) + len(hands.boxes)
    assert np.isfinite(joint.feats.float().numpy()).all()


def test_gallery_examples_are_current_and_a_joint_dataset_is_refused(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("examples", ROOT / "tools/examples.py")
    examples = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(examples)
    out = tmp_path / "examples"
    assert examples.main(["--out", str(out)]) == 0
    shipped = ROOT / "assets/examples"
    names = sorted(p.name for p in shipped.iterdir())
    assert sorted(p.name for p in out.iterdir()) == names, "the staging folder is left behind, or files differ"
    for n in names:
        assert (out / n).read_bytes() == (shipped / n).read_bytes(), f"{n} differs: regenerate with python tools/examples.py"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["examples"]
    from train.data.joint import write as write_joint

    joint = tmp_path / "joint"
    write_joint(joint, [SUBSET, ROOT / "assets/episodes-egohand"])
    with pytest.raises(SystemExit, match="joint dataset"):
        examples.main(["--data", str(joint), "--out", str(tmp_path / "j")])
    assert (out / "examples.json").exists()
