import pytest
import torch
from safetensors.torch import load_file

from train import parity
from train.model.stage2.vae import Vae, VaeConfig


def test_fixture_is_current(tmp_path):
    parity.vae_fixture(tmp_path)
    for f in ["vae_tiny_io.safetensors", "vae_tiny.safetensors", "vae_tiny_shuffle.safetensors",
              "vae_tiny_shuffle_io.safetensors", "vae_tiny_composite.safetensors", "vae_tiny_composite_io.safetensors",
              "vae_tiny_deep.safetensors", "vae_tiny_deep_io.safetensors", "vae_tiny_unshuffle.safetensors",
              "vae_tiny_unshuffle_io.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.allclose(ours[k], shipped[k], atol=1e-5) for k in ours), \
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


def test_unshuffled_encoder_skips_the_first_resolutions():
    """Leading encoder widths of 0: the frame's pixel blocks become channels
    and the first convolution runs at that resolution; zeros elsewhere are refused."""
    cfg = VaeConfig(image_size=32, latent_channels=8, enc_channels=[0, 0, 6, 10], dec_channels=[12, 8, 8, 0])
    m = Vae(cfg)
    assert cfg.unshuffled == 2 and m.encoder.conv_in.weight.shape == (6, 48, 3, 3)
    assert {n for n, _ in m.encoder.named_children()} == {"conv_in", "block2", "down3", "block3", "conv_out"}
    assert m.encode(torch.rand(2, 3, 32, 32)).shape == (2, 8, 4, 4)
    for bad in ([6, 0, 6, 10], [0, 0, 0, 0]):
        with pytest.raises(ValueError):
            VaeConfig(image_size=32, latent_channels=8, enc_channels=bad, dec_channels=[12, 8, 8, 0]).validate()


def test_smoke_training_learns_and_exports(tmp_path):
    from train.model.stage2 import vae_train
    from train.io.weights import load_weights

    out = tmp_path / "run"
    args = ["--config", "smoke", "--data", str(parity.ROOT / "assets/episodes"), "--train-split", "test",
            "--eval-split", "test", "--threads", "1", "--out", str(out)]
    assert vae_train.main(args) == 0
    losses = [float(r.split(",")[1]) for r in (out / "loss.csv").read_text().splitlines()[1:]]
    assert len(losses) == 30 and sum(losses[-5:]) < sum(losses[:5])
    _, cfg = load_weights(out / "vae.safetensors", "vae")
    assert cfg["scaling_factor"] > 0 and cfg["scaling_factor"] != 1.0


def test_psnr_and_ssim_by_hand():
    from train.eval.metrics import psnr, ssim

    a = torch.full((1, 3, 16, 16), 0.5)
    assert torch.isclose(psnr(a, a + 0.1), torch.tensor(20.0))  # mse 0.01
    assert torch.isclose(ssim(a, a), torch.tensor(1.0))
    assert ssim(a, torch.rand(1, 3, 16, 16)) < 0.5


def test_metrics_fixture_is_current(tmp_path):
    parity.metrics_fixture(tmp_path)
    assert (tmp_path / "metrics_cases.json").read_text() == (parity.FIXTURES / "metrics_cases.json").read_text()


def test_composite_decoder_copies_what_did_not_move():
    import json

    import pytest

    from train.distill.decoder import composite_init

    plain = Vae(VaeConfig(dec_channels=[32, 16, 0]))
    comp = Vae(VaeConfig(dec_channels=[32, 16, 0], composite=True))
    assert "composite" not in json.loads(plain.cfg.to_json()) and json.loads(comp.cfg.to_json())["composite"] is True
    sd = {k[len("decoder."):]: v for k, v in plain.state_dict().items() if k.startswith("decoder.")}
    comp.decoder.load_state_dict(composite_init(sd))
    z = torch.randn(2, 4, 16, 16)
    with torch.no_grad():
        y = plain.decode(z)
        assert torch.allclose(comp.decode(z), y, atol=1e-6)  # no last frame: the decoder's own frame, as before
        # a last frame equal to the decoded one except in a patch: outside it the output is the last frame
        last = y.clone()
        last[:, :, 20:30, 20:30] = (last[:, :, 20:30, 20:30] + 0.5) % 1.0
        assert torch.allclose(comp.decode(z, last), y, atol=1e-6)  # no last latents: no composite
        out = comp.decode(z, last, z)  # the latents' change is zero: the colours are the plain decoder's
        inside = torch.zeros_like(y, dtype=torch.bool)
        inside[:, :, 20:30, 20:30] = True
        assert torch.allclose(out[~inside], last[~inside], atol=1e-6)
        # where it moved (by far more than the threshold) the decoded frame shows through
        far = (y - last).abs().sum(1, keepdim=True).expand_as(y) > 0.5
        assert (out[far & inside] - y[far & inside]).abs().max() < 0.05
    with pytest.raises(ValueError, match="pixel-shuffle"):
        VaeConfig(composite=True).validate()
