"""The paper's DUET-Imagine ablations as configuration, on the bundled sample world.

New ablations: sub-instruction text instead of imaginations (AgentConfig.sub_instruction_text), the
transformer imagination encoder (DuetConfig.bypass_imag_encoder=False, with its converter table),
imaginations in the visual stream (DuetConfig.concat_imagine_with='visual'), and the imagination
feature store as a setting. Also the `duet_imagine_sample` wiring of every other ablation (LAD, the
alignment losses, raw / project-all imaginations, the null / wrong / goal evaluation modes).

Compiled functions are shared: one jitted episode context (static configs) and one jitted navigation
step per model config; everything else is host code. The CLI training run is slow (one DAgger
gradient compilation, minutes on 2 CPU cores).
"""
import dataclasses
import json

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imaginejax.checkpoints_convert import duet as conv
from imaginejax.agents import batching as BT
from imaginejax.data import segmentation as SEG
from imaginejax.agents import duet_agent as A
from imaginejax.data.sample_world import load_sample_world
from imaginejax.errors import CheckpointError, ConfigError, DataError
from imaginejax.models import duet, hamt
from imaginejax.train import configs, wiring
from imaginejax.train.duet_task import DuetTask, tiny_model_config

from cheap_compile import cheap_compile

_context = jax.jit(A.episode_context, static_argnames=("model_config", "agent_config"))


@pytest.fixture(scope="module")
def world():
    return load_sample_world()


@pytest.fixture(scope="module")
def task(world):
    cfg = tiny_model_config(world.feat_dim)
    # sub_instruction_text=True makes the task load the sub-instruction spans (the batch then carries them)
    return DuetTask.from_sample_world(world, cfg, A.AgentConfig(n_max=48, sub_instruction_text=True),
                                      splits=("train",))


@pytest.fixture(scope="module")
def batch(task):
    eps = task.episodes["train"][:8]
    return task.make_batch(eps, task.imaginations["train"], "train")[0]


@pytest.fixture(scope="module")
def params(task):
    return duet.init_duet(jax.random.PRNGKey(0), task.model_config)


DEFAULT = A.AgentConfig(n_max=48)
SUB_TEXT = A.AgentConfig(n_max=48, sub_instruction_text=True)


# ----------------------------------------------------------------------------- sub-instruction spans


def test_sub_instruction_masks_are_the_fgr2r_spans_with_exact_padding(task, batch, world):
    spans = SEG.load_sub_instruction_spans(world.noun_phrases_path("train"))
    eps = task.episodes["train"][:8]
    B, K, L = batch.sub_instr_masks.shape
    assert (B, L) == batch.txt_ids.shape and K == batch.imagine_masks.shape[1]
    for b, e in enumerate(eps):
        expect = np.zeros((K, L), bool)
        for k, (s, t) in enumerate(spans[e.instr_id][:K]):
            expect[k, s:t + 1] = True
        np.testing.assert_array_equal(batch.sub_instr_masks[b], expect)
        assert not batch.sub_instr_masks[b][:, len(e.instr_encoding):].any()   # padded tokens
    # every 'True' imagination has a non-empty sub-instruction
    assert batch.sub_instr_masks[batch.imagine_masks].any(-1).all()
    # without spans (make_batch's default, the default task), there is no field
    plain = BT.make_batch(eps, task.world, task.buckets, imaginations=task.imaginations["train"],
                          noun_phrase_segs=task.noun_phrases["train"], imagination_dim=world.feat_dim)[0]
    assert plain.sub_instr_masks is None


def test_bad_sub_instruction_spans_name_the_record(task, tmp_path):
    eps = task.episodes["train"][:2]
    e = eps[0]
    good = task.sub_instructions["train"]
    kw = dict(imaginations=task.imaginations["train"], noun_phrase_segs=task.noun_phrases["train"],
              imagination_dim=task.model_config.imagination_feat_size)
    outside = dict(good, **{e.instr_id: [[0, len(e.instr_encoding)]] + good[e.instr_id][1:]})
    with pytest.raises(DataError, match=rf"{e.instr_id}.*sub-instruction 0.*not inside its"):
        BT.make_batch(eps, task.world, task.buckets, sub_instr_spans=outside, **kw)
    short = dict(good, **{e.instr_id: good[e.instr_id][:-1]})
    with pytest.raises(DataError, match=rf"{e.instr_id}.*sub-instruction spans for"):
        BT.make_batch(eps, task.world, task.buckets, sub_instr_spans=short, **kw)
    missing = {k: v for k, v in good.items() if k != e.instr_id}
    with pytest.raises(DataError, match=rf"{e.instr_id}: no sub-instruction spans"):
        BT.make_batch(eps, task.world, task.buckets, sub_instr_spans=missing, **kw)
    bad_file = tmp_path / "seg.json"
    bad_file.write_text(json.dumps([{"instruction_id": "7_0", "instr_segmentation_indices": [[3, 1]]}]))
    with pytest.raises(DataError, match=r"seg.json: record 0 \(7_0\): sub-instruction 0"):
        SEG.load_sub_instruction_spans(bad_file)


# ----------------------------------------------------------------------------- 1. sub-instruction text


def test_sub_instruction_text_replaces_each_imagination_by_its_text_mean(task, batch, params):
    cfg = task.model_config
    ctx, loss = _context(params, batch, model_config=cfg, agent_config=SUB_TEXT)
    ref, ref_loss = _context(params, batch, model_config=cfg, agent_config=DEFAULT)
    L = batch.txt_ids.shape[1]
    txt = np.asarray(duet.encode_language(params, jnp.asarray(batch.txt_ids), jnp.asarray(batch.txt_masks), cfg))
    type_emb = np.asarray(params["imagination_type_embedding"]["embedding"][0])
    tokens = np.asarray(ctx.tokens)[:, L:]
    m = batch.sub_instr_masks.astype(np.float32)
    want = np.einsum("bkl,blh->bkh", m, txt) / np.maximum(m.sum(-1, keepdims=True), 1)
    want = np.where(batch.imagine_masks[..., None], want, 0.0) + type_emb
    np.testing.assert_allclose(tokens, want, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(ctx.tokens)[:, :L], np.asarray(ref.tokens)[:, :L])
    np.testing.assert_array_equal(np.asarray(ctx.additive_mask), np.asarray(ref.additive_mask))  # same masks
    assert float(loss) == 0.0 and float(ref_loss) > 0.0       # no alignment loss for the text substitute
    assert np.abs(tokens - np.asarray(ref.tokens)[:, L:])[batch.imagine_masks].max() > 1e-2
    # the imagination features are not read
    other = batch._replace(imagine_feats=batch.imagine_feats + 1.0)
    np.testing.assert_array_equal(np.asarray(_context(params, other, model_config=cfg, agent_config=SUB_TEXT)[0].tokens),
                                  np.asarray(ctx.tokens))
    with pytest.raises(ConfigError, match="sub_instr_masks"):
        A.episode_context(params, batch._replace(sub_instr_masks=None), model_config=cfg, agent_config=SUB_TEXT)


# ----------------------------------------------------------------------------- 2. transformer encoder


@pytest.fixture(scope="module")
def encoder_cfg(task):
    return dataclasses.replace(task.model_config, bypass_imag_encoder=False)


@pytest.fixture(scope="module")
def encoder_params(encoder_cfg):
    return duet.init_duet(jax.random.PRNGKey(0), encoder_cfg)


@pytest.mark.slow   # its own rollout compile with the encoder (~14 s)
def test_transformer_imagination_encoder(task, batch, params, encoder_cfg, encoder_params):
    enc = encoder_params["imagination_encoder"]
    assert enc["position"]["embedding"].shape == (20, 64) and len(enc["pano_encoder"]) == 2
    # the shared parts keep the default init (the encoder is drawn from its own key)
    np.testing.assert_array_equal(encoder_params["imagination_mlp"]["fc1"]["kernel"],
                                  params["imagination_mlp"]["fc1"]["kernel"])
    ctx, loss = _context(encoder_params, batch, model_config=encoder_cfg, agent_config=DEFAULT)
    ref, _ = _context(encoder_params, batch, model_config=task.model_config, agent_config=DEFAULT)
    L = batch.txt_ids.shape[1]
    assert np.isfinite(float(loss)) and float(loss) > 0.0
    diff = np.abs(np.asarray(ctx.tokens)[:, L:] - np.asarray(ref.tokens)[:, L:])[batch.imagine_masks]
    assert diff.max(-1).min() > 1e-4                        # every valid token changes
    # masked ('False' / padded) slots do not change the valid tokens
    noisy = batch._replace(imagine_feats=np.where(batch.imagine_masks[..., None], batch.imagine_feats, 7.0))
    out = np.asarray(_context(encoder_params, noisy, model_config=encoder_cfg, agent_config=DEFAULT)[0].tokens)[:, L:]
    np.testing.assert_allclose(out[batch.imagine_masks], np.asarray(ctx.tokens)[:, L:][batch.imagine_masks], atol=1e-5)
    # the alignment loss trains the encoder
    # one compiled gradient (op by op it was ~200 small compiles)
    grads = jax.jit(jax.grad(lambda p: A.episode_context(p, batch, model_config=encoder_cfg, agent_config=DEFAULT)[1]))(
        encoder_params)
    g = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grads["imagination_encoder"])])
    assert np.isfinite(g).all() and np.abs(g).max() > 0
    too_many = np.zeros((1, 20, 64), np.float32)
    with pytest.raises(DataError, match="< 20"):
        duet.embed_imaginations(encoder_params, too_many, np.ones((1, 20), bool), encoder_cfg)


def test_transformer_encoder_converts_both_ways_with_the_original_names(encoder_cfg, encoder_params, tmp_path):
    sd = conv.export_duet_state_dict(encoder_params, encoder_cfg)
    new = sorted(k for k in sd if k.startswith("imagine_embeddings.") and k != "imagine_embeddings.type_embedding.weight")
    # the names HAMT's ImagineEmbeddings has for the same module (HAMT's strict table)
    hcfg = hamt.HAMTConfig(hidden_size=64, num_attention_heads=4, intermediate_size=128, image_feat_size=64,
                           imagine=True, bypass_imag_encoder=False, num_h_pano_layers=2, imagine_feat_size=64)
    hamt_names = sorted({r.source for r in hamt.param_table(hcfg)
                         if r.source.startswith("imagine_embeddings.") and "type_embedding" not in r.source})
    assert new == hamt_names and "imagine_embeddings.pano_encoder.layer.1.output.LayerNorm.weight" in new
    params, config = conv.convert_duet_state_dict(sd, num_heads=4)
    assert config == encoder_cfg
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params),
                                                    jax.tree_util.tree_leaves(encoder_params)))
    back = conv.export_duet_state_dict(params, config)
    assert back.keys() == sd.keys() and all(np.array_equal(back[k], sd[k]) for k in sd)
    # through a file in the original checkpoint layout, bit-exact
    conv.export_duet_checkpoint(tmp_path / "ckpt", encoder_params, encoder_cfg)
    p2, _, c2 = conv.import_duet_checkpoint(tmp_path / "ckpt", num_heads=4)
    assert c2 == encoder_cfg and all(np.array_equal(a, b) for a, b in zip(
        jax.tree_util.tree_leaves(p2), jax.tree_util.tree_leaves(encoder_params)))
    # strict: a missing encoder tensor is named (and the rest of the table is checked against the shapes)
    broken = {k: v for k, v in sd.items() if k != "imagine_embeddings.pano_encoder.layer.0.output.dense.bias"}
    with pytest.raises(CheckpointError, match=r"1 missing tensor\(s\):\n\s+imagine_embeddings.pano_encoder.layer.0"):
        conv.convert_duet_state_dict(broken, num_heads=4)


# ----------------------------------------------------------------------------- 3. visual concatenation


def _nav_inputs(batch, n_nodes=6, n_views=10, seed=0):
    r = np.random.default_rng(seed)
    B, H = batch.txt_ids.shape[0], 64
    visited = np.zeros((B, n_nodes), bool)
    visited[:, 1] = True
    cand = -np.ones((B, 1 + n_views), np.int32)
    cand[:, 1], cand[:, 2] = 2, 3
    nav = np.zeros((B, 1 + n_views), bool)
    nav[:, :3] = True
    return dict(
        gmap_img_embeds=r.standard_normal((B, n_nodes, H), np.float32),
        gmap_step_ids=r.integers(0, 3, (B, n_nodes)).astype(np.int32),
        gmap_pos_fts=r.standard_normal((B, n_nodes, 7), np.float32),
        gmap_masks=np.arange(n_nodes)[None].repeat(B, 0) < 5,
        gmap_pair_dists=np.abs(r.standard_normal((B, n_nodes, n_nodes), np.float32)),
        gmap_visited_masks=visited, vp_img_embeds=r.standard_normal((B, 1 + n_views, H), np.float32),
        vp_pos_fts=r.standard_normal((B, 1 + n_views, 14), np.float32),
        vp_masks=np.arange(1 + n_views)[None].repeat(B, 0) < 8, vp_nav_masks=nav, vp_cand_gmap_idx=cand,
    )


@jax.jit
def _navigate_both(params, ctx_l, ctx_v, nav):
    cfg_l = tiny_model_config(64)
    cfg_v = tiny_model_config(64, concat_imagine_with="visual")
    return (duet.navigate(params, ctx_l, config=cfg_l, **nav)["fused_logits"],
            duet.navigate(params, ctx_v, config=cfg_v, **nav))


@pytest.mark.slow   # its own rollout compile, imaginations in the visual streams (~18 s)
def test_visual_concatenation(task, batch, params):
    cfg_v = dataclasses.replace(task.model_config, concat_imagine_with="visual")
    ctx_v, loss_v = _context(params, batch, model_config=cfg_v, agent_config=DEFAULT)
    ctx_l, loss_l = _context(params, batch, model_config=task.model_config, agent_config=DEFAULT)
    L = batch.txt_ids.shape[1]
    # the text context is the text alone; the aligned imaginations wait for the visual streams
    assert ctx_v.tokens.shape[1] == L
    np.testing.assert_array_equal(np.asarray(ctx_v.imagine_tokens), np.asarray(ctx_l.tokens)[:, L:])
    np.testing.assert_array_equal(np.asarray(ctx_v.imagine_masks), batch.imagine_masks)
    assert float(loss_v) == float(loss_l)
    nav = _nav_inputs(batch)
    ctx_v = jax.jit(duet.cache_context_kv, static_argnums=2)(params, ctx_v, cfg_v)
    assert ctx_v.imagine_tokens is not None                  # the kv cache keeps them
    logits_l, out_v = _navigate_both(params, ctx_l, ctx_v, nav)
    fused = np.asarray(out_v["fused_logits"])
    assert out_v["gmap_embeds"].shape == (8, 6, 64) and out_v["vp_embeds"].shape == (8, 11, 64)  # split off
    ok = np.isfinite(fused)
    np.testing.assert_array_equal(ok, np.isfinite(np.asarray(logits_l)))   # same -inf pattern
    assert np.abs(fused[ok] - np.asarray(logits_l)[ok]).max() > 1e-3
    # without imaginations the visual streams are exactly the base DUET's
    no_imag = ctx_v.__class__(ctx_v.tokens, ctx_v.additive_mask, ctx_v.kv,
                              jnp.asarray(ctx_v.imagine_tokens), jnp.zeros_like(ctx_v.imagine_masks))
    ref = jax.jit(lambda p, ctx, nav: duet.navigate(p, ctx, config=cfg_v, **nav)["fused_logits"])(
        params, duet.episode_context(ctx_v.tokens, jnp.asarray(batch.txt_masks)), nav)
    masked = _navigate_both(params, ctx_l, no_imag, nav)[1]["fused_logits"]
    np.testing.assert_allclose(np.asarray(masked)[ok], np.asarray(ref)[ok], atol=1e-4)
    with pytest.raises(ConfigError, match="lad_fusion"):
        tiny_model_config(64, concat_imagine_with="visual", lad_fusion=True)
    with pytest.raises(ConfigError, match="concat_imagine_with"):
        tiny_model_config(64, concat_imagine_with="history")


# ----------------------------------------------------------------------------- 4. the imagination store


def _copy_stores(world, folder, scale):
    folder.mkdir(parents=True)
    for split in ("train", "val_unseen"):
        with h5py.File(world.imagination_path(split), "r") as src, h5py.File(folder / f"imaginations_{split}.hdf5", "w") as dst:
            for key in src:
                dst[key] = np.asarray(src[key]) * scale
    return folder


def test_imagination_store_is_a_setting(world, tmp_path):
    variant = _copy_stores(world, tmp_path / "finetuned", -2.0)
    exp = configs.get_experiment("duet_imagine_sample", [f"settings.imagination_dir={variant}"])
    setup = wiring.setup(exp)
    b = setup.data.batch(0, 1)
    default = configs.get_experiment("duet_imagine_sample")
    b0 = wiring.setup(default).data.batch(0, 1)
    assert b.imagine_masks.any()
    np.testing.assert_array_equal(b.imagine_masks, b0.imagine_masks)
    np.testing.assert_allclose(b.imagine_feats, -2.0 * b0.imagine_feats, rtol=1e-6)
    empty = tmp_path / "empty"
    empty.mkdir()
    exp = configs.get_experiment("duet_imagine_sample", [f"settings.imagination_dir={empty}"])
    with pytest.raises(DataError) as e:   # the data check, before the task is built
        wiring.setup(exp)
    assert str(e.value).splitlines() == [
        f"data check of {world.root} (task r2r, splits train, val_unseen): 2 problems",
        f"train: {empty}/imaginations_train.hdf5: not found (imagination features)",
        f"val_unseen: {empty}/imaginations_val_unseen.hdf5: not found (imagination features)"]


def test_r2r_config_picks_the_official_store_folder(world, tmp_path):
    """duet_imagine_r2r on the sample world (the official layout): imagine_features_type=hamt-vit reads
    <imagination_dir>/vit-hamt-imagination-features-v2/, off-the-shelf-vit the other folder."""
    from imaginejax.train.demo import bundled_base_checkpoint

    _copy_stores(world, tmp_path / "vit-hamt-imagination-features-v2", 3.0)
    common = [f"settings.data_dir={world.root}", f"settings.view_features={world.view_features_path}",
              f"settings.imagination_dir={tmp_path}", "settings.imagination_pattern=imaginations_{split}.hdf5",
              f"settings.noun_phrase_dir={world.root / 'noun_phrases'}",
              "settings.noun_phrase_pattern=noun_phrases_{split}.json",
              f"settings.init_checkpoint={bundled_base_checkpoint()}", "settings.num_heads=4",
              "settings.splits=('train','val_unseen')", "iters=10"]
    exp = configs.get_experiment("duet_imagine_r2r", common + ["settings.imagine_features_type=hamt-vit",
                                                               "settings.bypass_imag_encoder=False"])
    setup = wiring.setup(exp)
    assert setup.model_meta["config"]["bypass_imag_encoder"] is False
    assert "imagination_encoder" in setup.init_params            # new module from N(0, 0.02)
    with h5py.File(world.imagination_path("train"), "r") as f:
        b = setup.data.batch(0, 1)
        assert b.imagine_masks.any() and np.abs(b.imagine_feats).max() > 2.0 * max(
            np.abs(np.asarray(f[k])).max() for k in f)
    exp = configs.get_experiment("duet_imagine_r2r", common + ["settings.imagine_features_type=off-the-shelf-vit"])
    with pytest.raises(DataError, match="vit-off-the-shelf-imagination-features-v2/imaginations_train.hdf5"):
        wiring.setup(exp)
    with pytest.raises(ConfigError, match="imagine_features_type"):   # refused by the override, before the setup
        configs.get_experiment("duet_imagine_r2r", common + ["settings.imagine_features_type=clip"])


# ----------------------------------------------------------------------------- every ablation's settings


@pytest.mark.parametrize("override, model_field, agent_field", [
    ("settings.sub_instruction_text=True", None, ("sub_instruction_text", True)),
    ("settings.bypass_imag_encoder=False", ("bypass_imag_encoder", False), None),
    ("settings.concat_imagine_with=visual", ("concat_imagine_with", "visual"), None),
    ("settings.lad_fusion=True", ("lad_fusion", True), None),
    ("settings.project_all=True", ("project_all_imaginations", True), None),
    ("settings.alignment_loss=infonce", None, ("alignment_loss", "infonce")),
    ("settings.alignment_loss=none", None, ("alignment_loss", "none")),
    ("settings.align_imaginations=False", None, ("align_imaginations", False)),
])
def test_sample_config_settings_reach_the_task(override, model_field, agent_field, monkeypatch):
    """Each ablation setting of duet_imagine_sample reaches the model / agent config the loss uses."""
    seen = {}

    def spy(world, cfg, agent, **kw):
        seen.update(cfg=cfg, agent=agent)
        raise _Stop

    monkeypatch.setattr(DuetTask, "from_sample_world", spy)
    exp = configs.get_experiment("duet_imagine_sample", [override])
    with pytest.raises(_Stop):
        wiring.setup(exp)
    if model_field:
        assert getattr(seen["cfg"], model_field[0]) == model_field[1]
    if agent_field:
        assert getattr(seen["agent"], agent_field[0]) == agent_field[1]
    defaults = dataclasses.asdict(tiny_model_config(64))
    changed = {k for k, v in dataclasses.asdict(seen["cfg"]).items() if defaults[k] != v}
    assert changed == ({model_field[0]} if model_field else set())


class _Stop(Exception):
    pass


# ----------------------------------------------------------------------------- the CLI


@pytest.mark.slow
def test_new_ablations_train_and_evaluate_from_the_command_line(world, tmp_path, capsys):
    """A few iterations of `imaginejax train --config duet_imagine_sample` with the sub-instruction
    text, the transformer encoder and the visual concatenation together, from another imagination
    store, validated with null imaginations: finite losses, checkpoints, val_unseen metrics. The run and
    the validation it is compared with are compiled by tests/cheap_compile.py's cheap build (training
    mechanics, not a replay of the original; its DAgger step is most of the test's time).

    Measured on the 2-core machine: 87 s inside the whole suite (two xdist workers, quiet) with the cheap
    build; before it, shared with other jobs (load 9-11), 7.3 and 14.6 min (7.9 min of it compiling the
    DAgger step); losses 20.05, 14.04; val_unseen SR 25.0 / SPL 11.75 with null imaginations (the base
    DUET's decisions)."""
    from imaginejax import cli
    from imaginejax.train.agent_checkpoint import load_agent
    from imaginejax.train.metrics_log import read_records

    variant = _copy_stores(world, tmp_path / "store", 0.5)
    workdir = tmp_path / "run"
    settings = ["settings.sub_instruction_text=True", "settings.bypass_imag_encoder=False",
                "settings.concat_imagine_with=visual", f"settings.imagination_dir={variant}",
                "settings.eval_imaginations=null"]
    argv = ["train", "--config", "duet_imagine_sample", "--workdir", str(workdir), "--devices", "1", "--override",
            "iters=2", "log_every=1", "eval_every=2", "checkpoint_every=2", "progress=False", "tensorboard=False",
            *settings]
    with cheap_compile():
        assert cli.main(argv) == 0
        lines = capsys.readouterr().out.splitlines()   # progress lines, then the summary JSON
        saved = load_agent(workdir, which="latest")
        direct = wiring.setup(configs.get_experiment("duet_imagine_sample", settings)).eval_fn(saved.params, 2)
    out = json.loads("\n".join(lines[max(i for i, line in enumerate(lines) if line == "{"):]))
    assert out["iteration"] == 2
    val = out["validation"]["val_unseen"]
    # the reported validation is the saved checkpoint's own: its params validated again by the same setup
    assert saved.iteration == 2
    assert {k: val[k] for k in direct["val_unseen"]} == pytest.approx(direct["val_unseen"], rel=1e-12, abs=1e-12)
    train = [r for r in read_records(workdir / "metrics.jsonl") if r["split"] == "train"]
    assert len(train) == 2 and all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in train)
    assert all(r["contrastive_loss"] == 0.0 for r in train)   # the text substitute has no alignment loss
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()) == ["2"]


def test_sample_config_imagination_modes_reach_training_and_validation(monkeypatch):
    """settings.train_imaginations / eval_imaginations (null, wrong, goal, none) pick the batches of
    the loss and the mode of the validation (the modes themselves: tests/test_demo_task.py)."""
    calls = []
    real_batches, real_eval_fn = DuetTask.batches, DuetTask.eval_fn
    monkeypatch.setattr(DuetTask, "batches", lambda self, split, mode: calls.append(("batches", split, mode))
                        or real_batches(self, split, mode))
    monkeypatch.setattr(DuetTask, "eval_fn", lambda self, split, mode: calls.append(("eval_fn", split, mode))
                        or real_eval_fn(self, split, mode))
    exp = configs.get_experiment("duet_imagine_sample", ["settings.train_imaginations=goal",
                                                         "settings.eval_imaginations=null"])
    setup = wiring.setup(exp)
    assert calls == [("batches", "train", "goal"), ("eval_fn", "val_unseen", "null")]
    b = setup.data.batch(0, 1)
    assert (b.imagine_masks.sum(1) <= 1).all() and b.imagine_masks.any()     # goal imagination only


def test_alignment_losses_and_null_imaginations_on_the_sample_world(task, batch, params):
    """no auxiliary loss / cosine / InfoNCE and null imaginations, on a sample-world batch."""
    cfg = task.model_config
    L = batch.txt_ids.shape[1]
    out = {loss: _context(params, batch, model_config=cfg, agent_config=A.AgentConfig(n_max=48, alignment_loss=loss))
           for loss in ("cosine", "infonce", "none")}
    cos, nce, none = (float(out[k][1]) for k in ("cosine", "infonce", "none"))
    assert 0.0 < cos < 2.0 and np.isfinite(nce) and nce > 0.0 and none == 0.0 and abs(nce - cos) > 1e-3
    # 'none' still projects (the MLP without a loss): the same tokens as with the cosine loss
    np.testing.assert_array_equal(np.asarray(out["none"][0].tokens), np.asarray(out["cosine"][0].tokens))
    null, _ = _context(params, batch, model_config=cfg, agent_config=A.AgentConfig(n_max=48, null_imaginations=True))
    mask = np.asarray(null.additive_mask)[:, 0, 0]
    assert (mask[:, L:] == -10000.0).all() and batch.imagine_masks.any()
    np.testing.assert_array_equal(mask[:, :L], np.asarray(out["cosine"][0].additive_mask)[:, 0, 0, :L])


def test_lad_late_fusion_changes_the_logits_on_the_sample_world(task, batch):
    lad_cfg = dataclasses.replace(task.model_config, lad_fusion=True)
    p = duet.init_duet(jax.random.PRNGKey(0), lad_cfg)
    ctx, _ = _context(p, batch, model_config=lad_cfg, agent_config=DEFAULT)
    nav = _nav_inputs(batch)
    L = batch.txt_ids.shape[1]

    @jax.jit
    def both(p, ctx, nav):
        return (duet.navigate(p, ctx, config=task.model_config, **nav)["fused_logits"],
                duet.navigate(p, ctx, imagine_embeds=ctx.tokens[:, L:], config=lad_cfg, **nav)["fused_logits"])

    plain, lad = (np.asarray(x) for x in both(p, ctx, nav))
    ok = np.isfinite(plain)
    np.testing.assert_array_equal(ok, np.isfinite(lad))
    assert np.abs(lad[ok] - plain[ok]).max() > 1e-3
