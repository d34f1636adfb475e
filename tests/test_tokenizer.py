"""The self-written bert-base-uncased WordPiece tokenizer against the reference implementations."""
import glob
import gzip
import json
from pathlib import Path

import pytest

from imaginejax.data.tokenizer import BUNDLED_VOCAB, load_bert_tokenizer, basic_tokenize
from imaginejax.errors import DataError

DATA = Path(__file__).parent / "data" / "imagine"
SHARED_R2R = Path(__file__).resolve().parents[2] / "shared" / "data" / "R2R"  # ../shared beside the repo

TRICKY = [
    "Walk past the pool table and turn left into the kitchen with blue walls.",
    "Café  naïve résumé — go up the stairs; stop!!",
    "Turn 90-degrees, then walk ~3m (approx.) to the \"blue\" door's handle.",
    "走到厨房 then stop",
    "tab\there\nnewline\r\x00\x07control\ufffd chars",
    "a" * 101 + " supercalifragilisticexpialidocious x",
    "$100 ^caret `tick` {brace} |pipe| \\back",
    "ÅNGSTRÖM ﬁne ½ ² ①",
    "",
]


@pytest.fixture(scope="module")
def tok():
    return load_bert_tokenizer()


@pytest.fixture(scope="module")
def references():
    from tokenizers import BertWordPieceTokenizer
    from transformers import BertTokenizer
    fast = BertWordPieceTokenizer(str(BUNDLED_VOCAB), lowercase=True)
    slow = BertTokenizer(vocab=str(BUNDLED_VOCAB))
    # transformers 5.x trap: a wrongly built tokenizer silently has a 2-token vocab.
    assert fast.get_vocab_size() == 30522 and len(slow) == 30522
    return fast, slow


def test_vocab_and_special_ids(tok):
    assert tok.vocab_size == 30522
    assert (tok.pad_token_id, tok.unk_token_id, tok.cls_token_id, tok.sep_token_id, tok.mask_token_id) == (0, 100, 101, 102, 103)
    assert tok.encode("walk past the pool table") == [101, 3328, 2627, 1996, 4770, 2795, 102]
    assert tok.convert_ids_to_tokens([101, 3328, 102]) == ["[CLS]", "walk", "[SEP]"]
    assert tok.tokenize("Walk past the pool-table.") == ["walk", "past", "the", "pool", "-", "table", "."]


def test_basic_tokenizer_rules():
    assert basic_tokenize("Café, 走到!") == ["cafe", ",", "走", "到", "!"]
    assert basic_tokenize("a\x00b\x07c\td") == ["abc", "d"]


def test_tricky_strings_match_references(tok, references):
    fast, slow = references
    for text in TRICKY:
        mine = tok.encode(text)
        assert mine == fast.encode(text).ids, text
        assert mine == slow(text)["input_ids"], text


def test_r2r_val_seen_instructions_match_references(tok, references):
    fast, slow = references
    with gzip.open(DATA / "r2r_val_seen_instructions.json.gz", "rt", encoding="utf-8") as f:
        texts = list(json.load(f).values())
    assert len(texts) == 1021
    expected = [e.ids for e in fast.encode_batch(texts)]
    mismatches = [t for t, m, e in zip(texts, (tok.encode(t) for t in texts), expected) if m != e]
    assert mismatches == []
    for text in texts[:200]:
        assert tok.encode(text) == slow(text)["input_ids"]


@pytest.mark.skipif(not SHARED_R2R.is_dir(), reason="needs ../shared/data/R2R (all 21,582 R2R instructions)")
def test_all_r2r_instructions_match_tokenizers(tok, references):
    fast, _ = references
    texts = []
    for f in sorted(glob.glob(str(SHARED_R2R / "R2R_*.json"))):
        texts += [t for r in json.load(open(f)) for t in r["instructions"]]
    assert len(texts) == 21582
    expected = [e.ids for e in fast.encode_batch(texts)]
    assert sum(tok.encode(t) != e for t, e in zip(texts, expected)) == 0


def test_decode_and_bad_ids(tok):
    ids = tok.encode("Go upstairs to the bathroom")
    assert tok.decode(ids) == "go upstairs to the bathroom"
    with pytest.raises(DataError, match="outside the vocabulary"):
        tok.convert_ids_to_tokens([30522])


def test_bad_vocab_file(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        load_bert_tokenizer(tmp_path / "missing.txt")
    bad = tmp_path / "vocab.txt"
    bad.write_text("[PAD]\n[UNK]\nhello\n")
    with pytest.raises(DataError, match=r"no \[CLS\]"):
        load_bert_tokenizer(bad)
