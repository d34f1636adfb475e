"""The DUET converter: full-size layouts from the real key manifests, round trips, strict errors."""
import pathlib
import pickle

import numpy as np
import pytest
import torch

from imaginejax.checkpoints_convert import duet as conv
from imaginejax.checkpoints_convert import torch_io
from imaginejax.errors import CheckpointError

IMAGINATION_TENSORS = {
    "imagine_embeddings.type_embedding.weight",
    "contrastive_alignment_model.image_proj.fc1.weight",
    "contrastive_alignment_model.image_proj.fc2.weight",
    "contrastive_alignment_model.image_proj.fc3.weight",
}


def read_manifest(path: pathlib.Path) -> dict[str, dict[str, tuple[int, ...]]]:
    """{'vln_bert': {name: shape}, 'critic': {...}} from a `*_state_dict_keys.tsv` manifest."""
    out: dict[str, dict[str, tuple[int, ...]]] = {"vln_bert": {}, "critic": {}}
    for line in path.read_text().splitlines()[1:]:
        key, shape, dtype = line.split("\t")
        part, name = key.split("/", 1)
        assert dtype == "float32"
        out[part][name] = tuple(int(x) for x in shape.strip("[]").split(",") if x.strip())
    return out


def random_state_dict(shapes: dict[str, tuple[int, ...]], seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    return {k: torch.from_numpy(rng.standard_normal(s, dtype=np.float32)) for k, s in shapes.items()}


@pytest.mark.slow
@pytest.mark.parametrize("manifest", ["duet_r2r", "duet_imagine_r2r", "duet_reverie", "duet_imagine_reverie"])
def test_full_size_manifest_converts_and_round_trips(manifest, reference_dir, tmp_path):
    m = read_manifest(reference_dir / f"{manifest}_state_dict_keys.tsv")
    sd = random_state_dict(m["vln_bert"], seed=0)
    critic = random_state_dict(m["critic"], seed=1)
    src = tmp_path / "best_val_unseen"
    torch.save({"vln_bert": {"epoch": 3, "state_dict": sd, "optimizer": {}},
                "critic": {"epoch": 3, "state_dict": critic, "optimizer": {}}}, src)

    params, critic_params, config = conv.import_duet_checkpoint(src)
    assert (config.hidden_size, config.num_attention_heads, config.intermediate_size) == (768, 12, 3072)
    assert (config.num_l_layers, config.num_pano_layers, config.num_x_layers) == (9, 2, 4)
    assert config.vocab_size == 30522 and config.image_feat_size == 768 and config.max_action_steps == 100
    assert config.use_imagination == ("imagine" in manifest)
    assert config.object_head == ("reverie" in manifest)

    import jax
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))
    expected = sum(int(np.prod(s)) for k, s in m["vln_bert"].items() if k.startswith("vln_bert."))
    assert n_params == expected
    if manifest == "duet_r2r":
        assert n_params == 180_489_221
    if manifest == "duet_imagine_r2r":
        plain = read_manifest(reference_dir / "duet_r2r_state_dict_keys.tsv")["vln_bert"]
        extra = {k[len("vln_bert."):] for k in m["vln_bert"]} - {k[len("vln_bert."):] for k in plain}
        assert extra == IMAGINATION_TENSORS
        assert n_params == 180_489_221 + sum(int(np.prod(m["vln_bert"]["vln_bert." + k])) for k in extra)

    out = tmp_path / "exported"
    conv.export_duet_checkpoint(out, params, config, critic_params)
    back = torch.load(out, weights_only=True)
    assert set(back["vln_bert"]["state_dict"]) == set(sd)
    assert all(torch.equal(back["vln_bert"]["state_dict"][k], sd[k]) for k in sd)
    assert all(torch.equal(back["critic"]["state_dict"][k], critic[k]) for k in critic)
    # and JAX -> PyTorch -> JAX is bit-exact
    params2, _, config2 = conv.import_duet_checkpoint(out)
    assert config2 == config
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params),
                                                    jax.tree_util.tree_leaves(params2)))


@pytest.mark.slow
def test_lad_checkpoint_converts_and_round_trips(reference_dir):
    m = read_manifest(reference_dir / "duet_imagine_lad_r2r_state_dict_keys.tsv")
    shapes = {k[len("vln_bert."):]: s for k, s in m["vln_bert"].items()}
    rng = np.random.default_rng(3)
    sd = {k: rng.standard_normal(s, dtype=np.float32) for k, s in shapes.items()}
    params, config = conv.convert_duet_state_dict(sd)
    assert config.lad_fusion and config.use_imagination
    import jax
    assert sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params)) == sum(
        int(np.prod(s)) for s in shapes.values())
    back = conv.export_duet_state_dict(params, config)
    assert set(back) == set(sd) and all(np.array_equal(back[k], sd[k]) for k in sd)


@pytest.fixture(scope="module")
def tiny_sd(reference_dir):
    obj = torch_io.load_torch_file(reference_dir / "duet_tiny" / "state_dict.pt")
    return torch_io.split_agent_checkpoint(obj, path="duet_tiny")["vln_bert"]


def test_layouts_bare_module_and_no_critic(tiny_sd, tmp_path):
    base, _, cfg = conv.import_duet_checkpoint(
        _save(tmp_path / "a", {"vln_bert": {"state_dict": _t(tiny_sd, "vln_bert.")}}), num_heads=4)
    for name, obj in {
        "bare": _t(tiny_sd, "vln_bert."),
        "ddp": {"vln_bert": {"state_dict": _t(tiny_sd, "module.vln_bert.")}},
        "state_dict_only": {"state_dict": _t(tiny_sd, "")},
    }.items():
        params, critic, cfg2 = conv.import_duet_checkpoint(_save(tmp_path / name, obj), num_heads=4)
        assert critic is None and cfg2 == cfg
        import jax
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(base), jax.tree_util.tree_leaves(params)))


def _t(sd, prefix):
    return {prefix + k: torch.from_numpy(v) for k, v in sd.items()}


def _save(path, obj):
    torch.save(obj, path)
    return path


def test_all_problems_reported_in_one_error(tiny_sd):
    sd = dict(tiny_sd)
    del sd["global_encoder.sprel_linear.bias"]
    del sd["lang_encoder.layer.0.attention.self.key.weight"]
    sd["some.extra.tensor"] = np.zeros(3, np.float32)
    sd["local_sap_head.net.0.bias"] = np.zeros(65, np.float32)
    with pytest.raises(CheckpointError) as info:
        conv.convert_duet_state_dict(sd, num_heads=4, where="my_ckpt")
    msg = str(info.value)
    assert "my_ckpt" in msg
    for needle in ("2 missing", "lang_encoder.layer.0.attention.self.key.weight", "global_encoder.sprel_linear.bias",
                   "1 unexpected", "some.extra.tensor", "1 mis-shaped", "local_sap_head.net.0.bias: expected [64], got [65]"):
        assert needle in msg, needle


def test_non_float_and_non_finite_tensors_named_in_one_error(tiny_sd):
    sd = dict(tiny_sd)
    sd["global_encoder.gmap_step_embeddings.weight"] = sd["global_encoder.gmap_step_embeddings.weight"].astype(np.int64)
    bad = sd["local_sap_head.net.0.weight"].copy()
    bad[0, :3] = [np.nan, np.inf, np.nan]
    sd["local_sap_head.net.0.weight"] = bad
    del sd["global_encoder.sprel_linear.bias"]
    with pytest.raises(CheckpointError) as info:
        conv.convert_duet_state_dict(sd, num_heads=4, where="my_ckpt")
    msg = str(info.value)
    for needle in ("my_ckpt", "1 missing", "1 non-float", "global_encoder.gmap_step_embeddings.weight: dtype int64",
                   "1 non-finite", f"local_sap_head.net.0.weight: 2 NaN, 1 Inf of {bad.size} values"):
        assert needle in msg, needle


def test_default_heads_are_64_dimensional(tiny_sd):
    # the fixture has 4 heads (its config.json says so); without it the rule gives 64 / 64 = 1
    assert conv.infer_duet_config(tiny_sd).num_attention_heads == 1
    assert conv.infer_duet_config(tiny_sd, num_heads=4).num_attention_heads == 4
    odd = {**tiny_sd, "embeddings.word_embeddings.weight": np.zeros((1000, 48), np.float32)}
    with pytest.raises(CheckpointError, match="hidden-48 model.*num_heads"):
        conv.infer_duet_config(odd)


class _Boom:
    """Unpickling it would run a shell command that creates ``marker``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return (os.system, (f"touch {self.marker}",))


def test_pickle_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "pwned_marker"
    evil = tmp_path / "evil.pt"
    with open(evil, "wb") as f:
        pickle.dump({"vln_bert": {"state_dict": _Boom(marker)}}, f)
    with pytest.raises(CheckpointError, match="refused"):
        conv.import_duet_checkpoint(evil)
    assert not marker.exists()


def test_unreadable_and_missing_files(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        conv.import_duet_checkpoint(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pt"):
        conv.import_duet_checkpoint(junk)


def test_cli_import_export_round_trip(reference_dir, tmp_path):
    from imaginejax.checkpoints_convert.__main__ import main

    src = reference_dir / "duet_tiny" / "state_dict.pt"
    assert main(["import", str(src), "--out", str(tmp_path / "model")]) == 0  # heads from config.json
    assert main(["export", str(tmp_path / "model"), "--out", str(tmp_path / "back.pt")]) == 0
    a = torch.load(src, weights_only=True)["vln_bert"]["state_dict"]
    b = torch.load(tmp_path / "back.pt", weights_only=True)["vln_bert"]["state_dict"]
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    # refusing to overwrite a non-empty output directory
    assert main(["import", str(src), "--out", str(tmp_path / "model")]) == 2
