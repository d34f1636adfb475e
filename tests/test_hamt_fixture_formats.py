"""The replay derives everything from the fixture files: other batch shapes, other model sizes."""
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert.hamt import convert_state_dicts, export_hamt_checkpoint, import_hamt_checkpoint
from imaginejax.models import hamt
from imaginejax.testing.hamt_fixture import replay_hamt_fixture

def _replay(d):
    """The fixture folder's checkpoint converted, then replayed."""
    return replay_hamt_fixture(d, *import_hamt_checkpoint(d / "state_dict.pt"))


JSON_INPUTS = ("sub_instr_segs", "sub_instr_imag_flag", "noun_phrase_segs", "obs_instr_ids")


@pytest.fixture(scope="module")
def tiny(reference_dir):
    d = reference_dir / "hamt_tiny"
    with np.load(d / "inputs_outputs.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return d, arrays, json.loads((d / "config.json").read_text())


def _sub_batch(arrays, items, batch):
    """Items `items` of every per-item call array (real recorded numerics for a B=len(items) fixture).

    Dropped: the batch-mean cosine loss and the run-level arrays, which depend on the whole batch."""
    out = {}
    for key, value in arrays.items():
        parts = key.split("/")
        if len(parts) < 4 or key.endswith("/out/loss"):
            continue
        if parts[-1] in JSON_INPUTS:
            out[key] = np.asarray(json.dumps([json.loads(str(value))[i] for i in items]))
        elif value.ndim and value.shape[0] == batch:
            out[key] = value[list(items)]
        else:  # history CLS (1, H), step ids, flags
            out[key] = value
    return out


@pytest.fixture(scope="module")
def sub_batch_dir(tiny, tmp_path_factory):
    src, arrays, cfg = tiny
    d = tmp_path_factory.mktemp("hamt_sub_batch")
    shutil.copy(src / "state_dict.pt", d / "state_dict.pt")
    # two runs keep it short: the 'visual' concat ablation, and rl (states, critic)
    runs = ("tf_visconcat", "rl")
    cfg = {**cfg, "runs": {r: cfg["runs"][r] for r in runs}}
    (d / "config.json").write_text(json.dumps(cfg))
    # items 2 and 1: both shorter than the padded text length, item 2 has no imagination at all
    kept = {k: v for k, v in arrays.items() if k.split("/")[0] in runs}
    np.savez(d / "inputs_outputs.npz", **_sub_batch(kept, (2, 1), batch=3))
    return d


def test_other_batch_shape_real_numerics(sub_batch_dir):
    results = _replay(sub_batch_dir)
    assert len(results) > 40 and any(r.name.startswith("rl/") and "critic" in r.name for r in results)
    bad = [r.line() for r in results if not r.ok]
    assert not bad, "\n".join(bad)


def test_corrupted_output_is_reported(sub_batch_dir, tmp_path):
    d = tmp_path / "corrupt"
    shutil.copytree(sub_batch_dir, d)
    with np.load(d / "inputs_outputs.npz") as z:
        arrays = {k: z[k] for k in z.files}
    logits = arrays["tf_visconcat/06_visual/out/act_logits"].copy()
    finite = np.argwhere(np.isfinite(logits))[0]
    logits[tuple(finite)] += 1e-3
    arrays["tf_visconcat/06_visual/out/act_logits"] = logits
    states = arrays["rl/08_visual/out/states"].copy()
    states[0, 0] = -np.inf
    arrays["rl/08_visual/out/states"] = states
    np.savez(d / "inputs_outputs.npz", **arrays)
    failing = {r.name: r for r in _replay(d) if not r.ok}
    assert set(failing) == {"tf_visconcat/06_visual/out/act_logits", "rl/08_visual/out/states"}
    assert failing["tf_visconcat/06_visual/out/act_logits"].pattern_ok
    assert not failing["rl/08_visual/out/states"].pattern_ok


# ----------------------------------------------------------------------------- another model size


OTHER = dict(hidden_size=48, num_attention_heads=3, intermediate_size=80, vocab_size=200, image_feat_size=24,
             angle_feat_size=8, num_l_layers=1, num_x_layers=3, num_h_pano_layers=2, max_action_steps=100,
             critic_input_size=48, critic_hidden_size=40, imagine_feat_size=48, mlp_hidden_size=30, imagine=True)


def _navcmt_config(c):
    return {"hidden_size": c.hidden_size, "num_attention_heads": c.num_attention_heads,
            "intermediate_size": c.intermediate_size, "vocab_size": c.vocab_size, "image_feat_size": c.image_feat_size,
            "angle_feat_size": c.angle_feat_size, "num_l_layers": c.num_l_layers, "num_x_layers": c.num_x_layers,
            "num_h_pano_layers": c.num_h_pano_layers, "max_action_steps": c.max_action_steps,
            "layer_norm_eps": 1e-12, "hidden_act": "gelu", "concat_imagine_with": "language"}


_STATIC = ("config", "return_layers", "return_hooks", "return_panorama")
_encode_language = jax.jit(hamt.encode_language, static_argnames=_STATIC[:2])
_navigate = jax.jit(hamt.navigate, static_argnames=("config", "return_hooks"))
_history_step = jax.jit(hamt.embed_history_step, static_argnames=("config", "return_panorama"))
_embed_imagination = jax.jit(hamt.embed_imagination, static_argnames=("config",))
_align = jax.jit(hamt.align_imagination, static_argnames=("config",))
_history_cls = jax.jit(hamt.history_cls, static_argnames=("config",))
_critic = jax.jit(hamt.critic, static_argnames=("config",))


def _record_other_size(config, params, critic):
    """A fixture in the hamt_tiny format recorded from this port (B=2, L=7, I=2, two steps)."""
    rng = np.random.default_rng(5)
    b, length, num_imag = 2, 7, 2
    a = {}
    ids = rng.integers(1, config.vocab_size, (b, length))
    masks = np.array([[1] * 7, [1] * 5 + [0] * 2], bool)
    txt, trace = _encode_language(params, ids, masks, config=config, return_layers=True)
    p = "tf/00_language/"
    a.update({p + "in/txt_ids": ids, p + "in/txt_masks": masks, p + "out/txt_embeds": txt,
              p + "hook/txt_input_embeds": trace[0], p + "hook/lang_layer_0": trace[1]})
    feats = rng.normal(size=(b, num_imag, config.hidden_size)).astype(np.float32)
    imag = _embed_imagination(params, feats, config=config)
    a.update({"tf/01_imagine/in/imagine_pano_img_feats": feats, "tf/01_imagine/out/imagine_embeds": imag})
    flags = [["True", "True"], ["False", "True"]]
    segs = [[[1, 3], [4, 6]], [[1, 2], [3, 4]]]
    nps = [[[[1, 2]], [[5, 6]]], [[[2, 2]], [[3, 4]]]]
    imasks = np.array([[True, True], [False, True]])
    counts = hamt.hamt_noun_phrase_token_counts(nps, segs, flags, masks, num_imag)
    aligned, loss = _align(params, txt, imag, imasks, counts, config=config)
    p = "tf/02_align_with_contrastive_loss/"
    a.update({p + "in/align_txt_embeds": txt, p + "in/txt_masks": masks, p + "in/align_imagine_embeds": imag,
              p + "in/imagine_masks": imasks, p + "in/sub_instr_segs": np.asarray(json.dumps(segs)),
              p + "in/sub_instr_imag_flag": np.asarray(json.dumps(flags)),
              p + "in/noun_phrase_segs": np.asarray(json.dumps(nps)),
              p + "in/obs_instr_ids": np.asarray(json.dumps(["1_0", "2_1"])),
              p + "out/loss": loss, p + "out/aligned_imagine_embeds": aligned})
    cls = _history_cls(params, config=config)
    a["tf/03_history/out/hist_embeds"] = cls
    hist = [jnp.broadcast_to(cls, (b, config.hidden_size))]
    calls = ["tf/00_language", "tf/01_imagine", "tf/02_align_with_contrastive_loss", "tf/03_history"]
    n = 4
    for step, num_obs in enumerate((6, 9)):
        p = f"tf/{n:02d}_visual/"
        x = {"txt_embeds": txt, "txt_masks": masks, "hist_embeds": jnp.stack(hist, 1),
             "hist_lens": np.array([step + 1, max(step, 1)]),
             "ob_img_feats": rng.normal(size=(b, num_obs, config.image_feat_size)).astype(np.float32),
             "ob_ang_feats": rng.normal(size=(b, num_obs, config.angle_feat_size)).astype(np.float32),
             "ob_nav_types": np.array([[1, 1, 2] + [0] * (num_obs - 3), [1, 2] + [0] * (num_obs - 2)]),
             "ob_masks": np.array([[True] * num_obs, [True] * (num_obs - 1) + [False]]),
             "imagine_embeds": aligned, "imagine_masks": imasks}
        out = _navigate(params, *x.values(), config=config, return_hooks=True)
        a.update({p + "in/" + k: v for k, v in x.items()})
        a.update({p + "in/return_states": np.asarray(True), p + "out/act_logits": out["act_logits"],
                  p + "out/states": out["states"], p + "hook/ob_input_embeds": out["ob_input_embeds"]})
        for k in ("txt_embeds", "hist_embeds", "ob_embeds"):
            a[p + "navcmt_out/" + k] = out[k]
        for j in range(config.num_x_layers):
            a[p + f"hook/x_layer_lang_{j}"] = out["x_layer_lang"][j]
            a[p + f"hook/x_layer_visn_{j}"] = out["x_layer_visn"][j]
        calls.append(p[:-1])
        n += 1
        p = f"tf/{n:02d}_history/"
        h = {"hist_img_feats": rng.normal(size=(b, config.image_feat_size)).astype(np.float32),
             "hist_ang_feats": rng.normal(size=(b, config.angle_feat_size)).astype(np.float32),
             "hist_pano_img_feats": rng.normal(size=(b, 36, config.image_feat_size)).astype(np.float32),
             "hist_pano_ang_feats": rng.normal(size=(b, 36, config.angle_feat_size)).astype(np.float32)}
        token, pano = _history_step(params, *h.values(), step, config=config, return_panorama=True)
        a.update({p + "in/" + k: v for k, v in h.items()})
        a.update({p + "in/ob_step": np.asarray(step), p + "out/hist_embeds": token, p + "hook/pano_encoder": pano})
        hist.append(token)
        calls.append(p[:-1])
        n += 1
        p = f"tf/{n:02d}_critic/"
        a.update({p + "in/state": out["states"], p + "out/value": _critic(critic, out["states"], config=config)})
        calls.append(p[:-1])
        n += 1
    return {k: np.asarray(v) for k, v in a.items()}, calls


@pytest.fixture(scope="module")
def other_size_dir(tmp_path_factory):
    config = hamt.HAMTConfig(**OTHER)
    # random non-degenerate weights straight from the table (cheaper than compiling init_hamt)
    rng = np.random.default_rng(12)

    def tensors(rules):
        return {r.source: (rng.standard_normal(r.shape) / np.sqrt(r.shape[-1]) + (r.source.endswith("LayerNorm.weight")
                           or r.source.endswith("norm.weight"))).astype(np.float32) for r in rules}

    params, critic = convert_state_dicts(tensors(hamt.param_table(config)), tensors(hamt.critic_param_table(config)), config)
    d = tmp_path_factory.mktemp("hamt_other_size")
    export_hamt_checkpoint(params, critic, config, d / "state_dict.pt")
    arrays, calls = _record_other_size(config, params, critic)
    np.savez(d / "inputs_outputs.npz", **arrays)
    runs = {"tf": {"feedback": "teacher", "train_ml": None, "train_rl": False, "imagine_on": True,
                   "concat_imagine_with": "language", "calls": calls}}
    (d / "config.json").write_text(json.dumps({"navcmt_config": _navcmt_config(config), "runs": runs}))
    return d


@pytest.mark.slow
def test_other_model_size(other_size_dir):
    results = _replay(other_size_dir)
    names = {r.name for r in results}
    assert "tf/04_visual/hook/x_layer_visn_2" in names and "tf/05_history/hook/pano_encoder" in names
    bad = [r.line() for r in results if not r.ok]
    assert not bad, "\n".join(bad)
