"""The text tokenizer: byte-level BPE trained on the dataset's instructions and
narrations, with Ego-PM's special tokens (paper, Method, Stage I: the `<ACT>`
token that marks an action embedding, and the `[MASK]` state of CoSMo).

    python -m train.model.tokenizer [--manifest assets/episodes/manifest.json] [--out assets/tokenizer.json]

Byte-level, so any prompt a user types encodes without an unknown token. The
Rust side (`crate/src/model/tokenizer.rs`) loads the same `tokenizer.json` with the
`tokenizers` crate; `crate/tests/fixtures/tokenizer_cases.json` (written by
`--fixtures`) pins that both encode alike.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

from train import ROOT


#: Special tokens, in id order (ids 0..len-1). The Rust side checks each one.
SPECIAL_TOKENS = [
    "[PAD]",  # padding
    "[BOS]",  # start of a sequence
    "[EOS]",  # end of a generated narration
    "[MASK]",  # CoSMo's zero-initialized state at t = 0 (Appendix II, Algorithm 1)
    "<ACT>",  # where an action embedding stands (Stage I, action intent encoder)
    "<IMG>",  # start of a frame's vision tokens
    "</IMG>",  # end of a frame's vision tokens
    "<STATE>",  # start of one state (frame + action)
    "</STATE>",  # end of one state
    "<PROMPT>",  # start of the text prompt
    "<NARR>",  # start of the narration of the next action
]
VOCAB_SIZE = 512


def corpus(manifest: dict) -> list[str]:
    """Every instruction and narration the dataset uses, deduplicated, in order."""
    seen, out = set(), []
    for t in manifest["tasks"]:
        for s in list(t["instructions"]) + list(t["narrations"].values()):
            if s not in seen:
                seen.add(s)
                out.append(s)
    return out


def train_tokenizer(sentences: list[str], vocab_size: int = VOCAB_SIZE) -> Tokenizer:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=True)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=True)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=1,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(sentences, trainer=trainer)
    for i, s in enumerate(SPECIAL_TOKENS):
        assert tok.token_to_id(s) == i, s
    return tok


#: Texts whose encodings the Rust test compares against Python's.
FIXTURE_TEXTS = [
    "pick up the puck and place it at the goal",
    "the gripper lowers onto the red puck",
    "Open the DOOR, please!",
    "  spaces   and\ttabs\n",
    "Grüße, 日本語 and emoji 🤖",
    "<ACT> [MASK] the gripper",
    "",
]


DEFAULT = ROOT / "assets/tokenizer.json"


def load(path: Path | None = None) -> Tokenizer:
    """The tokenizer at `path` (default: the shipped one), set up for user
    text: special-token strings a user types ("<ACT>") are encoded as plain
    text, never as the special id (the setting is not stored in
    tokenizer.json, so both sides set it)."""
    tok = Tokenizer.from_file(str(path or DEFAULT))
    tok.encode_special_tokens = True
    return tok


def encode_text(tok: Tokenizer, text: str) -> list[int]:
    """Ids of a prompt or narration (no special tokens added)."""
    return tok.encode(text, add_special_tokens=False).ids


def decode_text(tok: Tokenizer, ids: list[int]) -> str:
    """Text of ids, special tokens dropped, the byte-level prefix space trimmed."""
    return tok.decode(ids, skip_special_tokens=True).strip()


def fixtures(tok: Tokenizer) -> dict:
    tok.encode_special_tokens = True
    cases = []
    for text in FIXTURE_TEXTS:
        ids = encode_text(tok, text)
        cases.append({"text": text, "ids": ids, "decoded": decode_text(tok, ids)})
    return {"vocab_size": tok.get_vocab_size(), "special_tokens": SPECIAL_TOKENS, "cases": cases}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--manifest", type=Path, default=ROOT / "assets/episodes/manifest.json")
    p.add_argument("--out", type=Path, default=ROOT / "assets/tokenizer.json")
    p.add_argument("--fixtures", type=Path, default=ROOT / "crate/tests/fixtures/tokenizer_cases.json")
    p.add_argument("--vocab-size", type=int, default=VOCAB_SIZE)
    a = p.parse_args(argv)
    from train.data import Dataset

    sentences = corpus(Dataset(a.manifest.parent).manifest)  # a joint dataset's: every part's tasks
    tok = train_tokenizer(sentences, a.vocab_size)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tok.save(str(a.out), pretty=True)
    a.fixtures.parent.mkdir(parents=True, exist_ok=True)
    a.fixtures.write_text(json.dumps(fixtures(tok), indent=1, ensure_ascii=False) + "\n")
    lens = [len(tok.encode(s).ids) for s in sentences]
    print(f"{a.out}: vocab {tok.get_vocab_size()} from {len(sentences)} sentences; "
          f"tokens per sentence {min(lens)}..{max(lens)} (mean {sum(lens) / len(lens):.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
