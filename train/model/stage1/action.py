"""The action of a state (paper, Method, Stage I, "action intent encoder"
and decoder): up to two hand boxes with their presence, plus the robot's
end-effector xyz and gripper when known, as one vector; the 3-layer MLPs
Φ_A (`act_enc`) and the decoder (`act_dec`) are `Mlp3`s over it, and the
"action as plain text" ablation writes a box as eight digit tokens. The
PyTorch mirror of the action part of `crate/src/model/stage1/mod.rs`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from train.model.stage1 import StageOneConfig

N_BOXES = 2
STATE_DIM = 4  # end-effector xyz + gripper opening
ACTION_DIM = N_BOXES * 4 + N_BOXES + STATE_DIM + 1  # boxes, presence, state, has-state flag
TEXT_DIGITS = 8  # one box, two digits per coordinate


class Mlp3(nn.Module):
    """Three linear layers with SiLU between them (`fc1`, `fc2`, `fc3`)."""

    def __init__(self, d_in: int, hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc3 = nn.Linear(hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(F.silu(self.fc2(F.silu(self.fc1(x)))))


def decode_action(raw: torch.Tensor, cfg: "StageOneConfig | None" = None, anchor: torch.Tensor | None = None,
                  anchor_ok: torch.Tensor | None = None) -> torch.Tensor:
    """Decoder output (..., ACTION_DIM - 1) -> an action vector (..., ACTION_DIM).

    A box slot that the last input state has (`anchor` its action vector,
    `anchor_ok` its slot not [MASK]) is that box plus `anchor_step` x the
    output, corners re-ordered: the decoder predicts the motion. Other
    slots are absolute: sigmoid centre and size. Then presence
    probabilities, the normalized robot state, and has-state = 1."""
    nb = N_BOXES
    out = raw[..., : 4 * nb].unflatten(-1, (nb, 4))
    cxcywh = torch.sigmoid(out)
    c, wh = cxcywh[..., :2], cxcywh[..., 2:]
    boxes = torch.cat([c - wh * 0.5, c + wh * 0.5], -1).clamp(0.0, 1.0)
    if anchor is not None and cfg is not None and cfg.anchor_step > 0:
        rel = (anchor[..., : 4 * nb].unflatten(-1, (nb, 4)) + cfg.anchor_step * out).clamp(0.0, 1.0)
        rel = torch.cat([torch.minimum(rel[..., :2], rel[..., 2:]), torch.maximum(rel[..., :2], rel[..., 2:])], -1)
        use = anchor_ok[..., None] & (anchor[..., 4 * nb: 5 * nb] > 0.5)
        boxes = torch.where(use[..., None], rel, boxes)
    presence = torch.sigmoid(raw[..., 4 * nb: 5 * nb])
    state = raw[..., 5 * nb: 5 * nb + STATE_DIM]
    one = torch.ones_like(raw[..., :1])
    return torch.cat([boxes.flatten(-2), presence, state, one], -1)


def presence_logits(raw: torch.Tensor) -> torch.Tensor:
    return raw[..., 4 * N_BOXES: 5 * N_BOXES]


def box_digits(box: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyxy in [0, 1] -> (..., 8) digits 0..9 (two per coordinate, 00..99)."""
    q = (box.clamp(0.0, 1.0) * 99.0).round().long()
    return torch.stack([q // 10, q % 10], -1).flatten(-2)


def digits_box(d: torch.Tensor) -> torch.Tensor:
    """(..., 8) digits -> (..., 4) xyxy; an inverted box becomes a point box."""
    q = d.unflatten(-1, (4, 2))
    v = (q[..., 0] * 10 + q[..., 1]).float() / 99.0
    x0, x1 = torch.minimum(v[..., 0], v[..., 2]), torch.maximum(v[..., 0], v[..., 2])
    y0, y1 = torch.minimum(v[..., 1], v[..., 3]), torch.maximum(v[..., 1], v[..., 3])
    return torch.stack([x0, y0, x1, y1], -1)


def action_vector(boxes: torch.Tensor, present: torch.Tensor, ee: torch.Tensor, gripper: torch.Tensor,
                  cfg: StageOneConfig, has_state: torch.Tensor | None = None) -> torch.Tensor:
    """Boxes (b, 2, 4), presence (b, 2) bool, ee xyz (b, 3), gripper (b,) -> (b, ACTION_DIM).
    Where `has_state` (b,) is False the robot state is zeros and its flag 0
    (boxes alone, as the CLI gives them)."""
    mean = torch.tensor(cfg.state_mean)
    scale = torch.tensor(cfg.state_scale)
    state = (torch.cat([ee, gripper[:, None]], -1) - mean) / scale
    flag = torch.ones_like(gripper[:, None]) if has_state is None else has_state.float()[:, None]
    boxes = boxes * present[..., None]
    return torch.cat([boxes.flatten(1), present.float(), state * flag, flag], -1)
