import torch
from safetensors.torch import load_file

from train import parity


def test_fixture_is_current(tmp_path):
    import shutil

    for f in ["stage1_tiny_cosmo.safetensors", "stage1_tiny_io.safetensors"]:
        shutil.copy(parity.FIXTURES / f, tmp_path / f)
    parity.pipeline_fixture(tmp_path)
    for f in ["pipeline_tiny_io.safetensors", "stage2_tiny.safetensors", "pipeline_tiny_composite_io.safetensors",
              "stage2_tiny_composite.safetensors", "stage2_tiny_flow.safetensors", "pipeline_tiny_flow_io.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.allclose(ours[k], shipped[k], atol=1e-6) for k in ours), \
            f"{f}: rerun python -m train.parity"
    io = load_file(str(parity.FIXTURES / "pipeline_tiny_io.safetensors"))
    assert io["frames"].shape == (2, 3, 64, 64) and io["frames"].min() >= 0 and io["frames"].max() <= 1
