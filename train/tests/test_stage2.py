import torch
from safetensors.torch import load_file

from train import parity
from train.model.stage2.fusion import ConditionConfig, Conditioner


def test_fixture_is_current(tmp_path):
    parity.stage2_fixture(tmp_path)
    for f in ["cond_tiny_io.safetensors", "cond_tiny.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.allclose(ours[k], shipped[k], atol=1e-5) for k in ours), \
            f"{f}: rerun python -m train.parity"


def test_causal_blocks_padding_and_shape():
    torch.manual_seed(0)
    cfg = ConditionConfig(vision_width=12, text_width=10, stage1_width=14, width=16, heads=2, states=2)
    m = Conditioner(cfg).eval()
    vis, text = torch.randn(1, 2, 5, 12), torch.randn(1, 10)
    narr, acts = torch.randn(1, 4, 14), torch.randn(1, 3, 14)
    c = m(vis, text, narr, torch.tensor([2]), acts)
    assert c.shape == (1, 8, 16)
    narr2 = narr.clone()
    narr2[:, 2:] = torch.randn(1, 2, 14)  # padding beyond the length changes nothing
    assert torch.allclose(c, m(vis, text, narr2, torch.tensor([2]), acts))
    vis2 = vis.clone()
    vis2[:, 1] = torch.randn(5, 12)
    c2 = m(vis2, text, narr, torch.tensor([2]), acts)
    # the frames reach the queries of t=0 and t=1; the query of t=n+1=2 has no frame at or after it
    assert not torch.allclose(c[:, 0], c2[:, 0]) and not torch.allclose(c[:, 1], c2[:, 1])
    assert torch.allclose(c[:, 2], c2[:, 2]) and torch.allclose(c[:, 3:], c2[:, 3:])
