"""Replay a DUET-Imagine reference fixture (the duet_tiny format) through the JAX functions.

The caller converts the fixture's `state_dict.pt` (``imaginejax.checkpoints_convert.duet``) and passes the
parameters. A fixture directory holds `state_dict.pt` (original agent layout), `inputs_outputs.npz` with every
recorded model call named `<run>.<cc>.<mode>.<in|out|derived>.<name>`, optionally
`reverie_og_head.pt` (object-grounding head tensors for the REVERIE runs), `config.json` (for the
number of attention heads, and ``start_heading``: 'unsnapped' when the recording's mock simulator kept the
continuous start heading, see ``fixture_start_heading``) and `episodes.json` (python-list inputs). Each call is replayed in
isolation from its recorded inputs; the per-episode tensors a call references (text, imaginations,
the panorama of the same step) are the recorded outputs of the earlier calls of the same run.
Nothing here depends on the particular fixture: sizes, runs and call order are read from the files.
"""
from __future__ import annotations

import json
import pathlib
import re
from collections import OrderedDict


import jax
import jax.numpy as jnp
import numpy as np

from imaginejax.agents.duet_agent import cross_entropy_sum
from imaginejax.env.environment import START_HEADINGS
from imaginejax.errors import CheckpointError, DataError
from imaginejax.models import duet, imagination
from imaginejax.testing.compare import Comparison, compare

# Compiled once per (config, shapes); faster than op-by-op dispatch even with a few shapes per run.
_language = jax.jit(duet.encode_language, static_argnums=3)
_imagine = jax.jit(imagination.embed_imaginations)
_align = jax.jit(imagination.align_imaginations, static_argnames=("project_all",))
_panorama = jax.jit(duet.encode_panorama, static_argnums=5)
_context = jax.jit(duet.episode_context)
_navigate = jax.jit(duet.navigate, static_argnames=("config",))

BUCKET = 16


def _pad_to(x: np.ndarray, axis: int, size: int, value=0) -> np.ndarray:
    """Pad `axis` of x up to `size` (padded slots are masked, so valid outputs are unchanged)."""
    pad = size - x.shape[axis]
    if pad <= 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, pad)
    return np.pad(x, widths, constant_values=value)


def _bucket(n: int) -> int:
    # Replaying many calls of slightly different sizes: pad to a few sizes so each compiles once.
    return -(-n // BUCKET) * BUCKET


KEY = re.compile(r"^(?P<run>.+)\.(?P<cc>\d+)\.(?P<mode>[a-z_]+)\.(?P<kind>in|out|derived)\.(?P<name>.+)$")


def is_duet_fixture(fixture_dir) -> bool:
    d = pathlib.Path(fixture_dir)
    if not (d / "inputs_outputs.npz").is_file():
        return False
    with np.load(d / "inputs_outputs.npz") as z:
        return any(".panorama." in k or ".navigation." in k for k in z.files)


def _calls(npz) -> "OrderedDict[str, list[tuple[int, str, dict]]]":
    runs: OrderedDict[str, dict[int, tuple[str, dict]]] = OrderedDict()
    for key in npz.files:
        m = KEY.match(key)
        if not m:
            raise CheckpointError(f"inputs_outputs.npz: unexpected array name {key!r}")
        run, cc, mode = m["run"], int(m["cc"]), m["mode"]
        call = runs.setdefault(run, {}).setdefault(cc, (mode, {"in": {}, "out": {}, "derived": {}}))
        if call[0] != mode:
            raise CheckpointError(f"inputs_outputs.npz: call {run}.{cc:02d} has two modes ({call[0]}, {mode})")
        call[1][m["kind"]][m["name"]] = npz[key]
    return OrderedDict((run, [(cc, mode, arrs) for cc, (mode, arrs) in sorted(calls.items())])
                       for run, calls in runs.items())


def fixture_num_heads(fixture_dir, override: int | None = None) -> int | None:
    """The attention heads to convert the fixture's checkpoint with: `override`, else config.json's
    ``num_attention_heads`` (None when neither says: the converter then infers them)."""
    if override is not None:
        return override
    cfg = pathlib.Path(fixture_dir) / "config.json"
    if cfg.is_file():
        return json.loads(cfg.read_text()).get("num_attention_heads")
    return None


def uses_object_inputs(fixture_dir) -> bool:
    """Whether a run of the fixture has object inputs (REVERIE): its replay then needs the parameters
    converted with `reverie_og_head.pt` (``replay_duet_fixture(..., reverie=)``). Reads only the array names."""
    with np.load(pathlib.Path(fixture_dir) / "inputs_outputs.npz") as z:
        return any(_OBJECTS.match(k) for k in z.files)


_OBJECTS = re.compile(r"^.+\.\d+\.panorama\.in\.obj_img_fts$")


def start_heading_flag(cfg_json, where: str) -> str:
    """The start-heading rule a fixture was recorded with: its config.json ``start_heading``
    ('unsnapped': a mock simulator kept the continuous start heading until the first move); a fixture
    without the key was recorded as the simulator does ('snapped'). Pass it as the agent config's
    ``start_heading`` when replaying the fixture's rollouts. DataError for another value."""
    flag = cfg_json.get("start_heading", "snapped") if isinstance(cfg_json, dict) else "snapped"
    if flag not in START_HEADINGS:
        raise DataError(f"{where}: start_heading must be one of {' | '.join(START_HEADINGS)}, got {flag!r}")
    return flag


def fixture_start_heading(fixture_dir) -> str:
    """``start_heading_flag`` of the fixture folder's config.json ('snapped' when it has none)."""
    cfg = pathlib.Path(fixture_dir) / "config.json"
    if not cfg.is_file():
        return "snapped"
    try:
        obj = json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{cfg}: cannot read as JSON: {exc}") from exc
    return start_heading_flag(obj, str(cfg))


def replay_duet_fixture(fixture_dir, params, config: duet.DuetConfig, *,
                        reverie: tuple | None = None) -> list[Comparison]:
    """Replay every recorded call of every run with `params` / `config` (the fixture's converted
    `state_dict.pt`); runs with object inputs use `reverie` = (params, config) converted with
    `reverie_og_head.pt` (needed only when ``uses_object_inputs``). One Comparison per recorded output,
    plus the derived CE sums (the project's ``cross_entropy_sum``) and noun-phrase counts."""
    d = pathlib.Path(fixture_dir)
    npz_path = d / "inputs_outputs.npz"
    if not npz_path.is_file():
        raise CheckpointError(f"{d}: no inputs_outputs.npz")
    results: list[Comparison] = []
    with np.load(npz_path) as npz:
        runs = _calls(npz)
    episodes = json.loads((d / "episodes.json").read_text()) if (d / "episodes.json").is_file() else None

    for run, calls in runs.items():
        uses_objects = any(mode == "panorama" and "obj_img_fts" in a["in"] for _, mode, a in calls)
        if uses_objects:
            if reverie is None:
                if not (d / "reverie_og_head.pt").is_file():
                    raise CheckpointError(f"{d}: run {run!r} has object inputs but there is no reverie_og_head.pt")
                raise CheckpointError(f"{d}: run {run!r} has object inputs: pass reverie= (the parameters "
                                      "converted with reverie_og_head.pt)")
            run_params, run_config = reverie
        else:
            run_params, run_config = params, config
        results += _replay_run(run, calls, run_params, run_config, episodes)
    return results


def _replay_run(run, calls, params, cfg: duet.DuetConfig, episodes) -> list[Comparison]:
    out: list[Comparison] = []
    text = text_masks = imag = imag_masks = pano = None

    def check(prefix, name, ours, arrays):
        if name in arrays:
            out.append(compare(f"{prefix}.{name}", ours, arrays[name]))

    for cc, mode, a in calls:
        prefix = f"{run}.{cc:02d}.{mode}"
        i, o, dv = a["in"], a["out"], a["derived"]
        if mode == "language":
            ours = _language(params, jnp.asarray(i["txt_ids"]), jnp.asarray(i["txt_masks"]), cfg)
            check(prefix + ".out", "txt_embeds", ours, o)
            text, text_masks = o["txt_embeds"], i["txt_masks"]
        elif mode == "imagine":
            ours = _imagine(params, jnp.asarray(i["imagine_feats"]))
            check(prefix + ".out", "imagine_embeds", ours, o)
        elif mode == "align_with_contrastive_loss":
            counts = dv["np_token_counts"]
            aligned, loss = _align(
                params, jnp.asarray(text), jnp.asarray(i["align_imagine_embeds"]),
                jnp.asarray(i["imagine_masks"]), jnp.asarray(counts),
                project_all=cfg.project_all_imaginations,
            )
            check(prefix + ".out", "aligned_imagine_embeds", aligned, o)
            check(prefix + ".out", "loss", loss, o)
            if "projected" in dv:
                projected = (counts.sum(-1) > 0) & i["imagine_masks"]
                out.append(compare(f"{prefix}.derived.projected", projected, dv["projected"]))
            ep_counts = _episode_token_counts(episodes, run, cc, counts.shape)
            if ep_counts is not None:
                out.append(compare(f"{prefix}.derived.np_token_counts(from episodes.json)", ep_counts, counts))
            imag, imag_masks = o["aligned_imagine_embeds"], i["imagine_masks"]
        elif mode == "panorama":
            width = i["loc_fts"].shape[1]
            vw = _bucket(width)
            views = i["view_img_fts"]
            objects = "obj_img_fts" in i
            # R2R pads views and locations together; REVERIE gathers views + objects into loc width.
            views = _pad_to(views, 1, vw if not objects else _bucket(views.shape[1]))
            emb, masks = _panorama(
                params, jnp.asarray(views), jnp.asarray(_pad_to(i["loc_fts"], 1, vw)),
                jnp.asarray(_pad_to(i["nav_types"], 1, vw)), jnp.asarray(i["view_lens"]), cfg,
                obj_img_fts=jnp.asarray(_pad_to(i["obj_img_fts"], 1, _bucket(i["obj_img_fts"].shape[1])))
                if objects else None,
                obj_lens=jnp.asarray(i["obj_lens"]) if "obj_lens" in i else None,
            )
            emb, masks = np.asarray(emb)[:, :width], np.asarray(masks)[:, :width]
            check(prefix + ".out", "pano_embeds", emb, o)
            check(prefix + ".out", "pano_masks", masks, o)
            pano = o["pano_embeds"]
        elif mode == "navigation":
            if text is None or pano is None:
                raise CheckpointError(f"{prefix}: navigation call before its language / panorama call")
            ctx = _context(
                jnp.asarray(text), jnp.asarray(text_masks),
                None if imag is None else jnp.asarray(imag),
                None if imag_masks is None else jnp.asarray(imag_masks),
            )
            b, _, h = pano.shape
            vp_img = np.concatenate([np.zeros((b, 1, h), pano.dtype), pano], axis=1)
            n_nodes, n_vp = i["gmap_masks"].shape[1], i["vp_masks"].shape[1]
            gn, vn = _bucket(n_nodes), _bucket(n_vp)
            g = {k: _pad_to(i[k], 1, gn) for k in ("gmap_img_embeds", "gmap_step_ids", "gmap_pos_fts",
                                                    "gmap_masks", "gmap_visited_masks")}
            g["gmap_pair_dists"] = _pad_to(_pad_to(i["gmap_pair_dists"], 1, gn), 2, gn)
            v = {k: _pad_to(i[k], 1, vn) for k in ("vp_pos_fts", "vp_masks", "vp_nav_masks")}
            res = _navigate(
                params, ctx, **{k: jnp.asarray(x) for k, x in g.items()},
                vp_img_embeds=jnp.asarray(_pad_to(vp_img, 1, vn)), **{k: jnp.asarray(x) for k, x in v.items()},
                vp_cand_gmap_idx=jnp.asarray(_pad_to(dv["vp_cand_gmap_idx"], 1, vn, value=-1)),
                vp_obj_masks=jnp.asarray(_pad_to(i["vp_obj_masks"], 1, vn)) if "vp_obj_masks" in i else None,
                config=cfg,
            )
            crop = {"gmap_embeds": n_nodes, "global_logits": n_nodes, "fused_logits": n_nodes,
                    "vp_embeds": n_vp, "local_logits": n_vp, "obj_logits": n_vp}
            res = {k: np.asarray(x)[:, :crop[k]] for k, x in res.items()}
            for name in ("gmap_embeds", "vp_embeds", "global_logits", "local_logits", "fused_logits", "obj_logits"):
                if name in o:
                    if name not in res:
                        out.append(Comparison(f"{prefix}.out.{name}", float("inf"), False, shape_ok=False))
                    else:
                        check(prefix + ".out", name, res[name], o)
            # the recorded CE sums against the agent's own loss (torch CrossEntropyLoss, ignore -100, sum)
            logits = duet.decision_logits(res, cfg)
            if "nav_targets" in dv and "nav_ce_sum" in dv:
                out.append(compare(f"{prefix}.derived.nav_ce_sum",
                                   cross_entropy_sum(logits, jnp.asarray(dv["nav_targets"])), dv["nav_ce_sum"]))
            if "obj_targets" in dv and "obj_ce_sum" in dv and "obj_logits" in res:
                out.append(compare(f"{prefix}.derived.obj_ce_sum",
                                   cross_entropy_sum(jnp.asarray(res["obj_logits"]), jnp.asarray(dv["obj_targets"])),
                                   dv["obj_ce_sum"]))
        else:
            raise CheckpointError(f"{prefix}: unknown mode {mode!r}")
    return out


def _episode_token_counts(episodes, run, cc, shape):
    """Rebuild the noun-phrase token counts from episodes.json's python inputs (R2R runs only)."""
    if episodes is None:
        return None
    task, _, run_name = run.rpartition(".")
    task = task or "r2r"
    try:
        call = episodes[task]["runs"][run_name]["calls"][cc]
        segs, flags = call["noun_phrase_segs"], call["sub_instr_imag_flag"]
    except (KeyError, IndexError, TypeError):
        return None
    b, k, length = shape
    return imagination.noun_phrase_token_counts(segs, flags, length, k)
