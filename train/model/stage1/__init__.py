"""Stage I: explicit action modeling with Consecutive State Modeling (paper,
Method, "Stage I", "Consecutive State Modeling", Appendix Algorithm 1). The
PyTorch mirror of `crate/src/model/stage1/mod.rs`; the module tree is the weight names.

A state is a frame and the hand action at that frame. The autoregressive
model reads a fixed layout (every row of a batch has the same positions):

    [BOS]
    per input state:  <STATE> <IMG> F(v) x K </IMG> <ACT>+Φ_A(a) </STATE>
    <PROMPT> prompt ids, [PAD] up to max_prompt_tokens
    <NARR> narration ids of the next action ... <ACT>

- Φ_V (`vision`) is the frozen CLIP vision encoder; its tokens are reduced
  to K = 1 + (grid / vision_pool)^2 (the class token and an average-pooled
  patch grid) and projected by F (`proj`) to the model width.
- Φ_A (`act_enc`) embeds an action (hand boxes, their presence, robot state)
  into the `<ACT>` slot of a state; the decoder (`act_dec`) reads the hidden
  state at the generated `<ACT>` that closes the narration and returns the
  next state's action. Both are 3-layer MLPs.
- `[MASK]`: a missing state (t = 0 with no history) puts the `[MASK]` token
  embedding in all its vision slots and its action slot; boxes not given put
  `[MASK]` in the action slot only.
- CoSMo (`states = 2`): t = 2 is predicted from (t = 0, t = 1), then t = 3
  from (t = 1, t̂ = 2) where t̂ = 2 carries the *predicted* action (Φ_A of the
  decoder's output) and, for its frame, the ground-truth frame in training
  with probability `p_frame_step2` and `[MASK]` otherwise (Stage I alone
  has no predicted frame; Stage II supplies one). `states = 1` is the
  no-CoSMo ablation: one state in.
- `action_mode = "text"` is the "action as plain text" ablation: the action
  slot holds the first box written as eight digit tokens (two per
  coordinate, 00..99) instead of Φ_A, and the model writes the next box the
  same way after its `<ACT>`; no encoder or decoder.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import nn

from train.config import JsonConfig
from train.model.clip import ClipConfig, VisionEncoder
from train.model.layers import LN_EPS, Block
from train.model.stage1.action import (ACTION_DIM, N_BOXES, STATE_DIM, TEXT_DIGITS, Mlp3, action_vector, box_digits,
                                       decode_action, digits_box)


@dataclass
class StageOneConfig(JsonConfig):
    """One schema for both sides (`egopm::model::stage1::StageOneConfig`)."""

    NESTED = {"clip": ClipConfig}

    clip: ClipConfig = field(default_factory=ClipConfig)
    width: int = 192
    layers: int = 4
    heads: int = 4
    mlp_ratio: int = 4
    vision_pool: int = 2
    action_hidden: int = 256
    anchor_step: float = 0.1  # decoded boxes = last input box + this x output (0: absolute boxes)
    states: int = 2  # 2 = CoSMo, 1 = the single-state ablation
    action_mode: str = "embedding"  # or "text"
    max_prompt_tokens: int = 16
    # the prompt's [PAD]s are no position's keys, so inference can leave them
    # out of the sequence (the same result; the student's shorter prefix)
    mask_prompt_pad: bool = False
    max_narration_tokens: int = 12
    # the action decoder reads the input states' actions ([MASK]ed ones as zeros) beside the <ACT>
    # state: the motion the box-only baseline reads, given to the decoder directly (the head round's
    # --with-actions; docs/TRAINING.md)
    act_dec_actions: bool = False
    vocab_size: int = 494
    # robot state normalization: (x - mean) / scale
    state_mean: list = field(default_factory=lambda: [0.0, 0.7, 0.15, 0.0])
    state_scale: list = field(default_factory=lambda: [0.2, 0.2, 0.15, 1.0])
    # special ids of the tokenizer
    pad_id: int = 0
    bos_id: int = 1
    eos_id: int = 2
    mask_id: int = 3
    act_id: int = 4
    img_start_id: int = 5
    img_end_id: int = 6
    state_start_id: int = 7
    state_end_id: int = 8
    prompt_id: int = 9
    narr_id: int = 10
    digit_ids: list = field(default_factory=lambda: list(range(26, 36)))

    def validate(self) -> "StageOneConfig":
        self.clip.validate()
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by {self.heads} heads")
        g = self.clip.image_size // self.clip.patch_size
        if self.vision_pool < 1 or g % self.vision_pool:
            raise ValueError(f"vision_pool {self.vision_pool} does not divide the {g}x{g} patch grid")
        if self.max_narration_tokens < 1:
            raise ValueError(f"max_narration_tokens must be at least 1, not {self.max_narration_tokens}")
        if self.states not in (1, 2):
            raise ValueError(f"states must be 1 or 2, not {self.states}")
        if self.action_mode not in ("embedding", "text"):
            raise ValueError(f"action_mode must be 'embedding' or 'text', not {self.action_mode!r}")
        if self.act_dec_actions and self.action_mode != "embedding":
            raise ValueError("act_dec_actions needs action_mode 'embedding' (the text mode has no decoder)")
        if len(self.state_mean) != STATE_DIM or len(self.state_scale) != STATE_DIM:
            raise ValueError(f"state_mean and state_scale need {STATE_DIM} values")
        if len(self.digit_ids) != 10:
            raise ValueError("digit_ids needs the ids of '0'..'9'")
        return self

    @property
    def vision_tokens(self) -> int:
        g = self.clip.image_size // self.clip.patch_size // self.vision_pool
        return 1 + g * g

    @property
    def action_slots(self) -> int:
        return 1 if self.action_mode == "embedding" else 1 + TEXT_DIGITS

    @property
    def state_len(self) -> int:
        return 4 + self.vision_tokens + self.action_slots

    @property
    def narr_start(self) -> int:
        """Position of <NARR>; narration ids follow it."""
        return 1 + self.states * self.state_len + 1 + self.max_prompt_tokens

    @property
    def out_len(self) -> int:
        """Tokens after <NARR>: narration, <ACT>, and the digits in text mode."""
        return self.max_narration_tokens + 1 + (TEXT_DIGITS if self.action_mode == "text" else 0)

    @property
    def max_seq(self) -> int:
        return self.narr_start + 1 + self.out_len


def dec_width(cfg: StageOneConfig) -> int:
    """The action decoder's input: the <ACT> state, and with `act_dec_actions` the input actions."""
    return cfg.width + (cfg.states * ACTION_DIM if cfg.act_dec_actions else 0)


def dec_inputs(actions: torch.Tensor, act_masked: torch.Tensor) -> torch.Tensor:
    """The input actions (b, states, ACTION_DIM) as the decoder reads them: [MASK]ed slots zero."""
    return torch.where(act_masked[..., None], 0.0, actions)


def dec_input(cfg: StageOneConfig, h_act: torch.Tensor, inputs: torch.Tensor | None) -> torch.Tensor:
    """What `act_dec` reads: h_act, then with `act_dec_actions` the flattened input actions."""
    if not cfg.act_dec_actions:
        return h_act
    if inputs is None:
        raise ValueError("this model's action decoder reads the input actions: pass them")
    return torch.cat([h_act, inputs.flatten(-2)], -1)


def vision_slots(cfg: StageOneConfig, s: int) -> int:
    """First vision position of state s."""
    return 1 + s * cfg.state_len + 2


def action_slot(cfg: StageOneConfig, s: int) -> int:
    """Position of the <ACT> of state s (its digits follow in text mode)."""
    return vision_slots(cfg, s) + cfg.vision_tokens + 1


def prompt_pad_mask(ids: torch.Tensor, cfg: StageOneConfig) -> torch.Tensor:
    """(b, L) bool: the [PAD]s of the prompt slots (between <PROMPT> and <NARR>)."""
    p0 = 1 + cfg.states * cfg.state_len
    pos = torch.arange(ids.shape[1])
    return (ids == cfg.pad_id) & (pos > p0) & (pos < cfg.narr_start)


def repool(feats: torch.Tensor, cfg: StageOneConfig) -> torch.Tensor:
    """Pooled features (…, 1 + g'², c) of a finer pooling -> (…, K, c) at
    cfg.vision_pool (averages of equal blocks: the same as pooling the patch
    grid directly)."""
    *lead, n, c = feats.shape
    gf = int(round((n - 1) ** 0.5))
    g = cfg.clip.image_size // cfg.clip.patch_size // cfg.vision_pool
    if gf * gf != n - 1 or gf % g:
        raise ValueError(f"cannot pool {n} tokens to {cfg.vision_tokens}")
    f = gf // g
    grid = feats[..., 1:, :].reshape(-1, g, f, g, f, c).mean((2, 4)).reshape(*lead, g * g, c)
    return torch.cat([feats[..., :1, :], grid], -2)


def pool_tokens(tokens: torch.Tensor, cfg: StageOneConfig) -> torch.Tensor:
    """(b, 1 + g*g, c) CLIP tokens -> (b, K, c): the class token, then the
    patch grid average-pooled by vision_pool (row-major)."""
    b, n, c = tokens.shape
    g = cfg.clip.image_size // cfg.clip.patch_size
    p = cfg.vision_pool
    grid = tokens[:, 1:].reshape(b, g // p, p, g // p, p, c).mean((2, 4)).reshape(b, -1, c)
    return torch.cat([tokens[:, :1], grid], 1)


class StageOne(nn.Module):
    def __init__(self, cfg: StageOneConfig):
        super().__init__()
        self.cfg = cfg.validate()
        w = cfg.width
        self.vision = VisionEncoder(cfg.clip)
        for p in self.vision.parameters():
            p.requires_grad_(False)
        self.proj = nn.Linear(cfg.clip.vision_width, w)
        self.token_embed = nn.Embedding(cfg.vocab_size, w)
        self.pos_embed = nn.Parameter(torch.randn(cfg.max_seq, w) * 0.01)
        self.blocks = nn.ModuleList(Block(w, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers))
        self.ln_final = nn.LayerNorm(w, eps=LN_EPS)
        self.lm_head = nn.Linear(w, cfg.vocab_size, bias=False)
        if cfg.action_mode == "embedding":
            self.act_enc = Mlp3(ACTION_DIM, cfg.action_hidden, w)
            self.act_dec = Mlp3(dec_width(cfg), cfg.action_hidden, ACTION_DIM - 1)

    def features(self, images: torch.Tensor, pool: int | None = None) -> torch.Tensor:
        """(b, 3, S, S) in [0, 1] -> (b, K, vision_width): Φ_V's pooled tokens
        (frozen), by this model's vision_pool or `pool` (Stage II's)."""
        cfg = self.cfg if pool is None else replace(self.cfg, vision_pool=pool)
        with torch.no_grad():
            return pool_tokens(self.vision.tokens(images), cfg)

    def embed(self, ids, feats, vis_masked, actions, act_masked):
        """Input embeddings of a batch in the fixed layout.

        ids (b, L) long; feats (b, states, K, Cv); vis_masked (b, states) bool;
        actions (b, states, ACTION_DIM) (ignored in text mode, where the ids
        hold the digits); act_masked (b, states) bool. Features of a finer
        pooling (the teacher's, as the split caches them) are pooled to
        this model's."""
        cfg = self.cfg
        if feats.shape[2] != cfg.vision_tokens:
            feats = repool(feats, cfg)
        x = self.token_embed(ids)
        mask_e = self.token_embed.weight[cfg.mask_id]
        parts = []
        pos = 0
        for s in range(cfg.states):
            v0 = vision_slots(cfg, s)
            a0 = action_slot(cfg, s)
            v = self.proj(feats[:, s])  # (b, K, w)
            v = torch.where(vis_masked[:, s, None, None], mask_e.expand_as(v), v)
            parts += [x[:, pos:v0], v]
            if cfg.action_mode == "embedding":
                a = x[:, a0] + self.act_enc(actions[:, s])
                a = torch.where(act_masked[:, s, None], mask_e.expand_as(a), a)
                parts += [x[:, v0 + cfg.vision_tokens:a0], a[:, None]]
                pos = a0 + 1
            else:
                pos = v0 + cfg.vision_tokens
        parts.append(x[:, pos:])
        x = torch.cat(parts, 1)
        return x + self.pos_embed[: x.shape[1]]

    def slot_embedding(self, actions: torch.Tensor, masked: torch.Tensor) -> torch.Tensor:
        """What stands at a state's <ACT> slot: <ACT> + Φ_A(a), or the [MASK]
        embedding. actions (b, ACTION_DIM), masked (b,) -> (b, width). Stage
        II's action embedding of a time step."""
        cfg = self.cfg
        a = self.token_embed.weight[cfg.act_id] + self.act_enc(actions)
        return torch.where(masked[:, None], self.token_embed.weight[cfg.mask_id].expand_as(a), a)

    def hidden(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x, causal=True, key_mask=key_mask)
        return self.ln_final(x)

    def forward(self, ids, feats, vis_masked, actions, act_masked):
        """-> (logits (b, L, vocab), hidden (b, L, w)). With
        `mask_prompt_pad` the rows at the prompt's [PAD]s are computed but
        nothing reads them (no position attends to them)."""
        km = prompt_pad_mask(ids, self.cfg) if self.cfg.mask_prompt_pad else None
        h = self.hidden(self.embed(ids, feats, vis_masked, actions, act_masked), km)
        return self.lm_head(h), h

    def decode(self, h_act: torch.Tensor, inputs: torch.Tensor | None = None) -> torch.Tensor:
        """(…, w) hidden at the generated <ACT> -> raw decoder output (…, ACTION_DIM - 1); with
        `act_dec_actions`, `inputs` (…, states, ACTION_DIM) are the input actions (`dec_inputs`)."""
        return self.act_dec(dec_input(self.cfg, h_act, inputs))

    @torch.no_grad()
    def generate(self, ids, feats, vis_masked, actions, act_masked):
        """Greedy generation after <NARR>, batched (every row has the same
        layout). `ids` holds the prefix up to and including <NARR>. Returns
        (narration ids per row (list of lists), action vectors (b, ACTION_DIM) or
        digits (b, 8) in text mode, hidden at the <ACT> (b, w), hidden at the
        narration positions (b, n_max, w) with the row lengths)."""
        cfg = self.cfg
        b = ids.shape[0]
        done = torch.zeros(b, dtype=torch.bool)
        narr = [[] for _ in range(b)]
        act_pos = torch.full((b,), -1, dtype=torch.long)
        seq = ids
        for i in range(cfg.max_narration_tokens + 1):
            logits, h = self.forward(seq, feats, vis_masked, actions, act_masked)
            nxt = logits[:, -1].argmax(-1)
            if i == cfg.max_narration_tokens:
                nxt = torch.full_like(nxt, cfg.act_id)
            nxt = torch.where(done, torch.full_like(nxt, cfg.pad_id), nxt)
            for r in range(b):
                if not done[r]:
                    if nxt[r] == cfg.act_id:
                        act_pos[r] = seq.shape[1]
                    else:
                        narr[r].append(int(nxt[r]))
            done = done | (nxt == cfg.act_id)
            seq = torch.cat([seq, nxt[:, None]], 1)
            if bool(done.all()):
                break
        if cfg.action_mode == "text":
            # the 8 digits after each row's <ACT>, restricted to digit tokens
            digits = torch.zeros(b, TEXT_DIGITS, dtype=torch.long)
            rows = [self._digits_after(seq[r:r + 1], feats[r:r + 1], vis_masked[r:r + 1], actions[r:r + 1],
                                       act_masked[r:r + 1], int(act_pos[r])) for r in range(b)]
            for r, d in enumerate(rows):
                digits[r] = d
            _, h = self.forward(seq, feats, vis_masked, actions, act_masked)
            h_act = h[torch.arange(b), act_pos]
            return narr, digits, h_act, narr_hidden(h, narr, cfg)
        _, h = self.forward(seq, feats, vis_masked, actions, act_masked)
        h_act = h[torch.arange(b), act_pos]
        last = cfg.states - 1
        act = decode_action(self.decode(h_act, dec_inputs(actions, act_masked)), cfg, actions[:, last], ~act_masked[:, last])
        return narr, act, h_act, narr_hidden(h, narr, cfg)

    def _digits_after(self, seq, feats, vis_masked, actions, act_masked, act_pos):
        cfg = self.cfg
        seq = seq[:, : act_pos + 1]
        digit_ids = torch.tensor(cfg.digit_ids)
        out = []
        for _ in range(TEXT_DIGITS):
            logits, _ = self.forward(seq, feats, vis_masked, actions, act_masked)
            d = logits[0, -1, digit_ids].argmax()
            out.append(int(d))
            seq = torch.cat([seq, digit_ids[d].view(1, 1)], 1)
        return torch.tensor(out)


def narr_hidden(h: torch.Tensor, narr: list, cfg: StageOneConfig):
    """Hidden states at the narration positions: the input position of each
    generated narration token (position narr_start + 1 + i)."""
    start = cfg.narr_start + 1
    n = max((len(r) for r in narr), default=0)
    out = torch.zeros(h.shape[0], n, h.shape[2])
    for r, ids in enumerate(narr):
        out[r, : len(ids)] = h[r, start:start + len(ids)]
    return out


def prefix_ids(cfg: StageOneConfig, prompts: list, digits: torch.Tensor | None = None,
               act_masked: torch.Tensor | None = None) -> torch.Tensor:
    """(b, narr_start + 1) ids of the fixed prefix, ending with <NARR>. Vision
    slots hold [PAD] (replaced by features); in text mode `digits` (b, states, 8)
    fill the action slots, [MASK] where `act_masked`."""
    b = len(prompts)
    ids = torch.full((b, cfg.narr_start + 1), cfg.pad_id, dtype=torch.long)
    ids[:, 0] = cfg.bos_id
    digit_ids = torch.tensor(cfg.digit_ids)
    for s in range(cfg.states):
        st = 1 + s * cfg.state_len
        v0 = vision_slots(cfg, s)
        a0 = action_slot(cfg, s)
        ids[:, st] = cfg.state_start_id
        ids[:, st + 1] = cfg.img_start_id
        ids[:, v0 + cfg.vision_tokens] = cfg.img_end_id
        ids[:, a0] = cfg.act_id
        if cfg.action_mode == "text":
            d = digit_ids[digits[:, s]]
            d = torch.where(act_masked[:, s, None], torch.full_like(d, cfg.mask_id), d)
            ids[:, a0 + 1: a0 + 1 + TEXT_DIGITS] = d
        ids[:, st + cfg.state_len - 1] = cfg.state_end_id
    p0 = 1 + cfg.states * cfg.state_len
    ids[:, p0] = cfg.prompt_id
    for r, p in enumerate(prompts):
        p = list(p)[: cfg.max_prompt_tokens]
        ids[r, p0 + 1: p0 + 1 + len(p)] = torch.tensor(p, dtype=torch.long)
    ids[:, cfg.narr_start] = cfg.narr_id
    return ids


@torch.no_grad()
def predict(model: StageOne, feats: torch.Tensor, first_masked: torch.Tensor, boxes: torch.Tensor | None,
            prompts: list):
    """The two-step greedy rollout, as `StageOne::predict` in Rust does it.

    feats (b, 2, K, Cv): Φ_V features of the two input frames (t = 0, 1);
    first_masked (b,) bool: t = 0 is the [MASK] state; boxes (b, 2, 4): the
    first hand box of each input frame, or None (no action history). Inputs
    carry boxes only (no robot state). The predicted state t = 2 enters step
    2 with its predicted action and a [MASK] frame. Returns boxes (b, 2, 4)
    for t = 2, 3 and the narration id lists of both steps."""
    cfg = model.cfg
    b = feats.shape[0]
    nb = torch.full((b,), boxes is None)
    no = torch.zeros(b, dtype=torch.bool)
    bx = boxes if boxes is not None else torch.zeros(b, 2, 4)
    present = torch.zeros(b, N_BOXES, dtype=torch.bool)
    present[:, 0] = True
    acts = torch.stack([action_vector(torch.cat([bx[:, s, None], torch.zeros(b, N_BOXES - 1, 4)], 1), present,
                                      torch.zeros(b, 3), torch.zeros(b), cfg, no) for s in range(2)], 1)
    digits = box_digits(bx)  # (b, 2, 8)
    if cfg.states == 2:
        steps = [(feats, torch.stack([first_masked, no], 1), torch.stack([first_masked | nb, nb], 1), acts, digits),
                 (feats[:, [1, 1]], torch.stack([no, ~no], 1), torch.stack([nb, no], 1), acts[:, [1, 1]],
                  digits[:, [1, 1]])]
        s_hat = 1
    else:
        steps = [(feats[:, 1:], no[:, None], nb[:, None], acts[:, 1:], digits[:, 1:]),
                 (feats[:, 1:], ~no[:, None], no[:, None], acts[:, 1:], digits[:, 1:])]
        s_hat = 0
    out_boxes, out_narr, over = [], [], None
    for k, (f, vm, am, a, d) in enumerate(steps):
        a, d = a.clone(), d.clone()
        if over is not None:
            if cfg.action_mode == "text":
                d[:, s_hat] = over
            else:
                a[:, s_hat] = over
        prefix = prefix_ids(cfg, prompts, d if cfg.action_mode == "text" else None, am)
        narr, act, _, _ = model.generate(prefix, f, vm, a, am)
        out_boxes.append(digits_box(act) if cfg.action_mode == "text" else act[:, :4])
        out_narr.append(narr)
        over = act
    return torch.stack(out_boxes, 1), out_narr


PRESETS = {
    "tiny": dict(width=32, layers=2, heads=2, mlp_ratio=2, action_hidden=24, max_prompt_tokens=6,
                 max_narration_tokens=5),
    "base": dict(),
    "no-cosmo": dict(states=1),
    "text-action": dict(action_mode="text"),
}
