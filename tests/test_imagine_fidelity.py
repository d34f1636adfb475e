"""`imaginejax imagine fidelity` on real R2R instructions imagined by the tiny offline SDXL of the pipeline
tests, with a tiny random-weight OWLv2 (imaginejax.imagine.testing): every imagination reported once (the
ones without an image with their reason), the scores the detector's own, the rates the fraction of the
records, the threshold, a --limit run + a killed run + a torn record resumed to the same report byte for
byte as one run, the noun-phrase file and query template, and bad input as one `error:` line."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from imaginejax.cli import build_parser, main
from imaginejax.imagine import fidelity
from imaginejax.imagine.landmarks import LandmarkFilter
from imaginejax.imagine.segment import segment_fgr2r_records
from imaginejax.data.segmentation import phrase_text

DATA = Path(__file__).parent / "data" / "imagine"


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from imaginejax.imagine.generate import Manifest, read_manifests
    from imaginejax.imagine.testing import save_tiny_owlv2, save_tiny_sdxl

    root = tmp_path_factory.mktemp("fidelity")
    records = json.loads((DATA / "fgr2r_val_seen_first100.json").read_text())[:2]   # 6 real instructions
    fgr2r = root / "fgr2r.json"
    fgr2r.write_text(json.dumps(records))
    segs = {s.instr_id: s for s in segment_fgr2r_records(records)}
    filt = LandmarkFilter()
    flags = filt.flag_segmentations(list(segs.values()))
    all_flags = root / "all_flags.json"
    all_flags.write_text(json.dumps(flags))
    # the 15 imaginations in one pipeline call
    assert main(["imagine", "generate", "--fgr2r", str(fgr2r), "--flags", str(all_flags), "--model-dir",
                 str(save_tiny_sdxl(root / "tiny-sdxl")), "--out", str(root / "imag"), "--steps", "2", "--height",
                 "64", "--width", "64", "--device", "cpu", "--batch-size", "16", "--no-progress"]) == 0
    imagined = [(i, k) for i, v in flags.items() for k, f in enumerate(v) if f == "True"]
    assert len(imagined) == 15 and sorted(read_manifests(root / "imag")) == sorted(imagined)
    # two imaginations never made (no manifest record, no file), one made and then lost (record, no file)
    manifest = Manifest(root / "imag").path
    never, lost = [imagined[1], imagined[8]], imagined[5]
    lines = [ln for ln in manifest.read_text().splitlines() if tuple(json.loads(ln)[k] for k in ("instr_id", "index"))
             not in never]
    manifest.write_text("\n".join(lines) + "\n")
    for iid, k in never + [lost]:
        (root / "imag" / "images" / iid / f"{k:02d}.png").unlink()
    # two splits: the first path's instructions, the second's
    first = {i: v for i, v in flags.items() if i.startswith(f"{records[0]['path_id']}_")}
    second = {i: v for i, v in flags.items() if i not in first}
    assert len(first) == len(second) == 3
    (root / "generated_flags_val_seen.json").write_text(json.dumps(first))
    (root / "second.json").write_text(json.dumps(second))
    phrases = {i: [list(dict.fromkeys(phrase_text(s.tokens, sp) for sp in spans))
                   for spans in filt.noun_phrase_spans(s)] for i, s in segs.items()}
    return {"root": root, "fgr2r": fgr2r, "segs": segs, "flags": flags, "first": first, "second": second,
            "imagined": imagined, "never": never, "lost": lost, "phrases": phrases,
            "detector": save_tiny_owlv2(root / "tiny-owlv2")}


def argv(world, out, *extra, flags=None):
    r = world["root"]
    flags = flags or ["--flags", str(r / "generated_flags_val_seen.json"), "--flags", f"part2={r / 'second.json'}"]
    return ["imagine", "fidelity", "--images", str(r / "imag"), "--fgr2r", str(world["fgr2r"]), *flags,
            "--detector", str(world["detector"]), "--out", str(out), "--no-progress", *extra]


@pytest.fixture(scope="module")
def one_shot(world):
    """The whole folder in one run, batches of 2."""
    out = world["root"] / "one_shot" / "report.json"
    assert main(argv(world, out, "--batch-size", "2")) == 0
    return out


def _records(out):
    return [json.loads(line) for line in fidelity.records_path(out).read_text().splitlines()]


def test_every_imagination_reported_once_with_the_detectors_scores(world, one_shot):
    import torch
    from PIL import Image
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    report = json.loads(one_shot.read_text())
    entries = report["imaginations"]
    assert [(e["instr_id"], e["index"]) for e in entries] == world["imagined"]        # every 'True' flag, once
    assert [e["split"] for e in entries] == ["val_seen" if e["instr_id"] in world["first"] else "part2"
                                             for e in entries]
    status = {(e["instr_id"], e["index"]): e["status"] for e in entries}
    assert {k for k, s in status.items() if s == "no_image"} == set(world["never"])
    assert {k for k, s in status.items() if s == "image_file_missing"} == {world["lost"]}
    assert sum(s == "scored" for s in status.values()) == 12 and report["complete"] is True
    for e in entries:
        assert e["noun_phrases"] == world["phrases"][e["instr_id"]][e["index"]]
        assert e["sub_instruction"] == world["segs"][e["instr_id"]].sub_instructions[e["index"]]
        if e["status"] != "scored":
            assert e["reason"] == fidelity.REASONS[e["status"]].format(image=e["image"])
            assert "score" not in e and "present" not in e
            continue
        assert e["queries"] == e["noun_phrases"] and len(e["scores"]) == len(e["queries"]) >= 1
        best = int(np.argmax(e["scores"]))
        assert (e["best_phrase"], e["score"]) == (e["noun_phrases"][best], max(e["scores"]))
        assert e["present"] is (e["score"] >= 0.1)
        x0, y0, x1, y1 = e["box"]
        assert 0 <= x0 <= x1 <= 64 and 0 <= y0 <= y1 <= 64
    missing = next(e for e in entries if (e["instr_id"], e["index"]) == world["lost"])
    assert missing["image"] == f"images/{world['lost'][0]}/{world['lost'][1]:02d}.png"
    assert missing["reason"].startswith("image file missing: its manifest records images/")

    # one record per scored imagination, and the first batch's scores are the raw model's on that batch
    recs = _records(one_shot)
    scored = [e for e in entries if e["status"] == "scored"]
    assert [(r["instr_id"], r["index"]) for r in recs] == [(e["instr_id"], e["index"]) for e in scored]
    model = Owlv2ForObjectDetection.from_pretrained(world["detector"], local_files_only=True).eval()
    processor = Owlv2Processor.from_pretrained(world["detector"], local_files_only=True)
    batch = scored[:2]
    images = [Image.open(world["root"] / "imag" / e["image"]).convert("RGB") for e in batch]
    inputs = processor(text=[e["queries"] for e in batch], images=images, return_tensors="pt")
    with torch.no_grad():
        probs = torch.sigmoid(model(**inputs).logits).amax(1)
    for b, e in enumerate(batch):
        assert e["scores"] == probs[b, :len(e["queries"])].tolist()

    # a phrase's score does not depend on the other phrases asked with it (why OWLv2: the module docstring)
    detector = fidelity.OwlDetector(world["detector"], device="cpu")
    alone = detector.score(images, [[e["queries"][0]] for e in batch])
    crowded = detector.score(images, [[e["queries"][0], "a red lamp", "the stairs"] for e in batch])
    assert [a[0][0] for a in alone] == [c[0][0] for c in crowded] == [r["scores"][0] for r in recs[:2]]
    assert [a[1][0] for a in alone] == [c[1][0] for c in crowded] == [r["boxes"][0] for r in recs[:2]]

    # the rates are the fraction of the records, per split and overall
    for name, c in list(report["splits"].items()) + [("all", report["overall"])]:
        mine = [e for e in entries if name == "all" or e["split"] == name]
        s = [e for e in mine if e["status"] == "scored"]
        assert c["imaginations"] == len(mine) and c["scored"] == len(s)
        assert c["detected"] == sum(e["present"] for e in s)
        assert c["rate"] == 100.0 * c["detected"] / c["scored"]
        assert c["no_image"] + c["image_file_missing"] + c["no_noun_phrase"] + c["pending"] + c["scored"] == len(mine)
    assert report["splits"]["val_seen"]["sub_instructions"] == sum(map(len, world["first"].values()))
    assert report["overall"]["sub_instructions"] == 18 and report["overall"]["imaginations"] == 15
    assert list(report["splits"]) == ["val_seen", "part2"]
    assert report["splits"]["part2"]["flags"] == str(world["root"] / "second.json")


def test_threshold_reuses_the_records(world, one_shot, tmp_path, capsys):
    out = tmp_path / "report.json"
    shutil.copy(fidelity.records_path(one_shot), fidelity.records_path(out))
    scores = sorted(r["score"] for r in json.loads(one_shot.read_text())["imaginations"] if r["status"] == "scored")
    middle = scores[len(scores) // 2]
    for threshold, want in ((0.0, len(scores)), (float(np.nextafter(scores[-1], 2.0)), 0),
                            (middle, sum(s >= middle for s in scores)), (scores[-1], 1)):
        capsys.readouterr()
        assert main(argv(world, out, "--threshold", repr(threshold))) == 0
        assert "0 scored now, 12 from" in capsys.readouterr().out          # nothing scored again
        report = json.loads(out.read_text())
        assert report["threshold"] == threshold and report["overall"]["detected"] == want
        assert report["overall"]["rate"] == 100.0 * want / 12
        for e in report["imaginations"]:
            if e["status"] == "scored":
                assert e["present"] is (e["score"] >= threshold)
    assert 0 < sum(s >= middle for s in scores) < len(scores)


def test_limit_kill_and_torn_record_resume_to_the_same_report(world, one_shot, tmp_path, capsys):
    out = tmp_path / "report.json"
    assert main(argv(world, out, "--batch-size", "2", "--limit", "3")) == 0
    partial = json.loads(out.read_text())
    assert partial["complete"] is False and partial["overall"]["scored"] == 3
    c = partial["overall"]
    assert c["pending"] == 9 and c["rate"] == 100.0 * c["detected"] / 3
    pending = [e["reason"] for e in partial["imaginations"] if e["status"] == "pending"]
    assert pending == [fidelity.REASONS["pending"]] * 9
    assert len(_records(out)) == 3

    n = [0]

    def die_after_two(rec):
        n[0] += 1
        if n[0] == 2:
            raise Killed()

    with pytest.raises(Killed):
        fidelity.run(build_parser().parse_args(argv(world, out, "--batch-size", "2")), after_record=die_after_two)
    assert len(_records(out)) == 5
    with open(fidelity.records_path(out), "a") as f:
        f.write('{"instr_id": "5593_1", "ind')                     # a kill during the append
    orphans = [tmp_path / ".report.json.12345.0123abcd.tmp", tmp_path / ".report.records.jsonl.12345.0123abcd.tmp"]
    for p in orphans:                                               # a kill during an atomic write
        p.write_text("{half")
    keep = tmp_path / ".other.json.12345.0123abcd.tmp"
    keep.write_text("not ours")
    capsys.readouterr()
    assert main(argv(world, out, "--batch-size", "2", "--workers", "3")) == 0    # threads: the same pixels
    assert "7 scored now, 5 from" in capsys.readouterr().out
    assert out.read_bytes() == one_shot.read_bytes()
    assert not any(p.exists() for p in orphans) and keep.exists()
    assert _records(out) == _records(one_shot)                         # torn line dropped, nothing twice


def test_noun_phrase_file_and_query_template(world, one_shot, tmp_path):
    filt = LandmarkFilter()
    rows = [{"instruction_id": i, "instr_segmentation_indices": [list(sp) for sp in s.spans],
             "noun_phrase_indices": filt.noun_phrase_spans(s)} for i, s in world["segs"].items()]
    blank = next(e for e in json.loads(one_shot.read_text())["imaginations"] if e["status"] == "scored")
    rows[list(world["segs"]).index(blank["instr_id"])]["noun_phrase_indices"][blank["index"]] = []
    nps = tmp_path / "noun_phrases.json"
    nps.write_text(json.dumps(rows))
    out = tmp_path / "report.json"
    assert main(argv(world, out, "--noun-phrases", str(nps), "--query-template", "a photo of {phrase}")) == 0
    report = json.loads(out.read_text())
    assert report["noun_phrases"] == [str(nps)] and report["query_template"] == "a photo of {phrase}"
    by_key = {(e["instr_id"], e["index"]): e for e in report["imaginations"]}
    gone = by_key.pop((blank["instr_id"], blank["index"]))
    assert gone["status"] == "no_noun_phrase" and gone["noun_phrases"] == [] and "score" not in gone
    assert report["overall"]["no_noun_phrase"] == 1 and report["overall"]["scored"] == 11
    for (iid, k), e in by_key.items():
        assert e["noun_phrases"] == world["phrases"][iid][k]
        if e["status"] == "scored":
            assert e["queries"] == [f"a photo of {p}" for p in e["noun_phrases"]]


def _fails(capsys, args, says, out):
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    assert all(s in err for s in ([says] if isinstance(says, str) else says)), err
    assert not out.exists()


def test_bad_input_is_one_error_line(world, tmp_path, capsys):
    out = tmp_path / "report.json"
    r = world["root"]
    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "unknown.json").write_text(json.dumps({"9999_0": ["True"]}))
    some = next(iter(world["flags"]))
    (tmp_path / "short.json").write_text(json.dumps({some: world["flags"][some][:-1]}))
    (tmp_path / "vit").mkdir()
    (tmp_path / "vit" / "config.json").write_text(json.dumps({"model_type": "vit"}))
    (tmp_path / "bare").mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copy(world["detector"] / name, tmp_path / "bare" / name)
    flags = lambda p: ["--flags", str(p)]                                        # noqa: E731
    cases = [
        (argv(world, out, flags=flags(tmp_path / "broken.json")), "cannot read flags file"),
        (argv(world, out, flags=flags(tmp_path / "unknown.json")), "instruction 9999_0 is not in the sub-instruction"),
        (argv(world, out, flags=flags(tmp_path / "short.json")),
         f"instruction {some} has {len(world['flags'][some]) - 1} flags but {len(world['flags'][some])} "
         "sub-instructions"),
        (argv(world, tmp_path / "report.txt"), "--out " + str(tmp_path / "report.txt") + ": a FILE.json name"),
        (argv(world, out, "--threshold", "1.5"), "--threshold 1.5: a probability in [0, 1]"),
        (argv(world, out, "--query-template", "a photo"), "has no '{phrase}' placeholder"),
        (argv(world, out, "--batch-size", "0"), "--batch-size must be >= 1, got 0"),
        (argv(world, out, "--workers", "0"), "--workers must be >= 1, got 0"),
        (argv(world, out, "--limit", "0"), "--limit must be >= 1, got 0"),
    ]
    import torch

    if not torch.cuda.is_available():
        cases.append((argv(world, out, "--device", "cuda"), "--device cuda: torch sees no CUDA device here"))
    for args, says in cases:
        _fails(capsys, args, says, out if "report.txt" not in says else tmp_path / "report.txt")
    images = argv(world, out)
    images[images.index("--images") + 1] = str(tmp_path / "none")
    _fails(capsys, images, f"--images {tmp_path / 'none'}: not a folder", out)
    for folder, says in ((tmp_path / "absent", "not a folder"), (r / "tiny-sdxl", "no config.json"),
                         (tmp_path / "vit", "a vit model, not an OWLv2 detector"),
                         (tmp_path / "bare", "the Owlv2Processor was not saved with the model")):
        args = argv(world, out)
        args[args.index("--detector") + 1] = str(folder)
        _fails(capsys, args, [f"--detector {folder}", says], out)


def test_records_of_another_detector_are_refused(world, one_shot, tmp_path, capsys):
    from imaginejax.imagine.testing import save_tiny_owlv2

    out = tmp_path / "report.json"
    shutil.copy(fidelity.records_path(one_shot), fidelity.records_path(out))
    before = fidelity.records_path(out).read_bytes()
    args = argv(world, out)
    args[args.index("--detector") + 1] = str(save_tiny_owlv2(tmp_path / "other", seed=1))
    _fails(capsys, args, "was scored with other detector settings", out)
    assert fidelity.records_path(out).read_bytes() == before


def test_a_changed_image_and_a_second_writer_are_refused(world, one_shot, tmp_path, capsys):
    import subprocess
    import sys

    folder = tmp_path / "imag"
    shutil.copytree(world["root"] / "imag", folder)
    scored = next(e for e in json.loads(one_shot.read_text())["imaginations"] if e["status"] == "scored")
    (folder / scored["image"]).write_bytes((folder / scored["image"]).read_bytes()[:-1] + b"\0")
    out = tmp_path / "report.json"
    args = argv(world, out)
    args[args.index("--images") + 1] = str(folder)
    _fails(capsys, args, [str(folder / scored["image"]), "does not match its manifest sha256"], out)

    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom imaginejax.locking import output_lock\n"
                               f"with output_lock({str(out)!r}, 'holder', inside=False):\n"
                               "    print('held', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        _fails(capsys, argv(world, out), [f"{out}: imagine fidelity --out is being written by pid {holder.pid}"], out)
    finally:
        holder.kill()
        holder.wait()
    assert not fidelity.records_path(out).exists()
