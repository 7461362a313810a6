import json

from train import ROOT
from train.model import tokenizer as T


def test_training_reproduces_the_shipped_tokenizer_and_fixtures(tmp_path):
    out, fx = tmp_path / "tokenizer.json", tmp_path / "cases.json"
    assert T.main(["--out", str(out), "--fixtures", str(fx)]) == 0
    assert out.read_text() == (ROOT / "assets/tokenizer.json").read_text(), "retrain: python -m train.model.tokenizer"
    assert fx.read_text() == (ROOT / "crate/tests/fixtures/tokenizer_cases.json").read_text()


def test_every_dataset_sentence_round_trips_without_unknowns():
    tok = T.load()
    manifest = json.loads((ROOT / "assets/episodes/manifest.json").read_text())
    sentences = T.corpus(manifest)
    assert len(sentences) > 50
    for s in sentences:
        ids = T.encode_text(tok, s)
        assert 0 < len(ids) <= 12, s
        assert min(ids) >= len(T.SPECIAL_TOKENS), s  # plain text never yields a special id
        assert T.decode_text(tok, ids) == s


def test_special_tokens_have_fixed_ids_and_are_literal_in_user_text():
    tok = T.load()
    assert [tok.token_to_id(s) for s in T.SPECIAL_TOKENS] == list(range(len(T.SPECIAL_TOKENS)))
    ids = T.encode_text(tok, "<ACT> then [MASK]")
    assert tok.token_to_id("<ACT>") not in ids and tok.token_to_id("[MASK]") not in ids
