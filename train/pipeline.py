"""The whole Ego-PM prediction, Algorithm 1 at inference: Stage I predicts
the action and narration of t = 2, Stage II draws frame t = 2, Stage I
predicts t = 3 from (t = 1, t̂ = 2) with the drawn frame, Stage II draws t = 3.
The PyTorch mirror of `crate/src/pipeline.rs` (batch 1; for parity tests
and evaluation).

Stage II's inputs per drawn frame t = n+1: the pooled Φ_V tokens of the two
frames before it (a `[MASK]` frame as zeros), ψ(prompt), T_A = Stage I's
hidden states over the generated narration followed by the one at its
`<ACT>`, and the action embeddings of t = n-1, n, n+1 (`slot_embedding`:
<ACT> + Φ_A(a), or [MASK]); the UNet starts from z_n noised: E(v_1) for
t = 2, and for t = 3 the latent sampled for t = 2. Stage II may draw at a
power-of-two multiple of Stage I's frame size: Stage I then reads every
frame averaged down (`at_size`), as the dataset's smaller frames are made.
With guidance scales (action, text) not 1, each step adds the scaled
difference to the UNet's output with that condition nulled
(`train.model.stage2.data.null_conditions`, as in training).
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from train.model.stage1 import N_BOXES, StageOne, action_vector, prefix_ids
from train.model.stage2 import StageTwo


@torch.no_grad()
def predict(s1: StageOne, s2: StageTwo, images: torch.Tensor, boxes: torch.Tensor | None, prompt_ids: list,
            text_ids: torch.Tensor, noise: torch.Tensor, steps: int, strength: float, first_masked: bool = False,
            callback=None, guidance=(1.0, 1.0)) -> dict:
    """images (2, 3, S, S) in [0, 1] (t = 0, 1); boxes (2, 4) or None; text_ids
    (1, max_text_len) ψ's ids of the prompt; noise (2, C, s, s) for t = 2, 3;
    callback(frame, i, t, x0, last, z_last) after every step (`last`, `z_last`:
    the frame a composite decoder lays x0's image over, and its latents).
    Returns boxes (2, 4), narration id lists, frames (2, 3, S, S), latents."""
    cfg = s1.cfg
    if cfg.states != 2 or cfg.action_mode != "embedding":
        raise ValueError("the pipeline needs the CoSMo Stage I with action embeddings")
    from train.model.stage2.data import inputs_to_c

    pool = s2.cond.cfg.vision_pool  # the conditioner's; a coarser Stage I pools them again (StageOne.embed)
    read = cfg.clip.image_size
    feats = s1.features(at_size(images, read), pool)  # (2, K, Cv)
    psi = s2.text(text_ids)  # (1, embed_dim)
    no_boxes = boxes is None
    present = torch.zeros(1, N_BOXES, dtype=torch.bool)
    present[0, 0] = True
    act = lambda b: action_vector(torch.cat([b.view(1, 1, 4), torch.zeros(1, N_BOXES - 1, 4)], 1), present,
                                  torch.zeros(1, 3), torch.zeros(1), cfg, torch.zeros(1, dtype=torch.bool))
    acts = [None if no_boxes or (k == 0 and first_masked) else act(boxes[k]) for k in range(2)]
    zero_act = torch.zeros(1, acts[1].shape[1] if acts[1] is not None else 15)
    state_feats = [None if first_masked else feats[0], feats[1]]
    out_boxes, out_narr, frames, latents = [], [], [], []
    for step in range(2):
        f = torch.stack([x if x is not None else torch.zeros_like(feats[1]) for x in state_feats])[None]
        vm = torch.tensor([[state_feats[0] is None, state_feats[1] is None]])
        a = torch.stack([x if x is not None else zero_act for x in acts], 1)
        am = torch.tensor([[acts[0] is None, acts[1] is None]])
        prefix = prefix_ids(cfg, [prompt_ids], None, am)
        narr, nxt, h_act, h_narr = s1.generate(prefix, f, vm, a, am)
        out_boxes.append(nxt[0, :4])
        out_narr.append(narr[0])
        # Stage II
        slots = [s1.slot_embedding(x if x is not None else zero_act, torch.tensor([x is None])) for x in acts]
        slots.append(s1.slot_embedding(nxt, torch.tensor([False])))
        t_a = torch.cat([h_narr[0, :len(narr[0])], h_act], 0)[None]
        vis = torch.stack([x if x is not None else torch.zeros_like(feats[1]) for x in state_feats])[None]
        inputs = (vis, psi, t_a, torch.tensor([t_a.shape[1]]), torch.stack(slots, 1), s2.box_maps(acts[1], nxt))
        c, maps = inputs_to_c(s2, inputs)
        yes = np.ones(1, dtype=bool)
        guide = [(sc, *inputs_to_c(s2, inputs, **{k: yes})) for sc, k in zip(guidance, ("drop_action", "drop_text"))
                 if sc != 1.0]
        # z_n: E(v_1) for t = 2; for t = 3 the latent just sampled (no decode-encode round trip)
        z_last = s2.vae.encode(images[1:2]) if step == 0 else latents[-1]
        last = images[1:2] if step == 0 else frames[-1]  # what a composite decoder lays its frames over
        z = s2.sample(z_last, c, noise[step:step + 1], steps, strength,
                      None if callback is None else (lambda i, t, x0, x, s=step, l=last, zl=z_last: callback(s, i, t, x0, l, zl)),
                      maps, guide)
        frame = s2.vae.decode(z, last, z_last)
        frames.append(frame)
        latents.append(z)
        # the drawn frame becomes the state t = 2 for the next step
        state_feats = [state_feats[1], s1.features(at_size(frame, read), pool)[0]]
        acts = [acts[1], nxt]
    return {"boxes": torch.stack(out_boxes), "narration": out_narr, "frames": torch.cat(frames), "latents": torch.cat(latents)}


def at_size(images: torch.Tensor, size: int) -> torch.Tensor:
    """(b, 3, S, S) at edge `size`: themselves, or their means over k x k
    blocks where S = k·size. Mirror: `egopm::pipeline::at_size`."""
    s = images.shape[-1]
    if s == size:
        return images
    if s % size:
        raise ValueError(f"{s}x{s} frames cannot be averaged down to {size}x{size}")
    return F.avg_pool2d(images, s // size)
