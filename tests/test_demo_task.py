"""The main job's DUET task on the bundled sample world: imagination modes and evaluation."""
import dataclasses

import jax
import numpy as np
import pytest

from imaginejax.agents import duet_agent as A
from imaginejax.data.sample_world import load_sample_world
from imaginejax.errors import ConfigError, DataError
from imaginejax.models import duet
from imaginejax.train import wiring
from imaginejax.train.configs import get_experiment
from imaginejax.train.duet_task import DuetTask, goal_only, tiny_model_config, wrong_imaginations


@pytest.fixture(scope="module")
def task():
    world = load_sample_world()
    cfg = tiny_model_config(world.feat_dim)
    return DuetTask.from_sample_world(world, cfg, A.AgentConfig(n_max=48), splits=("train", "val_unseen"))


def test_wrong_imaginations_are_a_seeded_derangement(task):
    eps, feats = task.episodes["val_unseen"], task.imaginations["val_unseen"]
    wrong = wrong_imaginations(eps, feats, seed=0)
    assert wrong_imaginations(eps, feats, seed=0).keys() == wrong.keys()
    with_imag = [e.instr_id for e in eps if any(e.imagine_flags)]
    changed = 0
    for iid in with_imag:
        assert wrong[iid].shape == feats[iid].shape            # own count of rows kept
        changed += not np.array_equal(wrong[iid], feats[iid])
    assert changed == len(with_imag)                          # nobody keeps their own imaginations
    other = wrong_imaginations(eps, feats, seed=1)
    assert any(not np.array_equal(other[i], wrong[i]) for i in with_imag)
    with pytest.raises(ConfigError):
        wrong_imaginations(eps[:1], feats, seed=0)


def test_goal_only_keeps_the_last_true_sub_instruction(task):
    eps, feats = task.episodes["val_unseen"], task.imaginations["val_unseen"]
    new_eps, new_feats = goal_only(eps, feats)
    for old, new in zip(eps, new_eps):
        if any(old.imagine_flags):
            last = max(i for i, f in enumerate(old.imagine_flags) if f)
            assert [i for i, f in enumerate(new.imagine_flags) if f] == [last]
            np.testing.assert_array_equal(new_feats[old.instr_id], feats[old.instr_id][-1:])
        else:
            assert not any(new.imagine_flags)


def test_batches_per_mode(task):
    normal = task.make_batch(task.episodes["train"][:8], task.imaginations["train"], "train")[0]
    assert normal.imagine_masks.any() and normal.np_token_counts.sum() > 0
    data = task.batches("train", "none")
    none = data.batch(0, 1)
    assert not none.imagine_masks.any() and none.np_token_counts.sum() == 0
    assert none.txt_ids.shape == normal.txt_ids.shape              # one text bucket: one compiled program
    with pytest.raises(ConfigError, match="imaginations"):
        task.batches("train", "sometimes")


def test_out_of_vocabulary_ids_are_refused(task):
    small = dataclasses.replace(task.model_config, vocab_size=1000)
    batch = task.make_batch(task.episodes["train"][:2], None, "train")[0]
    with pytest.raises(DataError, match="vocabulary"):
        A.check_token_ids(batch, small)


@pytest.mark.slow
def test_evaluation_in_every_mode(task, monkeypatch):
    params = duet.init_duet(jax.random.PRNGKey(0), task.model_config)
    eps = task.episodes["val_unseen"]
    graphs = task.evaluators["val_unseen"].graphs
    by_id = {e.instr_id: e for e in eps}
    # the records each evaluation scored, taken from its own predict call (one argmax pass per mode, not a
    # second one to get the same records)
    calls = []
    real_predict = DuetTask.predict

    def predict(self, *args, **kwargs):
        calls.append((args, kwargs, real_predict(self, *args, **kwargs)))
        return calls[-1][2]

    monkeypatch.setattr(DuetTask, "predict", predict)
    for mode in ("normal", "none", "null", "wrong", "goal"):
        calls.clear()
        summary = task.evaluate(params, "val_unseen", mode)
        ((args, kwargs, recs),) = calls            # one pass, of this split in this mode, on one device
        assert args[0] is params and args[1:] == ("val_unseen", mode) and kwargs.get("mesh") is None, (args[1:], kwargs)
        # SR and the path length recomputed here from the graphs: success = stopping within 3 m of the goal
        final = [(by_id[r["instr_id"]], r["trajectory"][-1][-1]) for r in recs]
        sr = 100.0 * np.mean([graphs[e.scan].distance(vp, e.path[-1]) < 3.0 for e, vp in final])
        walked = [[vp for step in r["trajectory"] for vp in step] for r in recs]
        lengths = np.mean([sum(graphs[by_id[r["instr_id"]].scan].distance(a, b) for a, b in zip(w, w[1:]))
                           for r, w in zip(recs, walked)])
        assert summary["sr"] == pytest.approx(sr, abs=1e-9) and summary["lengths"] == pytest.approx(lengths, rel=1e-9), mode
    # every episode is predicted exactly once, and every step of a trajectory is a list of viewpoints
    assert sorted(r["instr_id"] for r in recs) == sorted(e.instr_id for e in eps)
    assert all(r["trajectory"] and all(isinstance(step, list) and step for step in r["trajectory"]) for r in recs)
    # a validation on the first 5 episodes (settings.eval_episodes) = the full pass's records of those 5
    first = {e.instr_id for e in eps[:5]}
    assert task.evaluate(params, "val_unseen", "null", limit=5) == task.score(
        [r for r in recs if r["instr_id"] in first], "val_unseen", "null", require_all=False)[0]


def test_first_episodes_and_a_partial_score(task):
    """first_episodes cuts one split (file order), the others kept; a partial score needs require_all=False."""
    from imaginejax.train.evaluation import first_episodes

    eps = task.episodes["val_unseen"]
    cut = first_episodes(task, "val_unseen", 3)
    assert cut.episodes["val_unseen"] == eps[:3] and cut.episodes["train"] is task.episodes["train"]
    assert task.episodes["val_unseen"] is eps and first_episodes(task, "val_unseen", None) is task
    assert first_episodes(task, "val_unseen", 10**6).episodes["val_unseen"] == eps
    for bad in (0, -1, True, 2.5):
        with pytest.raises(ConfigError, match="eval_episodes"):
            first_episodes(task, "val_unseen", bad)
    with pytest.raises(ConfigError, match="not loaded"):
        first_episodes(task, "test", 3)
    gt = [{"instr_id": e.instr_id, "trajectory": [[vp] for vp in e.path]} for e in eps[:3]]
    assert task.score(gt, "val_unseen", require_all=False)[0]["sr"] == 100.0
    with pytest.raises(DataError, match="trajectories not provided"):
        task.score(gt, "val_unseen")


def test_paper_config_wiring_on_a_data_dir_with_the_official_layout():
    """duet_imagine_r2r's setup on the sample world, which is laid out like the public data."""
    from imaginejax.train.demo import bundled_base_checkpoint

    world = load_sample_world()
    root = world.root
    exp = get_experiment("duet_imagine_r2r", [
        f"settings.data_dir={root}", f"settings.view_features={world.view_features_path}",
        f"settings.imagination_dir={root / 'features'}", "settings.imagination_pattern=imaginations_{split}.hdf5",
        f"settings.noun_phrase_dir={root / 'noun_phrases'}", "settings.noun_phrase_pattern=noun_phrases_{split}.json",
        f"settings.init_checkpoint={bundled_base_checkpoint()}", "settings.num_heads=4",
        "settings.splits=('train','val_unseen')", "iters=10"])
    setup = wiring.setup(exp)
    assert setup.init_params["imagination_mlp"]["fc1"]["kernel"].shape == (64, 512)  # the paper MLP
    batch = setup.data.batch(0, 1)
    assert batch.txt_ids.shape[0] == 8 and batch.imagine_masks.any()
    # settings.teacher_plan: the DAgger teacher runs the train split's plan (at most its longest path)
    task = setup.loss_fn.__self__
    plan = task.compile_config.teacher_map_widths
    assert plan == A.teacher_map_widths(task.world, task.episodes["train"], task.agent_config.max_action_len)
    assert len(plan) == max(len(e.path) for e in task.episodes["train"]) < task.agent_config.max_action_len
    with pytest.raises(ConfigError, match="R2R tasks only"):
        dataclasses.replace(task, task="reverie").with_teacher_plan()
    missing = get_experiment("duet_imagine_r2r")
    with pytest.raises(ConfigError, match="data_dir"):
        wiring.setup(missing)
