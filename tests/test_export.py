"""load_agent (original file / model folder / run workdir) and `imaginejax export`: export -> import bit-exact
for every family, the choice of a run's checkpoint, a HAMT critic that does not fit its model."""
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from imaginejax.checkpoints_convert import duet as duet_conv
from imaginejax.checkpoints_convert import hamt as hamt_conv
from imaginejax.checkpoints_convert import table as T
from imaginejax.models import duet, hamt, param_table
from imaginejax.errors import CheckpointError, ConfigError
from imaginejax.models.duet import DuetConfig
from imaginejax.models.hamt import HAMTConfig
from imaginejax.train.agent_checkpoint import load_agent
from imaginejax.train.export import export_agent

DUET = dict(hidden_size=32, num_attention_heads=2, intermediate_size=48, num_l_layers=1, num_pano_layers=1,
            num_x_layers=1, vocab_size=50, max_position_embeddings=40, image_feat_size=16, max_action_steps=9,
            imagination_feat_size=32, imagination_mlp_hidden=20)
HAMT = dict(hidden_size=32, num_attention_heads=2, intermediate_size=48, vocab_size=50, max_position_embeddings=40,
            image_feat_size=16, num_l_layers=1, num_x_layers=1, num_h_pano_layers=1, max_action_steps=7,
            critic_input_size=32, critic_hidden_size=24, imagine_feat_size=32, mlp_hidden_size=20)
FAMILIES = {
    "duet": ("duet", DuetConfig(**DUET, use_imagination=False)),
    "duet_imagine": ("duet", DuetConfig(**DUET)),
    "duet_lad": ("duet", DuetConfig(**DUET, lad_fusion=True)),
    "duet_reverie": ("duet", DuetConfig(**DUET, use_imagination=False, obj_feat_size=24)),  # separate obj_linear
    "duet_imagine_reverie": ("duet", DuetConfig(**DUET, obj_feat_size=16)),
    "hamt": ("hamt", HAMTConfig(**HAMT)),
    "hamt_imagine": ("hamt", HAMTConfig(**HAMT, imagine=True)),
}


def random_tree(rules, seed):
    """A params tree of the table's layout with random float32 values (numpy only: no model init to compile)."""
    rng = np.random.default_rng(seed)
    sd = {r.source: rng.standard_normal(r.shape).astype(np.float32) for r in rules}
    return T.import_tensors(sd, rules, what="random")


def agent_params(model, config, seed):
    """(VLN-BERT params, critic or None) as a run holds them: HAMT trains a critic, DUET none."""
    if model == "duet":
        return random_tree(duet.param_table(config), seed), None
    return random_tree(hamt.param_table(config), seed), random_tree(hamt.critic_param_table(config), seed + 1)


def write_run(workdir, model, config, iterations, *, scores=None, settings=None):
    """A run workdir as train() writes it: TrainCheckpoints items 'state' (TrainState: iteration, params,
    Adam state) and 'meta' (the model meta of the experiment configs). -> {iteration: (params, critic)}."""
    import jax.numpy as jnp
    import optax

    from imaginejax.train.checkpointing import TrainCheckpoints, flat_metrics
    from imaginejax.train.loop import TrainState

    scores = scores or {}
    ckpts = TrainCheckpoints(workdir / "checkpoints", keep_latest=len(iterations), keep_best=1, async_save=False)
    written = {}
    meta_model = {"model": model, "config": dataclasses.asdict(config), "settings": dict(settings or {})}
    for it in iterations:
        params, critic = agent_params(model, config, seed=it)
        tree = params if critic is None else {**params, "critic": critic}
        state = TrainState(jnp.asarray(it, jnp.int32), tree, optax.adam(1e-3).init(tree))
        metrics = None
        if it in scores:
            metrics = flat_metrics({"val_unseen": {"sr": scores[it], "spl": 0.0}}, scores[it])
        ckpts.save(it, state, {"train_config": {}, "model": meta_model, "sweep": None, "iteration": it,
                               "eval": None}, metrics=metrics)
        written[it] = (params, critic)
    ckpts.close()
    return written


def assert_trees_bit_equal(a, b):
    la, lb = dict(param_table.flatten_params(a)), dict(param_table.flatten_params(b))
    assert la.keys() == lb.keys()
    for k in la:
        x, y = np.asarray(la[k]), np.asarray(lb[k])
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x.view(np.uint8), y.view(np.uint8)), k


@pytest.mark.parametrize("family", list(FAMILIES))
def test_run_export_import_bit_exact(family, tmp_path):
    model, config = FAMILIES[family]
    written = write_run(tmp_path / "run", model, config, [3], scores={3: 50.0}, settings={"eval_split": "val_unseen"})
    agent = load_agent(tmp_path / "run")
    assert (agent.model, agent.family, agent.iteration) == (model, family, 3)
    assert agent.task == ("reverie" if "reverie" in family else "r2r")
    assert agent.config == config and agent.settings == {"eval_split": "val_unseen"}
    params, critic = written[3]
    assert_trees_bit_equal(agent.params, params)  # the VLN-BERT params, for HAMT without the critic
    assert "critic" not in agent.params

    out = tmp_path / "best_val_unseen"
    info = export_agent(agent, out)
    assert info["epoch"] == 4  # the original's load() resumes at epoch - 1 = iteration 3
    saved = torch.load(out, weights_only=True)
    assert saved["vln_bert"]["epoch"] == 4 and all(k.startswith("vln_bert.") for k in saved["vln_bert"]["state_dict"])
    if model == "duet":
        # DUET trains no critic: a placeholder of the original's hard-coded shape, since its load() reads one
        assert info["critic"] == "placeholder"
        assert tuple(saved["critic"]["state_dict"]["state2value.0.weight"].shape) == (512, 768)
        p2, c2, cfg2 = duet_conv.import_duet_checkpoint(out, num_heads=config.num_attention_heads)
    else:
        assert info["critic"] == "from the source"
        p2, c2, cfg2 = hamt_conv.import_hamt_checkpoint(out, num_heads=config.num_attention_heads)
        assert_trees_bit_equal(c2, critic)
    assert_trees_bit_equal(p2, params)
    # the config comes back from the shapes; a model without imagination MLP has no tensors for its sizes
    unseen = (("imagination_mlp_hidden",) if model == "duet" and not config.use_imagination else
              ("imagine_feat_size", "mlp_hidden_size") if model == "hamt" and not config.imagine else ())
    assert cfg2 == dataclasses.replace(config, **{k: getattr(cfg2, k) for k in unseen})
    # the file is an original checkpoint load_agent reads back as the same family
    again = load_agent(out, num_heads=config.num_attention_heads)
    assert again.family == family and again.iteration is None and again.source == str(out)
    assert_trees_bit_equal(again.params, params)


@pytest.fixture(scope="module")
def hamt_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("hamt_run")
    written = write_run(d, "hamt", FAMILIES["hamt_imagine"][1], [2, 4, 6], scores={2: 30.0, 4: 70.0})
    return d, written


@pytest.mark.parametrize("which, iteration", [("best", 4), ("latest", 6), ("2", 2), (6, 6)])
def test_which_checkpoint_of_a_run(hamt_run, which, iteration):
    d, written = hamt_run
    agent = load_agent(d, which=which)
    assert agent.iteration == iteration and agent.source == str(d / "checkpoints" / str(iteration))
    assert_trees_bit_equal(agent.params, written[iteration][0])
    assert_trees_bit_equal(agent.critic, written[iteration][1])


def test_absent_iteration_and_bad_which(hamt_run):
    d, _ = hamt_run
    with pytest.raises(CheckpointError, match=f"pass the run workdir: {d} --which 4$"):
        load_agent(d / "checkpoints" / "4")
    with pytest.raises(CheckpointError, match=r"checkpoints: no checkpoint of iteration 5 \(it has \[2, 4, 6\]\)"):
        load_agent(d, which="5")
    with pytest.raises(ConfigError, match="best, latest or an iteration"):
        load_agent(d, which="first")


def test_best_without_scores_says_pass_latest(tmp_path):
    write_run(tmp_path, "duet", FAMILIES["duet"][1], [1])
    with pytest.raises(CheckpointError, match=r"no checkpoint has a validation score \(iterations \[1\].*--which latest"):
        load_agent(tmp_path)
    assert load_agent(tmp_path, which="latest").iteration == 1


def test_sweep_run_needs_a_member(tmp_path):
    import jax
    import jax.numpy as jnp
    import optax

    from imaginejax.train.checkpointing import TrainCheckpoints
    from imaginejax.train.loop import TrainState

    model, config = FAMILIES["duet_imagine"]
    members = [agent_params(model, config, seed)[0] for seed in (10, 11)]
    stacked = jax.tree_util.tree_map(lambda a, b: np.stack([a, b]), *members)  # the leading member axis
    ckpts = TrainCheckpoints(tmp_path / "checkpoints", async_save=False)
    ckpts.save(5, TrainState(jnp.zeros([2], jnp.int32) + 5, stacked, optax.adam(1e-3).init(stacked)),
               {"model": {"model": model, "config": dataclasses.asdict(config)}, "sweep": [[0, 1e-4], [1, 1e-4]],
                "iteration": 5}, metrics=None)
    ckpts.close()
    with pytest.raises(CheckpointError, match="a sweep run of 2 members"):
        load_agent(tmp_path, which="latest")
    agent = load_agent(tmp_path, which="latest", member=1)
    assert agent.iteration == 5 and agent.settings == {}
    assert_trees_bit_equal(agent.params, members[1])
    with pytest.raises(ConfigError, match="members 0..1"):
        load_agent(tmp_path, which="latest", member=2)


def test_orbax_read_only_notes_are_dropped():
    """Reading a run prints none of Orbax's read-only notes; its other warnings pass."""
    import logging

    from imaginejax.train.agent_checkpoint import _ReadOnlyNotes

    keep = _ReadOnlyNotes().filter
    record = lambda msg: logging.LogRecord("absl", logging.WARNING, __file__, 1, msg, None, None)  # noqa: E731
    for note in ("CheckpointManagerOptions.read_only=True, setting save_interval_steps=0.",
                 "Given directory is read only=/x/run/checkpoints",
                 "Metadata file does not exist: /x/run/checkpoints/3/state/_CHECKPOINT_METADATA"):
        assert not keep(record(note)), note
    assert keep(record("Metadata file does not exist: /x/other_file")) and keep(record("something else"))


def test_cli_export_and_converter_import(hamt_run, tmp_path, capsys, caplog):
    """`imaginejax export RUN_DIR` -> `checkpoints_convert import` -> the model folder loads as the run."""
    import logging

    from imaginejax.checkpoints_convert.__main__ import main as convert_main
    from imaginejax.cli import main

    d, written = hamt_run
    out = tmp_path / "latest_dict"
    with caplog.at_level(logging.WARNING):
        assert main(["export", str(d), "--which", "latest", "--out", str(out)]) == 0
    assert not [r.getMessage() for r in caplog.records if "read only" in r.getMessage() or "read_only" in r.getMessage()]
    printed = capsys.readouterr().out
    assert "hamt_imagine (r2r) iteration 6," in printed and "critic 32x24 from the source" in printed
    assert main(["export", str(d), "--out", str(out)]) == 2  # exists, no --overwrite
    assert "exists (use --overwrite" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"num_attention_heads": 2}))  # heads beside the file
    assert convert_main(["import", str(out), "--out", str(tmp_path / "model")]) == 0
    folder = load_agent(tmp_path / "model")
    assert folder.family == "hamt_imagine" and folder.iteration is None
    assert_trees_bit_equal(folder.params, written[6][0])
    assert_trees_bit_equal(folder.critic, written[6][1])
    with pytest.raises(ConfigError, match="run workdir"):
        load_agent(tmp_path / "model", which="latest")
    with pytest.raises(ConfigError, match="records 2 attention heads"):
        load_agent(tmp_path / "model", num_heads=4)


def test_overwrite_replaces_the_whole_model_folder(reference_dir, tmp_path):
    """A model folder re-imported from a checkpoint without critic keeps no stale critic/."""
    from imaginejax.checkpoints_convert.__main__ import main as convert_main

    src = tmp_path / "fx"
    src.mkdir()
    shutil.copy(reference_dir / "duet_tiny" / "config.json", src / "config.json")
    obj = torch.load(reference_dir / "duet_tiny" / "state_dict.pt", weights_only=True)
    torch.save(obj, src / "with_critic.pt")
    torch.save({"vln_bert": obj["vln_bert"]}, src / "no_critic.pt")
    model = tmp_path / "model"
    assert convert_main(["import", str(src / "with_critic.pt"), "--out", str(model)]) == 0
    assert (model / "critic").is_dir()
    assert convert_main(["import", str(src / "no_critic.pt"), "--out", str(model), "--overwrite"]) == 0
    assert not (model / "critic").exists() and load_agent(model).critic is None
    # no temp or old folder left (the import's lock file sits beside the folder it writes)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".imaginejax.lock")) == ["fx", "model"]


def test_original_files_of_the_fixtures(reference_dir):
    duet_agent = load_agent(reference_dir / "duet_tiny" / "state_dict.pt")  # heads from the config.json beside it
    assert (duet_agent.model, duet_agent.family, duet_agent.task, duet_agent.config.num_attention_heads) == ("duet", "duet_imagine", "r2r", 4)
    reverie = load_agent(reference_dir / "duet_tiny" / "state_dict.pt", og_head=reference_dir / "duet_tiny" /
                         "reverie_og_head.pt")
    assert (reverie.family, reverie.task) == ("duet_imagine_reverie", "reverie")
    hamt_agent = load_agent(reference_dir / "hamt_tiny" / "state_dict.pt")
    assert (hamt_agent.family, hamt_agent.task, hamt_agent.config.hidden_size) == ("hamt_imagine", "r2r", 64)
    assert "critic" not in hamt_agent.params and np.shape(hamt_agent.critic["hidden"]["kernel"]) == (64, 512)


def test_hamt_of_another_size_keeps_its_768_critic(reference_dir, tmp_path):
    """The original's Critic is Linear(768, 512) whatever the hidden size: such a critic is kept as the file
    has it (not reshaped, not applied) and exported back bit for bit."""
    raw = torch.load(reference_dir / "hamt_tiny" / "state_dict.pt", weights_only=True)
    gen = torch.Generator().manual_seed(0)
    critic = {"state2value.0.weight": torch.randn(512, 768, generator=gen), "state2value.0.bias": torch.randn(512, generator=gen),
              "state2value.3.weight": torch.randn(1, 512, generator=gen), "state2value.3.bias": torch.randn(1, generator=gen)}
    shutil.copy(reference_dir / "hamt_tiny" / "config.json", tmp_path / "config.json")
    src = tmp_path / "best_val_unseen"
    torch.save({"vln_bert": raw["vln_bert"], "critic": {"epoch": 1, "state_dict": critic, "optimizer": {}}}, src)
    agent = load_agent(src)
    assert agent.config.hidden_size == 64 and agent.config.critic_input_size == 768
    assert np.shape(agent.critic["hidden"]["kernel"]) == (768, 512) and "critic" not in agent.params
    assert np.array_equal(agent.critic["hidden"]["kernel"], critic["state2value.0.weight"].numpy().T)
    out = tmp_path / "exported"
    export_agent(agent, out)
    back = torch.load(out, weights_only=True)
    for k, v in critic.items():
        assert torch.equal(back["critic"]["state_dict"][k], v), k
    for k, v in raw["vln_bert"]["state_dict"].items():
        assert torch.equal(back["vln_bert"]["state_dict"][k], v), k


def test_bad_paths(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint file or folder"):
        load_agent(tmp_path / "absent")
    with pytest.raises(CheckpointError, match="neither a model folder"):
        load_agent(tmp_path)
    (tmp_path / "checkpoints").mkdir()
    with pytest.raises(CheckpointError, match="checkpoints: no complete checkpoint"):
        load_agent(tmp_path)
