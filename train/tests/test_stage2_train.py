import os

from train import parity, stage2_train, vae_train
from train.weights import load_weights


def test_smoke_training_runs_and_exports(tmp_path):
    os.environ["EGOPM_CACHE"] = str(tmp_path / "cache")
    subset = str(parity.ROOT / "assets/episodes")
    vae_out = tmp_path / "vae"
    assert vae_train.main(["--config", "smoke", "--data", subset, "--train-split", "test", "--eval-split", "test",
                           "--threads", "1", "--steps", "4", "--out", str(vae_out)]) == 0
    out = tmp_path / "s2"
    args = ["--config", "smoke", "--data", subset, "--train-split", "test", "--threads", "1",
            "--stage1", str(parity.FIXTURES / "stage1_tiny_cosmo.safetensors"), "--vae", str(vae_out / "vae.safetensors"),
            "--clip", str(parity.FIXTURES / "clip_tiny.safetensors"), "--out", str(out)]
    assert stage2_train.main(args) == 0
    rows = (out / "loss.csv").read_text().splitlines()[1:]
    assert len(rows) == stage2_train.RUN_PRESETS["smoke"][1]
    state, cfg = load_weights(out / "stage2.safetensors", "stage2")
    assert "unet.conv_out.weight" in state and "text.proj.weight" in state and "cond.vis_cca.q.weight" in state
    assert stage2_train.main(args) == 0  # resumes at the end
