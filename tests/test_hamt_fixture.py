"""hamt_tiny parity: every recorded call of every run, through the converted checkpoint."""
import collections
import json
import shutil

import numpy as np
import pytest

from imaginejax.checkpoints_convert.compare import ATOL
from imaginejax.checkpoints_convert.hamt import import_hamt_checkpoint
from imaginejax.checkpoints_convert.hamt_fixture import is_hamt_fixture, replay_hamt_fixture
from imaginejax.errors import DataError
from imaginejax.models import hamt


@pytest.fixture(scope="module")
def fixture_dir(reference_dir):
    return reference_dir / "hamt_tiny"


@pytest.fixture(scope="module")
def arrays(fixture_dir):
    with np.load(fixture_dir / "inputs_outputs.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def results(fixture_dir):
    return replay_hamt_fixture(fixture_dir)


@pytest.fixture(scope="module")
def converted(fixture_dir):
    return import_hamt_checkpoint(fixture_dir / "state_dict.pt")


def _kind(name):
    parts = name.split("/")
    if len(parts) >= 4:
        return parts[1].split("_", 1)[1] + "/" + parts[-1]
    return parts[-1]


def test_every_recorded_output_is_compared(results, arrays, fixture_dir):
    recorded = {k for k in arrays if len(k.split("/")) >= 4 and k.split("/")[2] in ("out", "navcmt_out", "hook")}
    compared = {r.name for r in results}
    assert recorded <= compared
    # every call of every run listed in config.json was replayed
    runs = json.loads((fixture_dir / "config.json").read_text())["runs"]
    calls = {"/".join(k.split("/")[:2]) for k in compared if len(k.split("/")) >= 4}
    assert calls == {c for run in runs.values() for c in run["calls"]}
    # run-level losses: IL for the 3 teacher runs, cosine for the 4 imagination runs, total for 4
    extra = compared - recorded
    assert sorted(k.split("/", 1)[1] for k in extra if "IL_loss" in k) == ["logs/IL_loss"] * 3
    assert len([k for k in extra if "contrastive_loss" in k]) == 4
    assert len([k for k in extra if k.endswith("total_loss")]) == 4
    assert "rl/logs/entropy" in extra


def test_parity_every_call(results):
    worst = collections.defaultdict(float)
    for r in results:
        worst[_kind(r.name)] = max(worst[_kind(r.name)], r.max_abs_diff)
    failing = [r.line() for r in results if not r.ok]
    assert not failing, "\n".join(failing)
    for kind in ("language/txt_embeds", "visual/act_logits", "visual/states", "history/hist_embeds",
                 "history/pano_encoder", "critic/value", "align_with_contrastive_loss/loss",
                 "align_with_contrastive_loss/aligned_imagine_embeds", "imagine/imagine_embeds",
                 "visual/x_layer_lang_1", "visual/x_layer_visn_1"):
        assert kind in worst and worst[kind] <= ATOL


def test_act_logits_inf_pattern_exact(results, arrays, fixture_dir):
    runs = json.loads((fixture_dir / "config.json").read_text())["runs"]
    n_visual = sum(c.endswith("_visual") for run in runs.values() for c in run["calls"])
    logits = [r for r in results if r.name.endswith("/out/act_logits")]
    assert len(logits) == sum(1 for k in arrays if k.endswith("/out/act_logits")) == n_visual == 23
    assert all(r.pattern_ok for r in logits)
    assert any(np.isneginf(arrays[r.name]).any() for r in logits)


def test_unpadded_visual_step_equals_padded(converted, arrays):
    """The replay pads visual steps; the exact recorded shapes give the same outputs."""
    params, _, config = converted
    p = "tf/08_visual/in/"
    args = [arrays[p + k] for k in ("txt_embeds", "txt_masks", "hist_embeds", "hist_lens", "ob_img_feats",
                                    "ob_ang_feats", "ob_nav_types", "ob_masks", "imagine_embeds", "imagine_masks")]
    out = hamt.navigate(params, *args, config=config)
    ref = arrays["tf/08_visual/out/act_logits"]
    ours = np.asarray(out["act_logits"])
    assert np.array_equal(np.isneginf(ours), np.isneginf(ref))
    finite = np.isfinite(ref)
    assert np.max(np.abs(ours[finite] - ref[finite])) <= ATOL
    assert np.max(np.abs(np.asarray(out["ob_embeds"]) - arrays["tf/08_visual/navcmt_out/ob_embeds"])) <= ATOL


def test_is_hamt_fixture(fixture_dir, reference_dir, tmp_path):
    assert is_hamt_fixture(fixture_dir)
    assert not is_hamt_fixture(reference_dir / "duet_tiny")
    assert not is_hamt_fixture(tmp_path)


def test_unknown_recorded_output_is_an_error(fixture_dir, arrays, tmp_path):
    """A recorded array the replay does not reproduce must not pass silently."""
    d = tmp_path / "fx"
    d.mkdir()
    for f in ("config.json", "state_dict.pt"):
        shutil.copy(fixture_dir / f, d / f)
    cfg = json.loads((fixture_dir / "config.json").read_text())
    cfg["runs"] = {"tf_base": cfg["runs"]["tf_base"]}
    (d / "config.json").write_text(json.dumps(cfg))
    subset = {k: v for k, v in arrays.items() if k.startswith("tf_base/")}
    subset["tf_base/01_history/hook/mystery"] = np.zeros(3, np.float32)
    np.savez(d / "inputs_outputs.npz", **subset)
    with pytest.raises(DataError, match="mystery"):
        replay_hamt_fixture(d)
