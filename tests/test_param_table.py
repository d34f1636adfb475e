"""A model's parameters are defined once (`param_table`): init, shapes, checks and the PyTorch name map
are derived from the same rows, so adding a tensor is one edit."""
import dataclasses

import jax
import numpy as np
import pytest

from imaginejax.checkpoints_convert import duet as duet_conv
from imaginejax.checkpoints_convert import hamt as hamt_conv
from imaginejax.checkpoints_convert import table as T
from imaginejax.errors import CheckpointError
from imaginejax.models import duet, hamt
from imaginejax.models import param_table as PT

DUET = dict(hidden_size=32, num_attention_heads=2, intermediate_size=48, num_l_layers=1, num_pano_layers=1,
            num_x_layers=1, vocab_size=50, max_position_embeddings=40, image_feat_size=16, max_action_steps=9,
            imagination_feat_size=32, imagination_mlp_hidden=20)
DUET_FAMILIES = {
    "duet": duet.DuetConfig(**DUET, use_imagination=False),
    "duet_imagine": duet.DuetConfig(**DUET),
    "duet_lad": duet.DuetConfig(**DUET, lad_fusion=True),
    "duet_reverie": duet.DuetConfig(**DUET, use_imagination=False, obj_feat_size=24),
    "duet_imagine_reverie": duet.DuetConfig(**DUET, obj_feat_size=16),
    "duet_avg_no_sprels": duet.DuetConfig(**DUET, fusion="avg", graph_sprels=False),
    "duet_imagination_encoder": duet.DuetConfig(**DUET, bypass_imag_encoder=False, num_imagination_layers=1,
                                                max_imagination_len=6),
}
HAMT = dict(hidden_size=32, num_attention_heads=2, intermediate_size=48, vocab_size=50, max_position_embeddings=40,
            image_feat_size=16, num_l_layers=1, num_x_layers=1, num_h_pano_layers=1, max_action_steps=7,
            critic_input_size=32, critic_hidden_size=24, imagine_feat_size=32, mlp_hidden_size=20)


def _leaves(tree):
    return {PT.path_name(p): np.asarray(v) for p, v in PT.flatten_params(tree)}


@pytest.mark.parametrize("family", sorted(DUET_FAMILIES))
def test_duet_init_shapes_and_round_trip_from_one_table(family):
    config = DUET_FAMILIES[family]
    table = duet.param_table(config)
    params = duet.init_duet(jax.random.PRNGKey(0), config)
    PT.check_params(params, table, what=family)          # init has exactly the table's tensors
    shapes = {PT.path_name(p): s.shape for p, s in PT.flatten_params(PT.param_shapes(table))}
    assert shapes == {n: v.shape for n, v in _leaves(params).items()}
    # the torch names of the export are the table's sources; importing them gives the init back bit for bit
    sd = duet_conv.export_duet_state_dict(params, config)
    assert sorted(sd) == sorted({row.source for row in table})
    back, inferred = duet_conv.convert_duet_state_dict(sd, num_heads=config.num_attention_heads)
    if not config.use_imagination:   # no MLP tensors: its sizes are not in the checkpoint
        config = dataclasses.replace(config, imagination_feat_size=config.hidden_size, imagination_mlp_hidden=512)
    assert inferred == config
    a, b = _leaves(params), _leaves(back)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_init_follows_each_rows_init():
    """HF init: N(0, 0.02) weights and embeddings, zero biases, unit LayerNorm scales; HAMT's padding row
    and cls_token zero; torch's default Linear init for HAMT's critic, each tensor from its own key."""
    config = hamt.HAMTConfig(**HAMT, imagine=True)
    rng = jax.random.PRNGKey(5)
    params, critic = hamt.init_hamt(rng, config), hamt.init_critic(rng, config)
    for row in hamt.param_table(config):
        value = np.asarray(PT.get_path(params, row.target))
        if row.init.kind == "normal":
            want = 0.02 * np.array(jax.random.normal(PT.tensor_key(rng, row), row.param_shape))
            want[list(row.init.zero_rows)] = 0.0
        else:
            want = np.full(row.param_shape, 1.0 if row.init.kind == "ones" else 0.0, np.float32)
        np.testing.assert_array_equal(value, want, err_msg=row.name)
    assert hamt.param_table(config)[0].init.zero_rows == (0,)          # the word embedding's padding row
    for row in hamt.critic_param_table(config):
        bound = 1.0 / np.sqrt(config.critic_input_size if row.target[0] == "hidden" else config.critic_hidden_size)
        assert row.init == PT.Init("uniform", float(bound))
        want = jax.random.uniform(PT.tensor_key(rng, row), row.param_shape, minval=-bound, maxval=bound)
        np.testing.assert_array_equal(np.asarray(PT.get_path(critic, row.target)), np.asarray(want))


def test_adding_a_tensor_is_one_row(monkeypatch):
    """The CONTRIBUTING example: one row added to `duet.param_table` is initialised, exported under its
    torch name, imported back and required by the strict import, and no other tensor's init changes."""
    config = DUET_FAMILIES["duet_imagine"]
    before = duet.init_duet(jax.random.PRNGKey(0), config)
    original_table = duet.param_table

    def with_a_new_tensor(cfg):
        return [*original_table(cfg),
                *PT.linear("imagination_gate", ("imagination_gate",), cfg.hidden_size, 1)]

    monkeypatch.setattr(duet, "param_table", with_a_new_tensor)
    after = duet.init_duet(jax.random.PRNGKey(0), config)
    assert np.shape(after["imagination_gate"]["kernel"]) == (config.hidden_size, 1)
    assert np.all(np.asarray(after["imagination_gate"]["bias"]) == 0.0)
    old, new = _leaves(before), _leaves(after)
    assert set(new) - set(old) == {"imagination_gate/kernel", "imagination_gate/bias"}
    for name in old:
        np.testing.assert_array_equal(old[name], new[name], err_msg=name)
    sd = duet_conv.export_duet_state_dict(after, config)
    assert sd["imagination_gate.weight"].shape == (1, config.hidden_size)
    params = T.import_tensors(sd, duet.param_table(config), what="with gate")
    np.testing.assert_array_equal(params["imagination_gate"]["kernel"], np.asarray(after["imagination_gate"]["kernel"]))
    del sd["imagination_gate.bias"]
    with pytest.raises(CheckpointError, match=r"1 missing tensor\(s\):\n    imagination_gate.bias"):
        T.import_tensors(sd, duet.param_table(config), what="without its bias")
    # a params tree without the new tensor cannot be exported silently
    with pytest.raises(CheckpointError, match="imagination_gate/kernel"):
        duet_conv.export_duet_state_dict(before, config)


def test_check_params_names_every_problem_once():
    config = hamt.HAMTConfig(**HAMT)
    table = hamt.param_table(config)
    params = jax.tree.map(lambda s: np.zeros(s.shape, np.float32), PT.param_shapes(table))
    del params["action_head"]["out"]["bias"]
    params["action_head"]["extra"] = np.zeros(3, np.float32)
    params["history_embeddings"]["cls_token"] = np.zeros((1, 2, config.hidden_size), np.float32)
    with pytest.raises(CheckpointError) as err:
        PT.check_params(params, table, what="edited")
    assert str(err.value).splitlines() == [
        "edited: the parameters do not fit the model",
        "  1 missing parameter(s):", "    action_head/out/bias",
        "  1 unexpected parameter(s):", "    action_head/extra",
        "  1 mis-shaped parameter(s):", f"    history_embeddings/cls_token: expected [1, 1, {config.hidden_size}], "
                                       f"got [1, 2, {config.hidden_size}]",
    ]
    with pytest.raises(CheckpointError, match="HAMT params to export"):
        hamt_conv.export_state_dicts(params, None, config)


def test_a_row_defined_twice_is_a_table_bug():
    rows = PT.linear("a", ("a",), 2, 3)
    with pytest.raises(ValueError, match="a/kernel defined twice"):
        PT.init_params(jax.random.PRNGKey(0), [*rows, dataclasses.replace(rows[0], source="b.weight")])
