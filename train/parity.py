"""Parity fixtures: fixed inputs and PyTorch outputs of each module at a
small config, for the candle tests in `crate/tests/` (tolerance stated there).

    python -m train.parity          # rewrites crate/tests/fixtures/*_tiny*.safetensors
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import save_file

from .clip import PRESETS, Clip
from .weights import save_weights

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "crate/tests/fixtures"


def clip_fixture(out: Path = FIXTURES) -> None:
    torch.manual_seed(0)
    cfg = PRESETS["tiny"]
    model = Clip(cfg).eval()
    # non-trivial LayerNorm and bias values, so a wrong name or layout shows
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or ".ln" in name or "ln_" in name:
                p.add_(torch.randn_like(p) * 0.1)
    save_weights(out / "clip_tiny.safetensors", model, "clip", cfg.to_json())
    g = torch.Generator().manual_seed(1)
    images = torch.rand(2, 3, cfg.image_size, cfg.image_size, generator=g)
    ids = torch.full((3, cfg.max_text_len), cfg.pad_id, dtype=torch.long)
    for r, n in enumerate([3, 7, cfg.max_text_len - 2]):
        ids[r, 0] = cfg.bos_id
        ids[r, 1:1 + n] = torch.randint(11, cfg.vocab_size, (n,), generator=g)
        ids[r, 1 + n] = cfg.eos_id
    with torch.no_grad():
        io = {
            "images": images,
            "ids": ids.to(torch.int64),
            "vision_tokens": model.vision.tokens(images),
            "image_embeds": model.vision(images),
            "text_tokens": model.text.tokens(ids),
            "text_embeds": model.text(ids),
            "score": model.score(images, ids),
        }
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / "clip_tiny_io.safetensors"))


def main() -> int:
    FIXTURES.mkdir(parents=True, exist_ok=True)
    clip_fixture()
    print(f"wrote parity fixtures to {FIXTURES}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
