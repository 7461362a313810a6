import torch
from torch.nn import functional as F

from train import parity
from train.io.weights import load_weights
from train.model import clip as C
from train.model import clip_train
from train.model.tokenizer import load as load_tokenizer


def test_parity_fixture_is_current(tmp_path):
    parity.clip_fixture(tmp_path)
    ours, cfg = load_weights(tmp_path / "clip_tiny.safetensors", "clip")
    shipped, shipped_cfg = load_weights(parity.FIXTURES / "clip_tiny.safetensors", "clip")
    assert cfg == shipped_cfg and ours.keys() == shipped.keys()
    for k in ours:
        assert torch.allclose(ours[k], shipped[k], atol=1e-6), f"{k}: rerun python -m train.parity"


def test_weight_names_are_the_module_tree():
    names = set(C.Clip(C.PRESETS["tiny"]).state_dict())
    assert {"vision.patch_embed.weight", "vision.cls", "vision.pos_embed", "vision.blocks.0.attn.qkv.weight",
            "vision.blocks.1.mlp.fc2.bias", "vision.ln_post.weight", "vision.proj.weight", "text.token_embed.weight",
            "text.blocks.0.ln1.bias", "text.ln_final.weight", "text.proj.weight", "logit_scale"} <= names


def test_loss_is_symmetric_infonce():
    torch.manual_seed(0)
    m = C.Clip(C.PRESETS["tiny"])
    images = torch.rand(4, 3, 64, 64)
    ids = torch.full((4, 16), 0)
    ids[:, 0], ids[:, 1], ids[:, 2] = 1, torch.tensor([20, 30, 40, 50]), 2
    logits = m.score(images, ids) * m.logit_scale.exp()
    want = 0.5 * (F.cross_entropy(logits, torch.arange(4)) + F.cross_entropy(logits.T, torch.arange(4)))
    assert torch.allclose(m.loss(images, ids), want, atol=1e-6)
    # duplicate texts share the target instead of being pushed apart
    same = torch.eye(4, dtype=torch.bool)
    same[0, 1] = same[1, 0] = True
    assert m.loss(images, ids, same) < m.loss(images, ids) + 1.0  # finite, defined


def test_text_ids_frame_bos_eos_and_pad():
    cfg = C.PRESETS["tiny"]
    ids = C.text_ids(load_tokenizer(), ["open the drawer", "word " * 40], cfg)
    assert ids.shape == (2, cfg.max_text_len)
    assert ids[0, 0] == cfg.bos_id and (ids[0] == cfg.eos_id).sum() == 1 and ids[0, -1] == cfg.pad_id
    assert ids[1, -1] == cfg.eos_id  # cut, but the [EOS] is kept


def test_smoke_training_learns(tmp_path):
    out = tmp_path / "run"
    args = ["--config", "tiny", "--data", str(parity.ROOT / "assets/episodes"), "--train-split", "test",
            "--eval-split", "test", "--steps", "40", "--batch", "32", "--eval-every", "40", "--threads", "1",
            "--out", str(out)]
    assert clip_train.main(args) == 0
    rows = (out / "loss.csv").read_text().splitlines()[1:]
    losses = [float(r.split(",")[1]) for r in rows]
    assert len(losses) == 40 and sum(losses[-10:]) / 10 < sum(losses[:10]) / 10 - 0.1
    # resuming at the end does nothing more and keeps the checkpoint's step
    assert clip_train.main(args) == 0
    assert len((out / "loss.csv").read_text().splitlines()) == 41
    state, cfg = load_weights(out / "clip.safetensors", "clip")
    assert cfg["vision_width"] == 32
