"""FG-R2R noun-phrase segmentation files: noun-phrase spans and sub-instruction spans, checked.

``fgr2r_nounphrase_segmentation_data_{split}.json`` is a JSON list of ``{instruction_id,
instr_segmentation_indices, noun_phrase_indices}``: inclusive token indices into ``instr_encoding``
([CLS] = 0), one [start, end] span per sub-instruction and, per sub-instruction, a list of noun-phrase
spans. Bad records raise :class:`DataError` naming the file and record.
"""
from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from imaginejax.data.r2r import Episode
from imaginejax.errors import DataError
from imaginejax.jsonio import read_json


def load_noun_phrase_segments(path) -> dict[str, list]:
    """``{instruction_id: noun_phrase_indices}`` of an FG-R2R noun-phrase segmentation file (a JSON list
    of ``{instruction_id, instr_segmentation_indices, noun_phrase_indices}``)."""
    path = os.fspath(path)
    data = read_json(path, "noun-phrase segmentation file")
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of segmentation records")
    out: dict[str, list] = {}
    for k, rec in enumerate(data):
        if not isinstance(rec, dict) or "instruction_id" not in rec or "noun_phrase_indices" not in rec:
            raise DataError(f"{path}: record {k} needs 'instruction_id' and 'noun_phrase_indices'")
        iid = str(rec["instruction_id"])
        nps = rec["noun_phrase_indices"]
        check_noun_phrase_spans(nps, f"{path}: record {k} ({iid})")
        if iid in out:
            raise DataError(f"{path}: duplicate instruction_id {iid!r} (record {k})")
        out[iid] = nps
    return out


def load_sub_instruction_spans(path) -> dict[str, list[list[int]]]:
    """``{instruction_id: instr_segmentation_indices}`` (one inclusive [start, end] token span per
    sub-instruction, [CLS] = 0) of an FG-R2R noun-phrase segmentation file."""
    path = os.fspath(path)
    data = read_json(path, "noun-phrase segmentation file")
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of segmentation records")
    out: dict[str, list[list[int]]] = {}
    for k, rec in enumerate(data):
        if not isinstance(rec, dict) or "instruction_id" not in rec or "instr_segmentation_indices" not in rec:
            raise DataError(f"{path}: record {k} needs 'instruction_id' and 'instr_segmentation_indices'")
        iid = str(rec["instruction_id"])
        spans = rec["instr_segmentation_indices"]
        where = f"{path}: record {k} ({iid})"
        if not isinstance(spans, list):
            raise DataError(f"{where}: instr_segmentation_indices must be a list of [start, end] spans")
        for j, span in enumerate(spans):
            if not _is_span(span) or span[0] > span[1] or span[0] < 0:
                raise DataError(f"{where}: sub-instruction {j}: span {span!r} is not an inclusive [start, end] "
                                "pair with 0 <= start <= end")
        if iid in out:
            raise DataError(f"{path}: duplicate instruction_id {iid!r} (record {k})")
        out[iid] = [[int(a), int(b)] for a, b in spans]
    return out


def _is_span(s) -> bool:
    return isinstance(s, (list, tuple)) and len(s) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in s)


def check_noun_phrase_spans(nps, where: str) -> None:
    """A record's ``noun_phrase_indices``: one list of inclusive [start, end] spans per sub-instruction."""
    if not isinstance(nps, list):
        raise DataError(f"{where}: noun_phrase_indices must be a list (one list of spans per sub-instruction)")
    for j, spans in enumerate(nps):
        if not isinstance(spans, list):
            raise DataError(f"{where}: noun phrases of sub-instruction {j} must be a list of [start, end] spans")
        for s in spans:
            if not _is_span(s):
                raise DataError(f"{where}: sub-instruction {j}: span {s!r} is not an inclusive [start, end] pair")


def sub_instruction_masks(episodes: Sequence[Episode], spans: Mapping[str, list], num_tokens: int,
                          num_slots: int) -> np.ndarray:
    """(len(episodes), K, L) bool: token l in sub-instruction k's inclusive span, k < K.

    Every episode with imagination flags needs one span per flag, each inside its instruction's
    tokens (DataError naming the record otherwise); sub-instructions past K are dropped (their slots
    do not exist: K holds every sub-instruction of the items that have imaginations).
    """
    out = np.zeros((len(episodes), num_slots, num_tokens), bool)
    for b, e in enumerate(episodes):
        s = spans.get(e.instr_id)
        flags = e.imagine_flags or ()
        if s is None:
            if any(flags):
                raise DataError(f"{e.where}: no sub-instruction spans (instr_segmentation_indices)")
            continue
        if flags and len(s) != len(flags):
            raise DataError(f"{e.where}: {len(s)} sub-instruction spans for {len(flags)} sub-instruction flags")
        n_tok = len(e.instr_encoding)
        for k, span in enumerate(s):
            if not _is_span(span) or not (0 <= span[0] <= span[1] < n_tok):
                raise DataError(f"{e.where}: sub-instruction {k}: span {span!r} is not inside its {n_tok} "
                                "instruction tokens")
            if k < num_slots:
                out[b, k, span[0]: span[1] + 1] = True
    return out


def phrase_text(tokens: Sequence[str], span) -> str:
    """The words of an inclusive BERT-token span (word pieces joined)."""
    s, e = int(span[0]), int(span[1])
    out = ""
    for t in tokens[s:e + 1]:
        out += t[2:] if t.startswith("##") else ((" " if out else "") + t)
    return out
