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
