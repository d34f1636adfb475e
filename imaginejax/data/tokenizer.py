"""bert-base-uncased WordPiece tokenizer, self-contained (no model hub, no transformers at run time).

DUET, HAMT and VLN-Imagine encode instructions with the bert-base-uncased tokenizer:
[CLS]=101 + WordPiece ids + [SEP]=102. The vocabulary ships inside the package
(`imaginejax/data/assets/bert-base-uncased/vocab.txt`, Apache-2.0, see the README next to it).

The algorithm is BERT's: a basic tokenizer (clean control characters, space out CJK ideographs,
lower-case, strip accents, split on whitespace and punctuation) followed by greedy
longest-match-first WordPiece with the `##` continuation prefix. It is checked token-for-token
against `tokenizers.BertWordPieceTokenizer` and transformers' `BertTokenizer` on every R2R
instruction (tests/test_tokenizer.py).
"""
from __future__ import annotations

import os
import unicodedata
from functools import lru_cache
from pathlib import Path

from imaginejax.errors import DataError

BUNDLED_VOCAB = Path(__file__).resolve().parent / "assets" / "bert-base-uncased" / "vocab.txt"
BERT_BASE_UNCASED_VOCAB_SIZE = 30522

PAD_TOKEN, UNK_TOKEN, CLS_TOKEN, SEP_TOKEN, MASK_TOKEN = "[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"
SPECIAL_TOKENS = (PAD_TOKEN, UNK_TOKEN, CLS_TOKEN, SEP_TOKEN, MASK_TOKEN)


def _is_whitespace(ch: str) -> bool:
    if ch in (" ", "\t", "\n", "\r"):
        return True
    return unicodedata.category(ch) == "Zs"


def _is_control(ch: str) -> bool:
    # \t \n \r count as whitespace, not control, exactly as in BERT.
    if ch in ("\t", "\n", "\r"):
        return False
    return unicodedata.category(ch).startswith("C")


def _is_punctuation(ch: str) -> bool:
    cp = ord(ch)
    # BERT treats every non-alphanumeric ASCII character as punctuation ("$", "^", "`" are not
    # Unicode "P*" but are split off too).
    if 33 <= cp <= 47 or 58 <= cp <= 64 or 91 <= cp <= 96 or 123 <= cp <= 126:
        return True
    return unicodedata.category(ch).startswith("P")


def _is_cjk(cp: int) -> bool:
    # The CJK Unified Ideographs blocks (not Hangul, Hiragana or Katakana), as in BERT.
    return (
        0x4E00 <= cp <= 0x9FFF
        or 0x3400 <= cp <= 0x4DBF
        or 0x20000 <= cp <= 0x2A6DF
        or 0x2A700 <= cp <= 0x2B73F
        or 0x2B740 <= cp <= 0x2B81F
        or 0x2B820 <= cp <= 0x2CEAF
        or 0xF900 <= cp <= 0xFAFF
        or 0x2F800 <= cp <= 0x2FA1F
    )


def basic_tokenize(text: str, *, lowercase: bool = True, strip_accents: bool = True) -> list[str]:
    """BERT's basic tokenizer: the words and punctuation marks WordPiece is applied to."""
    cleaned = []
    for ch in text:
        cp = ord(ch)
        if cp == 0 or cp == 0xFFFD or _is_control(ch):
            continue
        if _is_whitespace(ch):
            cleaned.append(" ")
        elif _is_cjk(cp):
            cleaned.append(f" {ch} ")
        else:
            cleaned.append(ch)
    words = []
    for word in "".join(cleaned).split():
        if lowercase:
            word = word.lower()
        if strip_accents:
            # NFD splits accented letters into base + combining mark (category Mn), which is dropped.
            word = "".join(c for c in unicodedata.normalize("NFD", word) if unicodedata.category(c) != "Mn")
        current = []
        for ch in word:
            if _is_punctuation(ch):
                if current:
                    words.append("".join(current))
                    current = []
                words.append(ch)
            else:
                current.append(ch)
        if current:
            words.append("".join(current))
    return words


def load_vocab(path: str | os.PathLike) -> dict[str, int]:
    """token -> id from a BERT `vocab.txt` (one token per line, id = line number)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except OSError as exc:
        raise DataError(f"cannot read BERT vocabulary {path}: {exc}") from exc
    if lines and lines[-1] == "":
        lines.pop()
    vocab: dict[str, int] = {}
    for i, token in enumerate(lines):
        token = token.rstrip("\r")
        if token in vocab:
            raise DataError(f"{path}: line {i + 1}: token {token!r} repeats line {vocab[token] + 1}")
        vocab[token] = i
    for special in SPECIAL_TOKENS:
        if special not in vocab:
            raise DataError(f"{path}: the vocabulary has no {special} token")
    return vocab


class BertTokenizer:
    """WordPiece tokenizer with BERT's special tokens; ids and tokens as in bert-base-uncased."""

    def __init__(self, vocab: dict[str, int], *, lowercase: bool = True, max_input_chars_per_word: int = 100):
        self.vocab = vocab
        self.ids_to_tokens = {i: t for t, i in vocab.items()}
        self.lowercase = lowercase
        self.max_input_chars_per_word = max_input_chars_per_word
        self.pad_token_id = vocab[PAD_TOKEN]
        self.unk_token_id = vocab[UNK_TOKEN]
        self.cls_token_id = vocab[CLS_TOKEN]
        self.sep_token_id = vocab[SEP_TOKEN]
        self.mask_token_id = vocab[MASK_TOKEN]
        self._word_cache: dict[str, tuple[str, ...]] = {}

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def __len__(self) -> int:
        return len(self.vocab)

    def wordpiece(self, word: str) -> list[str]:
        """Greedy longest-match-first split of one basic token; [UNK] if any piece is unknown."""
        cached = self._word_cache.get(word)
        if cached is not None:
            return list(cached)
        if len(word) > self.max_input_chars_per_word:
            pieces = [UNK_TOKEN]
        else:
            pieces = []
            start = 0
            while start < len(word):
                end = len(word)
                piece = None
                while start < end:
                    candidate = word[start:end]
                    if start > 0:
                        candidate = "##" + candidate
                    if candidate in self.vocab:
                        piece = candidate
                        break
                    end -= 1
                if piece is None:
                    # BERT maps the whole word to [UNK], not only the unknown tail.
                    pieces = [UNK_TOKEN]
                    break
                pieces.append(piece)
                start = end
        self._word_cache[word] = tuple(pieces)
        return pieces

    def tokenize(self, text: str) -> list[str]:
        """WordPiece tokens of `text`, without [CLS]/[SEP]."""
        tokens = []
        for word in basic_tokenize(text, lowercase=self.lowercase, strip_accents=self.lowercase):
            tokens.extend(self.wordpiece(word))
        return tokens

    def convert_tokens_to_ids(self, tokens: list[str]) -> list[int]:
        return [self.vocab.get(t, self.unk_token_id) for t in tokens]

    def convert_ids_to_tokens(self, ids) -> list[str]:
        out = []
        for i in ids:
            i = int(i)
            if i not in self.ids_to_tokens:
                raise DataError(f"token id {i} is outside the vocabulary (size {self.vocab_size})")
            out.append(self.ids_to_tokens[i])
        return out

    def encode(self, text: str, *, add_special_tokens: bool = True) -> list[int]:
        """[CLS] + WordPiece ids + [SEP] (as DUET's `instr_encodings`)."""
        ids = self.convert_tokens_to_ids(self.tokenize(text))
        if add_special_tokens:
            ids = [self.cls_token_id] + ids + [self.sep_token_id]
        return ids

    def decode(self, ids, *, skip_special_tokens: bool = True) -> str:
        """Ids back to text: '##' pieces joined to the previous piece, words joined by spaces."""
        tokens = self.convert_ids_to_tokens(ids)
        if skip_special_tokens:
            tokens = [t for t in tokens if t not in SPECIAL_TOKENS]
        return merge_wordpieces(tokens)


def merge_wordpieces(tokens: list[str]) -> str:
    words: list[str] = []
    for t in tokens:
        if t.startswith("##") and words:
            words[-1] += t[2:]
        else:
            words.append(t)
    return " ".join(words)


@lru_cache(maxsize=4)
def _cached(path: str) -> BertTokenizer:
    vocab = load_vocab(path)
    return BertTokenizer(vocab)


def load_bert_tokenizer(vocab_path: str | os.PathLike | None = None) -> BertTokenizer:
    """The bert-base-uncased tokenizer from the bundled vocab (or `vocab_path`); never downloads.

    The bundled vocabulary must have exactly 30,522 tokens; a different file is accepted as given.
    """
    path = Path(vocab_path) if vocab_path is not None else BUNDLED_VOCAB
    tok = _cached(str(path.resolve()))
    if vocab_path is None and tok.vocab_size != BERT_BASE_UNCASED_VOCAB_SIZE:
        raise DataError(f"{path}: bundled bert-base-uncased vocabulary has {tok.vocab_size} tokens, "
                        f"expected {BERT_BASE_UNCASED_VOCAB_SIZE}")
    return tok
