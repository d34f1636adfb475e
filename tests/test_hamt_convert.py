"""HAMT checkpoint conversion: layouts, config inference, strictness, bit-exact round trips."""
import dataclasses
import json
import os
import pickle
import shutil

import jax
import numpy as np
import pytest
import torch

from imaginejax.checkpoints_convert import hamt as conv
from imaginejax.models import param_table
from imaginejax.checkpoints_convert import torch_io
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.models import hamt


@pytest.fixture(scope="module")
def fixture_dir(reference_dir):
    return reference_dir / "hamt_tiny"


@pytest.fixture(scope="module")
def raw(fixture_dir):
    """The fixture checkpoint as torch.load gives it."""
    return torch.load(fixture_dir / "state_dict.pt", weights_only=True)


@pytest.fixture(scope="module")
def converted(fixture_dir):
    return conv.import_hamt_checkpoint(fixture_dir / "state_dict.pt")


def _leaves(tree):
    return dict(param_table.flatten_params(tree))


def _assert_trees_bit_equal(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert la.keys() == lb.keys()
    for k in la:
        x, y = np.asarray(la[k]), np.asarray(lb[k])
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x.view(np.uint8), y.view(np.uint8)), k


def _save(obj, path):
    torch.save(obj, path)
    return path


# ----------------------------------------------------------------------------- tiny fixture


def test_tiny_config_inferred(converted):
    params, critic, config = converted
    assert (config.hidden_size, config.num_attention_heads, config.intermediate_size) == (64, 4, 128)
    assert (config.num_l_layers, config.num_x_layers, config.num_h_pano_layers) == (2, 2, 1)
    assert (config.vocab_size, config.image_feat_size, config.angle_feat_size) == (1000, 32, 4)
    assert config.max_action_steps == 50
    assert config.imagine and config.bypass_imag_encoder and config.alignment
    assert (config.critic_input_size, config.critic_hidden_size) == (64, 512)
    assert params["history_embeddings"]["cls_token"].shape == (1, 1, 64)
    assert params["cross_modal_encoder"][1]["cross_attention"]["query"]["kernel"].shape == (64, 64)
    assert critic["hidden"]["kernel"].shape == (64, 512)


def test_tiny_round_trip_bit_exact(converted, raw, tmp_path):
    params, critic, config = converted
    out = tmp_path / "exported.pt"
    conv.export_hamt_checkpoint(params, critic, config, out)
    # the exported file holds exactly the original tensors under the original names
    saved = torch.load(out, weights_only=True)
    for part in ("vln_bert", "critic"):
        ref, got = raw[part]["state_dict"], saved[part]["state_dict"]
        assert ref.keys() == got.keys()
        for k in ref:
            assert torch.equal(ref[k], got[k]) and got[k].dtype == torch.float32, k
    params2, critic2, config2 = conv.import_hamt_checkpoint(out, num_heads=4)
    assert config2 == config
    _assert_trees_bit_equal(params, params2)
    _assert_trees_bit_equal(critic, critic2)
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp file


def _state_dicts(raw):
    return raw["vln_bert"]["state_dict"], raw["critic"]["state_dict"]


@pytest.mark.parametrize("layout", ["module", "bare", "state_dict", "pretrain"])
def test_tiny_layouts(layout, raw, converted, tmp_path):
    params_ref, critic_ref, _ = converted
    sd, csd = _state_dicts(raw)
    if layout == "module":
        obj = {"vln_bert": {"state_dict": {"module." + k: v for k, v in sd.items()}},
               "critic": {"state_dict": {"module." + k: v for k, v in csd.items()}}}
    elif layout == "bare":
        obj = dict(sd)
    elif layout == "state_dict":
        obj = {"state_dict": dict(sd)}
    else:  # pretraining: bert.<key>, the SAP head next_action.* at top level, other heads ignored
        obj = {}
        for k, v in sd.items():
            name = k[len("vln_bert."):]
            obj[name if name.startswith("next_action.") else "bert." + name] = v
        obj["mlm_head.predictions.bias"] = torch.zeros(1000)
        obj["itm_head.weight"] = torch.zeros(2, 64)
    path = _save(obj, tmp_path / f"{layout}.pt")
    if layout == "pretrain":
        with pytest.warns(UserWarning, match="ignored 2 tensors"):
            params, critic, config = conv.import_hamt_checkpoint(path, num_heads=4)
    else:
        params, critic, config = conv.import_hamt_checkpoint(path, num_heads=4)
    _assert_trees_bit_equal(params, params_ref)
    if layout == "module":
        _assert_trees_bit_equal(critic, critic_ref)
    else:
        assert critic is None


def test_history_position_table_size_from_checkpoint(raw, tmp_path):
    sd, csd = _state_dicts(raw)
    sd = dict(sd)
    sd["vln_bert.hist_embeddings.position_embeddings.weight"] = torch.randn(100, 64)
    path = _save({"vln_bert": {"state_dict": sd}, "critic": {"state_dict": csd}}, tmp_path / "p100.pt")
    params, _, config = conv.import_hamt_checkpoint(path, num_heads=4)
    assert config.max_action_steps == 100
    assert params["history_embeddings"]["position"]["embedding"].shape == (100, 64)


# ----------------------------------------------------------------------------- bad checkpoints


def _modified(raw, tmp_path, edit, name="bad.pt"):
    sd, csd = _state_dicts(raw)
    sd = dict(sd)
    edit(sd)
    return _save({"vln_bert": {"state_dict": sd}, "critic": {"state_dict": dict(csd)}}, tmp_path / name)


def test_missing_tensor_refused(raw, tmp_path):
    key = "vln_bert.encoder.x_layers.1.visual_attention.output.LayerNorm.bias"
    path = _modified(raw, tmp_path, lambda sd: sd.pop(key))
    with pytest.raises(CheckpointError, match=r"(?s)1 missing tensor.*encoder\.x_layers\.1\.visual_attention\.output\.LayerNorm\.bias"):
        conv.import_hamt_checkpoint(path, num_heads=4)


def test_extra_tensor_refused(raw, tmp_path):
    path = _modified(raw, tmp_path, lambda sd: sd.update({"vln_bert.encoder.x_layers.0.extra.weight": torch.zeros(3)}))
    with pytest.raises(CheckpointError, match=r"(?s)unexpected.*encoder\.x_layers\.0\.extra\.weight"):
        conv.import_hamt_checkpoint(path, num_heads=4)


def test_wrong_shape_refused(raw, tmp_path):
    key = "vln_bert.encoder.x_layers.0.lang_inter.dense.weight"
    path = _modified(raw, tmp_path, lambda sd: sd.update({key: torch.zeros(129, 64)}))
    with pytest.raises(CheckpointError, match=r"(?s)mis-shaped.*lang_inter\.dense\.weight: expected \[128, 64\], got \[129, 64\]"):
        conv.import_hamt_checkpoint(path, num_heads=4)


def test_all_problems_in_one_error(raw, tmp_path):
    def edit(sd):
        sd.pop("vln_bert.next_action.net.4.bias")
        sd["vln_bert.bogus"] = torch.zeros(1)
        sd["vln_bert.img_embeddings.nav_type_embedding.weight"] = torch.zeros(4, 64)
    path = _modified(raw, tmp_path, edit)
    with pytest.raises(CheckpointError) as info:
        conv.import_hamt_checkpoint(path, num_heads=4)
    msg = str(info.value)
    assert "next_action.net.4.bias" in msg and "bogus" in msg and "nav_type_embedding" in msg
    assert str(path) in msg


def test_missing_critic_tensor_refused(raw, tmp_path):
    sd, csd = _state_dicts(raw)
    csd = {k: v for k, v in csd.items() if k != "state2value.3.bias"}
    path = _save({"vln_bert": {"state_dict": dict(sd)}, "critic": {"state_dict": csd}}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match=r"(?s)critic.*state2value\.3\.bias"):
        conv.import_hamt_checkpoint(path, num_heads=4)


def test_truncated_layers_caught_by_config_json(raw, fixture_dir, tmp_path):
    """Removing a whole last layer changes the inferred count; config.json's count catches it."""
    d = tmp_path / "fx"
    d.mkdir()
    shutil.copy(fixture_dir / "config.json", d / "config.json")
    path = _modified(raw, d, lambda sd: [sd.pop(k) for k in list(sd) if k.startswith("vln_bert.encoder.layer.1.")],
                     name="state_dict.pt")
    with pytest.raises(CheckpointError, match="num_l_layers = 1 but config.json says 2"):
        conv.import_hamt_checkpoint(path)


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_code_running_pickle_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"vln_bert": {"state_dict": _RunsCode(marker)}}, f, protocol=2)
    with pytest.raises(CheckpointError, match="refused to load"):
        conv.import_hamt_checkpoint(path, num_heads=4)
    assert not marker.exists()


def test_no_file_and_no_heads(raw, tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        conv.import_hamt_checkpoint(tmp_path / "absent.pt")
    path = _save(raw, tmp_path / "noconfig.pt")  # hidden 64, no config.json, no num_heads: 64-d heads
    assert conv.import_hamt_checkpoint(path)[2].num_attention_heads == 1
    sd, csd = _state_dicts(raw)
    odd = {k[len("vln_bert."):]: v for k, v in sd.items()}
    odd["embeddings.word_embeddings.weight"] = torch.zeros(1000, 48)
    with pytest.raises(ConfigError, match="attention heads.*hidden size 48"):
        conv.infer_hamt_config(odd)


# ----------------------------------------------------------------------------- init -> export -> import


TINY = dict(hidden_size=32, num_attention_heads=2, intermediate_size=48, vocab_size=50, max_position_embeddings=40,
            image_feat_size=16, num_l_layers=1, num_x_layers=2, num_h_pano_layers=1, max_action_steps=7,
            critic_input_size=32, critic_hidden_size=24, imagine_feat_size=32, mlp_hidden_size=20)


@pytest.mark.parametrize("variant", [
    dict(),
    dict(imagine=True),
    dict(imagine=True, alignment=False),
    dict(imagine=True, bypass_imag_encoder=False, image_feat_size=32, max_imagination_len=6),
    dict(hist_enc_pano=False, num_h_pano_layers=0),
])
def test_init_export_import_round_trip(variant):
    config = hamt.HAMTConfig(**{**TINY, **variant})
    params = hamt.init_hamt(jax.random.PRNGKey(0), config)
    critic = hamt.init_critic(jax.random.PRNGKey(1), config)
    sd, csd = conv.export_state_dicts(params, critic, config)
    assert len(sd) == len(_leaves(params)) and len(csd) == 4
    inferred = conv.infer_hamt_config(sd, csd, num_heads=2)
    default = hamt.HAMTConfig()
    expected = config
    if not (config.imagine and config.alignment):  # no MLP tensors: its sizes are not in the checkpoint
        expected = dataclasses.replace(expected, imagine_feat_size=default.imagine_feat_size,
                                       mlp_hidden_size=default.mlp_hidden_size)
    assert inferred == expected
    params2, critic2 = conv.convert_state_dicts(sd, csd, inferred)
    _assert_trees_bit_equal({k: v for k, v in params.items()}, params2)
    _assert_trees_bit_equal(critic, critic2)


def test_config_dict_round_trip(converted):
    _, _, config = converted
    assert conv.config_from_dict(conv.config_dict(config)) == config
    with pytest.raises(ConfigError, match="unknown field"):
        conv.config_from_dict({**conv.config_dict(config), "num_heads": 4})


def test_full_size_table_sizes():
    """387 NavCMT tensors for HAMT, +4 for HAMT-Imagine (paper), 430 for the non-bypass ablation."""
    assert len(hamt.param_table(hamt.HAMTConfig())) == 387
    assert len(hamt.param_table(hamt.HAMTConfig.imagine_r2r())) == 391
    assert len(hamt.param_table(hamt.HAMTConfig.imagine_r2r(bypass_imag_encoder=False))) == 430
    assert len(hamt.critic_param_table(hamt.HAMTConfig())) == 4


def test_hf_init_statistics():
    config = hamt.HAMTConfig(**TINY, imagine=True)
    params = hamt.init_hamt(jax.random.PRNGKey(0), config)
    word = np.asarray(params["text_embeddings"]["word"]["embedding"])
    assert np.all(word[0] == 0.0)  # padding_idx 0
    assert abs(word[1:].std() - 0.02) < 0.002
    assert np.all(np.asarray(params["history_embeddings"]["cls_token"]) == 0.0)
    assert np.all(np.asarray(params["action_head"]["dense"]["bias"]) == 0.0)
    assert np.all(np.asarray(params["cross_modal_encoder"][0]["visual_layer"]["ffn"]["output_norm"]["scale"]) == 1.0)
    assert abs(float(np.asarray(params["imagination_mlp"]["fc2"]["kernel"]).std()) - 0.02) < 0.002


def test_export_refuses_params_outside_the_table(converted, tmp_path):
    params, critic, config = converted
    extra = {**params, "stray": {"kernel": np.zeros((2, 2), np.float32)}}
    with pytest.raises(CheckpointError, match="stray"):
        conv.export_hamt_checkpoint(extra, critic, config, tmp_path / "x.pt")


# ----------------------------------------------------------------------------- full-size layouts


def _manifest(path):
    parts = {"vln_bert": {}, "critic": {}}
    lines = path.read_text().splitlines()
    assert lines[0].split("\t") == ["key", "shape", "dtype"]
    for line in lines[1:]:
        key, shape, dtype = line.split("\t")
        top, name = key.split("/", 1)
        assert dtype == "float32"
        parts[top][name] = tuple(json.loads(shape))
    return parts


def _random_checkpoint(manifest, seed=0):
    """Torch tensors with the manifest's names and shapes: small random float32 values, each a
    different window of one random buffer (memory stays at one buffer)."""
    rng = np.random.default_rng(seed)
    biggest = max(int(np.prod(s)) for part in manifest.values() for s in part.values())
    buf = (0.02 * rng.standard_normal(biggest + 4099)).astype(np.float32)
    obj, i = {}, 0
    for top, shapes in manifest.items():
        sd = {}
        for name, shape in shapes.items():
            n = int(np.prod(shape))
            off = (i * 4099) % (buf.size - n + 1)
            sd[name] = torch.from_numpy(buf[off : off + n].reshape(shape))
            i += 1
        obj[top] = {"epoch": 1, "state_dict": sd, "optimizer": {}}
    return obj


@pytest.mark.slow
@pytest.mark.parametrize("name, imagine, steps, n_model, n_values", [
    ("hamt_r2r_state_dict_keys.tsv", False, 100, 387, 170_431_489),
    ("hamt_imagine_r2r_state_dict_keys.tsv", True, 50, 391, None),
])
def test_full_size_layout_round_trip(reference_dir, name, imagine, steps, n_model, n_values):
    manifest = _manifest(reference_dir / name)
    assert len(manifest["vln_bert"]) == n_model and len(manifest["critic"]) == 4
    obj = _random_checkpoint(manifest)
    parts = torch_io.split_agent_checkpoint(obj, path=name)
    sd, csd = parts["vln_bert"], parts["critic"]
    config = conv.infer_hamt_config(sd, csd, where=name)
    assert config == hamt.HAMTConfig(imagine=imagine, max_action_steps=steps)  # bert-base sizes, 12 heads
    params, critic = conv.convert_state_dicts(sd, csd, config, where=name)

    leaves, cleaves = _leaves(params), _leaves(critic)
    want_values = sum(int(np.prod(s)) for s in manifest["vln_bert"].values())
    if n_values is not None:
        assert want_values == n_values
    assert len(leaves) == n_model and sum(np.size(v) for v in leaves.values()) == want_values
    assert len(cleaves) == 4 and sum(np.size(v) for v in cleaves.values()) == 394_241

    back, cback = conv.export_state_dicts(params, critic, config)
    for ref, got in ((sd, back), (csd, cback)):
        assert ref.keys() == got.keys()
        for k in ref:
            assert got[k].dtype == np.float32 and np.array_equal(ref[k].view(np.uint32), got[k].view(np.uint32)), k
    del params, back


@pytest.mark.slow
def test_full_size_imagine_file_round_trip(reference_dir, tmp_path):
    """Through real files: original layout -> JAX -> export -> JAX, bit-exact."""
    manifest = _manifest(reference_dir / "hamt_imagine_r2r_state_dict_keys.tsv")
    src = tmp_path / "imagine.pt"
    torch.save(_random_checkpoint(manifest, seed=1), src)
    params, critic, config = conv.import_hamt_checkpoint(src)
    assert config.imagine and config.max_action_steps == 50 and config.num_attention_heads == 12
    src.unlink()
    out = tmp_path / "exported.pt"
    conv.export_hamt_checkpoint(params, critic, config, out)
    params2, critic2, config2 = conv.import_hamt_checkpoint(out)
    assert config2 == config
    _assert_trees_bit_equal(params, params2)
    _assert_trees_bit_equal(critic, critic2)
