import torch
from safetensors.torch import load_file

from train import parity
from train.model.stage2.unet import Unet, UnetConfig, timestep_embedding


def test_fixture_is_current(tmp_path):
    parity.unet_fixture(tmp_path)
    for f in ["unet_tiny_io.safetensors", "unet_tiny.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.allclose(ours[k], shipped[k], atol=1e-5) for k in ours), \
            f"{f}: rerun python -m train.parity"


def test_shapes_and_conditioning_matter():
    torch.manual_seed(0)
    m = Unet(UnetConfig(channels=16, cond_width=12, heads=2, groups=4, time_dim=24))
    z, zl = torch.randn(2, 4, 16, 16), torch.randn(2, 4, 16, 16)
    c = torch.randn(2, 7, 12)
    y = m(z, torch.tensor([1, 999]), c, zl)
    assert y.shape == z.shape
    assert not torch.allclose(y, m(z, torch.tensor([1, 999]), c * 2, zl))  # C reaches the output
    assert not torch.allclose(y, m(z, torch.tensor([500, 500]), c, zl))  # so does t
    e = timestep_embedding(torch.tensor([0, 10]), 8)
    assert e.shape == (2, 8) and torch.allclose(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))
