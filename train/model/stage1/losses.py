"""Stage I training objectives (paper, Method, "Training Objectives").

L_act(b̂, b) = L1(b̂, b) + λ2 · L_GIoU(b̂, b) on hand boxes (normalized xyxy),
plus L1 on the robot state (end-effector xyz, gripper) for robot data;
L_CoSMo = L_lang,1 + λ1 · L_act,1 + L_lang,2 + λ1 · L_act,2 over the two
rollout steps of Algorithm 1 (t = 2 from (t = 0, t = 1), t = 3 from
(t = 1, t̂ = 2)). λ1 = 0.1 and λ2 = 0.01 are the paper's values.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from train.geometry import giou

LAMBDA1 = 0.1
LAMBDA2 = 0.01


def action_loss(pred_boxes: torch.Tensor, boxes: torch.Tensor, box_mask: torch.Tensor,
                pred_state: torch.Tensor | None = None, state: torch.Tensor | None = None,
                lambda2: float = LAMBDA2) -> torch.Tensor:
    """L_act over a batch. Boxes (b, k, 4) with `box_mask` (b, k) marking the
    boxes present; robot state (b, s) when given. Means over present boxes."""
    m = box_mask.float()
    n = m.sum().clamp(min=1.0)
    l1 = ((pred_boxes - boxes).abs().sum(-1) * m).sum() / n
    lg = ((1.0 - giou(pred_boxes, boxes)) * m).sum() / n
    loss = l1 + lambda2 * lg
    if pred_state is not None and state is not None:
        loss = loss + F.l1_loss(pred_state, state, reduction="none").sum(-1).mean()
    return loss


def cosmo_loss(lang1: torch.Tensor, act1: torch.Tensor, lang2: torch.Tensor, act2: torch.Tensor,
               lambda1: float = LAMBDA1) -> torch.Tensor:
    """L_CoSMo from the per-step language and action losses."""
    return lang1 + lambda1 * act1 + lang2 + lambda1 * act2
