"""The loss terms against values worked out by hand."""

import torch

from train.geometry import giou
from train.model.stage1.losses import LAMBDA1, LAMBDA2, action_loss, cosmo_loss


def test_giou_by_hand():
    a = torch.tensor([0.0, 0.0, 0.2, 0.2])
    # same box: 1
    assert torch.isclose(giou(a, a), torch.tensor(1.0))
    # half overlap: inter 0.02, union 0.06, hull 0.06 -> 1/3
    b = torch.tensor([0.1, 0.0, 0.3, 0.2])
    assert torch.isclose(giou(a, b), torch.tensor(1 / 3), atol=1e-6)
    # disjoint: inter 0, union 0.08, hull 0.6 x 0.2 = 0.12 -> 0 - (0.12 - 0.08) / 0.12 = -1/3
    c = torch.tensor([0.4, 0.0, 0.6, 0.2])
    assert torch.isclose(giou(a, c), torch.tensor(-1 / 3), atol=1e-6)


def test_action_loss_by_hand():
    pred = torch.tensor([[[0.1, 0.0, 0.3, 0.2], [0.5, 0.5, 0.6, 0.6]]])
    gt = torch.tensor([[[0.0, 0.0, 0.2, 0.2], [0.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, False]])  # the second box is absent and must not count
    # L1 = |0.1| + 0 + |0.1| + 0 = 0.2; 1 - GIoU = 2/3
    want = 0.2 + LAMBDA2 * (2 / 3)
    assert torch.isclose(action_loss(pred, gt, mask), torch.tensor(want), atol=1e-6)
    # robot state adds a plain L1 (summed over dims, mean over the batch)
    ps, s = torch.tensor([[0.1, 0.2, 0.3, 1.0]]), torch.tensor([[0.0, 0.2, 0.5, 0.5]])
    assert torch.isclose(action_loss(pred, gt, mask, ps, s), torch.tensor(want + 0.8), atol=1e-6)


def test_cosmo_loss_weights():
    assert LAMBDA1 == 0.1 and LAMBDA2 == 0.01  # the paper's values
    got = cosmo_loss(torch.tensor(2.0), torch.tensor(3.0), torch.tensor(5.0), torch.tensor(7.0))
    assert torch.isclose(got, torch.tensor(2.0 + 0.3 + 5.0 + 0.7))


def test_giou_loss_has_gradients_for_disjoint_boxes():
    p = torch.tensor([[[0.4, 0.0, 0.6, 0.2]]], requires_grad=True)
    action_loss(p, torch.tensor([[[0.0, 0.0, 0.2, 0.2]]]), torch.tensor([[True]])).backward()
    assert p.grad.abs().sum() > 0
