"""The DUET-Imagine agent (``GMapNavAgent.rollout`` of VLN-Imagine's DUET) as one compiled program.

Public API (stable; the train loop codes against it):

  AgentConfig                 frozen dataclass of what the agent computes (the paper's and the original's
                              run options): max_action_len, ml_weight, cosine_weight, feat_dropout,
                              expert, n_max (GraphMap node slots), alignment options, null_imaginations,
                              start_heading (snapped, as the simulator; unsnapped for fixture replays)
  CompileConfig               frozen dataclass of how a rollout is compiled (the speed options, results
                              unchanged, and force_max_steps, a timing option): see "How it is compiled"
  AgentEnv(world, view_feats) the device-resident world (environment.WorldArrays) + (R, 36, D) view
                              features in ``World.feature_keys`` row order (``ViewFeatureStore.table``);
                              build it with make_env(world, table, model_config)
  safe_n_max(world, T)        GraphMap slots that cannot overflow on that world
  teacher_map_widths(world, episodes, T)   the teacher plan of those episodes (CompileConfig.teacher_map_widths)
  rollout(params, batch, rng, *, env, model_config, agent_config, mode, train=None, train_ml=None,
          compile_config=CompileConfig())
        -> RolloutOutput      mode 'teacher' | 'argmax' | 'sample'; a pure function, jit it with
                              ``jit_rollout`` (static: model_config, agent_config, compile_config, mode,
                              train, train_ml)
  dagger_loss(params, batch, rng, *, env, model_config, agent_config, sample_batch=None,
              return_rollouts=False, compile_config=CompileConfig())
        -> (scalar loss, metrics dict)   teacher rollout (ml_weight) + sampled rollout (1.0), one
                                         vmapped program when both batches have the same shapes
  trajectories(output, world, meta) / predictions(output, world, meta)   host-side decoding
  check_output(output, meta)  ConfigError / DataError for map overflow or impossible moves
  begin_episodes(params, batch, rng, ...) -> (EpisodeInputs, StepState, align loss)   before step 0
  navigation_step(params, inputs, state, t, key, mode_code, ...) -> (StepState, step outputs)
                              one decision; t may be one index per item (agents/continuous.py, where
                              every slot of the batch is at its own step)

What one rollout computes (the paper's agent; ``begin_episodes`` and ``navigation_step`` read top to
bottom): ``begin_episodes`` (language + imagine + align once per episode), then ``max_action_len``
times ``navigation_step``: observe (env) -> panorama (drop_env on view features in training) ->
GraphMap update -> navigation inputs -> navigate -> decision logits -> record the stop probability ->
targets (teacher: next ground-truth viewpoint, 0 at the goal; sample / argmax: the ``spl`` expert) ->
action (teacher: the target; argmax; sample: categorical) -> act (teleport along the map path, the
stop-time jump to the visited node with the best stop probability) -> env move. Stopping: argmax 0
(argmax mode), at the ground-truth goal (teacher / sample), no unvisited node left, or the last step;
a sampled 0 away from the goal ends the episode without the jump (as the original, where
``nav_vpids[0]`` is None).

How it is compiled (``CompileConfig``, chosen by the runner: ``rollout`` / ``jit_rollout`` /
``dagger_loss`` and ``continuous.ContinuousArgmax``): the step loop as a ``lax.scan`` or unrolled, ended
steps skipped, the encoders on the smallest compiled width that holds the batch, the teacher plan.
None of it changes a result; the class documents each option, and the helpers that carry them out
(``_encode_panorama_compiled``, ``_navigate_compiled``, ``_rollout``'s loop) sit in a section of their own.

Losses (as ``GMapNavAgent``): IL = sum over steps of CrossEntropy(ignore -100, reduction sum) of the
decision logits, times ``train_ml`` / B (B = real items of the batch); plus ``cosine_weight`` x the
alignment loss, once per rollout (so twice per DAgger iteration).

REVERIE (``AgentEnv.objects`` set, ``make_batch(task='reverie')``): the viewpoint's objects follow the
views in the panorama, the object-grounding loss (target: the goal object's local slot at a goal
viewpoint) is added like the IL loss, the spl expert also gives the teacher targets, the training
stop rule is "at a goal viewpoint", and the object predicted at the stop node is ``pred_objid``.

Not covered: fusion 'local' (a local action space), the ``ndtw`` expert.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.agents.batching import AgentBatch, BatchMeta, same_shapes
from imaginejax.env import environment as E
from imaginejax.env import graph_map as gm
from imaginejax.errors import ConfigError, DataError
from imaginejax.models import duet, imagination, layers

IGNORE_ID = -100
AUTO_VIEW_BUCKETS = (38,)
MODES = ("teacher", "argmax", "sample")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """What the agent computes: the paper's and the original's run options (its args). Hashable: a
    static argument under jit. How a rollout is compiled is :class:`CompileConfig`'s."""

    max_action_len: int = 15
    ml_weight: float = 0.2          # train_ml of the teacher rollout in a DAgger iteration
    sample_ml_weight: float = 1.0   # train_ml of the sampled rollout
    cosine_weight: float = 0.5      # weight of the imagination alignment loss (per rollout)
    feat_dropout: float = 0.4       # drop_env on the view features (training only)
    expert: str = "spl"             # expert of the sample / argmax targets
    n_max: int = 64                 # GraphMap node slots per episode (overflow -> ConfigError on the host)
    align_imaginations: bool = True  # False: raw imagination tokens, no MLP (use_cosine_aux_loss off)
    alignment_loss: str = "cosine"  # cosine | infonce | none (project, no loss)
    detach_text: bool = True        # --fix_lang_inside_cosine_model (R2R script: on)
    null_imaginations: bool = False  # evaluate with every imagination masked out
    # Ablation: each imagination token is replaced by the mean language output over its
    # sub-instruction's tokens (same flags / masks; needs AgentBatch.sub_instr_masks). It goes through
    # the imagination embedding (type embedding, or the transformer encoder), so it is marked as an
    # extra-modality token exactly like an imagination; the alignment MLP and loss are skipped: they
    # map ViT features into the text space and pull them to the noun-phrase text means, while this
    # substitute already is text (aligning text to text would be a trivial regression).
    sub_instruction_text: bool = False
    # Model behaviour: the agent's heading at t = 0 (GraphMap / viewpoint position features, REVERIE's
    # object angles). 'snapped': the simulator's, which snaps the episode's start heading to the 30 deg
    # grid (discretized views); 'unsnapped': the continuous start heading until the first move, only for
    # replaying a fixture recorded that way (its config.json says "start_heading": "unsnapped").
    start_heading: str = "snapped"

    def __post_init__(self):
        if self.max_action_len < 1:
            raise ConfigError(f"AgentConfig.max_action_len must be >= 1, got {self.max_action_len}")
        if self.expert != "spl":
            raise ConfigError(f"AgentConfig.expert must be 'spl' (the ndtw expert is not implemented), got {self.expert!r}")
        if self.alignment_loss not in ("cosine", "infonce", "none"):
            raise ConfigError(f"AgentConfig.alignment_loss must be cosine | infonce | none, got {self.alignment_loss!r}")
        if not 0.0 <= self.feat_dropout < 1.0:
            raise ConfigError(f"AgentConfig.feat_dropout must be in [0, 1), got {self.feat_dropout}")
        if self.start_heading not in E.START_HEADINGS:
            raise ConfigError(f"AgentConfig.start_heading must be snapped | unsnapped, got {self.start_heading!r}")
        if self.n_max < 2:
            raise ConfigError(f"AgentConfig.n_max must be >= 2, got {self.n_max}")


# CompileConfig.remats_steps: the hidden size from which a rolled training loop on a CPU rematerializes its
# steps automatically (the real-width models: 768; the tiny ones, 64, keep the stacked residuals).
REMAT_MIN_HIDDEN = 256


@dataclasses.dataclass(frozen=True)
class CompileConfig:
    """How a rollout is compiled: the speed options (results unchanged, tested against the plain
    program: tests/test_agent_duet_rollout.py) and one timing option. Hashable: a static argument under
    jit. Chosen by the runner (``rollout`` / ``jit_rollout`` / ``dagger_loss``, ``ContinuousArgmax``);
    the step itself (``navigation_step``) only hands it to the helpers that carry it out.

    Widths. The GraphMap has n_max + 1 fixed slots, but the coarse encoder runs on the smallest of a
    few compiled widths that holds every used node of the batch (a ``lax.switch``; the navigation
    inputs put used nodes first), and the panorama and fine-scale encoders on the smallest compiled
    panorama width that holds the batch's views (``gmap_widths`` / ``view_widths``). Ended steps. A step
    where every episode has already ended is skipped by a ``lax.cond`` (the original breaks its loop
    then; ``skips_ended_steps``). By default neither is used in training rollouts: under a gradient they
    cost more than they save; explicit buckets there get jax.checkpoint'ed branches (``remats_buckets``).
    The branches depend on batch-wide values that stay unbatched under ``vmap`` (the two DAgger
    rollouts share one branch), so they remain real branches and only the chosen one runs, forward and
    backward.

    Unrolled training loops (``unroll_steps``; automatic: on an accelerator, not on a CPU): the backward
    then uses each step's residuals in place instead of stacking and slicing them, and each step's
    coarse encoder runs on the widest GraphMap that step can reach (``map_width_cap``): no branch, and
    exact under dropout since ``layers.keyed_bits`` keys the masks by coordinates.

    The teacher plan (``teacher_map_widths``, from the function ``teacher_map_widths`` over the training
    episodes): teacher forcing walks the ground truth, so the GraphMap of every step is known before
    the run, and a teacher rollout then runs only the steps the longest path needs, each coarse encoder
    on that step's widest map (the original pads to the batch's nodes and stops once every episode
    has); a batch the plan does not cover is flagged, never cropped.
    """

    # The coarse encoder runs on the smallest of these GraphMap widths that holds every used node of
    # the batch (None: automatic, geometric from 16 up to n_max + 1, in rollouts without dropout, full
    # width in training; (): always the full n_max + 1).
    map_buckets: tuple[int, ...] | None = None
    # R2R: the panorama and fine-scale encoders run on the smallest of these panorama widths that holds
    # every view of the batch (None: automatic, (38, P) where P is the world's longest panorama; in
    # training as ``map_buckets``; (): always P).
    view_buckets: tuple[int, ...] | None = None
    # Steps after every episode of the batch has ended are skipped. None: automatic, on in rollouts
    # without dropout, off in training (see ``skips_ended_steps``).
    early_exit: bool | None = None
    # The training rollouts' step loop as straight-line code instead of a rolled lax.scan. None:
    # automatic, by backend (unrolled on an accelerator, rolled on a CPU: see ``unrolls_steps``).
    unroll_steps: bool | None = None
    # Timing / analysis, not a speed option: the argmax policy never picks STOP before the last step
    # (every episode makes max_action_len decisions unless no unvisited node is left), for like-for-like
    # speed comparisons.
    force_max_steps: bool = False
    # Training rollouts with buckets: each bucket branch a jax.checkpoint (None: automatic, see
    # ``remats_buckets``).
    bucket_remat: bool | None = None
    # Teacher-forcing rollouts: per step, the GraphMap width ([stop] + nodes) that teacher forcing
    # reaches on the training episodes, from ``teacher_map_widths``; its length is the number of steps a
    # teacher rollout runs (the longest ground-truth path, at most AgentConfig.max_action_len). Teacher
    # rollouts then run only those steps, each coarse encoder on that width, and a batch that needs more
    # is flagged (``RolloutOutput.plan_exceeded``, a ConfigError in check_output). R2R only.
    teacher_map_widths: tuple[int, ...] | None = None
    # Rolled training loops: each step a jax.checkpoint (the backward recomputes the step's forward from
    # its carry instead of reading stacked residuals). None: automatic, by backend and model size (on a
    # CPU for the real-width models), see ``remats_steps``.
    step_remat: bool | None = None

    def __post_init__(self):
        for name in ("map_buckets", "view_buckets"):
            if getattr(self, name) is not None:
                b = tuple(int(x) for x in getattr(self, name))
                if any(x < 2 for x in b) or list(b) != sorted(set(b)):
                    raise ConfigError(f"CompileConfig.{name} must be increasing widths >= 2, got {getattr(self, name)}")
                object.__setattr__(self, name, b)  # hashable: the config is a static jit argument
        if self.teacher_map_widths is not None:
            w = tuple(int(x) for x in self.teacher_map_widths)
            if not w or min(w) < 2:
                raise ConfigError(f"CompileConfig.teacher_map_widths must be 1 to max_action_len widths >= 2, "
                                  f"got {self.teacher_map_widths}")
            object.__setattr__(self, "teacher_map_widths", w)

    def check(self, agent_config: AgentConfig) -> None:
        """ConfigError when this compilation does not fit the agent (a plan longer than its steps)."""
        w = self.teacher_map_widths
        if w is not None and len(w) > agent_config.max_action_len:
            raise ConfigError(f"CompileConfig.teacher_map_widths must be 1 to max_action_len="
                              f"{agent_config.max_action_len} widths >= 2, got {w}")

    def skips_ended_steps(self, train: bool = False) -> bool:
        """Whether the rollout wraps each step in a lax.cond that skips it once every episode ended.

        Automatic (``early_exit=None``): not in training rollouts, for the reason of ``gmap_widths``:
        under a gradient the cond keeps both branches' residuals and copies them into the scan's
        stacked buffers (measured: full-size teacher train step 13.9 s with the cond, 11.1 s without,
        in the same process; benchmarks/README.md). True / False force it in every rollout.
        """
        return (not train) if self.early_exit is None else bool(self.early_exit)

    def unrolls_steps(self, train: bool = False) -> bool:
        """Whether the rollout's step loop is unrolled (a Python loop over the steps): training rollouts
        (dropout on) only, never without a gradient (nothing to save there). ``unroll_steps`` True /
        False forces it; None (the default, and the paper experiments' setting) chooses by backend, here
        and nowhere else: unrolled on an accelerator, rolled (a ``lax.scan``) on a CPU.

        What unrolling buys: under a gradient a rolled scan writes every step's residuals into stacked
        buffers, reads them back one slice per step in the backward loop and accumulates each weight's
        gradient across the iterations; unrolled, XLA uses the residuals where they were computed, and
        each step, traced with its index as a Python int, crops its coarse encoder to ``map_width_cap``
        (no branch). Measured on the 2-core CPU (benchmarks/README.md, batch 8): the full-size teacher
        half-iteration (6 steps) 15.1 vs 20.0 s in one process, then 9.3 -> 8.5 s with the crop; tiny
        214 vs 355 ms. What it costs: the step is compiled once per step of the loop. On the CPU that
        is the whole story for a DAgger iteration (a planned teacher rollout + 15 sampled steps): the
        full-size unrolled step compiled for 37 minutes and its compile reached 19.7 GB of RSS on the
        24 GB machine (the real-data journey, benchmarks/results/vm-2026-12-21-030455.json), where the
        rolled one compiles in minutes; at tiny size the unrolled compile is about twice the rolled.
        A CPU run never lasts long enough to win that back, so the CPU gets the rolled loop. On an
        accelerator the per-step kernels are fast and the run long, so the paper experiments keep the
        unrolled loop there (not yet timed on one: ``benchmarks/device_check.py`` times the train step
        with the automatic choice; ``--agent-set unroll_steps=False`` for the rolled one).
        """
        if not train:
            return False
        if self.unroll_steps is None:
            return jax.default_backend() != "cpu"
        return bool(self.unroll_steps)

    def remats_steps(self, train: bool = False, model_config: duet.DuetConfig | None = None) -> bool:
        """Whether a rolled training loop's step is a jax.checkpoint: its forward is computed again in the
        backward from the step's carry, so the loop stacks only the carries instead of every step's
        residuals. Only rolled training loops; ``step_remat`` True / False forces it there.

        Automatic (None): on a CPU for models of hidden size >= ``REMAT_MIN_HIDDEN`` (the real-width
        ones), the memory a rolled loop would stack being what bounds them there, and nowhere else (the
        recomputed forward costs time; at tiny size the stack is a few MB). Measured at full size,
        batch 8 (XLA's memory analysis of the donated DAgger step, a planned teacher rollout + 15
        sampled steps: benchmarks/README.md): 10.4 GB of temporaries rolled, 2.3 GB rematerialized,
        beside the 2.0 GB of parameters and AdamW moments; the rolled step without it was stopped at
        14.2 GB of RSS.
        """
        if not train or self.unrolls_steps(train):
            return False
        if self.step_remat is None:
            wide = model_config is not None and model_config.hidden_size >= REMAT_MIN_HIDDEN
            return wide and jax.default_backend() == "cpu"
        return bool(self.step_remat)

    def remats_buckets(self, train: bool = False) -> bool:
        """Whether bucket switches (``_cropped``) make each branch a jax.checkpoint. Automatic: in
        rolled training loops only (there every branch's zero-filled residuals would be stacked)."""
        if self.bucket_remat is None:
            return train and not self.unrolls_steps(train)
        return bool(self.bucket_remat) and train

    def view_widths(self, full: int, train: bool = False) -> tuple[int, ...]:
        """The panorama widths the rollout compiles for a world whose longest panorama has ``full``
        views (the last is always ``full``). Automatic: 38 and ``full`` (a batch of 8 has <= 38 views
        in 95% of R2R steps: 36 + the candidates sharing a view); in training only ``full`` (as
        ``gmap_widths``)."""
        if self.view_buckets is None and train:
            return (full,)
        widths = AUTO_VIEW_BUCKETS if self.view_buckets is None else self.view_buckets
        return tuple(int(w) for w in widths if int(w) < full) + (full,)

    def gmap_widths(self, full: int, train: bool = False, cap: int | None = None) -> tuple[int, ...]:
        """The coarse-encoder widths the rollout compiles for a GraphMap of ``full`` entries (n_max + 1;
        the last width is always ``full``, or ``cap``: a step that can never need more,
        ``map_width_cap`` / the teacher plan, compiles only the widths below it and the cap itself).

        Automatic buckets are off in training rollouts (``train``: dropout on). There an explicit
        ``map_buckets`` / ``view_buckets`` makes every switch branch a jax.checkpoint (the switch saves
        only its shared operands, the backward recomputes the chosen branch), and still did not pay
        (benchmarks/README.md: full-size train step, donated, 12.2 s bucketed vs 11.3 s full width in
        one process; +30 s compile). An explicit ``map_buckets`` applies to every rollout.
        """
        if self.map_buckets is None and train:
            widths = []
        elif self.map_buckets is None:
            widths, w = [], 16
            while w < full:
                widths.append(w)
                w = -(-(w * 3 // 2) // 8) * 8  # x1.5, rounded up to a multiple of 8
        else:
            widths = [int(x) for x in self.map_buckets if int(x) < full]
        if cap is not None:
            return tuple(w for w in widths if w < cap) + (cap,)
        return tuple(widths) + (full,)


def safe_n_max(world: E.World, max_action_len: int = 15, scans=None) -> int:
    """GraphMap slots that can never overflow on ``world`` (or on its ``scans`` only): per scan, a
    rollout observes at most ``max_action_len`` viewpoints, each adding at most its candidates (the
    start adds itself too), and never more nodes than the scan has."""
    ncand = np.asarray(world.arrays.num_cands)
    bound = 0
    for scan in (world.scans if scans is None else scans):
        if scan not in world.scan_index:
            raise ConfigError(f"safe_n_max: scan {scan!r} is not in the world")
        s = world.scan_index[scan]
        n = len(world.graphs[scan])
        bound = max(bound, min(n, 1 + max_action_len * int(ncand[s, :n].max(initial=0))))
    return max(bound, 2)


def teacher_map_widths(world: E.World, episodes, max_action_len: int = 15) -> tuple[int, ...]:
    """The plan of ``CompileConfig.teacher_map_widths`` for teacher forcing on ``episodes`` (anything with
    ``scan`` and ``path``, the ground-truth viewpoints): per step t, 1 + the most GraphMap nodes an
    episode still going at t has, and as many steps as the longest path needs (capped at
    ``max_action_len``).

    Teacher forcing walks the ground truth, so before step t's navigation the map holds exactly the
    viewpoints path[0..t] and their candidates; an episode stops at its last viewpoint. The original
    pads each step to the batch's nodes and breaks once every episode stopped; this bound, fixed per
    dataset, gives one compiled program for every batch of it. DataError for an unknown viewpoint.
    """
    ncand, cands = np.asarray(world.arrays.num_cands), np.asarray(world.arrays.cand_nodes)
    most = np.zeros(max_action_len, np.int64)
    steps = 0
    for e in episodes:
        name = getattr(e, "instr_id", None) or getattr(e, "path_id", e)
        try:
            rows = [world.encode(e.scan, vp) for vp in e.path]
        except DataError as err:
            raise DataError(f"teacher_map_widths: episode {name!r}: {err}") from None
        if not rows:
            raise DataError(f"teacher_map_widths: episode {name!r} has an empty path")
        nodes: set[int] = set()
        length = min(len(rows), max_action_len)
        for t, (s, v) in enumerate(rows[:length]):
            nodes.add(v)
            nodes.update(int(c) for c in cands[s, v, :ncand[s, v]])
            most[t] = max(most[t], len(nodes))
        steps = max(steps, length)
    if steps == 0:
        raise DataError("teacher_map_widths: no episodes")
    return tuple(int(1 + n) for n in most[:steps])


class ObjectTable(NamedTuple):
    """REVERIE objects per feature-table row (viewpoint), M = max objects per viewpoint."""

    feats: jax.Array       # (R, M, D_obj) float32
    headings: jax.Array    # (R, M) float32 absolute heading of the object (rad)
    elevations: jax.Array  # (R, M) float32 absolute elevation
    boxes: jax.Array       # (R, M, 3) float32 [h / 480, w / 640, area] box features
    obj_ids: jax.Array     # (R, M) int32, -1 padding
    counts: jax.Array      # (R,) int32


def object_table(world: E.World, objects: dict, max_objects: int | None = None) -> ObjectTable:
    """Host side: ``{"<scan>_<vp>": {'feats': (n, D), 'headings': (n,), 'elevations': (n,),
    'sizes': (n, 2) as (w, h) pixels, 'obj_ids': (n,)}}`` -> an :class:`ObjectTable` in
    ``World.feature_keys`` row order; viewpoints without an entry have no objects. ``max_objects``
    keeps the first ones (the original's train env: 20)."""
    rows = {k: i for i, k in enumerate(world.feature_keys)}
    unknown = sorted(set(objects) - set(rows))
    if unknown:
        raise DataError(f"object_table: {len(unknown)} key(s) are not viewpoints of the world, first {unknown[0]!r}")
    dims = {np.asarray(v["feats"]).shape[-1] for v in objects.values() if len(v["obj_ids"])}
    if len(dims) > 1:
        raise DataError(f"object_table: object feature sizes differ: {sorted(dims)}")
    D = dims.pop() if dims else 1
    n = [min(len(v["obj_ids"]), max_objects or len(v["obj_ids"])) for v in objects.values()]
    M = max([1] + n)
    R = len(world.feature_keys)
    feats = np.zeros((R, M, D), np.float32)
    heads, elevs = np.zeros((R, M), np.float32), np.zeros((R, M), np.float32)
    boxes = np.zeros((R, M, 3), np.float32)
    ids = np.full((R, M), -1, np.int32)
    counts = np.zeros((R,), np.int32)
    for key, v in objects.items():
        r = rows[key]
        k = min(len(v["obj_ids"]), max_objects or len(v["obj_ids"]))
        f = np.asarray(v["feats"], np.float32)
        sizes = np.asarray(v["sizes"], np.float64).reshape(-1, 2)
        if f.shape[0] != len(v["obj_ids"]) or sizes.shape[0] != len(v["obj_ids"]):
            raise DataError(f"object_table: {key}: feats / sizes / obj_ids disagree on the number of objects")
        feats[r, :k] = f[:k]
        heads[r, :k] = np.asarray(v["headings"])[:k]
        elevs[r, :k] = np.asarray(v["elevations"])[:k]
        w, h = sizes[:k, 0], sizes[:k, 1]
        boxes[r, :k, 0], boxes[r, :k, 1] = h / 480, w / 640
        boxes[r, :k, 2] = boxes[r, :k, 0] * boxes[r, :k, 1]
        ids[r, :k] = np.asarray(v["obj_ids"])[:k]
        counts[r] = k
    return ObjectTable(*(jnp.asarray(x) for x in (feats, heads, elevs, boxes, ids, counts)))


class AgentEnv(NamedTuple):
    """Device-resident environment: world arrays + the (R, 36, D) view-feature table (+ REVERIE objects)."""

    world: E.WorldArrays
    view_feats: jax.Array
    objects: ObjectTable | None = None


def checked_view_table(world: E.World, view_feats, model_config=None, where: str = "make_env") -> jax.Array:
    """The (R, 36, D) view-feature table as float32 device array, after checking it against the world's
    rows (World.feature_keys order) and the model's image_feat_size (DataError / ConfigError)."""
    view_feats = view_feats if isinstance(view_feats, jax.Array) else np.asarray(view_feats)
    want = (len(world.feature_keys), E.NUM_VIEWS)
    if view_feats.ndim != 3 or tuple(view_feats.shape[:2]) != want:
        raise DataError(f"{where}: the view-feature table has shape {tuple(view_feats.shape)}, the world needs "
                        f"({want[0]}, {want[1]}, D) rows in World.feature_keys order")
    if model_config is not None and view_feats.shape[2] != model_config.image_feat_size:
        raise ConfigError(f"{where}: view features of size {view_feats.shape[2]}, the model expects "
                          f"image_feat_size={model_config.image_feat_size}")
    return jnp.asarray(view_feats, jnp.float32)


def make_env(world: E.World, view_feats, model_config: duet.DuetConfig | None = None,
             objects: ObjectTable | None = None) -> AgentEnv:
    """An :class:`AgentEnv` from the host world and its feature table (``ViewFeatureStore.table(
    world.feature_keys)``), checking the table's shape against the world (and the model)."""
    view_feats = checked_view_table(world, view_feats, model_config, "make_env")
    if objects is not None and objects.feats.shape[0] != len(world.feature_keys):
        raise DataError(f"make_env: the object table has {objects.feats.shape[0]} rows, the world {len(world.feature_keys)}")
    return AgentEnv(world.arrays, view_feats, objects)


class RolloutOutput(NamedTuple):
    """Per-step arrays have a leading T = max_action_len axis; N = n_max + 1 gmap entries."""

    logits: jax.Array        # (T, B, N) decision logits (-inf: visited / padding)
    targets: jax.Array       # (T, B) int32 CE targets (index into gmap, 0 = stop, -100 = ignored)
    actions: jax.Array       # (T, B) int32 chosen gmap index (meaningful where active)
    active: jax.Array        # (T, B) bool not ended before the step
    ce: jax.Array            # (T,) CrossEntropy(reduction sum) over the batch at each step
    move_ids: jax.Array      # (T, B, n_max) node ids of the move segment, -1 padded
    jump_ids: jax.Array      # (T, B, n_max) node ids of the stop-time jump segment, -1 padded
    gmap_vp_ids: jax.Array   # (T, B, N) node id of each gmap entry (-1: stop / padding)
    final_node: jax.Array    # (B,) node where the env agent ended (before the jump: the jump is bookkeeping)
    stop_node: jax.Array     # (B,) node of the stop-time jump target (-1: ended without a jump)
    overflow: jax.Array      # (B,) bool the map ran out of node slots
    plan_exceeded: jax.Array  # (B,) bool the teacher plan (CompileConfig.teacher_map_widths) did not cover it
    invalid: jax.Array       # (B,) bool the env was asked for an impossible move
    obj_targets: jax.Array   # (T, B) int32 REVERIE object-grounding targets (index into the 1+V local slots)
    og_ce: jax.Array         # (T,) object-grounding CrossEntropy sum per step (0 for R2R)
    pred_objid: jax.Array    # (B,) int32 REVERIE predicted object at the stop node (-1: None / R2R)
    il_loss: jax.Array       # () sum_t ce_t * train_ml / B
    og_loss: jax.Array       # () sum_t og_ce_t * train_ml / B (REVERIE)
    align_loss: jax.Array    # () unweighted alignment loss
    contrastive_loss: jax.Array  # () cosine_weight * align_loss
    loss: jax.Array          # () il_loss + og_loss + contrastive_loss
    # only from a rollout run with ``attention=True`` (None otherwise), see ``ATTENTION_FIELDS``
    attention: Any = None


# ``RolloutOutput.attention`` of a rollout with ``attention=True``: per step (leading T axis) the
# cross-attention of both cross-modal encoders and what labels their query tokens; once per episode the
# context they attend to. Lc = L + K context tokens (text, then imaginations), V + 1 viewpoint tokens.
ATTENTION_FIELDS = {
    "graph_map": "(T, layers, B, heads, N, Lc) GraphMap nodes (coarse scale) over the context",
    "viewpoint": "(T, layers, B, heads, 1 + V, Lc) [stop] + panorama tokens (fine scale) over the context",
    "gmap_masks": "(T, B, N) valid GraphMap entries ([stop] + used nodes)",
    "vp_masks": "(T, B, 1 + V) valid viewpoint tokens",
    "vp_cand_ids": "(T, B, 1 + V) node id of each viewpoint token's navigable candidate, -1 for the others",
    "context_tokens": "(B, Lc, H) the episode context cat(text, aligned imaginations)",
    "context_masks": "(B, Lc) its valid tokens",
}


def _check_reverie(env: AgentEnv, batch: AgentBatch, model_config: duet.DuetConfig) -> None:
    if env.objects is None:
        return
    if not model_config.object_head:
        raise ConfigError("rollout: the env has objects (REVERIE) but the model has no object-grounding head")
    if batch.obj_id is None or batch.end_vps is None:
        raise ConfigError("rollout: the env has objects (REVERIE) but the batch has no obj_id / end_vps "
                          "(make_batch(..., task='reverie'))")


def _observe_objects(objects: ObjectTable, world: E.WorldArrays, st: E.EnvState, o: E.DuetObservation,
                     heading, elevation, angle_feat_size: int):
    """REVERIE panorama: views then the viewpoint's objects. Object angle features are relative to the
    agent's heading / elevation (``environment.start_angles`` before the first move). Returns (obj_feats, obj_lens, obj_ids, loc_fts, nav_types)
    with loc_fts / nav_types over the V_views + M token slots."""
    rows = world.feat_rows[st.scan, st.node]
    obj_fts = objects.feats[rows]
    obj_lens = objects.counts[rows]
    obj_ids = objects.obj_ids[rows]
    h = objects.headings[rows] - heading[:, None]
    e = objects.elevations[rows] - elevation[:, None]
    ang = jnp.tile(jnp.stack([jnp.sin(h), jnp.cos(h), jnp.sin(e), jnp.cos(e)], -1), (1, 1, angle_feat_size // 4))
    obj_loc = jnp.concatenate([ang, objects.boxes[rows]], -1)
    width = o.loc_fts.shape[1] + obj_fts.shape[1]
    loc = duet._gather_views_and_objects(o.loc_fts, o.view_lens, obj_loc, obj_lens, width)
    pos = jnp.arange(width)[None, :]
    vl = o.view_lens[:, None]
    view_nav = jnp.take_along_axis(o.nav_types, jnp.clip(pos, 0, o.nav_types.shape[1] - 1), 1)
    nav_types = jnp.where(pos < vl, view_nav, jnp.where(pos < vl + obj_lens[:, None], 2, 0)).astype(jnp.int32)
    return obj_fts, obj_lens, obj_ids, loc, nav_types


def object_targets(cur, end_vps, gt_obj_id, obj_ids, obj_lens, view_lens):
    """``_teacher_object``: at a goal viewpoint, the local slot view_len + 1 + k of the target object
    (k its index among the viewpoint's objects), else -100."""
    at_end = jnp.any((end_vps == cur[:, None]) & (end_vps >= 0), -1)
    k_ok = (obj_ids == gt_obj_id[:, None]) & (jnp.arange(obj_ids.shape[1])[None, :] < obj_lens[:, None])
    found = k_ok.any(-1)
    tgt = view_lens + 1 + jnp.argmax(k_ok, -1)
    return jnp.where(at_end & found, tgt, IGNORE_ID).astype(jnp.int32)


def _check_static(model_config: duet.DuetConfig, agent_config: AgentConfig, mode: str,
                  compile_config: CompileConfig | None = None) -> None:
    if mode not in MODES:
        raise ConfigError(f"rollout mode must be one of {MODES}, got {mode!r}")
    if model_config.fusion == "local":
        raise ConfigError("rollout: fusion 'local' (a local action space) is not supported; use dynamic | avg | global")
    if not isinstance(agent_config, AgentConfig):
        raise ConfigError(f"agent_config must be an AgentConfig, got {type(agent_config).__name__}")
    if compile_config is not None:
        if not isinstance(compile_config, CompileConfig):
            raise ConfigError(f"compile_config must be a CompileConfig, got {type(compile_config).__name__}")
        compile_config.check(agent_config)


def episode_context(params, batch: AgentBatch, *, model_config: duet.DuetConfig, agent_config: AgentConfig, rng=None):
    """Language + imagine + align, once per episode: (EpisodeContext, unweighted alignment loss)."""
    r_lang, r_align = layers.split_rng(rng, 2)
    txt_masks = jnp.asarray(batch.txt_masks, bool)
    txt = duet.encode_language(params, jnp.asarray(batch.txt_ids, jnp.int32), txt_masks, model_config, rng=r_lang)
    if not model_config.use_imagination:
        return duet.episode_context(txt, txt_masks), jnp.zeros((), txt.dtype)
    masks = jnp.asarray(batch.imagine_masks, bool)
    if agent_config.null_imaginations:
        masks = jnp.zeros_like(masks)
    feats = jnp.asarray(batch.imagine_feats, txt.dtype)
    if agent_config.sub_instruction_text:
        if batch.sub_instr_masks is None:
            raise ConfigError("AgentConfig.sub_instruction_text needs AgentBatch.sub_instr_masks "
                              "(make_batch(..., sub_instr_spans=load_sub_instruction_spans(file)))")
        text = imagination.sub_instruction_embeddings(txt, jnp.asarray(batch.sub_instr_masks, bool))
        feats = jnp.where(masks[..., None], text, 0.0)  # like the zero features of 'False' slots
    # the encoder's dropout key is derived, so the default (bypass) path keeps its random streams
    r_imag = None if r_align is None else jax.random.fold_in(r_align, 1)
    imag = duet.embed_imaginations(params, feats, masks, model_config, rng=r_imag)
    if agent_config.align_imaginations and not agent_config.sub_instruction_text:
        imag, align_loss = imagination.align_imaginations(
            params, txt, imag, masks, jnp.asarray(batch.np_token_counts),
            loss_type=agent_config.alignment_loss, detach_text=agent_config.detach_text,
            project_all=model_config.project_all_imaginations, rng=r_align,
        )
    else:
        align_loss = jnp.zeros((), txt.dtype)
    return duet.episode_context(txt, txt_masks, imag, masks, model_config.concat_imagine_with), align_loss


def teacher_targets(nav: dict, t, gt_path, gt_len) -> jax.Array:
    """``_teacher_action_r4r`` with imitation learning: the gmap index of the next ground-truth
    viewpoint, 0 on the last ground-truth step (-100 when the viewpoint is not on the map)."""
    # t: one step for the batch, or one per item (the continuous-batching runner)
    nxt_index = jnp.broadcast_to(jnp.minimum(t + 1, gt_path.shape[1] - 1), gt_path.shape[:1])
    nxt = jnp.take_along_axis(gt_path, nxt_index[:, None], 1)[:, 0]
    ids = nav["gmap_vp_ids"]
    g = jnp.arange(ids.shape[1])[None, :]
    match = (ids == nxt[:, None]) & (nxt[:, None] >= 0) & (g > 0)
    tgt = jnp.where(match.any(-1), jnp.argmax(match, -1), IGNORE_ID)
    return jnp.where(t >= gt_len - 1, 0, tgt).astype(jnp.int32)


# Expert costs within this many metres of the minimum are ties (see spl_expert_targets).
EXPERT_TIE_TOLERANCE = 1e-4


def spl_expert_targets(nav: dict, world: E.WorldArrays, scan, cur, goal) -> jax.Array:
    """The ``spl`` expert: argmin over unvisited map nodes j > 0 of d(cur, j) + d(j, goal) on the TRUE
    graph distances; 0 at the goal; -100 when no node is left.

    Ties go to the first node in gmap order, like the original's strict '<' loop. Every map node on a
    shortest path to the goal ties at d(cur, goal), so costs within EXPERT_TIE_TOLERANCE (0.1 mm) of
    the minimum count as equal: the device distances are float32, and the original's float64 sums
    break such exact ties by rounding noise (which of two shortest-path nodes it picks is then
    arbitrary; this rule picks the first one)."""
    ids = nav["gmap_vp_ids"]
    g = jnp.arange(ids.shape[1])[None, :]
    ok = (g > 0) & nav["gmap_masks"] & ~nav["gmap_visited_masks"] & (ids >= 0)
    safe = jnp.maximum(ids, 0)
    d = world.distances[scan[:, None], cur[:, None], safe] + world.distances[scan[:, None], safe, goal[:, None]]
    d = jnp.where(ok, d, jnp.inf)
    best = jnp.min(d, -1, keepdims=True)
    tie = ok & (d <= best + EXPERT_TIE_TOLERANCE)
    tgt = jnp.where(ok.any(-1), jnp.argmax(tie, -1), IGNORE_ID)
    return jnp.where(cur == goal, 0, tgt).astype(jnp.int32)


def cross_entropy_sum(logits, targets) -> jax.Array:
    """torch CrossEntropyLoss(ignore_index=-100, reduction='sum'); -inf logits are allowed. Ignored rows
    (which may be all -inf, e.g. no objects) are replaced by zeros first, so neither the value nor the
    gradient sees a NaN."""
    keep = targets >= 0
    logits = jnp.where(keep[:, None], logits, 0.0)
    safe = jnp.where(keep, targets, 0)
    lse = jax.nn.logsumexp(logits, -1)
    picked = jnp.take_along_axis(logits, safe[:, None], -1)[:, 0]
    return jnp.sum(jnp.where(keep, lse - picked, 0.0))


def _defaults(agent_config: AgentConfig, mode: str, train, train_ml):
    train = (mode != "argmax") if train is None else bool(train)
    if train_ml is None:
        train_ml = agent_config.ml_weight if mode == "teacher" else agent_config.sample_ml_weight
    return train, float(train_ml)


# ----------------------------------------------------------- how a step is compiled (CompileConfig)
# The helpers below carry out a CompileConfig: the bucketed encoders, the ended-step skip's fill, the
# teacher plan's widths. navigation_step calls them in place of the plain encoders; they compute the
# same values (the plain program is the one with every option off: tests/test_agent_duet_rollout.py).


# Outputs of a skipped step (every episode ended): "nothing happened".
_SKIPPED_FILL = {"logits": -jnp.inf, "targets": IGNORE_ID, "obj_targets": IGNORE_ID, "move_ids": -1,
                 "jump_ids": -1, "stop_ids": -1, "gmap_vp_ids": -1, "stop_og": -1, "attn_vp_cand_ids": -1}


@jax.custom_batching.custom_vmap
def across_batch_any(x):
    """any(x) as one unbatched scalar. Under vmap (the two rollouts of a DAgger iteration) it is the
    any over the vmapped members too, so the lax.cond / lax.switch on it stays a real branch: a
    batched predicate would turn them into selects that compute every branch."""
    return jnp.any(x)


@across_batch_any.def_vmap
def across_batch_any_vmap(axis_size, in_batched, x):
    return jnp.any(x), False


@jax.custom_batching.custom_vmap
def _across_batch_max(x):
    """max(x) as one unbatched scalar; under vmap the max over the vmapped members too (see above)."""
    return jnp.max(x)


@_across_batch_max.def_vmap
def _across_batch_max_vmap(axis_size, in_batched, x):
    return jnp.max(x), False


_GMAP_KEYS = ("gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts", "gmap_masks", "gmap_visited_masks")


def _bucket_index(need, widths):
    """Index of the smallest of ``widths`` (increasing) >= the batch-wide ``need`` (the last if none)."""
    return jnp.minimum(jnp.searchsorted(jnp.asarray(widths, jnp.int32), need), len(widths) - 1)


def _pad_to(x, width: int, axis: int = 1):
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, width - x.shape[axis])
    return jnp.pad(x, pad)


def _cropped(fn, widths, index, full: int, operands, remat: bool = False):
    """``fn(width, *operands)`` on the compiled width chosen by ``index`` (a lax.switch), its outputs
    zero-padded back to ``full`` on axis 1; a plain call when only one width is compiled.

    ``remat`` (training rollouts): each branch is a ``jax.checkpoint``, so under a gradient the switch
    saves only its operands (shared by every branch) and the backward recomputes the chosen branch,
    instead of outputting every branch's residuals (zero-filled for the untaken ones)."""
    if len(widths) == 1:
        out = fn(widths[0], *operands)
        return out if widths[0] == full else jax.tree.map(lambda y: _pad_to(y, full), out)

    def at(width):
        branch = lambda ops: jax.tree.map(lambda y: _pad_to(y, full), fn(width, *ops))  # noqa: E731
        return jax.checkpoint(branch) if remat else branch
    return jax.lax.switch(index, [at(w) for w in widths], operands)


def map_width_cap(step: int, max_cands: int, full: int) -> int:
    """The GraphMap width ([stop] + nodes) that step ``step`` (0-based) can never exceed: by then
    step + 1 viewpoints were observed, the start adding itself and its candidates, every later one at
    most its candidates (a visited viewpoint is already a node)."""
    return min(full, 2 + (step + 1) * max_cands)


def _navigate_compiled(params, ctx, nav: dict, num_nodes, view_index, lad_imaginations, rng, active, t, *,
                       max_cands: int, plan: tuple[int, ...] | None, reverie: bool, model_config: duet.DuetConfig,
                       compile_config: CompileConfig, train: bool = False, attention: bool = False):
    """duet.navigate with the coarse encoder on the smallest compiled GraphMap width that holds every used
    node of the batch ([stop] + num_nodes entries: the navigation inputs put used nodes first, pads after)
    and the fine encoder on the panorama width chosen by ``view_index`` ([stop] + the views: pads after);
    the encoder outputs are zero-padded back and the heads run at full width, where every pad ends as
    -inf, so the result is the full-width one. Returns ((decision logits, object logits or None), the
    (B,) flag of active episodes whose map is wider than the step compiles: ``beyond_plan``).

    The widest compiled width is the step's cap (``_step_width_cap``): the teacher ``plan``'s width of
    step ``t``, or in the unrolled loop (``t`` a Python int, each step traced on its own) the width the
    step can reach (``map_width_cap``); only the widths up to it are compiled.

    ``attention`` (static): also return {'graph_map', 'viewpoint'}, each encoder's cross-attention
    (layers, B, heads, full width, Lc), zero on the rows of a crop's padding."""
    full = nav["gmap_masks"].shape[1]
    width_cap = _step_width_cap(t, plan, max_cands, full)
    # a width below the batch's nodes would crop used nodes: flagged, never silent
    beyond_plan = active & (1 + num_nodes > (full if width_cap is None else width_cap))
    vp_full = nav["vp_masks"].shape[1]
    r_g, r_l = layers.split_rng(rng, 2)   # as duet.navigate: the same dropout streams at full width

    def with_queries_second(out, width):
        # the cross-attention with its query axis second, so a crop pads it back like the embeddings
        # (the 'visual' ablation's imagination queries dropped)
        if not attention:
            return out
        embeds, att = out
        return embeds, jnp.moveaxis(att["cross"][:, :, :, :width], 3, 1)

    def coarse(width, nav, rng):
        g = {k: nav[k][:, :width] for k in _GMAP_KEYS}
        return with_queries_second(duet.encode_graph_map(
            params, ctx, g["gmap_img_embeds"], g["gmap_step_ids"], g["gmap_pos_fts"], g["gmap_masks"],
            nav["gmap_pair_dists"][:, :width, :width], model_config, rng=rng, return_attention=attention), width)

    def fine(width, nav, rng):
        return with_queries_second(duet.encode_viewpoint(
            params, ctx, nav["vp_img_embeds"][:, :width], nav["vp_pos_fts"][:, :width], nav["vp_masks"][:, :width],
            model_config, rng=rng, return_attention=attention), width)

    widths = compile_config.gmap_widths(full, train, cap=width_cap)
    # concat_imagine_with='visual': the imagination tokens follow the nodes / views, so a crop would
    # move them and, under dropout, change their masks; training rollouts then keep the full widths
    visual_dropout = train and ctx.imagine_tokens is not None
    if visual_dropout:
        widths = (full,)
    remat = compile_config.remats_buckets(train)
    index = _bucket_index(1 + _across_batch_max(num_nodes), widths) if len(widths) > 1 else 0
    gmap_embeds = _cropped(coarse, widths, index, full, (nav, r_g), remat=remat)
    vp_widths = (vp_full,) if reverie or visual_dropout else tuple(
        w + 1 for w in compile_config.view_widths(vp_full - 1, train))
    vp_embeds = _cropped(fine, vp_widths, view_index, vp_full, (nav, r_l), remat=remat)
    if attention:
        (gmap_embeds, g_att), (vp_embeds, v_att) = gmap_embeds, vp_embeds
        cross = {"graph_map": jnp.moveaxis(g_att, 1, 3), "viewpoint": jnp.moveaxis(v_att, 1, 3)}
    out = duet.navigation_heads(
        params, gmap_embeds, vp_embeds, gmap_masks=nav["gmap_masks"], gmap_visited_masks=nav["gmap_visited_masks"],
        vp_nav_masks=nav["vp_nav_masks"], vp_cand_gmap_idx=nav["vp_cand_gmap_idx"],
        vp_obj_masks=nav["vp_obj_masks"] if reverie else None, imagine_embeds=lad_imaginations, config=model_config,
    )
    logits, obj_logits = duet.decision_logits(out, model_config), (out["obj_logits"] if reverie else None)
    return ((logits, obj_logits, cross) if attention else (logits, obj_logits)), beyond_plan


def _encode_panorama_compiled(params, view_fts, o: E.DuetObservation, rng, *, model_config: duet.DuetConfig,
                              compile_config: CompileConfig, train: bool):
    """duet.encode_panorama (R2R) on the smallest compiled panorama width that holds the batch's views
    (``CompileConfig.view_widths``); the padded rows come back as zeros, masked everywhere downstream.
    Returns (panorama embeddings, masks, the chosen width's index, which the fine encoder reuses)."""
    view_widths = compile_config.view_widths(o.loc_fts.shape[1], train)
    view_index = _bucket_index(_across_batch_max(o.view_lens), view_widths)

    def panorama(width, view_fts, loc_fts, nav_types, view_lens, rng):
        return duet.encode_panorama(params, view_fts[:, :width], loc_fts[:, :width], nav_types[:, :width],
                                    view_lens, model_config, rng=rng)
    pano, pano_masks = _cropped(panorama, view_widths, view_index, o.loc_fts.shape[1],
                                (view_fts, o.loc_fts, o.nav_types, o.view_lens, rng),
                                remat=compile_config.remats_buckets(train))
    return pano, pano_masks, view_index


def _step_width_cap(t, plan, max_cands: int, full_width: int) -> int | None:
    """The widest GraphMap the coarse encoder compiles for step ``t``: the teacher plan's width of the
    step (of every step in a rolled loop), else in an unrolled loop (``t`` a Python int) the width the
    step can reach (``map_width_cap``); None (full width) in a rolled loop without a plan."""
    if plan is not None:
        return min(full_width, plan[t] if isinstance(t, int) else max(plan))
    return map_width_cap(t, max_cands, full_width) if isinstance(t, int) else None


def _greedy_actions(logits, t, T: int, compile_config: CompileConfig):
    """The argmax policy's action: the best entry of ``logits``; under ``force_max_steps`` (timing) STOP
    is masked before the last step."""
    if compile_config.force_max_steps:
        logits = logits.at[:, 0].set(jnp.where(t < T - 1, -jnp.inf, logits[:, 0]))
    return jnp.argmax(logits, -1).astype(jnp.int32)


def episode_geometry(batch: AgentBatch):
    """The batch's episode arrays as device values: (item_mask, scan, gt_path, gt_len, goal node)."""
    item_mask = jnp.asarray(batch.item_mask, bool)
    gt_path = jnp.asarray(batch.gt_path, jnp.int32)
    gt_len = jnp.asarray(batch.gt_len, jnp.int32)
    goal = jnp.take_along_axis(gt_path, jnp.maximum(gt_len - 1, 0)[:, None], 1)[:, 0]
    return item_mask, jnp.asarray(batch.scan, jnp.int32), gt_path, gt_len, goal


def rollout(
    params,
    batch: AgentBatch,
    rng,
    *,
    env: AgentEnv,
    model_config: duet.DuetConfig,
    agent_config: AgentConfig,
    mode: str,
    train: bool | None = None,
    train_ml: float | None = None,
    compile_config: CompileConfig = CompileConfig(),
) -> RolloutOutput:
    """One batched DUET-Imagine rollout (see the module docstring). Pure and traceable.

    rng: a PRNG key (required for ``sample`` and when ``train``; may be None otherwise).
    train: dropout on (model dropouts + drop_env); default: on for teacher / sample, off for argmax.
    train_ml: the IL weight; default ``agent_config.ml_weight`` for teacher, ``sample_ml_weight``
      otherwise (the fixture's teacher run used 1.0).
    The mode enters the program as a value, so under ``jit_rollout`` the three modes share one
    compilation per (batch shapes, configs, train); with a teacher plan (``CompileConfig.teacher_map_widths``)
    teacher mode is its own, shorter program.
    compile_config: how the rollout is compiled (results unchanged; ``CompileConfig``).
    """
    _check_static(model_config, agent_config, mode, compile_config)
    _check_reverie(env, batch, model_config)
    train, train_ml = _defaults(agent_config, mode, train, train_ml)
    if rng is None:
        if train or mode == "sample":
            raise ConfigError(f"rollout(mode={mode!r}, train={train}) needs a PRNG key")
        rng = jax.random.PRNGKey(0)  # unused: no dropout, no sampling
    return _rollout(params, batch, rng, jnp.int32(MODES.index(mode)), jnp.float32(train_ml), env=env,
                    model_config=model_config, agent_config=agent_config, compile_config=compile_config,
                    train=train, plan=_teacher_plan(env, compile_config, mode))


def _teacher_plan(env: AgentEnv, compile_config: CompileConfig, mode: str) -> tuple[int, ...] | None:
    """``compile_config.teacher_map_widths`` for a teacher rollout, None for the other modes."""
    if mode != "teacher" or compile_config.teacher_map_widths is None:
        return None
    if env.objects is not None:
        raise ConfigError("CompileConfig.teacher_map_widths is for R2R teacher forcing (REVERIE's teacher is the "
                          "spl expert, whose path the plan does not follow)")
    return compile_config.teacher_map_widths


class EpisodeInputs(NamedTuple):
    """What every step of an episode reads and never changes (per batch item): the text + imagination
    context, LAD's imagination tokens, and the episode's geometry."""

    ctx: Any                 # duet.EpisodeContext with the cross-attention keys / values cached
    lad_imaginations: Any    # (B, K, H) imagination tokens for LAD fusion, else None
    item_mask: jax.Array     # (B,) bool real episode
    scan: jax.Array          # (B,) int32
    gt_path: jax.Array       # (B, P) int32 ground-truth nodes, -1 padded
    gt_len: jax.Array        # (B,) int32
    goal: jax.Array          # (B,) int32 goal node
    end_vps: Any = None      # (B, G) int32 REVERIE goal viewpoints
    obj_id: Any = None       # (B,) int32 REVERIE target object


class StepState(NamedTuple):
    """What a step changes: the GraphMap, the environment, the agent's heading / elevation (the
    camera's once it moved) and whether it moved yet."""

    graph_map: gm.GraphMapState
    env: E.EnvState
    heading: jax.Array
    elevation: jax.Array
    moved: jax.Array


def begin_episodes(params, batch: AgentBatch, rng, *, env: AgentEnv, model_config: duet.DuetConfig,
                   agent_config: AgentConfig, train: bool) -> tuple[EpisodeInputs, StepState, jax.Array]:
    """Once per episode, before the first step: language + imagine + align (the context), the
    environment at the start viewpoint and an empty GraphMap. Returns (inputs, first state, unweighted
    alignment loss); padding items start ended."""
    item_mask, scan, gt_path, gt_len, goal = episode_geometry(batch)
    ctx, align_loss = episode_context(params, batch, model_config=model_config, agent_config=agent_config,
                                      rng=rng if train else None)
    # The text + imagination context is fixed through the episode: its cross-attention keys and values
    # are computed once here instead of at every step (the original recomputes them each step).
    ctx = duet.cache_context_kv(params, ctx, model_config)
    lad_imaginations = ctx.tokens[:, batch.txt_ids.shape[1]:] if model_config.lad_fusion else None
    reverie = env.objects is not None
    inputs = EpisodeInputs(ctx, lad_imaginations, item_mask, scan, gt_path, gt_len, goal,
                           end_vps=batch.end_vps if reverie else None, obj_id=batch.obj_id if reverie else None)
    st = E.reset(env.world, scan, jnp.asarray(batch.start, jnp.int32), jnp.asarray(batch.heading, jnp.float32))
    heading0, elevation0 = E.start_angles(st, batch.heading, agent_config.start_heading)
    st = st._replace(ended=~item_mask)
    m = gm.init_graph_map(item_mask.shape[0], agent_config.n_max, model_config.hidden_size,
                          env.world.cand_nodes.shape[-1])
    return inputs, StepState(m, st, heading0, elevation0, jnp.zeros(item_mask.shape, bool)), align_loss


def navigation_step(params, ep: EpisodeInputs, state: StepState, t, key, mode_code, *, env: AgentEnv,
                    model_config: duet.DuetConfig, agent_config: AgentConfig, train: bool,
                    compile_config: CompileConfig = CompileConfig(), plan: tuple[int, ...] | None = None,
                    attention: bool = False) -> tuple[StepState, dict]:
    """One decision of DUET-Imagine for every episode of the batch (paper Sec. 3 with DUET's steps):
    observe the panorama -> encode it -> update the GraphMap -> the coarse (GraphMap) and fine
    (viewpoint) cross-modal encoders attend to text + imaginations -> fused decision logits -> targets
    -> action -> move. Episodes already ended change nothing.

    t: the step index, a Python int (unrolled loop), a traced scalar (scan) or one per item (B,) (the
    continuous-batching runner, where every slot is at its own step). key: the step's PRNG key (None
    without dropout and sampling). mode_code: index into MODES. Returns (next state, step outputs).
    attention (static): the step outputs also hold the per-step entries of ``ATTENTION_FIELDS``, each
    under 'attn_<name>'.

    How the encoders are compiled is the runner's choice, handed through: ``compile_config`` and the
    teacher ``plan`` (``CompileConfig.teacher_map_widths`` of a teacher rollout, else None) go to the
    ``_compiled`` encoders, which compute what the plain ones do."""
    W, view_feats, objects = env.world, env.view_feats, env.objects
    reverie = objects is not None
    T = agent_config.max_action_len
    is_teacher, is_argmax = mode_code == 0, mode_code == 1
    ctx = ep.ctx
    m, st, heading, elevation, moved = state
    B = st.node.shape[0]
    if key is None:
        k_drop = k_pano = k_nav = k_sample = None
    else:
        k_drop, k_pano, k_nav, k_sample = jax.random.split(key, 4)
    if not train:
        k_drop = k_pano = k_nav = None
    active = ~st.ended
    o = E.observe_duet(W, view_feats, st, model_config.angle_feat_size)
    view_fts = layers.dropout(o.view_img_fts, agent_config.feat_dropout, k_drop)
    if reverie:
        k_drop_obj = None if k_drop is None else jax.random.fold_in(k_drop, 1)
        obj_fts, obj_lens, obj_ids, loc_fts, nav_types = _observe_objects(
            objects, W, st, o, heading, elevation, model_config.angle_feat_size)
        obj_fts = layers.dropout(obj_fts, agent_config.feat_dropout, k_drop_obj)  # drop_env on objects too
        pano, pano_masks = duet.encode_panorama(params, view_fts, loc_fts, nav_types, o.view_lens,
                                                model_config, obj_img_fts=obj_fts, obj_lens=obj_lens, rng=k_pano)
        view_index = 0   # REVERIE panoramas (views + objects) keep their full width
    else:
        nav_types = o.nav_types
        pano, pano_masks, view_index = _encode_panorama_compiled(params, view_fts, o, k_pano, model_config=model_config,
                                                                 compile_config=compile_config, train=train)
    m = gm.update_graph(m, W.positions[st.scan], st.node, o.candidates.nodes, active)
    m = gm.update_node_embeds(m, t, pano, pano_masks, active)
    # gmap / vp position features use the agent's heading: the camera's (the snapped start heading
    # before the first move), or under start_heading 'unsnapped' the episode's until the first move
    nav = gm.navigation_inputs(m, heading, elevation, pano, pano_masks, nav_types)
    nav_out, beyond_plan = _navigate_compiled(
        params, ctx, nav, m.num_nodes, view_index, ep.lad_imaginations, k_nav, active, t,
        max_cands=W.cand_nodes.shape[-1], plan=plan, reverie=reverie, model_config=model_config,
        compile_config=compile_config, train=train, attention=attention)
    logits, obj_logits = nav_out[:2]
    frozen = jax.lax.stop_gradient(logits)
    if reverie:
        # the predicted object at this node: argmax of the object logits over its objects
        # obj_logits: -inf off the object slots 1 + view_len + k
        k_best = jnp.argmax(jax.lax.stop_gradient(obj_logits), -1) - 1 - o.view_lens
        k_best = jnp.clip(k_best, 0, obj_ids.shape[1] - 1)
        og = jnp.where(obj_lens > 0, jnp.take_along_axis(obj_ids, k_best[:, None], 1)[:, 0], -1)
        m = gm.record_stop_scores(m, t, jax.nn.softmax(frozen, -1)[:, 0], active, og=og)
        obj_tgt = jnp.where(active, object_targets(st.node, ep.end_vps, ep.obj_id, obj_ids, obj_lens,
                                                   o.view_lens), IGNORE_ID)
        og_ce = cross_entropy_sum(obj_logits, obj_tgt)
        at_goal = jnp.any((ep.end_vps == st.node[:, None]) & (ep.end_vps >= 0), -1)
        # REVERIE's _teacher_action: the spl expert under teacher forcing too
        targets = spl_expert_targets(nav, W, st.scan, st.node, ep.goal)
    else:
        m = gm.record_stop_scores(m, t, jax.nn.softmax(frozen, -1)[:, 0], active)
        obj_tgt = jnp.full((B,), IGNORE_ID, jnp.int32)
        og_ce = jnp.zeros((), logits.dtype)
        at_goal = st.node == ep.goal
        # teacher: the next ground-truth viewpoint; sample / argmax: the spl expert
        targets = jnp.where(is_teacher, teacher_targets(nav, t, ep.gt_path, ep.gt_len),
                            spl_expert_targets(nav, W, st.scan, st.node, ep.goal))
    targets = jnp.where(active, targets, IGNORE_ID)
    ce = cross_entropy_sum(logits, targets)

    greedy = _greedy_actions(frozen, t, T, compile_config)
    if k_sample is None:   # no key: argmax only (a sampled action would need one)
        sampled = greedy
    else:
        sampled = jax.random.categorical(k_sample, frozen, -1).astype(jnp.int32)
    actions = jnp.where(is_teacher, targets, jnp.where(is_argmax, greedy, sampled))
    actions = jnp.where(active, jnp.maximum(actions, 0), 0)
    # argmax (evaluation) stops at action 0; training rollouts stop at the ground-truth goal
    a_t_stop = jnp.where(is_argmax, actions == 0, at_goal)
    stop = a_t_stop | nav["no_vp_left"] | (t == T - 1)
    res = gm.act(m, nav, actions, stop, active)
    st = E.move_to(W, st, res["target_ids"], res["prev_ids"])
    moved = moved | (res["target_ids"] >= 0)
    cam_h, cam_e = E.camera_angles(st)
    heading = jnp.where(moved, cam_h, heading)
    elevation = jnp.where(moved, cam_e, elevation)
    ys = {
        "logits": logits, "targets": targets, "actions": actions, "active": active, "ce": ce,
        "move_ids": res["move_ids"], "jump_ids": res["jump_ids"], "stop_ids": res["stop_ids"],
        "gmap_vp_ids": nav["gmap_vp_ids"], "obj_targets": obj_tgt, "og_ce": og_ce, "stop_og": res["stop_og"],
        "beyond_plan": beyond_plan,
    }
    if attention:
        cand = nav["vp_cand_gmap_idx"]
        cand_ids = jnp.take_along_axis(nav["gmap_vp_ids"], jnp.maximum(cand, 0), 1)
        ys.update(attn_graph_map=nav_out[2]["graph_map"], attn_viewpoint=nav_out[2]["viewpoint"],
                  attn_gmap_masks=nav["gmap_masks"], attn_vp_masks=nav["vp_masks"],
                  attn_vp_cand_ids=jnp.where(cand > 0, cand_ids, -1))
    return StepState(m, st, heading, elevation, moved), ys


def _rollout(params, batch: AgentBatch, rng, mode_code, train_ml, *, env: AgentEnv,
             model_config: duet.DuetConfig, agent_config: AgentConfig, train: bool,
             compile_config: CompileConfig = CompileConfig(), plan: tuple[int, ...] | None = None,
             attention: bool = False) -> RolloutOutput:
    """The rollout with the mode (index into MODES) and the IL weight as traced scalars: begin_episodes,
    then navigation_step over the steps (how the step loop is compiled: ``compile_config``), then the
    losses.

    plan: the teacher plan (``CompileConfig.teacher_map_widths``), only for teacher mode (``_teacher_plan``):
    len(plan) steps are run (the outputs padded to max_action_len like skipped steps), step t's coarse
    encoder on plan[t] GraphMap slots.

    attention (static): the output's ``attention`` holds ``ATTENTION_FIELDS`` (None without)."""
    T = agent_config.max_action_len
    K = T if plan is None else len(plan)   # steps run
    r_ctx, r_steps = jax.random.split(rng)
    step_keys = jax.random.split(r_steps, T)
    ep, carry, align_loss = begin_episodes(params, batch, r_ctx, env=env, model_config=model_config,
                                           agent_config=agent_config, train=train)
    item_mask = ep.item_mask

    def step(carry, xs):
        t, key = xs
        return navigation_step(params, ep, carry, t, key, mode_code, env=env, model_config=model_config,
                               agent_config=agent_config, train=train, compile_config=compile_config, plan=plan,
                               attention=attention)

    xs = (jnp.arange(K, dtype=jnp.int32), step_keys[:K])
    if compile_config.skips_ended_steps(train):
        # The original breaks out of its loop once every episode has ended; a step with no active
        # episode changes nothing, so it is skipped (lax.cond runs one branch) with "nothing happened"
        # outputs: logits all -inf, targets -100, no moves.
        ys_shape = jax.eval_shape(step, carry, (xs[0][0], xs[1][0]))[1]

        def skip(carry, _):
            return carry, {k: jnp.full(v.shape, _SKIPPED_FILL.get(k, 0), v.dtype) for k, v in ys_shape.items()}

        def step_fn(carry, x):
            t, key = x   # t closed over, not an operand: a Python int stays static in the unrolled loop
            return jax.lax.cond(across_batch_any(~carry.env.ended), lambda c, k: step(c, (t, k)),
                                lambda c, k: skip(c, None), carry, key)
    else:
        step_fn = step

    if compile_config.unrolls_steps(train):
        # Straight-line code, each step traced with its index as a Python int: the backward uses every
        # step's residuals where they were computed, and a step compiles only the GraphMap widths it
        # can reach (map_width_cap).
        per_step = []
        for t in range(K):
            carry, y = step_fn(carry, (t, step_keys[t]))
            per_step.append(y)
        ys = jax.tree.map(lambda *y: jnp.stack(y), *per_step)
    else:
        if compile_config.remats_steps(train, model_config):
            step_fn = jax.checkpoint(step_fn)
        carry, ys = jax.lax.scan(step_fn, carry, xs)
    m, st = carry.graph_map, carry.env
    # the plan: an episode still going after its last step, or a step wider than planned
    plan_exceeded = jnp.any(ys.pop("beyond_plan"), 0) | (item_mask & ~st.ended)
    if K < T:   # steps the plan does not run: what a skipped step outputs
        ys = {k: jnp.concatenate([v, jnp.full((T - K,) + v.shape[1:], _SKIPPED_FILL.get(k, 0), v.dtype)])
              for k, v in ys.items()}

    attn = None
    if attention:
        attn = {k[len("attn_"):]: ys.pop(k) for k in list(ys) if k.startswith("attn_")}
        attn.update(context_tokens=ep.ctx.tokens, context_masks=ep.ctx.additive_mask[:, 0, 0, :] == 0)

    n_items = jnp.maximum(jnp.sum(item_mask), 1).astype(jnp.float32)
    il_loss = jnp.sum(ys["ce"]) * train_ml / n_items
    og_loss = jnp.sum(ys["og_ce"]) * train_ml / n_items
    contrastive = agent_config.cosine_weight * align_loss
    return RolloutOutput(
        logits=ys["logits"], targets=ys["targets"], actions=ys["actions"], active=ys["active"], ce=ys["ce"],
        move_ids=ys["move_ids"], jump_ids=ys["jump_ids"], gmap_vp_ids=ys["gmap_vp_ids"],
        final_node=st.node, stop_node=jnp.max(ys["stop_ids"], 0),
        overflow=m.overflow, plan_exceeded=plan_exceeded, invalid=st.invalid,
        obj_targets=ys["obj_targets"], og_ce=ys["og_ce"], pred_objid=jnp.max(ys["stop_og"], 0),
        il_loss=il_loss, og_loss=og_loss, align_loss=align_loss, contrastive_loss=contrastive,
        loss=il_loss + og_loss + contrastive, attention=attn,
    )


_rollout_jit = jax.jit(_rollout, static_argnames=("model_config", "agent_config", "compile_config", "train", "plan",
                                                  "attention"))


def jit_rollout(params, batch: AgentBatch, rng, *, env: AgentEnv, model_config: duet.DuetConfig,
                agent_config: AgentConfig, mode: str, train: bool | None = None,
                train_ml: float | None = None, attention: bool = False,
                compile_config: CompileConfig = CompileConfig()) -> RolloutOutput:
    """:func:`rollout`, compiled once per (batch shapes, model_config, agent_config, compile_config, train)
    for all modes.

    attention (static): a separate program whose output also holds the per-step cross-attention
    (``RolloutOutput.attention``, ``ATTENTION_FIELDS``); the default program is unchanged by it."""
    _check_static(model_config, agent_config, mode, compile_config)
    _check_reverie(env, batch, model_config)
    train, train_ml = _defaults(agent_config, mode, train, train_ml)
    if rng is None:
        if train or mode == "sample":
            raise ConfigError(f"rollout(mode={mode!r}, train={train}) needs a PRNG key")
        rng = jax.random.PRNGKey(0)
    kw = {"attention": True} if attention else {}
    return _rollout_jit(params, batch, rng, np.int32(MODES.index(mode)), np.float32(train_ml), env=env,
                        model_config=model_config, agent_config=agent_config, compile_config=compile_config,
                        train=train, plan=_teacher_plan(env, compile_config, mode), **kw)


def check_token_ids(batch: AgentBatch, model_config: duet.DuetConfig) -> None:
    """Host-side: token ids outside the model's vocabulary would silently embed as NaN (jnp.take fills
    out-of-range rows), so refuse them before the compiled program runs."""
    ids = batch.txt_ids
    if isinstance(ids, np.ndarray) and ids.size:
        bad = int(ids.max())
        if bad >= model_config.vocab_size or int(ids.min()) < 0:
            raise DataError(f"instruction token id {bad if bad >= model_config.vocab_size else int(ids.min())} is "
                            f"outside the model's vocabulary of {model_config.vocab_size} (tokenizer / checkpoint mismatch)")


def dagger_rollouts(params, batch: AgentBatch, rng, *, env: AgentEnv, model_config: duet.DuetConfig,
                    agent_config: AgentConfig, sample_batch: AgentBatch | None = None,
                    compile_config: CompileConfig = CompileConfig()):
    """The two rollouts of a DAgger iteration with dropout on: (teacher, sampled) RolloutOutputs.

    When both batches have the same shapes the two rollouts run as ONE vmapped program (one
    compiled scan body for both); otherwise, or with a teacher plan (``CompileConfig.teacher_map_widths``:
    the teacher rollout is then its own, shorter and narrower program), one after the other.
    """
    if rng is None:
        raise ConfigError("dagger_loss needs a PRNG key (dropout and sampling)")
    _check_static(model_config, agent_config, "sample", compile_config)
    sample_batch = batch if sample_batch is None else sample_batch
    _check_reverie(env, batch, model_config)
    _check_reverie(env, sample_batch, model_config)
    keys = jax.random.split(rng, 2)
    codes = jnp.array([MODES.index("teacher"), MODES.index("sample")], jnp.int32)
    weights = jnp.array([agent_config.ml_weight, agent_config.sample_ml_weight], jnp.float32)
    kw = dict(env=env, model_config=model_config, agent_config=agent_config, compile_config=compile_config, train=True)
    plan = _teacher_plan(env, compile_config, "teacher")
    if plan is None and same_shapes(batch, sample_batch):
        both = jax.tree.map(lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)]), batch, sample_batch)
        outs = jax.vmap(lambda bt, k, c, w: _rollout(params, bt, k, c, w, **kw))(both, keys, codes, weights)
        return jax.tree.map(lambda x: x[0], outs), jax.tree.map(lambda x: x[1], outs)
    teacher = _rollout(params, batch, keys[0], codes[0], weights[0], plan=plan, **kw)
    sampled = _rollout(params, sample_batch, keys[1], codes[1], weights[1], **kw)
    return teacher, sampled


def dagger_loss(
    params,
    batch: AgentBatch,
    rng,
    *,
    env: AgentEnv,
    model_config: duet.DuetConfig,
    agent_config: AgentConfig,
    sample_batch: AgentBatch | None = None,
    return_rollouts: bool = False,
    compile_config: CompileConfig = CompileConfig(),
):
    """One DAgger iteration's loss: a teacher rollout (IL weight ``ml_weight``) plus a sampled rollout
    (``sample_ml_weight``) with dropout on, on the same params. The original resets the env between the
    two (a new batch): pass it as ``sample_batch``; None reuses ``batch``. Each rollout adds its own
    ``cosine_weight`` x alignment loss. Differentiable: ``jax.value_and_grad(dagger_loss, has_aux=True)``.

    Returns (loss, metrics) with scalar metrics (IL / OG / contrastive losses, steps, overflow and
    invalid flags); with ``return_rollouts`` (static) (loss, (metrics, (teacher, sampled))).
    ``compile_config``: how the two rollouts are compiled (``plan_exceeded`` joins the metrics with a
    teacher plan).
    """
    teacher, sampled = dagger_rollouts(params, batch, rng, env=env, model_config=model_config,
                                       agent_config=agent_config, sample_batch=sample_batch,
                                       compile_config=compile_config)
    loss = teacher.loss + sampled.loss
    beyond_plan = jnp.any(teacher.plan_exceeded)
    if compile_config.teacher_map_widths is not None:
        # a batch the teacher plan does not cover has no valid loss: NaN stops an imaginejax.train.loop run, whose
        # finite check names the 'plan_exceeded' metric
        loss = jnp.where(beyond_plan, jnp.nan, loss)
    metrics = {
        "loss": loss,
        "IL_loss": teacher.il_loss + sampled.il_loss,
        "OG_loss": teacher.og_loss + sampled.og_loss,
        "contrastive_loss": teacher.contrastive_loss + sampled.contrastive_loss,
        "teacher_IL_loss": teacher.il_loss,
        "sample_IL_loss": sampled.il_loss,
        "teacher_steps": jnp.sum(teacher.active),
        "sample_steps": jnp.sum(sampled.active),
        "overflow": jnp.any(teacher.overflow) | jnp.any(sampled.overflow),
        "invalid": jnp.any(teacher.invalid) | jnp.any(sampled.invalid),
    }
    if compile_config.teacher_map_widths is not None:
        metrics["plan_exceeded"] = jnp.where(beyond_plan, jnp.nan, 0.0)
    if return_rollouts:
        return loss, (metrics, (teacher, sampled))
    return loss, metrics


# ------------------------------------------------------------------------------------------ host side


def check_output(output: RolloutOutput, meta: BatchMeta, where: str = "rollout") -> None:
    """Raise on what a compiled program cannot: map overflow (ConfigError) or impossible moves (DataError)."""
    n = meta.size
    over = np.flatnonzero(np.asarray(output.overflow)[:n])
    if len(over):
        raise ConfigError(f"{where}: episodes {[meta.instr_ids[i] for i in over]} saw more viewpoints than "
                          f"the GraphMap's n_max={output.move_ids.shape[-1]} slots; raise AgentConfig.n_max")
    beyond = np.flatnonzero(np.asarray(output.plan_exceeded)[:n])
    if len(beyond):
        raise ConfigError(f"{where}: episodes {[meta.instr_ids[i] for i in beyond]} needed more steps or GraphMap "
                          "slots than CompileConfig.teacher_map_widths plans (computed on other episodes? rebuild "
                          "it with teacher_map_widths over these)")
    bad = np.flatnonzero(np.asarray(output.invalid)[:n])
    if len(bad):
        raise DataError(f"{where}: episodes {[meta.instr_ids[i] for i in bad]} requested a move that is not a "
                        "graph edge (map and world disagree)")


def trajectories(output: RolloutOutput, world: E.World, meta: BatchMeta) -> list[list[list[str]]]:
    """Per real item, the DUET trajectory: [[start], move segment, ..., stop-time jump segment]."""
    check_output(output, meta)
    tables = gm.build_episode_tables(world.graphs, meta.scans, meta.start_vps)
    n = meta.size
    move, jump = np.asarray(output.move_ids)[:, :n], np.asarray(output.jump_ids)[:, :n]
    segments = []
    for t in range(move.shape[0]):
        segments += [move[t], jump[t]]
    return gm.trajectory_segments(tables, segments)


def predictions(output: RolloutOutput, world: E.World, meta: BatchMeta, reverie: bool = False) -> list[dict[str, Any]]:
    """``[{'instr_id', 'trajectory'}]`` in the DUET format of ``imaginejax.eval`` (REVERIE adds
    ``pred_objid``, None when no object was predicted)."""
    out = [{"instr_id": iid, "trajectory": traj}
           for iid, traj in zip(meta.instr_ids, trajectories(output, world, meta))]
    if reverie:
        for rec, o in zip(out, np.asarray(output.pred_objid)):
            rec["pred_objid"] = None if int(o) < 0 else int(o)
    return out
