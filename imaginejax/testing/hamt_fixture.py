"""Replay a HAMT reference fixture (the `hamt_tiny` format) through the JAX model.

The caller converts the fixture's `state_dict.pt` (``imaginejax.checkpoints_convert.hamt``) and passes
(params, critic, config). A fixture folder holds `state_dict.pt` (a real `Seq2SeqCMTAgent.save` checkpoint), `config.json`
(`navcmt_config`, `agent_args`, `runs`: the ordered model calls of each run) and
`inputs_outputs.npz` (`<run>/<NN>_<mode>/{in,out,navcmt_out,hook}/<name>`). Every call of every run
is replayed from its recorded inputs and EVERY recorded output / hook is compared (max |diff|,
exact -inf / mask patterns). Sizes, heads, batch and sequence shapes all come from the files.

`replay_hamt_rollouts` then runs every recorded run as ONE compiled agent rollout on the fixture's
synthetic world (`fixture_world`, `fixture_batch`) and compares what the rollout produces itself
(observations -> logits, history, teacher targets, actions, trajectory, losses) with the recordings.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import re
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.agents import hamt_agent as HA
from imaginejax.agents.batching import AgentBatch, BatchMeta
from imaginejax.agents.duet_agent import cross_entropy_sum
from imaginejax.agents.hamt_agent import HamtAgentConfig, categorical_entropy, categorical_log_probs
from imaginejax.env import environment as E, graphs as G
from imaginejax.errors import DataError
from imaginejax.jsonio import read_json
from imaginejax.models import hamt
from imaginejax.models.imagination import COSINE_WEIGHT
from imaginejax.testing.compare import Comparison, compare
from imaginejax.testing.duet_fixture import start_heading_flag

FILES = ("config.json", "state_dict.pt", "inputs_outputs.npz")
_CALL = re.compile(r"^(\d+)_([a-z_]+)$")
_RECORDED = ("out", "navcmt_out", "hook")


def is_hamt_fixture(fixture_dir: str | pathlib.Path) -> bool:
    """A HAMT fixture has the three files and a config.json with a NavCMT config."""
    d = pathlib.Path(fixture_dir)
    if not all((d / f).is_file() for f in FILES):
        return False
    try:
        cfg = json.loads((d / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(cfg, dict) and isinstance(cfg.get("navcmt_config"), dict)


# ----------------------------------------------------------------------------- jitted calls


@functools.lru_cache(maxsize=None)
def _jitted(name: str) -> Callable:
    """The model functions, jitted once (the config is static; one compilation per shape)."""
    fns = {
        "language": functools.partial(hamt.encode_language, return_layers=True),
        "imagine": hamt.embed_imagination,
        "align": hamt.align_imagination,
        "history_cls": hamt.history_cls,
        "history": functools.partial(hamt.embed_history_step, return_panorama=True),
        "visual": functools.partial(hamt.navigate, return_hooks=True),
        "critic": hamt.critic,
    }
    return jax.jit(fns[name], static_argnames=("config",))


# ----------------------------------------------------------------------------- replay


class _Call:
    """One recorded call: its inputs, and bookkeeping of which recorded arrays were compared."""

    def __init__(self, arrays: dict[str, np.ndarray], prefix: str):
        self.prefix = prefix
        self.arrays = arrays
        self.results: list[Comparison] = []
        self.compared: set[str] = set()

    def has(self, kind: str, name: str) -> bool:
        return f"{self.prefix}/{kind}/{name}" in self.arrays

    def inp(self, name: str, *, optional: bool = False) -> Any:
        key = f"{self.prefix}/in/{name}"
        if key not in self.arrays:
            if optional:
                return None
            raise DataError(f"fixture call {self.prefix}: missing recorded input {key!r}")
        value = self.arrays[key]
        if value.dtype.kind == "U":  # nested lists are stored as 0-d JSON strings
            try:
                return json.loads(str(value))
            except json.JSONDecodeError as exc:
                raise DataError(f"fixture array {key!r}: not JSON: {exc}") from exc
        return value

    def check(self, kind: str, name: str, ours: Any) -> None:
        key = f"{self.prefix}/{kind}/{name}"
        if key in self.arrays:
            self.results.append(compare(key, np.asarray(ours), self.arrays[key]))
            self.compared.add(key)


def _replay_language(call: _Call, params, config) -> np.ndarray:
    out, trace = _jitted("language")(params, call.inp("txt_ids"), call.inp("txt_masks"), config=config)
    call.check("out", "txt_embeds", out)
    call.check("hook", "txt_input_embeds", trace[0])
    for j, x in enumerate(trace[1:]):
        call.check("hook", f"lang_layer_{j}", x)
    return out


def _replay_imagine(call: _Call, params, config) -> None:
    feats = call.inp("imagine_pano_img_feats")
    out = _jitted("imagine")(params, feats, call.inp("imagine_masks", optional=True), config=config)
    call.check("out", "imagine_embeds", out)


def _replay_align(call: _Call, params, config) -> float:
    txt = call.inp("align_txt_embeds")
    imag = call.inp("align_imagine_embeds")
    counts = hamt.hamt_noun_phrase_token_counts(
        call.inp("noun_phrase_segs"), call.inp("sub_instr_segs"), call.inp("sub_instr_imag_flag"),
        call.inp("txt_masks"), imag.shape[1], imagine_masks=call.inp("imagine_masks"),
        where=f"fixture call {call.prefix}",
    )
    aligned, loss = _jitted("align")(params, txt, imag, call.inp("imagine_masks"), counts, config=config)
    call.check("out", "loss", loss)
    call.check("out", "aligned_imagine_embeds", aligned)
    return float(loss)


def _replay_history(call: _Call, params, config) -> None:
    if call.inp("hist_img_feats", optional=True) is None:
        call.check("out", "hist_embeds", _jitted("history_cls")(params, config=config))
        return
    token, pano = _jitted("history")(
        params, call.inp("hist_img_feats"), call.inp("hist_ang_feats"),
        call.inp("hist_pano_img_feats", optional=True), call.inp("hist_pano_ang_feats", optional=True),
        int(call.inp("ob_step")), config=config,
    )
    call.check("out", "hist_embeds", token)
    if pano is not None:
        call.check("hook", "pano_encoder", pano)


def _pad_axis1(x: np.ndarray, size: int) -> np.ndarray:
    pad = [(0, 0)] * x.ndim
    pad[1] = (0, size - x.shape[1])
    return np.pad(x, pad)


def _bucket(n: int, pad_to: int | None) -> int:
    return n if not pad_to else -(-n // pad_to) * pad_to


def _replay_visual(call: _Call, params, config, imagine_on: bool, pad_to: int | None) -> np.ndarray:
    """The visual step. With `pad_to`, history and observations are padded (masked history tokens,
    masked nav-type-0 observations) to a multiple of `pad_to`, so one compilation serves many steps,
    as in a jitted rollout; the outputs are sliced back to the recorded shapes."""
    imagine_embeds = call.inp("imagine_embeds", optional=True)
    if (imagine_embeds is not None) != imagine_on:
        raise DataError(
            f"fixture call {call.prefix}: imagine_embeds {'present' if imagine_embeds is not None else 'absent'} "
            f"but the run has imagine_on={imagine_on}"
        )
    hist = call.inp("hist_embeds")
    ob_img, ob_ang = call.inp("ob_img_feats"), call.inp("ob_ang_feats")
    nav, ob_masks = call.inp("ob_nav_types"), call.inp("ob_masks")
    num_hist, num_obs = hist.shape[1], ob_img.shape[1]
    t_pad, o_pad = _bucket(num_hist, pad_to), _bucket(num_obs, pad_to)
    out = _jitted("visual")(
        params, call.inp("txt_embeds"), call.inp("txt_masks"), _pad_axis1(hist, t_pad), call.inp("hist_lens"),
        _pad_axis1(ob_img, o_pad), _pad_axis1(ob_ang, o_pad), _pad_axis1(nav, o_pad), _pad_axis1(ob_masks, o_pad),
        imagine_embeds, call.inp("imagine_masks", optional=True) if imagine_on else None, config=config,
    )
    hist_sl, ob_sl = slice(0, num_hist), slice(t_pad, t_pad + num_obs)
    logits = np.asarray(out["act_logits"])[:, :num_obs]
    call.check("out", "act_logits", logits)
    call.check("out", "states", out["states"])
    call.check("navcmt_out", "txt_embeds", out["txt_embeds"])
    call.check("navcmt_out", "hist_embeds", np.asarray(out["hist_embeds"])[:, hist_sl])
    call.check("navcmt_out", "ob_embeds", np.asarray(out["ob_embeds"])[:, :num_obs])
    call.check("hook", "ob_input_embeds", np.asarray(out["ob_input_embeds"])[:, :num_obs])
    for j, (lang, visn) in enumerate(zip(out["x_layer_lang"], out["x_layer_visn"])):
        call.check("hook", f"x_layer_lang_{j}", lang)
        visn = np.asarray(visn)
        # visual stream = [history, observations, (imaginations in the 'visual' ablation)]
        parts = [visn[:, hist_sl], visn[:, ob_sl], visn[:, t_pad + o_pad :]]
        call.check("hook", f"x_layer_visn_{j}", np.concatenate(parts, axis=1))
    return logits


def _replay_critic(call: _Call, critic_params, config) -> None:
    if critic_params is None:
        raise DataError(f"fixture call {call.prefix}: a critic call, but the checkpoint has no critic")
    value = np.asarray(_jitted("critic")(critic_params, call.inp("state"), config=config))
    key = f"{call.prefix}/out/value"
    if key in call.arrays and call.arrays[key].ndim == 0 and value.shape == (1,):
        value = value.reshape(())  # the original `.squeeze()` drops the batch axis when B = 1
    call.check("out", "value", value)


def _imitation_loss(logits_per_step: list[np.ndarray], targets: np.ndarray, train_ml: float) -> float:
    """The run's IL_loss: sum_t CE(logits_t, target_t) * train_ml / B, each step's CE the agent's own
    ``cross_entropy_sum`` (torch CrossEntropyLoss, ignore_index -100, reduction 'sum')."""
    total = sum(float(cross_entropy_sum(jnp.asarray(logits), jnp.asarray(target)))
                for logits, target in zip(logits_per_step, targets))
    return total * train_ml / targets.shape[1]


def _run_calls(arrays: dict[str, np.ndarray], run: str, listed: list[str] | None) -> list[str]:
    found = sorted({k.split("/")[1] for k in arrays if k.startswith(run + "/") and _CALL.match(k.split("/")[1])})
    if listed is None:
        return [f"{run}/{c}" for c in found]
    names = [c.split("/", 1)[1] if c.startswith(run + "/") else c for c in listed]
    if sorted(names) != found:
        raise DataError(
            f"fixture run {run!r}: config.json lists calls {names} but inputs_outputs.npz records {found}"
        )
    return [f"{run}/{c}" for c in names]


def load_recording(fixture_dir: str | pathlib.Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(config.json, every array of inputs_outputs.npz) of a HAMT fixture folder."""
    d = pathlib.Path(fixture_dir)
    for f in ("config.json", "inputs_outputs.npz"):
        if not (d / f).is_file():
            raise DataError(f"{d}: not a HAMT fixture folder (no {f})")
    cfg_json = read_json(d / "config.json", "HAMT fixture config.json")
    if not isinstance(cfg_json, dict):
        raise DataError(f"{d / 'config.json'}: expected a JSON object")
    with np.load(d / "inputs_outputs.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return cfg_json, arrays


def replay_hamt_fixture(fixture_dir: str | pathlib.Path, params, critic_params, config: hamt.HAMTConfig, *,
                        pad_to: int | None = 8, recording: tuple[dict, dict] | None = None) -> list[Comparison]:
    """Replay every recorded call of every run with the fixture's converted checkpoint (params, critic
    params or None, config); one Comparison per recorded output / hook, plus the run-level imitation /
    cosine / total losses and the sampled run's entropies where recorded (the agent's own loss terms).

    `pad_to`: visual steps run on history / observation lengths padded to a multiple of it (masked),
    which bounds the number of compilations; None replays the exact recorded shapes.
    `recording`: ``load_recording(fixture_dir)``, when the caller has it already.
    """
    d = pathlib.Path(fixture_dir)
    cfg_json, arrays = load_recording(d) if recording is None else recording

    runs = cfg_json.get("runs")
    if not isinstance(runs, dict):
        runs = {k.split("/")[0]: {} for k in arrays if len(k.split("/")) > 1 and _CALL.match(k.split("/")[1])}
    results: list[Comparison] = []
    compared: set[str] = set()
    for run, run_cfg in runs.items():
        # only the visual step depends on where imaginations are concatenated (one compile per mode)
        run_config = dataclasses.replace(
            config, concat_imagine_with=run_cfg.get("concat_imagine_with", config.concat_imagine_with)
        )
        imagine_on = bool(run_cfg.get("imagine_on", config.imagine))
        if imagine_on and not config.imagine:
            raise DataError(f"fixture run {run!r}: imagine_on but the checkpoint has no imagination modules")
        step_logits: list[np.ndarray] = []
        cos_loss = None
        for prefix in _run_calls(arrays, run, run_cfg.get("calls")):
            mode = _CALL.match(prefix.split("/")[1]).group(2)
            call = _Call(arrays, prefix)
            if mode == "language":
                _replay_language(call, params, config)
            elif mode == "imagine":
                _replay_imagine(call, params, config)
            elif mode == "align_with_contrastive_loss":
                cos_loss = _replay_align(call, params, config)
            elif mode == "history":
                _replay_history(call, params, config)
            elif mode == "visual":
                step_logits.append(_replay_visual(call, params, run_config, imagine_on, pad_to))
            elif mode == "critic":
                _replay_critic(call, critic_params, config)
            else:
                raise DataError(f"fixture call {prefix}: unknown mode {mode!r}")
            results += call.results
            compared |= call.compared
        results += _run_losses(arrays, run, run_cfg, step_logits, cos_loss, compared)

    recorded = {k for k in arrays if len(k.split("/")) >= 4 and k.split("/")[2] in _RECORDED}
    missed = sorted(recorded - compared)
    if missed:
        raise DataError(f"{d}: recorded outputs this replay does not reproduce: {missed}")
    return results


def _run_losses(arrays, run, run_cfg, step_logits, cos_loss, compared) -> list[Comparison]:
    out = []
    contrastive = None
    if cos_loss is not None:
        contrastive = COSINE_WEIGHT * cos_loss
        key = f"{run}/logs/contrastive_loss"
        if key in arrays:
            out.append(compare(key, np.asarray([contrastive]), arrays[key]))
    il = None
    train_ml = run_cfg.get("train_ml")
    key = f"{run}/teacher_actions"
    if train_ml is not None and key in arrays:
        targets = arrays[key]
        il = _imitation_loss(step_logits[: targets.shape[0]], targets, float(train_ml))
        if f"{run}/logs/IL_loss" in arrays:
            out.append(compare(f"{run}/logs/IL_loss", np.asarray([il]), arrays[f"{run}/logs/IL_loss"]))
    key = f"{run}/logs/entropy"
    if run_cfg.get("feedback") == "sample" and key in arrays:
        # per sampled step: sum over the batch of Categorical(softmax(logits)).entropy(), the agent's own
        steps = arrays[key].shape[0]
        if len(step_logits) < steps:
            raise DataError(f"fixture run {run!r}: {steps} entropy entries but {len(step_logits)} visual steps")
        ours = [float(jnp.sum(categorical_entropy(*categorical_log_probs(jnp.asarray(x)))))
                for x in step_logits[:steps]]
        out.append(compare(key, np.asarray(ours), arrays[key]))
    # total = IL + cosine (teacher runs) or cosine alone (evaluation); RL runs need rewards: not replayed.
    if not run_cfg.get("train_rl", False) and f"{run}/total_loss" in arrays and (il is not None or contrastive is not None):
        total = (il or 0.0) + (contrastive or 0.0)
        out.append(compare(f"{run}/total_loss", np.asarray(total), arrays[f"{run}/total_loss"]))
    return out


# ----------------------------------------------------------------------------- whole rollouts
#
# The fixture's synthetic world (`world/*`) and its 3 episodes, run through the compiled agent
# (`imaginejax.agents.hamt_agent.rollout`) in every recorded run: the rollout's own observations,
# history tokens, teacher targets, actions and env moves must reproduce every visual call, the teacher
# actions, the trajectory and the run's losses (RL: replaying the recorded sampled actions).

FIXTURE_SCAN = "scanA"


def _fixture_json(arrays: dict[str, np.ndarray], key: str) -> Any:
    if key not in arrays:
        raise DataError(f"fixture: no {key!r} array")
    try:
        return json.loads(str(arrays[key]))
    except json.JSONDecodeError as exc:
        raise DataError(f"fixture array {key!r}: not JSON: {exc}") from exc


def fixture_world(arrays: dict[str, np.ndarray], scan: str = FIXTURE_SCAN):
    """The fixture's synthetic world as an :class:`imaginejax.env.environment.World` with its explicit
    candidate table (`world/neighbours` rows [from, to, pointId, abs heading, abs elevation] in
    candidate order), and the (V, 36, D) view-feature table in ``World.feature_keys`` order."""
    vps = [str(v) for v in arrays["world/viewpoints"]]
    pos = np.asarray(arrays["world/positions"], np.float64)
    n = len(vps)
    adj = np.zeros((n, n), bool)
    per_node: list[list[tuple]] = [[] for _ in range(n)]
    for row, (f, t, pid, h, e) in enumerate(np.asarray(arrays["world/neighbours"])):
        f, t = int(f), int(t)
        if not (0 <= f < n and 0 <= t < n):
            raise DataError(f"fixture world/neighbours row {row}: viewpoint index outside 0..{n - 1}")
        adj[f, t] = True
        per_node[f].append((t, int(pid), float(h), float(e)))
    graph = G.scan_graph_from_arrays(scan, vps, pos, adj)
    table = G.CandidateTable(
        rows=[np.array([c[0] for c in cs], np.int64) for cs in per_node],
        point_ids=[np.array([c[1] for c in cs], np.int64) for cs in per_node],
        headings=[np.array([c[2] for c in cs]) for cs in per_node],
        elevations=[np.array([c[3] for c in cs]) for cs in per_node],
        distances=[np.linalg.norm(pos[[c[0] for c in cs]] - pos[i], axis=1) if cs else np.zeros(0)
                   for i, cs in enumerate(per_node)],
    )
    world = E.build_world({scan: graph}, candidate_tables={scan: table})
    feats = np.asarray(arrays["world/view_feats"], np.float32)
    rows = [vps.index(k.split("_", 1)[1]) for k in world.feature_keys]
    return world, feats[rows]


def fixture_batch(arrays: dict[str, np.ndarray], world, *, hidden_size: int):
    """The fixture's episodes as one AgentBatch (exact widths, as the original pads: the longest
    instruction, the most sub-instructions, the longest ground-truth path) and its BatchMeta.

    Imagination slots follow `_create_diffusion_imaginations_v2`: each 'True' feature at its
    sub-instruction index; the noun-phrase counts follow HAMT's alignment (`hamt_noun_phrase_token_counts`).
    """
    episodes = _fixture_json(arrays, "world/episodes")
    imag = _fixture_json(arrays, "world/imagination")
    B = len(episodes)
    ids = [e["instr_id"] for e in episodes]
    L = max(len(e["instr_encoding"]) for e in episodes)
    txt_ids = np.zeros((B, L), np.int32)
    txt_masks = np.zeros((B, L), bool)
    for b, e in enumerate(episodes):
        txt_ids[b, : len(e["instr_encoding"])] = e["instr_encoding"]
        txt_masks[b, : len(e["instr_encoding"])] = True
    flags = [imag["flags"][i] for i in ids]
    # an instruction whose flags are all 'False' has no imagination slots at all (length 0)
    K = max(len(f) if "True" in f else 0 for f in flags) or 1
    feats = np.zeros((B, K, hidden_size), np.float32)
    masks = np.zeros((B, K), bool)
    for b, (iid, fl) in enumerate(zip(ids, flags)):
        x = np.asarray(arrays.get(f"world/imagine_feats/{iid}", np.zeros((0, hidden_size))), np.float32)
        true = [k for k, f in enumerate(fl) if f == "True"]
        if x.shape[0] != len(true):
            raise DataError(f"fixture world/imagine_feats/{iid}: {x.shape[0]} features for {len(true)} 'True' flags")
        for j, k in enumerate(true):
            feats[b, k] = x[j]
            masks[b, k] = True
    counts = hamt.hamt_noun_phrase_token_counts(
        [imag["noun_phrase_segs"][i] for i in ids], [imag["sub_instr_segs"][i] for i in ids], flags, txt_masks, K,
        imagine_masks=masks, where="fixture world/imagination",
    )

    class _Ep:  # the fields encode_episodes reads
        def __init__(self, e):
            self.scan, self.path, self.heading = e["scan"], e["path"], e["heading"]
            self.instr_id, self.source = e["instr_id"], "fixture world/episodes"

    scan, start, heading, gt = E.encode_episodes(world, [_Ep(e) for e in episodes])
    batch = AgentBatch(
        txt_ids=txt_ids, txt_masks=txt_masks, imagine_feats=feats, imagine_masks=masks,
        np_token_counts=counts.astype(np.int32), scan=scan, start=start, heading=heading, gt_path=gt,
        gt_len=(gt >= 0).sum(1).astype(np.int32), item_mask=np.ones((B,), bool),
    )
    meta = BatchMeta(instr_ids=tuple(ids), scans=tuple(e["scan"] for e in episodes),
                     start_vps=tuple(e["path"][0] for e in episodes), text_len=L, num_imaginations=K)
    return batch, meta


def fixture_agent_config(cfg_json: dict, run_cfg: dict):
    """The HamtAgentConfig of one fixture run, from `agent_args`, the run's flags and the fixture's
    `start_heading` ('snapped' unless config.json says 'unsnapped')."""
    a = cfg_json.get("agent_args", {})
    return HamtAgentConfig(
        max_action_len=int(a.get("max_action_len", 15)), ml_weight=float(a.get("ml_weight", 0.2)),
        teacher_weight=float(a.get("teacher_weight", 1.0)), cosine_weight=float(a.get("cosine_weight", 0.5)),
        entropy_weight=float(a.get("entropy_loss_weight", 0.01)), gamma=float(a.get("gamma", 0.9)),
        normalize_loss=str(a.get("normalize_loss", "total")), feat_dropout=float(a.get("feat_dropout", 0.4)),
        critic_dropout=float(a.get("dropout", 0.5)), imagination=bool(run_cfg.get("imagine_on", True)),
        concat_imagine_with=run_cfg.get("concat_imagine_with"),
        start_heading=start_heading_flag(cfg_json, "fixture config.json"),
    )


def _exact(name: str, equal: bool) -> Comparison:
    return Comparison(name, 0.0 if equal else float("inf"), bool(equal))


def replay_hamt_rollouts(fixture_dir: str | pathlib.Path, params, critic, config: hamt.HAMTConfig, *,
                         runs: list[str] | None = None, recording: tuple[dict, dict] | None = None) -> list[Comparison]:
    """Run every recorded run (or `runs`) as ONE compiled rollout of the agent on the fixture world and
    compare: per visual step the act_logits (-inf pattern exact, the padded slots beyond the recorded
    width -inf) and critic states, the final history tokens, the teacher actions and the trajectory
    (exact), IL / contrastive / total losses and, for RL runs (replaying `<run>/sampled_actions`), the
    per-step entropy / policy / critic terms, total, RL_loss and the critic values.

    (params, critic, config): the fixture's converted checkpoint. Names are `rollout:<recorded key>`.
    `recording`: ``load_recording(fixture_dir)``, when the caller has it already.
    """
    d = pathlib.Path(fixture_dir)
    cfg_json, arrays = load_recording(d) if recording is None else recording
    world, table = fixture_world(arrays)
    env = HA.make_hamt_env(world, table, config)
    batch, meta = fixture_batch(arrays, world, hidden_size=config.hidden_size)
    all_runs = cfg_json.get("runs")
    if not isinstance(all_runs, dict):
        raise DataError(f"{d}/config.json: no 'runs' (the rollout replay needs each run's flags)")
    results: list[Comparison] = []
    for run in runs or list(all_runs):
        if run not in all_runs:
            raise DataError(f"{d}: no run {run!r} in config.json (runs: {sorted(all_runs)})")
        results += _replay_rollout(run, all_runs[run], cfg_json, arrays, params, critic, config, env, world,
                                   batch, meta)
    return results


def run_fixture_rollout(run: str, run_cfg: dict, cfg_json: dict, arrays, params, critic, config, env, batch):
    """The compiled rollout of one fixture run (mode / IL / RL flags and replayed actions from the files)."""
    agent_config = fixture_agent_config(cfg_json, run_cfg)
    mode = run_cfg.get("feedback")
    train_rl = bool(run_cfg.get("train_rl", False))
    replay = arrays.get(f"{run}/sampled_actions") if mode == "sample" else None
    if mode == "sample" and replay is None:
        raise DataError(f"fixture run {run!r}: feedback 'sample' but no {run}/sampled_actions to replay")
    train_ml = run_cfg.get("train_ml")
    out = HA.jit_rollout(params, critic, batch, None, env=env, model_config=config, agent_config=agent_config,
                         mode=mode, train=False, train_ml=None if train_ml is None else float(train_ml),
                         train_rl=train_rl, replay_actions=replay)
    return out, agent_config


def _replay_rollout(run, run_cfg, cfg_json, arrays, params, critic, config, env, world, batch, meta):
    out, agent_config = run_fixture_rollout(run, run_cfg, cfg_json, arrays, params, critic, config, env, batch)
    res: list[Comparison] = []
    calls = _run_calls(arrays, run, run_cfg.get("calls"))
    visual = [c for c in calls if c.endswith("_visual")]
    critics = [c for c in calls if c.endswith("_critic")]
    train_rl = bool(run_cfg.get("train_rl", False))
    steps = visual[:-1] if train_rl else visual  # RL: the last visual pass is the bootstrap's last_h
    if len(steps) > agent_config.max_action_len:
        raise DataError(f"fixture run {run!r}: {len(steps)} visual steps > max_action_len "
                        f"{agent_config.max_action_len}")
    logits, states = np.asarray(out.logits), np.asarray(out.states)
    for t, c in enumerate(steps):
        ref = arrays[f"{c}/out/act_logits"]
        O = ref.shape[1]
        res.append(compare(f"rollout:{c}/out/act_logits", logits[t, :, :O], ref))
        res.append(_exact(f"rollout:{c}/out/act_logits[padding is -inf]", bool(np.isneginf(logits[t, :, O:]).all())))
        res.append(compare(f"rollout:{c}/in/hist_lens", np.asarray(out.step_hist_lens)[t], arrays[f"{c}/in/hist_lens"]))
        if f"{c}/out/states" in arrays:
            res.append(compare(f"rollout:{c}/out/states", states[t], arrays[f"{c}/out/states"]))
    last = visual[-1]
    hist_ref = arrays[f"{last}/in/hist_embeds"]
    res.append(compare(f"rollout:{last}/in/hist_embeds", np.asarray(out.history)[:, : hist_ref.shape[1]], hist_ref))
    if train_rl:  # the bootstrap pass sees the lengths after the last step
        res.append(compare(f"rollout:{last}/in/hist_lens", np.asarray(out.hist_lens), arrays[f"{last}/in/hist_lens"]))

    key = f"{run}/teacher_actions"
    if key in arrays:
        S = arrays[key].shape[0]
        tgt = np.asarray(out.targets)
        res.append(compare(f"rollout:{key}", tgt[:S], arrays[key]))
        res.append(_exact(f"rollout:{key}[after the last step: -100]", bool((tgt[S:] == HA.IGNORE_ID).all())))
    key = f"{run}/trajectory"
    if key in arrays:
        ref = [r["path"] for r in _fixture_json(arrays, key)]
        ours = HA.trajectories(out, world, meta)
        same = len(ours) == len(ref) and all(
            len(a) == len(b) and all(x[0] == y[0] and abs(x[1] - y[1]) < 1e-9 and abs(x[2] - y[2]) < 1e-9
                                     for x, y in zip(a, b)) for a, b in zip(ours, ref))
        res.append(_exact(f"rollout:{key}", same))

    logs = f"{run}/logs"
    if f"{logs}/IL_loss" in arrays:
        res.append(compare(f"rollout:{logs}/IL_loss", np.asarray([out.il_loss], np.float64), arrays[f"{logs}/IL_loss"]))
    if f"{logs}/contrastive_loss" in arrays:
        res.append(compare(f"rollout:{logs}/contrastive_loss", np.asarray([out.contrastive_loss], np.float64),
                           arrays[f"{logs}/contrastive_loss"]))
    if train_rl:
        S = len(steps)
        res.append(compare(f"rollout:{run}/sampled_actions", np.asarray(out.actions)[:S],
                           arrays[f"{run}/sampled_actions"]))
        res.append(compare(f"rollout:{logs}/entropy", np.asarray(out.entropy_log)[:S], arrays[f"{logs}/entropy"]))
        # the original logs policy / critic terms backwards in time; after the break they are 0 here
        for name, ours in (("policy_loss", out.policy_loss), ("critic_loss", out.critic_loss)):
            ours = np.asarray(ours)
            res.append(compare(f"rollout:{logs}/{name}", ours[:S][::-1], arrays[f"{logs}/{name}"]))
            res.append(_exact(f"rollout:{logs}/{name}[after the last step: 0]", bool((ours[S:] == 0).all())))
        res.append(compare(f"rollout:{logs}/total", np.asarray([out.total], np.float64), arrays[f"{logs}/total"]))
        res.append(compare(f"rollout:{logs}/RL_loss", np.asarray([out.rl_loss], np.float64), arrays[f"{logs}/RL_loss"]))
        res.append(compare(f"rollout:{last}/out/states", np.asarray(out.last_state), arrays[f"{last}/out/states"]))
        if critics:
            # critic calls: last_h first, then h_t backwards in time
            res.append(compare(f"rollout:{critics[0]}/out/value", np.asarray(out.last_value),
                               arrays[f"{critics[0]}/out/value"]))
            values = np.asarray(out.values)
            for t, c in enumerate(reversed(critics[1:])):
                res.append(compare(f"rollout:{c}/out/value", values[t], arrays[f"{c}/out/value"]))
    if f"{run}/total_loss" in arrays:
        res.append(compare(f"rollout:{run}/total_loss", np.asarray(out.loss, np.float64), arrays[f"{run}/total_loss"]))
    return res
