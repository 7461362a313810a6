import torch
from safetensors.torch import load_file

from train import parity
from train.vae import Vae, VaeConfig


def test_fixture_is_current(tmp_path):
    parity.vae_fixture(tmp_path)
    for f in ["vae_tiny_io.safetensors", "vae_tiny.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.equal(ours[k], shipped[k]) for k in ours), \
            f"{f}: rerun python -m train.parity"


def test_shapes_and_range():
    m = Vae(VaeConfig())
    x = torch.rand(2, 3, 64, 64)
    z = m.encode(x)
    assert z.shape == (2, 4, 16, 16)
    y = m.decode(z)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    names = set(m.state_dict())
    assert {"encoder.conv_in.weight", "encoder.block1.conv2.bias", "decoder.up2.weight", "decoder.conv_out.bias"} <= names
