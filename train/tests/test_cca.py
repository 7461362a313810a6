import torch
from safetensors.torch import load_file

from train import parity
from train.model.stage2.cca import CausalCrossAttention, block_mask


def test_fixture_is_current(tmp_path):
    parity.cca_fixture(tmp_path)
    for f in ["cca_tiny_io.safetensors", "cca_tiny.safetensors"]:
        ours, shipped = load_file(str(tmp_path / f)), load_file(str(parity.FIXTURES / f))
        assert ours.keys() == shipped.keys() and all(torch.allclose(ours[k], shipped[k], atol=1e-5) for k in ours), \
            f"{f}: rerun python -m train.parity"


def test_mask_is_same_or_later_time_steps():
    m = block_mask(torch.tensor([1, 2, 3]), torch.tensor([1, 1, 2, 2, 3, 3]))
    assert m.tolist() == [[True] * 6, [False, False, True, True, True, True], [False] * 4 + [True, True]]


def test_earlier_tokens_do_not_reach_later_queries():
    torch.manual_seed(0)
    m = CausalCrossAttention(16, 12, 2)
    q, a = torch.randn(1, 3, 16), torch.randn(1, 6, 12)
    b = a.clone()
    b[:, :2] = torch.randn(1, 2, 12)
    t_q, t_kv = torch.tensor([1, 2, 3]), torch.tensor([1, 1, 2, 2, 3, 3])
    ya, yb = m(q, a, t_q, t_kv), m(q, b, t_q, t_kv)
    assert not torch.allclose(ya[0, 0], yb[0, 0]) and torch.allclose(ya[0, 1:], yb[0, 1:])
    # a query with no allowed token gets only the output bias, no NaN
    y = m(q, a, torch.tensor([1, 2, 9]), t_kv)
    assert torch.allclose(y[0, 2], m.out.bias)
