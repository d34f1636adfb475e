"""Sub-instructions and their BERT token spans.

Three sources of sub-instructions, all mapped to **inclusive** spans `[s, e]` of the instruction's
bert-base-uncased encoding `[CLS] ... [SEP]` ([CLS] = index 0), the convention of VLN-Imagine's
`fgr2r_nounphrase_segmentation_data_{split}.json` (`instr_segmentation_indices`):

* **FG-R2R** (`new_instructions`): each sub-instruction (a list of lemmatised lower-case words) is
  re-tokenised with the BERT tokenizer and located in the instruction's tokens by the fuzzy sliding
  window the official data were built with (HAMT `r2r/data_utils.py`, `find_best_segment`): punctuation
  tokens are dropped from the instruction, a window as long as the sub-instruction slides over the rest
  ([CLS]/[SEP] included), each window is scored with fuzzywuzzy's `fuzz.ratio` of the space-joined
  tokens, and the first window with the highest score wins. Spans may overlap and a window may take
  in [CLS] or [SEP] (6 of 3,775 val_seen spans, 9 of 8,481 val_unseen); nothing forces them to be
  monotone (the official data were built the same way).
* **REVERIE**: the whole instruction is one sub-instruction, span `[1, n - 2]` (everything but
  [CLS]/[SEP]).
* **New text** (`rule_based_segment`): a documented rule-based segmenter, see its docstring.
"""
from __future__ import annotations

import ast
import json
import string
from dataclasses import dataclass, field
from pathlib import Path

from imaginejax.data.tokenizer import BertTokenizer, basic_tokenize, load_bert_tokenizer
from imaginejax.errors import DataError

MAX_INSTRUCTIONS_PER_PATH = 3  # DUET / HAMT / VLN-Imagine keep instructions j = 0, 1, 2 only


@dataclass
class SubInstructions:
    """One instruction split into sub-instructions, with spans into its BERT encoding."""

    instr_id: str
    instruction: str
    tokens: list[str]  # bert tokens of the instruction, [CLS] ... [SEP]
    sub_instructions: list[str]  # the sub-instruction texts (FG-R2R: its lemmatised words joined)
    spans: list[tuple[int, int]]  # inclusive [s, e] into `tokens`
    scores: list[int] = field(default_factory=list)  # fuzzy-match score per span (100 = exact)

    def span_tokens(self, k: int) -> list[str]:
        s, e = self.spans[k]
        return self.tokens[s:e + 1]

    def to_json(self) -> dict:
        return {"instr_id": self.instr_id, "instruction": self.instruction,
                "sub_instructions": self.sub_instructions, "instr_segmentation_indices": [list(s) for s in self.spans]}

    def segmentation_row(self, noun_phrase_indices) -> dict:
        """This instruction as a row of a noun-phrase segmentation file (the official layout, what
        ``imagine filter --segments-out`` writes): instruction, sub-instructions, their token spans,
        ``instruction_id`` and the given ``noun_phrase_indices``."""
        row = self.to_json()
        row["instruction_id"] = row.pop("instr_id")
        row["noun_phrase_indices"] = noun_phrase_indices
        return row


def fuzz_ratio(a: str, b: str) -> int:
    """fuzzywuzzy's `fuzz.ratio` (python-Levenshtein backend): round(100 * 2 * LCS / (len a + len b)).

    Levenshtein's ratio is (|a| + |b| - indel distance) / (|a| + |b|), and the indel distance is
    |a| + |b| - 2 * LCS. The LCS length is computed with the bit-parallel algorithm (Allison-Dix /
    Hyyroe), one big-integer step per character of `b`, which keeps the sliding window fast.
    Checked on 20,000 random pairs against rapidfuzz's `fuzz.ratio`: equal except at exact .5 ties,
    where rapidfuzz's float rounding differs (38 pairs). Which fuzzywuzzy backend the authors had is
    unknown; with the pure-Python difflib backend instead, 2 of the 27,641 val/test spans change.
    """
    if not a or not b:
        return 0
    masks: dict[str, int] = {}
    for i, ch in enumerate(a):
        masks[ch] = masks.get(ch, 0) | (1 << i)
    full = (1 << len(a)) - 1
    v = full
    for ch in b:
        u = v & masks.get(ch, 0)
        v = ((v + u) | (v - u)) & full
    lcs = len(a) - bin(v).count("1")
    # fuzzywuzzy rounds with Python's round() (half to even).
    return int(round(100.0 * 2 * lcs / (len(a) + len(b))))


def _is_punctuation_token(token: str) -> bool:
    # Exactly the official test `token in string.punctuation`: a substring test, so any token made of
    # consecutive ASCII punctuation characters (in practice single marks) is skipped.
    return token in string.punctuation


def find_best_segment(instr_tokens: list[str], sub_tokens: list[str]) -> tuple[int, int, int]:
    """(start, end_exclusive, score) of the best window for `sub_tokens` in `instr_tokens`.

    Returns (0, 0, 0) when the sub-instruction is longer than the instruction without punctuation
    (the official code's default); callers treat that as a failed match.
    """
    kept = [(i, t) for i, t in enumerate(instr_tokens) if not _is_punctuation_token(t)]
    width = len(sub_tokens)
    target = " ".join(sub_tokens)
    best, best_score = (0, 0, 0), -1
    for i in range(len(kept) - width + 1):
        window = " ".join(t for _, t in kept[i:i + width])
        score = fuzz_ratio(window, target)
        if score > best_score:  # strict: the first best window wins
            best_score = score
            best = (kept[i][0], kept[i + width - 1][0] + 1, score)
    return best


def fgr2r_spans(instr_tokens: list[str], sub_instructions: list[list[str]], tokenizer: BertTokenizer,
                *, where: str = "") -> tuple[list[tuple[int, int]], list[int]]:
    """Inclusive spans (and scores) of FG-R2R sub-instructions in the instruction's BERT tokens."""
    spans, scores = [], []
    for k, words in enumerate(sub_instructions):
        sub_tokens = tokenizer.tokenize(" ".join(words))
        if not sub_tokens:
            raise DataError(f"{where}: sub-instruction {k} is empty")
        start, end, score = find_best_segment(instr_tokens, sub_tokens)
        if end == 0:
            raise DataError(f"{where}: sub-instruction {k} ({' '.join(words)!r}) is longer than the instruction; "
                            "no window to match it in")
        spans.append((start, end - 1))
        scores.append(score)
    return spans, scores


def parse_new_instructions(record: dict, *, where: str) -> list[list[list[str]]]:
    """FG-R2R `new_instructions`: a Python-literal string (not JSON) -> instr -> sub-instr -> words."""
    if "new_instructions" not in record:
        raise DataError(f"{where}: record has no 'new_instructions' (is this an FG-R2R file?)")
    raw = record["new_instructions"]
    try:
        value = ast.literal_eval(raw) if isinstance(raw, str) else raw
    except (ValueError, SyntaxError) as exc:
        raise DataError(f"{where}: 'new_instructions' is not a Python literal: {exc}") from exc
    if not isinstance(value, list) or not all(isinstance(s, list) for s in value):
        raise DataError(f"{where}: 'new_instructions' must be a list (per instruction) of lists of sub-instructions")
    for j, subs in enumerate(value):
        for k, words in enumerate(subs):
            if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
                raise DataError(f"{where}: new_instructions[{j}][{k}] must be a list of words")
    return value


def load_json_list(path: str | Path) -> list[dict]:
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of episode records, got {type(data).__name__}")
    return data


def segment_fgr2r_records(records: list[dict], *, source: str = "FG-R2R", tokenizer: BertTokenizer | None = None,
                          max_instructions: int = MAX_INSTRUCTIONS_PER_PATH) -> list[SubInstructions]:
    """Sub-instructions + spans for every instruction j < max_instructions of FG-R2R records."""
    tokenizer = tokenizer or load_bert_tokenizer()
    out = []
    for n, rec in enumerate(records):
        if not isinstance(rec, dict) or "path_id" not in rec or "instructions" not in rec:
            raise DataError(f"{source}: record {n} lacks 'path_id' or 'instructions'")
        where = f"{source}: path_id {rec['path_id']}"
        subs_all = parse_new_instructions(rec, where=where)
        needed = min(len(rec["instructions"]), max_instructions)
        # FG-R2R segmented only the first 3 instructions of the 15 paths that have a 4th.
        if len(subs_all) < needed:
            raise DataError(f"{where}: {needed} instructions to segment but only {len(subs_all)} "
                            "sub-instruction lists in 'new_instructions'")
        for j, text in enumerate(rec["instructions"]):
            if j >= max_instructions:
                continue
            instr_id = f"{rec['path_id']}_{j}"
            if not subs_all[j]:
                raise DataError(f"{source}: instruction {instr_id} has no sub-instructions")
            tokens = tokenizer.convert_ids_to_tokens(tokenizer.encode(text))
            spans, scores = fgr2r_spans(tokens, subs_all[j], tokenizer, where=f"{source}: instruction {instr_id}")
            out.append(SubInstructions(instr_id, text, tokens, [" ".join(w) for w in subs_all[j]], spans, scores))
    return out


def segment_fgr2r_file(path: str | Path, **kwargs) -> list[SubInstructions]:
    return segment_fgr2r_records(load_json_list(path), source=str(path), **kwargs)


def segment_reverie_records(records: list[dict], *, source: str = "REVERIE",
                            tokenizer: BertTokenizer | None = None) -> list[SubInstructions]:
    """REVERIE: each whole instruction is one sub-instruction; ids `"{id}_{j}"` for all j."""
    tokenizer = tokenizer or load_bert_tokenizer()
    out = []
    for n, rec in enumerate(records):
        if "id" not in rec or "instructions" not in rec:
            raise DataError(f"{source}: record {n} lacks 'id' or 'instructions'")
        for j, text in enumerate(rec["instructions"]):
            tokens = tokenizer.convert_ids_to_tokens(tokenizer.encode(text))
            if len(tokens) <= 2:
                raise DataError(f"{source}: instruction {rec['id']}_{j} is empty")
            out.append(SubInstructions(f"{rec['id']}_{j}", text, tokens, [text.strip()], [(1, len(tokens) - 2)], [100]))
    return out


# Words that start a new navigation step when they follow "and" / "then" (see rule_based_segment).
STEP_VERBS = frozenset("""walk go turn take exit enter stop wait continue head move proceed climb descend pass
make veer follow cross keep stand go leave travel step bear hang face pause""".split())
CLAUSE_BREAKS = frozenset(".!?;,")
# A piece made only of these words ("turn right", "turn around", "stop") is a bare manoeuvre; FG-R2R
# keeps it with the step that follows ("turn right and go down the hallway"), so no break after it.
MANOEUVRE_WORDS = frozenset("""turn left right around slightly slight sharp hard go walk stop straight forward ahead
back then and immediately quickly veer bear make take a u your to""".split())


def rule_based_segment(text: str, *, instr_id: str = "new", tokenizer: BertTokenizer | None = None) -> SubInstructions:
    """Split new text into sub-instructions without FG-R2R.

    Rules (on BERT's basic tokens, i.e. lower-cased words and punctuation marks):
    1. a break after each clause mark `. ! ? ; ,`;
    2. a break before "and" or "then" when the next word (after an optional "then") is a step verb
       (`STEP_VERBS`: walk, go, turn, take, exit, enter, stop, wait, ...), as FG-R2R splits
       "..., and turn left" / "then go up"; but not after a bare manoeuvre (a piece of
       `MANOEUVRE_WORDS` only: "turn right and go down the hallway" stays one piece, as in FG-R2R);
    3. pieces made only of punctuation are dropped; a piece keeps its leading "and"/"then", as FG-R2R does.
    Spans are exact (computed from word positions, not matched).
    """
    tokenizer = tokenizer or load_bert_tokenizer()
    words = basic_tokenize(text)
    if not words:
        raise DataError(f"instruction {instr_id}: empty text, nothing to segment")
    pieces: list[list[int]] = [[]]
    for i, w in enumerate(words):
        nxt = words[i + 1] if i + 1 < len(words) else ""
        nxt2 = words[i + 2] if i + 2 < len(words) else ""
        starts_step = (w == "and" and (nxt in STEP_VERBS or (nxt == "then" and nxt2 in STEP_VERBS))) or \
                      (w == "then" and nxt in STEP_VERBS and (i == 0 or words[i - 1] != "and"))
        bare_manoeuvre = all(words[j] in MANOEUVRE_WORDS for j in pieces[-1])
        if starts_step and pieces[-1] and not bare_manoeuvre:
            pieces.append([])
        pieces[-1].append(i)
        if w in CLAUSE_BREAKS:
            pieces.append([])
    # word index -> range of wordpiece positions (+1 for [CLS])
    positions, pos = [], 1
    for w in words:
        n = len(tokenizer.wordpiece(w))
        positions.append((pos, pos + n - 1))
        pos += n
    tokens = [ "[CLS]"] + [p for w in words for p in tokenizer.wordpiece(w)] + ["[SEP]"]
    subs, spans = [], []
    for piece in pieces:
        content = [i for i in piece if words[i] not in CLAUSE_BREAKS and not all(c in string.punctuation for c in words[i])]
        if not content:
            continue
        subs.append(" ".join(words[i] for i in content))
        spans.append((positions[content[0]][0], positions[content[-1]][1]))
    return SubInstructions(instr_id, text, tokens, subs, spans, [100] * len(spans))
