"""Replay a HAMT reference fixture (the `hamt_tiny` format) through the JAX model.

A fixture folder holds `state_dict.pt` (a real `Seq2SeqCMTAgent.save` checkpoint), `config.json`
(`navcmt_config`, `agent_args`, `runs`: the ordered model calls of each run) and
`inputs_outputs.npz` (`<run>/<NN>_<mode>/{in,out,navcmt_out,hook}/<name>`). Every call of every run
is replayed from its recorded inputs and EVERY recorded output / hook is compared (max |diff|,
exact -inf / mask patterns). Sizes, heads, batch and sequence shapes all come from the files.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import re
from typing import Any, Callable

import jax
import numpy as np

from checkpoints_convert.compare import Comparison, compare
from checkpoints_convert.hamt import import_hamt_checkpoint, load_config_json
from imaginejax.errors import DataError
from imaginejax.models import hamt
from imaginejax.models.imagination import COSINE_WEIGHT

FILES = ("config.json", "state_dict.pt", "inputs_outputs.npz")
_CALL = re.compile(r"^(\d+)_([a-z_]+)$")
_RECORDED = ("out", "navcmt_out", "hook")
IGNORE_INDEX = -100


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
    """sum_t CrossEntropy(logits_t, target_t, ignore_index=-100, reduction='sum') * train_ml / B."""
    total = 0.0
    for logits, target in zip(logits_per_step, targets):
        logits = logits.astype(np.float64)
        m = np.max(logits, axis=1, keepdims=True)
        logp = logits - (m + np.log(np.sum(np.exp(logits - m), axis=1, keepdims=True)))
        for b, t in enumerate(target):
            if t != IGNORE_INDEX:
                total -= logp[b, t]
    return total * train_ml / targets.shape[1]


def _entropy_sum(logits: np.ndarray) -> float:
    logits = logits.astype(np.float64)
    m = np.max(logits, axis=1, keepdims=True)
    logp = logits - (m + np.log(np.sum(np.exp(logits - m), axis=1, keepdims=True)))
    p = np.exp(logp)
    # 0 * log 0 = 0 for the -inf (non-navigable) logits, as torch's Categorical
    return float(-np.sum(p * np.where(p > 0, logp, 0.0)))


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


def replay_hamt_fixture(fixture_dir: str | pathlib.Path, *, pad_to: int | None = 8) -> list[Comparison]:
    """Convert `DIR/state_dict.pt` and replay every recorded call of every run; one Comparison per
    recorded output / hook, plus the run-level imitation / cosine / total losses where recorded.

    `pad_to`: visual steps run on history / observation lengths padded to a multiple of it (masked),
    which bounds the number of compilations; None replays the exact recorded shapes.
    """
    d = pathlib.Path(fixture_dir)
    for f in FILES:
        if not (d / f).is_file():
            raise DataError(f"{d}: not a HAMT fixture folder (no {f})")
    cfg_json = load_config_json(d / "config.json")
    params, critic_params, config = import_hamt_checkpoint(d / "state_dict.pt", config_json=cfg_json)
    with np.load(d / "inputs_outputs.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}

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
        # per sampled step: sum over the batch of Categorical(softmax(logits)).entropy()
        steps = arrays[key].shape[0]
        if len(step_logits) < steps:
            raise DataError(f"fixture run {run!r}: {steps} entropy entries but {len(step_logits)} visual steps")
        out.append(compare(key, np.asarray([_entropy_sum(x) for x in step_logits[:steps]]), arrays[key]))
    # total = IL + cosine (teacher runs) or cosine alone (evaluation); RL runs need rewards: not replayed.
    if not run_cfg.get("train_rl", False) and f"{run}/total_loss" in arrays and (il is not None or contrastive is not None):
        total = (il or 0.0) + (contrastive or 0.0)
        out.append(compare(f"{run}/total_loss", np.asarray(total), arrays[f"{run}/total_loss"]))
    return out
