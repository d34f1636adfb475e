"""Host side: episodes -> one padded device batch for the DUET-Imagine rollout, in a few shape buckets.

A batch is an :class:`AgentBatch` (a NamedTuple of numpy arrays, a pytree): the instruction tokens,
the imaginations at their sub-instruction index, the noun-phrase token counts of the alignment loss,
and the episode geometry (scan, start node, start heading, ground-truth path) as rows of the
:class:`imaginejax.env.environment.World`. Every array has a fixed width chosen from
:class:`BucketConfig` (text length bucket, imagination-count bucket, batch size, path width), so a
train or eval run compiles the rollout once per (text bucket, imagination bucket) pair.

Padding is exact: padded text tokens and imagination slots are masked (-10000 added to the attention
scores underflows to a zero weight), padded batch items (``item_mask`` False) start ended and carry no
loss. Bad input raises :class:`DataError` naming the record (file and instr_id).

Noun-phrase spans and sub-instruction spans come from the FG-R2R noun-phrase segmentation files, read
and checked by :mod:`imaginejax.data.segmentation`; the sub-instruction spans give ``sub_instr_masks``
(the sub-instruction text ablation, ``segmentation.sub_instruction_masks``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from imaginejax.data.features import ImaginationStore, imagination_arrays
from imaginejax.data.r2r import Episode
from imaginejax.data.segmentation import check_noun_phrase_spans, sub_instruction_masks
from imaginejax.env import environment as E
from imaginejax.errors import ConfigError, DataError
from imaginejax.models.imagination import noun_phrase_token_counts


class AgentBatch(NamedTuple):
    """One padded batch (B items, L text tokens, K imagination slots, P ground-truth path entries)."""

    txt_ids: np.ndarray  # (B, L) int32 bert ids [CLS] ... [SEP], 0 padded
    txt_masks: np.ndarray  # (B, L) bool
    imagine_feats: np.ndarray  # (B, K, D) float32 at the sub-instruction index, zeros elsewhere
    imagine_masks: np.ndarray  # (B, K) bool: the sub-instruction's flag is 'True'
    np_token_counts: np.ndarray  # (B, K, L) int32 noun-phrase token counts ('True' flags only)
    scan: np.ndarray  # (B,) int32 index into World.scans
    start: np.ndarray  # (B,) int32 start node (row of the scan graph)
    heading: np.ndarray  # (B,) float32 start heading (rad)
    gt_path: np.ndarray  # (B, P) int32 ground-truth path nodes, -1 padded
    gt_len: np.ndarray  # (B,) int32 number of ground-truth viewpoints (the goal is gt_path[gt_len - 1])
    item_mask: np.ndarray  # (B,) bool: a real episode (False: batch padding)
    # REVERIE only (None for R2R)
    obj_id: np.ndarray | None = None  # (B,) int32 target object id (-1: padding item)
    end_vps: np.ndarray | None = None  # (B, G) int32 goal viewpoints (object visible), -1 padded
    # (B, K, L) bool: token l lies in sub-instruction k (its inclusive FG-R2R span), for every
    # sub-instruction k < K whatever its flag; None when make_batch got no sub_instr_spans
    sub_instr_masks: np.ndarray | None = None


def same_shapes(a: AgentBatch, b: AgentBatch) -> bool:
    """Whether two batches have the same array shapes field by field (then one compiled program serves
    both, e.g. the teacher and sampled halves of a DAgger / IL + A2C iteration vmapped together)."""
    return all(np.shape(x) == np.shape(y) for x, y in zip(a, b))


@dataclass(frozen=True)
class BatchMeta:
    """What the host needs to decode a rollout of the batch (the real items only, in batch order)."""

    instr_ids: tuple[str, ...]
    scans: tuple[str, ...]
    start_vps: tuple[str, ...]
    text_len: int
    num_imaginations: int

    @property
    def size(self) -> int:
        return len(self.instr_ids)


@dataclass(frozen=True)
class BucketConfig:
    """Shape buckets. The batch takes the smallest text / imagination bucket its longest item fits."""

    batch_size: int = 8
    text_lengths: tuple[int, ...] = (48, 64, 96, 128, 192, 256, 512)
    imagination_counts: tuple[int, ...] = (4, 8, 16)
    max_path_len: int = 20
    max_goal_viewpoints: int = 16  # REVERIE: goal viewpoints per episode

    def __post_init__(self):
        if self.batch_size < 1:
            raise ConfigError(f"BucketConfig.batch_size must be >= 1, got {self.batch_size}")
        for name in ("text_lengths", "imagination_counts"):
            v = getattr(self, name)
            if not v or any(int(x) < 1 for x in v) or list(v) != sorted(set(v)):
                raise ConfigError(f"BucketConfig.{name} must be a non-empty increasing tuple of positive sizes, got {v}")
        if self.max_path_len < 1:
            raise ConfigError(f"BucketConfig.max_path_len must be >= 1, got {self.max_path_len}")


def pick_bucket(n: int, buckets: Sequence[int], what: str) -> int:
    """The smallest bucket >= n; ConfigError when n exceeds the largest."""
    for b in buckets:
        if n <= b:
            return int(b)
    raise ConfigError(f"{what} {n} exceeds the largest bucket {buckets[-1]} (add a larger bucket to BucketConfig)")


def imagination_bucket(episodes: Sequence[Episode], buckets: BucketConfig) -> int:
    """The imagination slots a batch of ``episodes`` needs: the smallest imagination bucket that holds the
    flags of every episode with at least one imagination (the first bucket when none has)."""
    need = max((len(e.imagine_flags) for e in episodes if e.imagine_flags and any(e.imagine_flags)), default=0)
    return pick_bucket(max(need, 1), buckets.imagination_counts, "number of sub-instructions")


def _imagination_features(e: Episode, imaginations, dim: int | None) -> np.ndarray:
    n_true = sum(bool(f) for f in e.imagine_flags)
    if isinstance(imaginations, ImaginationStore):
        x = imaginations.get(e.instr_id, n_true)
    else:
        x = imaginations.get(e.instr_id)
        if x is None:
            if n_true:
                raise DataError(f"{e.where}: no imagination features for its {n_true} 'True' flag(s)")
            x = np.zeros((0, dim or 0), np.float32)
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[0] != n_true:
            raise DataError(f"{e.where}: imagination features of shape {x.shape}, expected ({n_true}, D) "
                            f"for its {n_true} 'True' flag(s)")
    if dim is not None and x.shape[0] and x.shape[1] != dim:
        raise DataError(f"{e.where}: imagination features have size {x.shape[1]}, the model expects {dim}")
    return x


def make_batch(
    episodes: Sequence[Episode],
    world: E.World,
    buckets: BucketConfig,
    *,
    imaginations: ImaginationStore | Mapping[str, np.ndarray] | None = None,
    noun_phrase_segs: Mapping[str, list] | None = None,
    imagination_dim: int,
    task: str = "r2r",
    sub_instr_spans: Mapping[str, list] | None = None,
) -> tuple[AgentBatch, BatchMeta]:
    """Pad ``episodes`` (at most ``buckets.batch_size``) into one :class:`AgentBatch`.

    task: 'r2r' (noun-phrase anchors per sub-instruction) or 'reverie' (one goal imagination per
      instruction, anchored to all valid tokens; episodes need ``obj_id`` and ``goal_viewpoints``).

    episodes: with ``instr_encoding`` (``imaginejax.data.r2r.encode_instructions``) and, when
      ``imaginations`` is given, ``imagine_flags``.
    imaginations: an :class:`ImaginationStore` or ``{instr_id: (n_true, D)}``; None = no imaginations
      (every slot masked, the alignment loss is 0).
    noun_phrase_segs: ``{instr_id: per-sub-instruction lists of inclusive [start, end] token spans}``
      (``segmentation.load_noun_phrase_segments``); required for every episode with a 'True' flag.
    imagination_dim: the imagination feature size (= the model's hidden size).
    sub_instr_spans: ``{instr_id: one inclusive [start, end] token span per sub-instruction}``
      (``segmentation.load_sub_instruction_spans``); gives ``sub_instr_masks`` (None when not given). R2R only.
    """
    episodes = list(episodes)
    if task not in ("r2r", "reverie"):
        raise ConfigError(f"make_batch: task must be 'r2r' or 'reverie', got {task!r}")
    if not episodes:
        raise DataError("make_batch: no episodes")
    B = buckets.batch_size
    if len(episodes) > B:
        raise ConfigError(f"make_batch: {len(episodes)} episodes for a batch of {B}")
    for e in episodes:
        if e.instr_encoding is None:
            raise DataError(f"{e.where}: no instr_encoding (tokenize the instructions first)")
        if len(e.instr_encoding) < 2:
            raise DataError(f"{e.where}: instr_encoding has {len(e.instr_encoding)} tokens ([CLS] ... [SEP] expected)")
    n_tok = max(len(e.instr_encoding) for e in episodes)
    try:
        L = pick_bucket(n_tok, buckets.text_lengths, "instruction length")
    except ConfigError as err:
        longest = max(episodes, key=lambda e: len(e.instr_encoding))
        raise ConfigError(f"{longest.where}: {err}") from None

    txt_ids = np.zeros((B, L), np.int32)
    txt_masks = np.zeros((B, L), bool)
    for b, e in enumerate(episodes):
        txt_ids[b, : len(e.instr_encoding)] = e.instr_encoding
        txt_masks[b, : len(e.instr_encoding)] = True

    if imaginations is not None:
        flags = []
        for e in episodes:
            if e.imagine_flags is None:
                raise DataError(f"{e.where}: no imagination flags (attach_imagine_flags)")
            flags.append(tuple(bool(f) for f in e.imagine_flags))
        feats = [_imagination_features(e, imaginations, imagination_dim) for e in episodes]
        feats = [f if f.shape[0] else np.zeros((0, imagination_dim), np.float32) for f in feats]
        K = imagination_bucket(episodes, buckets)
        imag, imag_masks = imagination_arrays(flags, feats, pad_to=K)
    if imaginations is not None and task == "reverie":
        for e, fl in zip(episodes, flags):
            if len(fl) != 1:
                raise DataError(f"{e.where}: REVERIE has one goal imagination per instruction, got {len(fl)} flags")
        # the anchor of the single imagination is the mean over every valid token
        counts = (txt_masks[: len(episodes), None, :] & imag_masks[:, :, None]).astype(np.int32)
    elif imaginations is not None:
        segs = []
        for e, fl in zip(episodes, flags):
            s = None if noun_phrase_segs is None else noun_phrase_segs.get(e.instr_id)
            if s is None:
                if any(fl):
                    raise DataError(f"{e.where}: no noun-phrase segments for an instruction with imaginations")
                s = []
            check_noun_phrase_spans(s, e.where)
            if any(fl) and len(s) != len(fl):
                raise DataError(f"{e.where}: {len(s)} noun-phrase lists for {len(fl)} sub-instruction flags")
            segs.append(s)
        try:
            counts = noun_phrase_token_counts(segs, flags, L, K)
        except ValueError as err:
            raise DataError(f"make_batch: {err} (items {[e.instr_id for e in episodes]})") from None
    else:
        K = buckets.imagination_counts[0]
        imag = np.zeros((len(episodes), K, imagination_dim), np.float32)
        imag_masks = np.zeros((len(episodes), K), bool)
        counts = np.zeros((len(episodes), K, L), np.int32)

    sub_masks = None
    if sub_instr_spans is not None:
        if task != "r2r":
            raise ConfigError("make_batch: sub-instruction spans are an R2R (FG-R2R) input")
        sub_masks = sub_instruction_masks(episodes, sub_instr_spans, L, K)

    scan, start, heading, gt = E.encode_episodes(world, episodes, buckets.max_path_len)
    gt_len = (gt >= 0).sum(1).astype(np.int32)
    obj_id = end_vps = None
    if task == "reverie":
        obj_id = np.full((B,), -1, np.int32)
        end_vps = np.full((B, buckets.max_goal_viewpoints), -1, np.int32)
        for b, e in enumerate(episodes):
            if e.obj_id is None or not e.goal_viewpoints:
                raise DataError(f"{e.where}: a REVERIE episode needs obj_id and goal_viewpoints")
            if len(e.goal_viewpoints) > buckets.max_goal_viewpoints:
                raise ConfigError(f"{e.where}: {len(e.goal_viewpoints)} goal viewpoints > "
                                  f"max_goal_viewpoints={buckets.max_goal_viewpoints}")
            obj_id[b] = e.obj_id
            for j, vp in enumerate(e.goal_viewpoints):
                try:
                    end_vps[b, j] = world.encode(e.scan, vp)[1]
                except DataError as err:
                    raise DataError(f"{e.where}: goal viewpoint: {err}") from None

    def pad(x, fill=0):
        out = np.full((B,) + x.shape[1:], fill, x.dtype)
        out[: len(x)] = x
        return out

    item_mask = np.zeros((B,), bool)
    item_mask[: len(episodes)] = True
    batch = AgentBatch(
        txt_ids=txt_ids, txt_masks=txt_masks,
        imagine_feats=pad(imag.astype(np.float32)), imagine_masks=pad(imag_masks),
        np_token_counts=pad(counts.astype(np.int32)),
        scan=pad(scan), start=pad(start), heading=pad(heading),
        gt_path=pad(gt, -1), gt_len=pad(gt_len), item_mask=item_mask, obj_id=obj_id, end_vps=end_vps,
        sub_instr_masks=None if sub_masks is None else pad(sub_masks),
    )
    # a padded item still needs a valid start (row 0 of its scan) to observe something; its goal is itself
    batch.gt_path[len(episodes):, 0] = 0
    batch.gt_len[len(episodes):] = 1
    meta = BatchMeta(
        instr_ids=tuple(e.instr_id for e in episodes), scans=tuple(e.scan for e in episodes),
        start_vps=tuple(e.path[0] for e in episodes), text_len=L, num_imaginations=K,
    )
    return batch, meta


def bucketed_batches(episodes: Sequence[Episode], buckets: BucketConfig) -> list[list[Episode]]:
    """Evaluation order: episodes grouped by text bucket (then file order) and cut into batches, so a
    pass over a split compiles once per bucket and pads little. Every episode appears exactly once."""
    keyed = []
    for i, e in enumerate(episodes):
        if e.instr_encoding is None:
            raise DataError(f"{e.where}: no instr_encoding (tokenize the instructions first)")
        keyed.append((pick_bucket(len(e.instr_encoding), buckets.text_lengths, f"{e.where}: instruction length"), i))
    keyed.sort()
    out, cur, cur_bucket = [], [], None
    for bucket, i in keyed:
        if cur and (bucket != cur_bucket or len(cur) == buckets.batch_size):
            out.append(cur)
            cur = []
        cur.append(episodes[i])
        cur_bucket = bucket
    if cur:
        out.append(cur)
    return out
