"""`imaginejax show episode` and `imaginejax imagine show` on the bundled sample world: the figures are
opened and checked (size, not blank, the path's nodes drawn in the path colour where the connectivity
poses put them, the imagination images drawn), the HTML page is loaded in a real headless browser
(chromium: every image loads, the screenshot is not blank), and bad input gives one `error:` line.

The predictions-file tests need no model (a shortest-path predictions file); one slow test rolls the
bundled base DUET of the main job out on two episodes (one compiled program) and checks the drawn paths and
the decoded GraphMap steps against the rollout's trajectories.
"""
import hashlib
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from imaginejax import cli
from imaginejax.data.sample_world import load_sample_world
from imaginejax.env.graphs import load_scan_graph

SPLIT = "val_unseen"
AGENT_RGB = (214, 39, 40)      # imaginejax.viz.episode.AGENT_COLOR
GT_RGB = (44, 160, 44)         # GT_COLOR
MAP_KEY = "imaginejax:map"
# solid imagination images, one colour per (instr_id, k); 957_1's sub-instruction 2 has no image
IMAGES = {("2371_0", 0): (0, 90, 255), ("2371_0", 1): (255, 0, 200), ("2371_1", 0): (120, 60, 0),
          ("2371_1", 1): (0, 255, 255), ("2371_1", 2): (90, 0, 160), ("2371_2", 0): (255, 150, 0),
          ("957_1", 0): (0, 110, 60)}
NO_IMAGE = ("957_1", 2)


@pytest.fixture(scope="module")
def world():
    return load_sample_world()


@pytest.fixture(scope="module")
def images_dir(tmp_path_factory):
    """An `imaginejax imagine generate` output folder (images/<instr_id>/<k>.png + a shard manifest, the
    records generate writes) holding solid-colour 64x64 images."""
    import io

    from imaginejax.imagine.generate import Manifest, atomic_write_bytes

    out = tmp_path_factory.mktemp("imaginations")
    manifest = Manifest(out, (0, 1))
    for (iid, k), rgb in IMAGES.items():
        buf = io.BytesIO()
        Image.new("RGB", (64, 64), rgb).save(buf, format="PNG")
        data = buf.getvalue()
        rel = f"images/{iid}/{k:02d}.png"
        atomic_write_bytes(out / rel, data)
        manifest.append({"instr_id": iid, "index": k, "image": rel, "sha256": hashlib.sha256(data).hexdigest(),
                         "bytes": len(data), "steps": 2, "height": 64, "width": 64})
    return out


@pytest.fixture(scope="module")
def sp_preds(world, tmp_path_factory):
    """The shortest-path agent's trajectories of the split, in DUET format (one viewpoint per step)."""
    from imaginejax.eval.evaluator import R2REvaluator, shortest_path_predictions

    preds = shortest_path_predictions(R2REvaluator.from_data_dir(world.root, SPLIT))
    path = tmp_path_factory.mktemp("preds") / f"trajectories_{SPLIT}.json"
    path.write_text(json.dumps([{"instr_id": p.instr_id, "trajectory": [[v] for v in p.path]} for p in preds]))
    return path


def _episode(world, instr_id):
    from imaginejax.data.r2r import load_r2r_split

    return {e.instr_id: e for e in load_r2r_split(world.root, SPLIT, imagine_flags=True)}[instr_id]


def _open(png):
    img = Image.open(png)
    return img, json.loads(img.text[MAP_KEY]), np.asarray(img.convert("RGB")).astype(int)


def _project(meta, xy):
    """Graph x, y (m) -> PNG (column, row): the map axes' pixel box spans its data limits."""
    (x0, top, x1, bottom), (a, b), (c, d) = meta["axes_px"], meta["xlim"], meta["ylim"]
    xy = np.asarray(xy, float)
    return np.stack([x0 + (xy[..., 0] - a) / (b - a) * (x1 - x0), bottom - (xy[..., 1] - c) / (d - c) * (bottom - top)], -1)


def _near(px, col_row, rgb, radius=3, tol=40) -> bool:
    c, r = (int(round(v)) for v in col_row)
    patch = px[max(r - radius, 0):r + radius + 1, max(c - radius, 0):c + radius + 1]
    return bool((np.abs(patch - np.asarray(rgb)).max(-1) <= tol).any())


def _count(px, rgb) -> int:
    return int((px == np.asarray(rgb)).all(-1).sum())


def _assert_map_draws_path(png, world, scan, path, gt_path):
    img, meta, px = _open(png)
    assert img.size == tuple(meta["size"]) and img.size[0] == 14 * 80
    assert (px < 245).any(-1).mean() > 0.02 and len(np.unique(px.reshape(-1, 3), axis=0)) > 50   # not blank
    assert meta["agent_color"] == "#d62728" and meta["gt_color"] == "#2ca02c"
    graph = load_scan_graph(world.connectivity_dir, scan)
    xy = lambda vps: np.array([graph.positions[graph.row(v), :2] for v in vps])   # noqa: E731
    agent, gt = _project(meta, xy(path)), _project(meta, xy(gt_path))
    x0, top, x1, bottom = meta["axes_px"]
    assert ((agent[:, 0] > x0) & (agent[:, 0] < x1) & (agent[:, 1] > top) & (agent[:, 1] < bottom)).all()
    for vp, p in zip(path, agent):
        assert _near(px, p, AGENT_RGB), f"agent node {vp} not drawn at {p}"
    for vp, p in zip(gt_path, gt):
        assert _near(px, p, GT_RGB) or _near(px, p, AGENT_RGB), f"ground-truth node {vp} not drawn at {p}"
    # a node of the same floor far from the agent's path and its lines is not in the agent's colour
    on_map = _project(meta, graph.positions[:, :2])
    inside = (on_map[:, 0] > x0 + 5) & (on_map[:, 0] < x1 - 5) & (on_map[:, 1] > top + 5) & (on_map[:, 1] < bottom - 5)
    seg_a, seg_b = agent[:-1], agent[1:]
    far = []
    for i in np.flatnonzero(inside):
        p = on_map[i]
        if len(agent) > 1:
            t = np.clip(np.einsum("ij,ij->i", p - seg_a, seg_b - seg_a) / np.maximum(((seg_b - seg_a) ** 2).sum(1), 1e-9), 0, 1)
            d_line = np.linalg.norm(seg_a + t[:, None] * (seg_b - seg_a) - p, axis=1).min()
        else:
            d_line = np.inf
        if np.linalg.norm(agent - p, axis=1).min() > 20 and d_line > 8:
            far.append(i)
    assert far, "no node off the path on the map to check against"
    assert not any(_near(px, on_map[i], AGENT_RGB, radius=2, tol=30) for i in far)
    return px


def test_show_episode_from_a_predictions_file(world, sp_preds, images_dir, tmp_path):
    from imaginejax.viz.rollout import records_from_predictions

    out = tmp_path / "ep.png"
    assert cli.main(["show", "episode", "--preds", str(sp_preds), "--data-dir", str(world.root), "--split", SPLIT,
                     "--instr-id", "2371_0", "--images", str(images_dir), "--noun-phrases",
                     str(world.noun_phrases_path(SPLIT)), "--out", str(out)]) == 0
    e = _episode(world, "2371_0")
    px = _assert_map_draws_path(out, world, e.scan, list(e.path), list(e.path))
    # both imaginations of 2371_0 are drawn (solid colours, nearest-neighbour: exact pixels), no other
    for (iid, k), rgb in IMAGES.items():
        assert (_count(px, rgb) > 2000) == (iid == "2371_0"), (iid, k)

    shown = records_from_predictions(sp_preds, world.root, SPLIT, ["2371_0"], None,
                                     noun_phrases=world.noun_phrases_path(SPLIT))
    (r,) = shown.records
    assert r.metrics["success"] == 1.0 and r.metrics["nav_error"] == 0.0 and r.metrics["spl"] == 1.0
    assert r.metrics["nDTW"] == 1.0 and r.metrics["action_steps"] == len(e.path) - 1
    assert [s.node for s in r.steps] == list(e.path)
    assert [s.target for s in r.steps] == list(e.path[1:]) + [None]
    assert [s.decision for s in r.steps] == ["move"] * (len(e.path) - 1) + ["stop"]
    assert all(s.stop_prob is None and s.visited is None for s in r.steps)   # no model: no scores, no map
    assert r.flags == [True, True] and r.sub_instructions == [
        "go through the room past the counter and the pool", "stop at the other end before the bead doorway"]
    assert r.noun_phrases == [["the counter"], ["the beaded doorway"]]


def test_show_episode_from_leaderboard_rows(world, sp_preds, tmp_path):
    """HAMT's / the leaderboard's [viewpoint, heading, elevation] rows: a turn in place (the same viewpoint
    twice) is no step; the path, its steps and its metrics are the DUET file's."""
    from imaginejax.viz.rollout import records_from_predictions

    duet = json.loads(sp_preds.read_text())
    rows = [{"instr_id": r["instr_id"], "trajectory": [[seg[0], 0.5 * i, 0.0] for i, seg in enumerate(r["trajectory"])]}
            for r in duet]
    for r in rows:
        r["trajectory"].insert(1, [r["trajectory"][0][0], 1.57, 0.0])      # turn before the first move
    path = tmp_path / "rows.json"
    path.write_text(json.dumps(rows))
    out = tmp_path / "rows.png"
    assert cli.main(["show", "episode", "--preds", str(path), "--data-dir", str(world.root), "--split", SPLIT,
                     "--instr-id", "957_1", "--out", str(out)]) == 0
    e = _episode(world, "957_1")
    _assert_map_draws_path(out, world, e.scan, list(e.path), list(e.path))
    got = records_from_predictions(path, world.root, SPLIT, ["957_1"], None).records[0]
    want = records_from_predictions(sp_preds, world.root, SPLIT, ["957_1"], None).records[0]
    assert got.path == want.path == list(e.path) and got.steps == want.steps
    steps = ("action_steps", "trajectory_steps")   # the evaluator counts rows: the turn is one more
    assert {k: v for k, v in got.metrics.items() if k not in steps} == {
        k: v for k, v in want.metrics.items() if k not in steps} and got.metrics["success"] == 1.0
    assert got.metrics["action_steps"] == want.metrics["action_steps"] + 1 == len(e.path)


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_page_loads_in_a_headless_browser(world, sp_preds, images_dir, tmp_path):
    page = tmp_path / "page"
    assert cli.main(["show", "episode", "--preds", str(sp_preds), "--data-dir", str(world.root), "--split", SPLIT,
                     "--limit", "2", "--images", str(images_dir), "--html", str(page)]) == 0
    text = (page / "index.html").read_text()
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert srcs == [f"episodes/{i}.png" for i in ("2371_0", "2371_1")]
    assert all(Image.open(page / s).size[0] == 14 * 80 for s in srcs)
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium; .ci/run installs it)")
    common = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
              f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000"]
    url = (page / "index.html").as_uri()
    dom = subprocess.run(common + ["--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
    status = re.search(r'id="image-status" data-loaded="(\d+)" data-total="(\d+)"', dom)
    assert status, dom[:500]
    assert status.groups() == ("2", "2")       # every figure decoded (complete, naturalWidth > 0)
    shot = tmp_path / "shot.png"
    subprocess.run(common + ["--window-size=1200,1600", f"--screenshot={shot}", url], capture_output=True,
                   timeout=120, check=True)
    px = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert px.shape == (1600, 1200, 3)
    assert (px < 245).any(-1).mean() > 0.03 and len(np.unique(px.reshape(-1, 3), axis=0)) > 50   # not blank
    assert _count(px, IMAGES[("2371_0", 0)]) > 500     # the first figure's first imagination is on screen


@pytest.mark.parametrize("argv, says", [
    (["--instr-id", "9999_9", "--out", "{tmp}/x.png"], "unknown instruction id 9999_9"),
    (["--instr-id", "2371_0,957_0", "--out", "{tmp}/x.png"], "--out draws one episode"),
    (["--instr-id", "2371_0", "--out", "{tmp}/x.png", "--images", "{tmp}/none"], "--images {tmp}/none"),
    (["--instr-id", "2371_0"], "give --out FILE.png"),
])
def test_bad_input_is_one_error_line(world, sp_preds, tmp_path, capsys, argv, says):
    argv = [a.format(tmp=tmp_path) for a in argv]
    capsys.readouterr()
    assert cli.main(["show", "episode", "--preds", str(sp_preds), "--data-dir", str(world.root), "--split", SPLIT,
                     *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1 and says.format(tmp=tmp_path) in err, err
    assert not (tmp_path / "x.png").exists()


def test_missing_files_are_one_error_line(world, tmp_path, capsys):
    base = ["show", "episode", "--data-dir", str(world.root), "--split", SPLIT, "--instr-id", "2371_0",
            "--out", str(tmp_path / "x.png")]
    for extra, says in ((["--preds", str(tmp_path / "missing.json")], "missing.json"),
                        (["--checkpoint", str(tmp_path / "missing.pt")], "missing.pt")):
        capsys.readouterr()
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and len(err.splitlines()) == 1 and says in err, err
    assert not (tmp_path / "x.png").exists()


def test_imagine_show_grid(world, images_dir, tmp_path, capsys):
    from imaginejax.imagine.segment import segment_fgr2r_file
    from imaginejax.viz.grid import grid_entries
    from imaginejax.viz.images import ImageFolder

    out = tmp_path / "grid.png"
    argv = ["imagine", "show", "--images", str(images_dir), "--fgr2r", str(world.fgr2r_path(SPLIT)),
            "--flags", str(world.flags_path(SPLIT)), "--noun-phrases", str(world.noun_phrases_path(SPLIT)),
            "--instr-ids", "2371_1,957_1", "--out", str(out)]
    assert cli.main(argv) == 0
    px = np.asarray(Image.open(out).convert("RGB")).astype(int)
    # rows: 2371_1 (3 imagined), 957_1 (2 of 3 imagined): 3 image columns of 2.1 in beside 4.6 in of text
    assert px.shape[1] == round(80 * (4.6 + 3 * 2.1 + 0.4))
    for key, rgb in IMAGES.items():
        assert (_count(px, rgb) > 2000) == (key[0] in ("2371_1", "957_1")), key
    assert _count(px, (235, 235, 235)) > 2000          # the grey cell of 957_1's sub-instruction 2 (no image)
    segs = [s for s in segment_fgr2r_file(world.fgr2r_path(SPLIT)) if s.instr_id in ("2371_1", "957_1")]
    from imaginejax.agents.batching import load_noun_phrase_segments

    entries = grid_entries(segs, json.loads(world.flags_path(SPLIT).read_text()), images=ImageFolder(images_dir),
                           noun_phrases=load_noun_phrase_segments(world.noun_phrases_path(SPLIT)))
    e = {x.instr_id: x for x in entries}
    assert e["957_1"].imagined == [0, 2] and e["957_1"].images[2] is None
    assert e["957_1"].noun_phrases == [["pool", "room"], ["the steps"], ["the massage table"]]
    assert e["2371_1"].noun_phrases == [["the desk"], ["the pool"], ["the entrance", "the beaded curtain"]]
    assert (e["2371_1"].images[1] == np.asarray(IMAGES[("2371_1", 1)])).all()
    # an unknown instruction: one error line, nothing written
    capsys.readouterr()
    argv[argv.index("--instr-ids") + 1] = "2371_1,1_9"
    argv[-1] = str(tmp_path / "bad.png")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1 and "unknown instruction id 1_9" in err, err
    assert not (tmp_path / "bad.png").exists()


@pytest.mark.slow
def test_show_episode_from_the_main_jobs_checkpoint(world, images_dir, tmp_path):
    """The bundled base DUET (the main job's checkpoint) rolled out on two episodes (one compiled program,
    reused in process): the figures draw the trajectories the rollout decodes to (``duet_agent.predictions``,
    what `imaginejax predict` writes), and the decoded steps (GraphMap, decisions) are consistent with them."""
    import argparse

    from imaginejax.train.demo import bundled_base_checkpoint
    from imaginejax.viz.cli import add_arguments
    from imaginejax.viz.rollout import records_from_checkpoint

    shown_ids = ["2371_0", "957_1"]
    out, page = tmp_path / "ep.png", tmp_path / "page"
    common = ["--checkpoint", str(bundled_base_checkpoint()), "--num-heads", "4", "--data-dir", str(world.root),
              "--split", SPLIT, "--view-features", str(world.view_features_path), "--devices", "1"]
    assert cli.main(["show", "episode", *common, "--instr-id", ",".join(shown_ids), "--images", str(images_dir),
                     "--out", str(out), "--html", str(page)]) == 0
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    shown = {r.instr_id: r for r in records_from_checkpoint(parser.parse_args(common), shown_ids, None).records}
    assert list(shown) == shown_ids
    for r in shown.values():
        steps = r.steps
        assert r.source.endswith("duet, imaginations: none") and r.flags and r.sub_instructions
        # the trajectory is the start, then each step's move segment and stop-time jump
        assert r.trajectory == [[r.gt_path[0]]] + [list(x) for s in steps for x in (s.segment, s.jump) if x]
        assert steps[0].node == r.gt_path[0] and steps[0].visited == (r.gt_path[0],)
        assert steps[-1].decision in ("stop", "move, then forced stop")
        for s, nxt in zip(steps, steps[1:]):
            assert s.decision == "move" and s.target == s.segment[-1] == nxt.node and not s.jump
            assert s.target_prob >= s.stop_prob and s.target in s.frontier   # argmax: a frontier node over stop
            assert set(s.visited) | {s.target} <= set(nxt.visited)       # the map only grows
            assert set(s.frontier) - {s.target} <= set(nxt.frontier) | set(nxt.visited)
        assert not set(steps[-1].visited) & set(steps[-1].frontier)
        if steps[-1].decision == "stop":
            assert steps[-1].target is None and steps[-1].target_prob is None and steps[-1].stop_prob > 0.0
    assert len(shown["2371_0"].path) > 2                 # the trained agent walks
    _assert_map_draws_path(out, world, shown["2371_0"].scan, shown["2371_0"].path, list(shown["2371_0"].gt_path))
    srcs = re.findall(r'<img src="([^"]+)"', (page / "index.html").read_text())
    assert srcs == [f"episodes/{i}.png" for i in shown_ids]
    assert Image.open(page / srcs[0]).tobytes() == Image.open(out).tobytes()
    _assert_map_draws_path(page / srcs[1], world, shown["957_1"].scan, shown["957_1"].path,
                           list(shown["957_1"].gt_path))
