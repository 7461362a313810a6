import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from train import parity
from train.data import Dataset
from train.eval import stage1 as stage1_eval
from train.io.weights import load_weights
from train.model import stage1 as S
from train.model.clip import PRESETS as CLIP
from train.model.stage1 import blind
from train.model.stage1 import train as stage1_train
from train.model.stage1.data import Split, load_vision
from train.model.stage1.losses import LAMBDA1
from train.model.tokenizer import load as load_tokenizer

SUBSET = parity.ROOT / "assets/episodes"


def tiny(**extra) -> S.StageOneConfig:
    return S.StageOneConfig(clip=CLIP["tiny"], **{**S.PRESETS["tiny"], **extra}).validate()


@pytest.fixture(scope="module")
def subset(tmp_path_factory):
    import os
    os.environ["EGOPM_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    tok = load_tokenizer()
    vision, cc, sha = load_vision(parity.ROOT / "assets/clip.safetensors")
    cfg = S.StageOneConfig(clip=cc, vocab_size=tok.get_vocab_size(), **S.PRESETS["tiny"]).validate()
    return cfg, Split(Dataset(SUBSET), "test", vision, cfg, tok, sha, log=lambda m: None), vision


def test_parity_fixtures_are_current(tmp_path):
    parity.stage1_fixture(tmp_path)
    parity.blind_fixture(tmp_path)
    for name, kind in [("stage1_tiny_cosmo", "stage1"), ("stage1_tiny_text", "stage1"),
                       ("stage1_tiny_single", "stage1"), ("stage1_tiny_packed", "stage1"), ("stage1_tiny_actions", "stage1"),
                       ("blind_tiny", "blind")]:
        ours, cfg = load_weights(tmp_path / f"{name}.safetensors", kind)
        shipped, shipped_cfg = load_weights(parity.FIXTURES / f"{name}.safetensors", kind)
        assert cfg == shipped_cfg and ours.keys() == shipped.keys(), f"{name}: rerun python -m train.parity"
        for k in ours:
            assert torch.allclose(ours[k], shipped[k], atol=1e-6), f"{name} {k}: rerun python -m train.parity"


def test_masked_prompt_padding_leaves_the_other_rows_as_if_it_were_not_there():
    """`mask_prompt_pad`: the rows of the prompt's [PAD]s are no position's
    keys, so the other rows equal a forward over the sequence without them
    (what inference runs); features of a finer pooling are pooled again."""
    cfg = tiny(mask_prompt_pad=True)
    m = S.StageOne(cfg).eval()
    ids = S.prefix_ids(cfg, [[20, 21], [22, 23, 24, 25, 26, 27]], None, torch.zeros(2, 2, dtype=torch.bool))
    feats = torch.randn(2, 2, cfg.vision_tokens, cfg.clip.vision_width)
    no = torch.zeros(2, 2, dtype=torch.bool)
    acts = torch.rand(2, 2, S.ACTION_DIM)
    pad = S.prompt_pad_mask(ids, cfg)
    assert pad.sum(1).tolist() == [cfg.max_prompt_tokens - 2, 0]
    with torch.no_grad():
        _, h = m(ids, feats, no, acts, no)
        x = m.embed(ids, feats, no, acts, no)
        keep = ~pad[0]
        alone = x[:1, keep]
        for blk in m.blocks:
            alone = blk(alone, causal=True)
        assert torch.allclose(m.ln_final(alone)[0], h[0, keep], atol=1e-5)
        # without the mask the padding is attended to: <NARR>'s row changes
        plain = S.StageOne(tiny()).eval()
        plain.load_state_dict(m.state_dict())
        assert not torch.allclose(plain(ids, feats, no, acts, no)[1][0, -1], h[0, -1], atol=1e-4)
    tokens = torch.randn(3, 1 + 16, 8)  # a 4x4 grid
    c2, c4 = (S.StageOneConfig(clip=CLIP["tiny"].__class__(patch_size=16), vision_pool=p) for p in (1, 4))
    assert torch.allclose(S.repool(S.pool_tokens(tokens, c2), c4), S.pool_tokens(tokens, c4), atol=1e-6)


def test_weight_names_are_the_module_tree():
    names = set(S.StageOne(tiny()).state_dict())
    assert {"vision.cls", "vision.blocks.0.attn.qkv.weight", "proj.weight", "token_embed.weight", "pos_embed",
            "blocks.1.mlp.fc2.bias", "ln_final.weight", "lm_head.weight", "act_enc.fc1.weight",
            "act_enc.fc3.bias", "act_dec.fc2.weight"} <= names
    text = set(S.StageOne(tiny(action_mode="text")).state_dict())
    assert not any(n.startswith("act_") for n in text)


def test_layout_and_shapes():
    cfg = tiny()
    m = S.StageOne(cfg)
    b = 3
    feats = torch.randn(b, 2, cfg.vision_tokens, cfg.clip.vision_width)
    ids = S.prefix_ids(cfg, [[20, 21], [22], list(range(30, 60))], None, torch.zeros(b, 2, dtype=torch.bool))
    assert ids.shape == (b, cfg.narr_start + 1)
    assert ids[0, 0] == cfg.bos_id and ids[0, -1] == cfg.narr_id
    for s in range(2):
        assert ids[0, S.action_slot(cfg, s)] == cfg.act_id
        assert ids[0, S.vision_slots(cfg, s) - 1] == cfg.img_start_id
        assert ids[0, S.vision_slots(cfg, s) + cfg.vision_tokens] == cfg.img_end_id
    p0 = 1 + 2 * cfg.state_len
    assert ids[2, p0 + 1: p0 + 1 + cfg.max_prompt_tokens].tolist() == list(range(30, 30 + cfg.max_prompt_tokens))
    no = torch.zeros(b, 2, dtype=torch.bool)
    logits, h = m(ids, feats, no, torch.zeros(b, 2, S.ACTION_DIM), no)
    assert logits.shape == (b, ids.shape[1], cfg.vocab_size) and h.shape == (b, ids.shape[1], cfg.width)
    assert m.features(torch.rand(2, 3, 64, 64)).shape == (2, cfg.vision_tokens, cfg.clip.vision_width)


def test_mask_state_puts_the_mask_embedding_in_its_slots():
    cfg = tiny()
    m = S.StageOne(cfg)
    feats = torch.randn(1, 2, cfg.vision_tokens, cfg.clip.vision_width)
    ids = S.prefix_ids(cfg, [[20]], None, torch.tensor([[True, False]]))
    x = m.embed(ids, feats, torch.tensor([[True, False]]), torch.rand(1, 2, S.ACTION_DIM), torch.tensor([[True, False]]))
    mask = m.token_embed.weight[cfg.mask_id]
    v0, a0 = S.vision_slots(cfg, 0), S.action_slot(cfg, 0)
    for pos in [*range(v0, v0 + cfg.vision_tokens), a0]:
        assert torch.allclose(x[0, pos], mask + m.pos_embed[pos], atol=1e-6)
    v1 = S.vision_slots(cfg, 1)
    assert torch.allclose(x[0, v1], m.proj(feats[0, 1, 0]) + m.pos_embed[v1], atol=1e-6)  # float rounding near 0


def test_actions_and_digits():
    cfg = tiny()
    boxes = torch.tensor([[[0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.0, 0.0]]])
    v = S.action_vector(boxes, torch.tensor([[True, False]]), torch.tensor([[0.0, 0.7, 0.15]]), torch.tensor([1.0]),
                        cfg, torch.tensor([False]))
    assert v.shape == (1, S.ACTION_DIM)
    assert v[0, :4].tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4]) and v[0, 8:10].tolist() == [1.0, 0.0]
    assert v[0, 10:].abs().sum() == 0  # no robot state: zeros and flag 0
    a = S.decode_action(torch.randn(5, S.ACTION_DIM - 1) * 3)
    bx = a[:, :8].reshape(5, 2, 4)
    assert (bx >= 0).all() and (bx <= 1).all() and (bx[..., 0] <= bx[..., 2]).all() and (bx[..., 1] <= bx[..., 3]).all()
    # with an anchor (the last input state's action) a zero output keeps its box: the decoder predicts motion
    anchor = S.action_vector(boxes, torch.tensor([[True, False]]), torch.zeros(1, 3), torch.zeros(1), cfg)
    z = S.decode_action(torch.zeros(1, S.ACTION_DIM - 1), cfg, anchor, torch.tensor([True]))
    assert z[0, :4].tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4])
    assert z[0, 4:8].tolist() == pytest.approx([0.25, 0.25, 0.75, 0.75])  # slot 2 has no anchor box: absolute
    z = S.decode_action(torch.zeros(1, S.ACTION_DIM - 1), cfg, anchor, torch.tensor([False]))  # [MASK]ed: absolute
    assert z[0, :4].tolist() == pytest.approx([0.25, 0.25, 0.75, 0.75])
    b = torch.tensor([0.12, 0.0, 0.5, 1.0])
    assert torch.allclose(S.digits_box(S.box_digits(b)), b, atol=0.51 / 99)


def test_cosmo_loss_sums_both_rollout_steps_and_step2_sees_the_prediction(subset):
    cfg, sp, vision = subset
    torch.manual_seed(0)
    m = S.StageOne(cfg)
    rng = np.random.default_rng(0)
    loss, parts = stage1_train.cosmo_step(m, sp, sp.sample(rng, 8), rng)
    want = parts["lang1"] + LAMBDA1 * parts["act1"] + parts["lang2"] + LAMBDA1 * parts["act2"]
    assert loss.item() == pytest.approx(want, rel=1e-5)
    # the step-2 losses reach the action decoder through the predicted t=2 action
    m.zero_grad()
    rng = np.random.default_rng(1)
    cfg2 = m.cfg
    W = sp.windows[sp.sample(rng, 4)]
    prompts = [sp.prompt_ids[e] for e in W[:, 0]]
    no = np.zeros(4, dtype=bool)
    _, _, pred1, _ = stage1_train.step_loss(m, sp, cfg2, prompts, np.stack([W[:, 1], W[:, 2]], 1),
                                           np.stack([W[:, 1] < 0, no], 1), np.stack([W[:, 1] < 0, no], 1),
                                           None, None, W[:, 3], 0.01)
    lang2, act2, _, _ = stage1_train.step_loss(m, sp, cfg2, prompts, np.stack([W[:, 2], W[:, 3]], 1),
                                               np.stack([no, ~no], 1), np.stack([no, no], 1),
                                               {1: pred1}, None, W[:, 4], 0.01)
    (lang2 + act2).backward()
    assert m.act_dec.fc3.weight.grad is not None and m.act_dec.fc3.weight.grad.abs().sum() > 0


def test_smoke_training_learns_resumes_and_exports(tmp_path, subset):
    out = tmp_path / "run"
    args = ["--config", "smoke", "--data", str(SUBSET), "--train-split", "test", "--eval-split", "test",
            "--threads", "1", "--eval-windows", "16", "--out", str(out)]
    assert stage1_train.main(args) == 0
    rows = (out / "loss.csv").read_text().splitlines()[1:]
    losses = [float(r.split(",")[1]) for r in rows]
    steps = stage1_train.RUN_PRESETS["smoke"][1]
    assert len(losses) == steps and np.mean(losses[-10:]) < np.mean(losses[:10]) - 1.0
    assert stage1_train.main(args) == 0  # resuming at the end does nothing more
    assert len((out / "loss.csv").read_text().splitlines()) == steps + 1
    state, cfg = load_weights(out / "stage1.safetensors", "stage1")
    assert S.StageOneConfig.from_dict(cfg).width == 32 and "act_dec.fc3.weight" in state
    # a longer run continued from the export on a fresh schedule: it starts where the first ended
    more = tmp_path / "more"
    assert stage1_train.main([*args[:-1], str(more), "--init", str(out / "stage1.safetensors"), "--steps", "3"]) == 0
    first = [float(r.split(",")[1]) for r in (more / "loss.csv").read_text().splitlines()[1:]][0]
    assert first < np.mean(losses[:10]) - 1.0, (first, losses[:10])
    with pytest.raises(SystemExit, match="another config"):
        stage1_train.main([*args[:-1], str(tmp_path / "x"), "--config", "no-cosmo", "--init", str(out / "stage1.safetensors")])
    # continued with longer narrations: the old position rows kept, the new ones fresh, the rest the same
    longer = tmp_path / "longer"
    assert stage1_train.main([*args[:-1], str(longer), "--init", str(out / "stage1.safetensors"), "--steps", "1", "--lr", "0",
                              "--narration-tokens", "9"]) == 0
    grown, gcfg = load_weights(longer / "stage1.safetensors", "stage1")
    c0 = S.StageOneConfig.from_dict(cfg)
    assert S.StageOneConfig.from_dict(gcfg).max_narration_tokens == 9 and c0.max_narration_tokens == 5
    assert grown["pos_embed"].shape[0] == state["pos_embed"].shape[0] + 4
    assert torch.equal(grown["pos_embed"][: state["pos_embed"].shape[0]], state["pos_embed"])
    fresh = grown["pos_embed"][state["pos_embed"].shape[0]:]
    assert fresh.abs().min() > 0 and 0.2 * state["pos_embed"].std() < fresh.std() < 5 * state["pos_embed"].std(), \
        "the new position rows are initialized as the model's own (not zero, not of another scale)"
    assert all(torch.equal(grown[k], v) for k, v in state.items() if k != "pos_embed")
    with pytest.raises(SystemExit, match="longer --narration-tokens"):
        stage1_train.main([*args[:-1], str(tmp_path / "y"), "--init", str(longer / "stage1.safetensors"),
                           "--narration-tokens", "5"])


def test_predict_rollout_shapes_for_every_config(subset):
    cfg, sp, _ = subset
    for extra in [{}, {"states": 1}, {"action_mode": "text"}]:
        c = S.StageOneConfig.from_dict({**__import__("json").loads(cfg.to_json()), **extra})
        m = S.StageOne(c).eval()
        W = sp.windows[:3]
        boxes, narr = stage1_eval.predict_windows(m, sp, W)
        assert boxes.shape == (3, 2, 4) and len(narr) == 2 and len(narr[0]) == 3
        assert all(len(r) <= c.max_narration_tokens for r in narr[0])


def test_blind_inputs_and_residual_output():
    m = blind.Blind(blind.BlindConfig(n_tasks=10, hidden=8))
    b0, b1 = torch.rand(2, 4), torch.rand(2, 4)
    x = m.inputs(b0, torch.tensor([True, False]), b1, torch.tensor([3, 4]), torch.tensor([5, 6]))
    assert x.shape == (2, m.cfg.d_in)
    assert torch.equal(x[1, :4], b1[1])  # a missing t=0 box is the t=1 box, flagged 0
    assert x[1, 4] == 0 and x[0, 4] == 1
    assert m(x, b1).shape == (2, 2, 4)


def test_save_load_round_trip(tmp_path):
    from train.io.weights import save_weights

    torch.manual_seed(0)
    cfg = tiny()
    m = S.StageOne(cfg).eval()
    save_weights(tmp_path / "s1.safetensors", m, "stage1", cfg.to_json())
    tensors, c = load_weights(tmp_path / "s1.safetensors", "stage1")
    back = S.StageOne(S.StageOneConfig.from_dict(c)).eval()
    back.load_state_dict(tensors)
    assert S.StageOneConfig.from_dict(c) == cfg
    feats = torch.randn(1, 2, cfg.vision_tokens, cfg.clip.vision_width)
    ids = S.prefix_ids(cfg, [[20, 21]], None, torch.zeros(1, 2, dtype=torch.bool))
    args = (ids, feats, torch.zeros(1, 2, dtype=torch.bool), torch.rand(1, 2, S.ACTION_DIM), torch.zeros(1, 2, dtype=torch.bool))
    assert torch.equal(m(*args)[0], back(*args)[0])
    with pytest.raises(ValueError):
        load_weights(tmp_path / "s1.safetensors", "clip")


def test_head_round_refits_the_decoder_alone_and_folds_the_standardization(tmp_path, subset):
    from train.io.weights import save_weights
    from train.model.stage1 import head

    cfg, sp, vision = subset
    torch.manual_seed(0)
    m = S.StageOne(cfg).eval()
    m.vision.load_state_dict(vision.state_dict())
    h = torch.randn(7, cfg.width) * 3 + 1
    std = head.Standardized(m.act_dec, h.mean(0), h.std(0))
    assert torch.allclose(std(h), m.act_dec(h), atol=1e-5)  # the same function at the start
    with torch.no_grad():
        for p in std.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    from train.model.stage1.action import Mlp3

    folded = Mlp3(cfg.width, cfg.action_hidden, S.ACTION_DIM - 1)
    folded.load_state_dict(std.fold())
    assert torch.allclose(folded(h), std(h), atol=1e-4)  # the export reads the raw state
    # the inputs of step 2 as inference gives them; the other hands' entries dropped where asked
    d = head.rollout_states(m, sp, sp.windows[:5], None)
    assert d["h"].shape == (10, cfg.width) and bool(d["ok"].all())
    assert torch.equal(d["target"][:5], torch.from_numpy(sp.windows[:5, 3]))
    assert not d["anchor"][:5][:, head.OTHER_HANDS].any()
    f = tmp_path / "s1.safetensors"
    save_weights(f, m, "stage1", cfg.to_json())
    tok = parity.ROOT / "assets/tokenizer.json"
    assert head.main(["--stage1", str(f), "--clip", str(parity.ROOT / "assets/clip.safetensors"), "--data", str(SUBSET),
                      "--tokenizer", str(tok), "--train-split", "test",
                      "--eval-split", "test", "--windows", "48", "--eval-windows", "24", "--epochs", "3",
                      "--out", str(tmp_path / "head")]) == 0
    before, _ = load_weights(f, "stage1")
    after, c = load_weights(tmp_path / "head/stage1.safetensors", "stage1")
    assert S.StageOneConfig.from_dict(c) == cfg and set(after) == set(before)
    assert all(torch.equal(after[k], v) for k, v in before.items() if not k.startswith("act_dec."))
    ev = json.loads((tmp_path / "head/eval.json").read_text())
    assert len(ev["history"]) == 3 and 0 <= ev["best_epoch"] <= 3
    # the best epochs were rolled out again with their own t=2 action, and the export is the best of them:
    # its score is what the exported file gives when rolled out as `egopm eval stage1` runs it
    scores = {r["epoch"]: sum(r["iou"]) / 2 for r in ev["rescored"]}
    assert 0 in scores and ev["best_epoch"] in scores and scores[ev["best_epoch"]] == max(scores.values())
    exported = S.StageOne(cfg).eval()
    exported.load_state_dict(after)
    W = sp.windows[np.sort(np.random.default_rng(0).permutation(len(sp.windows))[:24])]
    d = head.rollout_states(exported, sp, W, None, generated=True)
    with torch.no_grad():
        iou = head.slot0_iou(exported.decode(d["h"]), d, sp, cfg)
    assert abs(sum(iou) / 2 - ev["best_iou_mean"]) < 1e-5, (iou, ev["best_iou_mean"])
    if ev["best_epoch"] == 0:  # no epoch beat the file's own decoder on val: it stays
        assert all(torch.equal(after[k], before[k]) for k in before)
    else:
        assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("act_dec."))


def test_head_round_with_actions_starts_as_the_files_decoder_and_exports_one_that_reads_them(tmp_path, subset):
    """`--with-actions`: the widened decoder is the file's own at the start (the new inputs'
    weights zero), the export reads the input actions (act_dec_actions), the rest of the file is
    unchanged, and the exported file rolled out gives the score it was chosen by."""
    from train.io.weights import save_weights
    from train.model.stage1 import head

    cfg, sp, vision = subset
    torch.manual_seed(1)
    m = S.StageOne(cfg).eval()
    m.vision.load_state_dict(vision.state_dict())
    d = head.rollout_states(m, sp, sp.windows[:6], np.random.default_rng(0))
    assert d["inputs"].shape == (12, cfg.states, S.ACTION_DIM)
    with torch.no_grad():
        before = m.decode(d["h"])
        wide_cfg = head.widen_decoder(m)
        assert wide_cfg.act_dec_actions and m.act_dec.fc1.in_features == cfg.width + cfg.states * S.ACTION_DIM
        assert torch.allclose(m.decode(d["h"], d["inputs"]), before, atol=1e-6)
    with pytest.raises(ValueError):
        m.decode(d["h"])  # the widened decoder needs the actions
    m = S.StageOne(cfg).eval()
    m.vision.load_state_dict(vision.state_dict())
    f = tmp_path / "s1.safetensors"
    save_weights(f, m, "stage1", cfg.to_json())
    assert head.main(["--stage1", str(f), "--clip", str(parity.ROOT / "assets/clip.safetensors"), "--data", str(SUBSET),
                      "--tokenizer", str(parity.ROOT / "assets/tokenizer.json"), "--train-split", "test",
                      "--eval-split", "test", "--windows", "48", "--eval-windows", "24", "--epochs", "3", "--with-actions",
                      "--out", str(tmp_path / "head")]) == 0
    before, _ = load_weights(f, "stage1")
    after, c = load_weights(tmp_path / "head/stage1.safetensors", "stage1")
    got = S.StageOneConfig.from_dict(c)
    assert got.act_dec_actions and got == replace(cfg, act_dec_actions=True)
    assert all(torch.equal(after[k], v) for k, v in before.items() if not k.startswith("act_dec."))
    assert after["act_dec.fc1.weight"].shape == (cfg.action_hidden, cfg.width + cfg.states * S.ACTION_DIM)
    ev = json.loads((tmp_path / "head/eval.json").read_text())
    exported = S.StageOne(got).eval()
    exported.load_state_dict(after)
    W = sp.windows[np.sort(np.random.default_rng(0).permutation(len(sp.windows))[:24])]
    d = head.rollout_states(exported, sp, W, None, generated=True)
    with torch.no_grad():
        iou = head.slot0_iou(exported.decode(d["h"], d["inputs"]), d, sp, got)
    assert abs(sum(iou) / 2 - ev["best_iou_mean"]) < 1e-5, (iou, ev["best_iou_mean"])
    # the student distilled from it keeps the decoder that reads the actions, and trains it (the joint chain's
    # student Stage I when the head round with the actions is the one chosen on val)
    from train.distill.cli import main as distill

    student = tmp_path / "student"
    assert distill(["stage1", "--stage1", str(tmp_path / "head/stage1.safetensors"), "--data", str(SUBSET),
                    "--tokenizer", str(parity.ROOT / "assets/tokenizer.json"), "--train-split", "test", "--threads", "1",
                    "--steps", "2", "--batch", "4", "--out", str(student)]) == 0
    sw, sc = load_weights(student / "stage1.safetensors", "stage1")
    assert sc["act_dec_actions"] and sw["act_dec.fc1.weight"].shape == after["act_dec.fc1.weight"].shape
    assert not torch.equal(sw["act_dec.fc1.weight"], after["act_dec.fc1.weight"])
