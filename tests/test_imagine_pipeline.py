"""The whole imagination chain on real R2R instructions with a tiny offline SDXL and a tiny ViT:
flags -> prompts -> images + manifest (killed and resumed) -> ViT features -> HDF5 store, read back."""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from imaginejax.errors import CheckpointError, ConfigError, DataError
from imaginejax.imagine.generate import (GenerationConfig, build_items, generate_imaginations,
                                         item_seed, parse_shard, read_manifests, shard_items)
from imaginejax.imagine.landmarks import LandmarkFilter
from imaginejax.imagine.prompts import DEFAULT_NEGATIVE, PromptConfig, make_prompt
from imaginejax.imagine.segment import SubInstructions, segment_fgr2r_records

DATA = Path(__file__).parent / "data" / "imagine"
CFG = GenerationConfig(steps=2, guidance=5.0, height=64, width=64, batch_size=3, device="cpu")


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import torch
    from transformers import ViTConfig, ViTModel

    from imaginejax.imagine.generate import load_pipeline
    from imaginejax.imagine.testing import save_tiny_sdxl

    root = tmp_path_factory.mktemp("imagine")
    model_dir = save_tiny_sdxl(root / "tiny-sdxl")
    torch.manual_seed(0)
    vit = ViTModel(ViTConfig(image_size=32, patch_size=16, hidden_size=768, num_hidden_layers=1,
                             num_attention_heads=12, intermediate_size=64, layer_norm_eps=1e-6),
                   add_pooling_layer=False).eval()
    vit.save_pretrained(root / "tiny-vit")
    records = json.loads((DATA / "fgr2r_val_seen_first100.json").read_text())[:2]  # 6 real instructions
    fgr2r = root / "fgr2r.json"
    fgr2r.write_text(json.dumps(records))
    segs = segment_fgr2r_records(records)
    flags = LandmarkFilter().flag_segmentations(segs)
    return {"root": root, "model_dir": model_dir, "vit": vit, "vit_dir": root / "tiny-vit", "fgr2r": fgr2r,
            "segs": segs, "flags": flags, "pipe": load_pipeline(model_dir, device="cpu")}


def test_prompts():
    assert make_prompt("walk past the pool table") == ("walk past the pool table, indoor, house, realistic, real estate",
                                                       DEFAULT_NEGATIVE)
    assert DEFAULT_NEGATIVE == "outdoor, text, humans, man, woman, boy, girl, collage"
    cfg = PromptConfig(positive="", negative="blurry", template="a photo of {text}, {positive}")
    assert make_prompt("  the  kitchen ", cfg) == ("a photo of the kitchen", "blurry")
    with pytest.raises(ConfigError, match="placeholder"):
        PromptConfig(template="no text here")
    with pytest.raises(ConfigError, match="empty sub-instruction"):
        make_prompt("  ")


def test_items_seeds_and_shards(world):
    items = build_items(world["segs"], world["flags"])
    n_true = sum(f == "True" for v in world["flags"].values() for f in v)
    assert len(items) == n_true > 5
    assert [it.key for it in items] == [(s.instr_id, k) for s in world["segs"] for k, f in enumerate(world["flags"][s.instr_id]) if f == "True"]
    assert items[0].seed == item_seed(items[0].instr_id, items[0].index) != item_seed(items[0].instr_id, items[0].index, 1)
    assert len({it.seed for it in items}) == len(items)
    parts = [shard_items(items, (i, 3)) for i in range(3)]
    assert sorted(it.key for p in parts for it in p) == sorted(it.key for it in items)
    assert parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ConfigError, match="--shard"):
            parse_shard(bad)


def test_generate_kill_resume_encode_store(world, capsys):
    from imaginejax.cli import main
    from imaginejax.imagine.encode import (PreprocessConfig, ViTEncoder, load_vit_weights, preprocess_image,
                                           read_imagination_store)

    out = world["root"] / "run"
    items = build_items(world["segs"], world["flags"])
    k = 4

    def die_after_k(rec, _n=[0]):
        _n[0] += 1
        if _n[0] == k:
            raise Killed()

    with pytest.raises(Killed):
        generate_imaginations(items, out, model_dir=world["model_dir"], config=CFG, pipeline=world["pipe"],
                              progress=False, after_image=die_after_k)
    manifest = out / "manifest.shard0of1.jsonl"
    assert len(manifest.read_text().splitlines()) == k
    # what a harder kill leaves behind: a torn manifest line and a half-written temporary image
    with open(manifest, "a") as f:
        f.write('{"instr_id": "5593_1", "ind')
    orphan = out / "images" / items[-1].instr_id / f".{items[-1].index:02d}.png.tmp-12345"
    orphan.parent.mkdir(parents=True, exist_ok=True)
    orphan.write_bytes(b"\x89PNG half")

    summary = generate_imaginations(items, out, model_dir=world["model_dir"], config=CFG, pipeline=world["pipe"],
                                    progress=True)
    assert summary["skipped"] == k and summary["generated"] == len(items) - k
    assert not orphan.exists()
    lines = manifest.read_text().splitlines()
    assert len(lines) == len(items)
    recs = [json.loads(line) for line in lines]
    assert sorted((r["instr_id"], r["index"]) for r in recs) == sorted(it.key for it in items)  # no duplicates
    for r in recs:
        data = (out / r["image"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == r["sha256"] and len(data) == r["bytes"]
        assert r["steps"] == 2 and r["guidance"] == 5.0 and r["dtype"] == "float32" and r["model_id"] == "tiny-sdxl" and len(r["model_sha256"]) == 64
        assert r["prompt"].endswith("indoor, house, realistic, real estate") and r["negative"] == DEFAULT_NEGATIVE
    pngs = sorted(p.relative_to(out).as_posix() for p in (out / "images").rglob("*") if p.is_file())
    assert pngs == sorted(r["image"] for r in recs)

    # resuming a finished run makes nothing; the CLI sees the same items (filter run inside)
    assert main(["imagine", "generate", "--fgr2r", str(world["fgr2r"]), "--model-dir", str(world["model_dir"]),
                 "--out", str(out), "--steps", "2", "--height", "64", "--width", "64", "--device", "cpu",
                 "--no-progress", "--verify"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["generated"] == 0
    # a lost image is made again; its new manifest line supersedes the old one
    lost = out / items[1].image_relpath
    lost.unlink()
    again = generate_imaginations(items, out, model_dir=world["model_dir"], config=CFG, pipeline=world["pipe"],
                                  progress=False)
    assert again["generated"] == 1 and lost.is_file()
    final = read_manifests(out)
    assert len(final) == len(items)
    for r in final.values():
        assert hashlib.sha256((out / r["image"]).read_bytes()).hexdigest() == r["sha256"]
    # other settings on the same folder are refused
    with pytest.raises(ConfigError, match="other settings"):
        generate_imaginations(items, out, model_dir=world["model_dir"], config=GenerationConfig(
            steps=3, height=64, width=64, device="cpu"), pipeline=world["pipe"], progress=False)

    # encode -> store via the CLI, then read it back the way the training loaders do
    flags_path = world["root"] / "flags.json"
    flags_path.write_text(json.dumps(world["flags"]))
    store = world["root"] / "imagine_val_seen.hdf5"
    assert main(["imagine", "encode", "--images", str(out), "--flags", str(flags_path), "--vit", str(world["vit_dir"]),
                 "--out", str(store), "--batch-size", "4"]) == 0
    feats = read_imagination_store(store)
    expected_keys = {i for i, f in world["flags"].items() if "True" in f}
    assert set(feats) == expected_keys
    for instr_id in expected_keys:
        assert feats[instr_id].shape == (world["flags"][instr_id].count("True"), 768)
    # the training data path reads the store back (imaginejax.data.features)
    from imaginejax.data.features import ImaginationStore, imagination_arrays
    ids = sorted(world["flags"])
    bool_flags = [[f == "True" for f in world["flags"][i]] for i in ids]
    with ImaginationStore(store, feat_dim=768) as db:
        got = [db.get(i, sum(fl)) for i, fl in zip(ids, bool_flags)]
    arrays, masks = imagination_arrays(bool_flags, got)
    assert masks.tolist() == [fl + [False] * (arrays.shape[1] - len(fl)) for fl in bool_flags]
    for b, i in enumerate(ids):
        assert np.array_equal(arrays[b][masks[b]], feats.get(i, np.zeros((0, 768), np.float32)))
    # row j of a key is the j-th "True" sub-instruction's image
    first = items[0]
    params, vcfg = load_vit_weights(world["vit_dir"])
    enc = ViTEncoder(params, vcfg, batch_size=1, preprocess=PreprocessConfig(size=32))
    row = enc.encode_arrays(preprocess_image(out / first.image_relpath, PreprocessConfig(size=32))[None])[0]
    assert np.abs(feats[first.instr_id][0] - row).max() < 1e-5
    # and it is the transformers ViT's CLS token on the same pixels
    import torch
    px = torch.from_numpy(preprocess_image(out / first.image_relpath, PreprocessConfig(size=32))[None]).permute(0, 3, 1, 2)
    with torch.no_grad():
        ref = world["vit"](pixel_values=px).last_hidden_state[0, 0].numpy()
    assert np.abs(row - ref).max() < 1e-4

    # a changed image is caught by its manifest hash
    (out / first.image_relpath).write_bytes(b"not a png")
    capsys.readouterr()
    assert main(["imagine", "encode", "--images", str(out), "--flags", str(flags_path), "--vit", str(world["vit_dir"]),
                 "--out", str(world["root"] / "bad.hdf5")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and err.endswith("does not match its manifest sha256") and "\n" not in err
    assert not (world["root"] / "bad.hdf5").exists()


def test_bad_inputs(world, tmp_path):
    from imaginejax.imagine.encode import (PreprocessConfig, ViTEncoder, build_imagination_store, load_vit_weights,
                                           preprocess_image)
    from imaginejax.imagine.generate import load_pipeline

    with pytest.raises(ConfigError, match="model directory .*nope does not exist"):
        load_pipeline(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no model_index.json"):
        load_pipeline(tmp_path / "empty")
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n garbage")
    with pytest.raises(DataError, match="broken.png: not a readable image"):
        preprocess_image(bad)
    with pytest.raises(DataError, match="cannot read image"):
        preprocess_image(tmp_path / "missing.png")
    empty = SubInstructions("77_0", "Go.", ["[CLS]", "go", ".", "[SEP]"], [], [])
    with pytest.raises(DataError, match="instruction 77_0 has no sub-instructions"):
        build_items([empty], None)
    seg = world["segs"][0]
    with pytest.raises(DataError, match=f"flags.json: instruction {seg.instr_id} has 1 flags but 3"):
        build_items([seg], {seg.instr_id: ["True"]}, flags_source="flags.json")
    with pytest.raises(DataError, match="no flags for instruction"):
        build_items([seg], {}, flags_source="flags.json")
    # a store cannot be built from an output folder that lacks images
    params, vcfg = load_vit_weights(world["vit_dir"])
    enc = ViTEncoder(params, vcfg, batch_size=2, preprocess=PreprocessConfig(size=32))
    with pytest.raises(DataError, match="have no finished image"):
        build_imagination_store(tmp_path, {"5593_0": ["True"]}, tmp_path / "s.hdf5", enc)
    # manifests: a corrupt line, and two shards disagreeing about an image
    mdir = tmp_path / "m"
    mdir.mkdir()
    rec = {"instr_id": "1_0", "index": 0, "image": "images/1_0/00.png", "sha256": "a" * 64}
    (mdir / "manifest.shard0of2.jsonl").write_text(json.dumps(rec) + "\nnot json\n")
    with pytest.raises(DataError, match=r"manifest.shard0of2.jsonl: line 2 is not a manifest record"):
        read_manifests(mdir)
    (mdir / "manifest.shard0of2.jsonl").write_text(json.dumps(rec) + "\n")
    (mdir / "manifest.shard1of2.jsonl").write_text(json.dumps(dict(rec, sha256="b" * 64)) + "\n")
    with pytest.raises(DataError, match="1_0 sub-instruction 0 with different images"):
        read_manifests(mdir)
    with pytest.raises(CheckpointError, match="ViT weights .* do not exist"):
        load_vit_weights(tmp_path / "nothing.safetensors")
