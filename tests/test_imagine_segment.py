"""Sub-instruction spans: FG-R2R fuzzy matching, REVERIE, rule-based segmenter."""
import json
import random
import string
from pathlib import Path

import pytest

from imaginejax.data.tokenizer import load_bert_tokenizer
from imaginejax.errors import DataError
from imaginejax.imagine.segment import (find_best_segment, fuzz_ratio, rule_based_segment, segment_fgr2r_file,
                                        segment_fgr2r_records, segment_reverie_records)

DATA = Path(__file__).parent / "data" / "imagine"


def lcs_dp(a, b):
    dp = [[0] * (len(b) + 1) for _ in range(len(a) + 1)]
    for i, ca in enumerate(a):
        for j, cb in enumerate(b):
            dp[i + 1][j + 1] = dp[i][j] + 1 if ca == cb else max(dp[i][j + 1], dp[i + 1][j])
    return dp[-1][-1]


@pytest.fixture(scope="module")
def segs():
    return segment_fgr2r_file(DATA / "fgr2r_val_seen_first100.json")


def test_fuzz_ratio_is_levenshtein_ratio():
    # fuzzywuzzy's documented example
    assert fuzz_ratio("this is a test", "this is a test!") == 97
    assert fuzz_ratio("abc", "abc") == 100 and fuzz_ratio("", "abc") == 0
    rng = random.Random(0)
    for _ in range(300):
        a = "".join(rng.choice("ab c") for _ in range(rng.randint(1, 40)))
        b = "".join(rng.choice("abc ") for _ in range(rng.randint(1, 40)))
        assert fuzz_ratio(a, b) == int(round(100 * 2 * lcs_dp(a, b) / (len(a) + len(b))))


def test_find_best_segment_skips_punctuation_and_takes_first_best():
    toks = ["[CLS]", "go", "up", ",", "go", "up", ".", "[SEP]"]
    assert find_best_segment(toks, ["go", "up"]) == (1, 3, 100)
    # window spanning the comma covers it (end index is exclusive)
    assert find_best_segment(toks, ["up", "go"]) == (2, 5, 100)
    assert find_best_segment(["[CLS]", "[SEP]"], ["a", "b", "c"]) == (0, 0, 0)


def test_fgr2r_spans_align_with_paper_flags(segs):
    flags = json.loads((DATA / "generated_flags_val_seen_first100.json").read_text())
    assert len(segs) == 300 and set(flags) == {s.instr_id for s in segs}
    for s in segs:
        assert len(s.spans) == len(flags[s.instr_id])
        assert s.tokens[0] == "[CLS]" and s.tokens[-1] == "[SEP]"
        for (a, b), score in zip(s.spans, s.scores):
            # windows may include [CLS]/[SEP], as in the official data (6 of 3,775 val_seen spans)
            assert 0 <= a <= b <= len(s.tokens) - 1 and 0 <= score <= 100
    edge = [(s.instr_id, k) for s in segs for k, (a, b) in enumerate(s.spans) if a == 0 or b == len(s.tokens) - 1]
    assert edge == [("5057_0", 2), ("619_0", 4)]
    first = segs[0]
    assert first.instr_id == "5593_0"
    assert first.spans == [(1, 3), (5, 10), (11, 20)]
    assert first.span_tokens(0) == ["exit", "the", "bedroom"]
    # lemmatised FG-R2R words still find the original wording
    s1 = segs[1]
    assert s1.span_tokens(0) == ["exit", "the", "room", "using", "the", "door", "on", "the", "left"]
    assert s1.scores[0] == 95
    tok = load_bert_tokenizer()
    exact = [(s, k) for s in segs for k in range(len(s.spans)) if s.scores[k] == 100]
    assert len(exact) > 700
    equal = 0
    for s, k in exact:
        # a score-100 window is the re-tokenised sub-instruction once punctuation is skipped, up to
        # rounding (e.g. "leaves" vs the lemma "leave" in a long window still rounds to 100)
        words = [t for t in s.span_tokens(k) if t not in string.punctuation]
        sub = tok.tokenize(s.sub_instructions[k])
        assert len(words) == len(sub) and fuzz_ratio(" ".join(words), " ".join(sub)) == 100
        equal += words == sub
    assert equal / len(exact) > 0.97


def test_reverie_whole_instruction():
    recs = [{"id": "4774_267", "instructions": ["Go to the bathroom and clean the sink", "Find the vase"]}]
    segs = segment_reverie_records(recs)
    assert [s.instr_id for s in segs] == ["4774_267_0", "4774_267_1"]
    assert segs[0].spans == [(1, 8)] and segs[0].span_tokens(0)[-1] == "sink"


def test_rule_based_segmenter():
    s = rule_based_segment("Exit the bedroom, cross the room to the left and stop near the divider. "
                           "Then go up the stairs and wait there.", instr_id="x")
    assert s.sub_instructions == ["exit the bedroom", "cross the room to the left", "and stop near the divider",
                                  "then go up the stairs", "and wait there"]
    tok = load_bert_tokenizer()
    assert s.tokens == ["[CLS]"] + tok.tokenize(s.instruction) + ["[SEP]"]
    for k, text in enumerate(s.sub_instructions):
        assert " ".join(s.span_tokens(k)) == " ".join(tok.tokenize(text))
    # "and" joining two nouns is not a break
    assert rule_based_segment("walk past the table and chairs").sub_instructions == ["walk past the table and chairs"]
    with pytest.raises(DataError, match="empty text"):
        rule_based_segment("  ", instr_id="y")


def test_bad_fgr2r_records():
    base = {"path_id": 7, "instructions": ["Go up the stairs."]}
    with pytest.raises(DataError, match="no sub-instructions"):
        segment_fgr2r_records([dict(base, new_instructions="[[]]")], source="f.json")
    with pytest.raises(DataError, match="f.json: path_id 7: 'new_instructions' is not a Python literal"):
        segment_fgr2r_records([dict(base, new_instructions="[[['go', 'up'")], source="f.json")
    with pytest.raises(DataError, match="no 'new_instructions'"):
        segment_fgr2r_records([base], source="f.json")
    with pytest.raises(DataError, match="longer than the instruction"):
        segment_fgr2r_records([dict(base, new_instructions=str([[["a"] * 12]]))], source="f.json")
    with pytest.raises(DataError, match="cannot read"):
        segment_fgr2r_file("/nonexistent/FGR2R.json")
