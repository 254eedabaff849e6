"""Rerun viewing: the ``--rerun`` option, the fixed entity tree of a saved recording (read back
with Rerun's own reader and ``rerun rrd verify``), the stage stream and the CLI.

The run is real for objects, views, completion and the predicted region (the tiny preset, the
shipped predictor); robot.h5, hands.h5 and labels.h5 are synthetic but schema-valid
(tests/test_review.py writes them). builtin/box-0 is annotated "anywhere", builtin/mug-0 has its
handle as the region.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cograsp.errors import ConfigError, DataError, SelectorError
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.store import read_file

rr = pytest.importorskip("rerun")
import rerun.chunk as rrc  # noqa: E402

from cograsp.viz import rerun_log as rl  # noqa: E402
from cograsp.viz import sink as sink_mod  # noqa: E402
from cograsp.viz.cli import app  # noqa: E402
from cograsp.viz.sink import RerunSink, SinkSpec, parse_sink  # noqa: E402
from cograsp.viz.view import default_blueprint, pair_rows, view  # noqa: E402

OBJECTS = {"builtin/box-0": (3, 2), "builtin/mug-0": (4, 3)}
SKIP_COLUMNS = {"rerun.controls.RowId", "log_time"}
CLEAR_FLAT = [False]  # Clear:is_recursive of a flat clear, as the chunk reader gives it


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """Entity path -> rows (oldest first), each a dict of component -> value and timeline ->
    time, ``"static"`` when the row is static; read with Rerun's own chunk reader."""
    with warnings.catch_warnings():
        # a file streamed by `rerun --save` has no footer; Rerun warns and reads it eagerly
        warnings.simplefilter("ignore")
        reader = rrc.RrdReader(path)
        try:
            chunks = list(reader.store().stream())
        except RuntimeError:
            chunks = list(reader.stream().collect().stream())
    out: dict[str, list[dict]] = defaultdict(list)
    for ch in chunks:
        batch = ch.to_record_batch()
        names = [n for n in batch.schema.names if n not in SKIP_COLUMNS]
        cols = {n: batch.column(n).to_pylist() for n in names}
        for i in range(batch.num_rows):
            row = {n: cols[n][i] for n in names if cols[n][i] is not None}
            if ch.is_static:
                row["static"] = True
            out[ch.entity_path].append(row)
    return out


def with_component(rows: list[dict], component: str) -> list[dict]:
    return [r for r in rows if component in r]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    from test_review import write_pairs

    from cograsp.config import build_config
    from cograsp.stages import run_stages

    root = tmp_path_factory.mktemp("viz") / "run"
    summaries = run_stages(
        RunFolder(root),
        ["objects", "render", "complete", "human-region"],
        sorted(OBJECTS),
        build_config(preset="tiny"),
        executor="serial",
    )
    assert all(not s.failed for s in summaries)
    folder = RunFolder(root)
    for i, (oid, (m, n)) in enumerate(sorted(OBJECTS.items())):
        write_pairs(folder, oid, m, n, seed=20 + i)
    return root


@pytest.fixture(scope="module")
def saved(run, tmp_path_factory) -> tuple[Path, object]:
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    return path, view(run, sink=f"save:{path}")


# ---------------------------------------------------------------------------------------------
# --rerun
# ---------------------------------------------------------------------------------------------
def test_parse_sink():
    assert parse_sink("spawn") == SinkSpec("spawn")
    assert parse_sink("connect") == SinkSpec("connect", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_sink("connect:10.0.0.5:9000") == SinkSpec(
        "connect", "rerun+http://10.0.0.5:9000/proxy"
    )
    assert parse_sink("connect:viewer-host") == SinkSpec(
        "connect", "rerun+http://viewer-host:9876/proxy"
    )
    assert (
        parse_sink("connect:rerun+https://x.org:443/proxy").target
        == "rerun+https://x.org:443/proxy"
    )
    assert parse_sink("save:out/run.rrd") == SinkSpec("save", "out/run.rrd")
    for bad in ("save", "save:", "open", "connect:host:99999", "connect:a b", "spawn:now"):
        with pytest.raises(ConfigError):
            parse_sink(bad)


def test_no_option_is_a_no_op(run):
    sink = RerunSink.from_option(None)
    assert not sink.enabled and not RerunSink.from_option("none").enabled
    rec = ObjectRecord.load(RunFolder(run).path("builtin/mug-0", "object"))
    sink.log_object(rec)
    sink.log_scalar("train/loss", 1.0, 0)
    sink.log_run_file(RunFolder(run), "builtin/mug-0", "labels")
    sink.close()


# ---------------------------------------------------------------------------------------------
# A saved recording of a run
# ---------------------------------------------------------------------------------------------
def test_saved_recording_verifies_with_the_rerun_cli(saved):
    path, _ = saved
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun CLI is not on the PATH")
    res = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    assert "verified without error" in res.stdout + res.stderr


def test_saved_recording_holds_the_entity_tree(run, saved):
    path, summary = saved
    data = read_rrd(path)
    folder = RunFolder(run)
    ids = sorted(OBJECTS)
    assert summary.objects == tuple(ids)
    # world: z up, static
    assert with_component(data["/world"], "ViewCoordinates:xyz")[0]["static"]
    # the object: one mesh per object, vertices unshared (3 per face), coloured per vertex
    meshes = with_component(data["/world/object"], "Mesh3D:vertex_positions")
    assert len(meshes) == len(ids)
    for m, oid in zip(meshes, ids, strict=True):
        obj = ObjectRecord.load(folder.path(oid, "object"))
        assert len(m["Mesh3D:vertex_positions"]) == 3 * len(obj.faces)
        assert len(m["Mesh3D:vertex_colors"]) == 3 * len(obj.faces)
        assert m["pair"] == summary.steps[oid][0]
    # views: pinhole per view with OpenCV (RDF) camera axes, depth and cloud
    views = read_file(folder.path(ids[0], "views"), "views")[0]
    n_views = len(views["depth"])
    for i in range(n_views):
        pin = with_component(data[f"/world/views/{i}/image"], "Pinhole:image_from_camera")
        assert len(pin) == len(ids)
        # OpenCV camera axes: x right, y down, z forward (Rerun's ViewDir 3, 2, 5 = RDF)
        assert pin[0]["Pinhole:camera_xyz"] == [[3, 2, 5]]
        assert pin[0]["Pinhole:resolution"] == [[views["depth"].shape[2], views["depth"].shape[1]]]
        # Rerun stores matrices column-major
        np.testing.assert_allclose(
            np.reshape(pin[0]["Pinhole:image_from_camera"], (3, 3)).T,
            views["cameras/intrinsics"],
            rtol=1e-6,
        )
        assert len(
            with_component(data[f"/world/views/{i}/image/depth"], "DepthImage:buffer")
        ) == len(ids)
        clouds = with_component(data[f"/world/views/{i}/cloud"], "Points3D:positions")
        o = views["cloud/offsets"]
        assert len(clouds[0]["Points3D:positions"]) == o[i + 1] - o[i]
    # robot grasps: PC^g per grasp; hands: a mesh and an a_h arrow per hand
    max_m = max(m for m, _ in OBJECTS.values())
    for j in range(max_m):
        pts = with_component(data[f"/world/grasps/robot/{j}"], "Points3D:positions")
        assert len(pts) == sum(m > j for m, _ in OBJECTS.values())
        assert len(pts[0]["Points3D:positions"]) == rl.DEFAULT_GRIPPER_POINTS
    assert f"/world/grasps/robot/{max_m}" not in data
    for k in range(max(n for _, n in OBJECTS.values())):
        assert len(
            with_component(data[f"/world/grasps/hand/{k}"], "Mesh3D:vertex_positions")
        ) == sum(n > k for _, n in OBJECTS.values())
        assert with_component(data[f"/world/grasps/hand/{k}/approach"], "Arrows3D:vectors")
    # the pair timeline: one step per pair, its text and its scores
    total = sum(m * n for m, n in OBJECTS.values())
    assert summary.pairs == total
    texts = with_component(data["/pairs/current"], "TextDocument:text")
    assert [t["pair"] for t in texts] == list(range(total))
    s_d = np.concatenate([read_file(folder.path(o, "labels"), "labels")[0]["S_d"] for o in ids])
    series = with_component(data["/pairs/scores/S_d"], "Scalars:scalars")
    assert [r["pair"] for r in series] == list(range(total))
    np.testing.assert_allclose([r["Scalars:scalars"][0] for r in series], s_d, rtol=1e-6)
    assert f"{s_d[0]:.4f}" in texts[0]["TextDocument:text"][0]
    # the current pair's gripper: link meshes once per object, moved per robot grasp
    links = [p for p in data if p.startswith("/world/pair/robot/")]
    assert len(links) == 11  # the 2F-85 links with collision geometry
    # histograms and the label balance, once per object
    for path in ("/pairs/hist/S_d", "/pairs/hist/S_a", "/pairs/balance"):
        assert len(with_component(data[path], "BarChart:values")) == len(ids)


def packed(rgb: np.ndarray) -> list[int]:
    """(n, 3) uint8 colours as the chunk reader gives them: packed RGBA, opaque."""
    rgb = np.asarray(rgb, np.int64)
    return (rgb[:, 0] << 24 | rgb[:, 1] << 16 | rgb[:, 2] << 8 | 255).tolist()


def test_saved_recording_shows_the_predicted_region(run, saved):
    path, summary = saved
    data = read_rrd(path)
    folder = RunFolder(run)
    ids = sorted(OBJECTS)
    meshes = with_component(data["/world/region"], "Mesh3D:vertex_positions")
    poses = with_component(data["/world/region"], "Transform3D:translation")
    borders = {name: with_component(data[f"/world/region/{name}"], "LineStrips3D:strips")
               for name in ("predicted", "annotated")}
    texts = with_component(data["/pairs/region"], "TextDocument:text")
    assert len(meshes) == len(poses) == len(texts) == len(ids)
    for i, oid in enumerate(ids):
        obj = ObjectRecord.load(folder.path(oid, "object"))
        region, attrs = read_file(folder.path(oid, "region"), "region")
        assert meshes[i]["pair"] == texts[i]["pair"] == summary.steps[oid][0]
        # one colour per face (3 unshared vertices each): face_prob on the fixed-range map
        assert len(meshes[i]["Mesh3D:vertex_positions"]) == 3 * len(obj.faces)
        want = np.repeat(rl.prob_colors(region["face_prob"]), 3, axis=0)
        assert meshes[i]["Mesh3D:vertex_colors"] == packed(want)
        np.testing.assert_allclose(poses[i]["Transform3D:translation"][0],
                                   obj.world_from_object[:3, 3], atol=1e-6)
        # the borders: of the thresholded faces (white) and of the annotation (orange)
        for name, mask in (("predicted", region["predicted"]), ("annotated", obj.region_mask)):
            strips = borders[name][i]["LineStrips3D:strips"]
            assert len(strips) == len(rl.region_border(obj.vertices, obj.faces, mask))
            assert (len(strips) > 0) == bool(np.asarray(mask).any())
        md = texts[i]["TextDocument:text"][0]
        assert f"threshold {float(attrs['threshold']):.2f}" in md
        if region["predicted"].any():
            assert f"**{int(region['predicted'].sum())} of {len(obj.faces)} faces**" in md
            assert f"{float(attrs['share']):.1%} of the surface area" in md
        else:
            assert "no region predicted" in md
        assert ("trained on this object" in md) == bool(attrs["trained_on_object"])
    box, mug = (t["TextDocument:text"][0] for t in texts)
    assert "not compared: the object is annotated as held anywhere" in box and "AUROC" not in box
    mug_attrs = read_file(folder.path("builtin/mug-0", "region"), "region")[1]
    assert f"AUROC {float(mug_attrs['auroc']):.3f}, IoU {float(mug_attrs['iou']):.3f}" in mug


def test_object_text_says_anywhere_and_pairs_say_what_steered_the_hands(saved):
    path, summary = saved
    data = read_rrd(path)
    box, mug = (t["TextDocument:text"][0]
                for t in with_component(data["/pairs/object"], "TextDocument:text"))
    assert "annotated as held anywhere" in box and "no faces kept free" in box
    assert "drawn orange" not in box and "0 of" not in box
    assert "faces (parts), drawn orange" in mug
    # the synthetic hands.h5 predates region_source; the hands tab and each pair say so
    hands = with_component(data["/pairs/hands"], "TextDocument:text")
    assert len(hands) == len(OBJECTS)
    assert all("steered by: **not recorded" in h["TextDocument:text"][0] for h in hands)
    first = with_component(data["/pairs/current"], "TextDocument:text")[0]
    assert "hands steered by: not recorded" in first["TextDocument:text"][0]


def test_a_stale_region_is_left_out_of_the_view(run, tmp_path, caplog):
    from cograsp.viz.view import ObjectScene

    copy = tmp_path / "stale"
    shutil.copytree(run, copy)
    folder = RunFolder(copy)
    # the box's region.h5 where the mug's should be: another face count (or another object)
    shutil.copyfile(folder.path("builtin/box-0", "region"), folder.path("builtin/mug-0", "region"))
    with caplog.at_level("WARNING", logger="cograsp.viz.view"):
        scene = ObjectScene.load(copy, "builtin/mug-0")
    assert scene.region is None and scene.record is not None
    assert "region.h5" in caplog.text and "left out" in caplog.text
    assert ObjectScene.load(copy, "builtin/box-0").region is not None


def test_region_border_of_a_grid():
    # a 4 x 4 grid of unit squares (two triangles each) in the plane z = 0, the region the
    # middle 2 x 2 block: its border is 8 unit edges on the square [1, 3] x [1, 3]
    xs, ys = np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij")
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(25)], axis=1)
    faces, inside = [], []
    for i in range(4):
        for j in range(4):
            a, b, c, d = 5 * i + j, 5 * (i + 1) + j, 5 * (i + 1) + j + 1, 5 * i + j + 1
            faces += [(a, b, c), (a, c, d)]
            inside += [1 <= i <= 2 and 1 <= j <= 2] * 2
    faces, inside = np.array(faces), np.array(inside)
    border = rl.region_border(vertices, faces, inside)
    assert border.shape == (8, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(border[:, 1] - border[:, 0], axis=1), 1.0)
    on_square = np.isin(border[..., 0], (1, 3)) | np.isin(border[..., 1], (1, 3))
    assert on_square.all()
    # a texture seam through the region (the vertices on x = 2 duplicated, the faces right of
    # it using the copies) is no border
    seam = np.flatnonzero(vertices[:, 0] == 2)
    remap = np.arange(len(vertices))
    remap[seam] = len(vertices) + np.arange(len(seam))
    right = vertices[faces].mean(axis=1)[:, 0] > 2
    split = faces.copy()
    split[right] = remap[faces[right]]
    seamed = rl.region_border(np.vstack([vertices, vertices[seam]]), split, inside)
    assert seamed.shape == (8, 2, 3)
    assert rl.region_border(vertices, faces, np.zeros(len(faces), bool)).shape == (0, 2, 3)
    # the whole grid: its outer boundary, 16 edges
    assert len(rl.region_border(vertices, faces, np.ones(len(faces), bool))) == 16


def test_pair_filters_and_net_scores(run, tmp_path):
    folder = RunFolder(run)
    table = read_file(folder.path("builtin/mug-0", "labels"), "labels")[0]
    path = tmp_path / "pos.rrd"
    net = {"builtin/mug-0": np.linspace(0, 1, len(table["label"]))}
    s = view(run, objects=["builtin/mug*"], pairs="positive", sink=f"save:{path}", net_scores=net)
    pos = np.flatnonzero(table["label"])
    assert s.objects == ("builtin/mug-0",) and s.pairs == len(pos) > 0
    data = read_rrd(path)
    labels = [
        r["Scalars:scalars"][0]
        for r in with_component(data["/pairs/scores/label"], "Scalars:scalars")
    ]
    assert labels == [1.0] * len(pos)
    nets = [
        r["Scalars:scalars"][0]
        for r in with_component(data["/pairs/scores/net"], "Scalars:scalars")
    ]
    np.testing.assert_allclose(nets, net["builtin/mug-0"][pos])
    assert (
        "net score"
        in with_component(data["/pairs/current"], "TextDocument:text")[0]["TextDocument:text"][0]
    )
    np.testing.assert_array_equal(pair_rows(table, [3, 1]), [3, 1])
    with pytest.raises(ConfigError):
        pair_rows(table, [len(table["label"])])
    with pytest.raises(ConfigError):
        pair_rows(table, "maybe")
    with pytest.raises(SelectorError):
        view(run, objects=["ycb/*"], sink=f"save:{tmp_path / 'none.rrd'}")


def test_blueprint_builds_for_any_view_count():
    import rerun.blueprint as rrb

    for n in (0, 2, 9):
        assert isinstance(default_blueprint(n), rrb.Blueprint)


def test_view_shows_verdicts(run, tmp_path):
    from cograsp.viz.review import REVIEWS_FILE, PairKey, ReviewStore

    db = tmp_path / "run2"
    shutil.copytree(run, db)
    with ReviewStore(db / REVIEWS_FILE) as store:
        store.record("alice", PairKey("builtin/box-0", 0, 1), False, "reject", "too close")
    path = tmp_path / "v.rrd"
    view(db, objects=["builtin/box-0"], pairs=[1], sink=f"save:{path}")
    data = read_rrd(path)
    (text,) = with_component(data["/pairs/current"], "TextDocument:text")
    (md,) = text["TextDocument:text"]
    assert "alice: **reject**" in md and "too close" in md
    (reviewed,) = with_component(data["/pairs/scores/reviewed"], "Scalars:scalars")
    assert reviewed["Scalars:scalars"] == [1.0]  # rejecting c = 0 means 1


# ---------------------------------------------------------------------------------------------
# The stage stream
# ---------------------------------------------------------------------------------------------
def test_stage_stream_logs_files_as_written(run, tmp_path):
    path = tmp_path / "stream.rrd"
    folder = RunFolder(run)
    with RerunSink.from_option(f"save:{path}") as sink:
        for oid in sorted(OBJECTS):
            for kind in ("object", "views", "region", "robot", "hands", "labels", "completion"):
                sink.log_run_file(folder, oid, kind)
        for step in range(5):
            sink.log_scalar("train/loss", 1.0 / (step + 1), step)
    data = read_rrd(path)
    meshes = with_component(data["/world/object"], "Mesh3D:vertex_positions")
    assert [m["object"] for m in meshes] == [0, 1]
    regions = with_component(data["/world/region"], "Mesh3D:vertex_colors")
    assert [m["object"] for m in regions] == [0, 1]
    # the second object starts with a flat clear of each entity the first one logged
    for entity in ("/world/grasps", "/world/grasps/robot/0", "/world/grasps/hand/0/approach"):
        clears = with_component(data[entity], "Clear:is_recursive")
        assert [(c["object"], c["Clear:is_recursive"]) for c in clears] == [(1, CLEAR_FLAT)]
    assert len(with_component(data["/world/grasps/robot/0"], "Points3D:positions")) == 2
    assert len(with_component(data["/pairs/balance"], "BarChart:values")) == 2
    loss = with_component(data["/metrics/train/loss"], "Scalars:scalars")
    assert [r["step"] for r in loss] == list(range(5))
    assert loss[-1]["Scalars:scalars"] == [pytest.approx(0.2)]


def test_stream_region_without_its_object_and_hands_steered_by(run, tmp_path):
    """A resumed pipeline streams region.h5 of an object it did not rebuild; the hands say
    which region steered them."""
    path = tmp_path / "region.rrd"
    folder = RunFolder(run)
    oid = "builtin/mug-0"
    hands = read_file(folder.path(oid, "hands"), "hands")[0]
    with RerunSink.from_option(f"save:{path}") as sink:
        sink.log_run_file(folder, oid, "region")  # no object logged before
        sink.log_hands(oid, hands, {"region_source": "predicted", "n_requested": 5})
        sink.log_hands("builtin/box-0", hands, {"region_source": "anywhere"})
    data = read_rrd(path)
    (mesh,) = with_component(data["/world/region"], "Mesh3D:vertex_colors")
    n_faces = len(ObjectRecord.load(folder.path(oid, "object")).faces)
    assert len(mesh["Mesh3D:vertex_colors"]) == 3 * n_faces and mesh["object"] == 0
    first, second = (t["TextDocument:text"][0]
                     for t in with_component(data["/pairs/hands"], "TextDocument:text"))
    assert f"### hands: {len(hands['vertices'])} of 5 requested" in first
    assert "steered by: **the predicted region (region.h5)**" in first
    assert "the object is annotated as held anywhere" in second


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_streams_to_a_listening_viewer(run, tmp_path):
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun CLI is not on the PATH")
    port, received = _free_port(), tmp_path / "received.rrd"
    # the rerun executable as a headless server that saves what it receives
    # (own session: the `rerun` entry point starts the viewer binary as a child, and the whole
    # group is stopped at the end)
    server = subprocess.Popen(
        [exe, "--port", str(port), "--save", str(received)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        s = view(run, objects=["builtin/box-0"], sink=f"connect:127.0.0.1:{port}")
        assert s.pairs == 6
        deadline = time.monotonic() + 20
        texts: list = []
        while time.monotonic() < deadline and len(texts) < 6:
            time.sleep(0.2)
            if received.is_file() and received.stat().st_size:
                try:
                    texts = with_component(
                        read_rrd(received).get("/pairs/current", []), "TextDocument:text"
                    )
                except (RuntimeError, ValueError, OSError):  # file still being written
                    texts = []
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)
    assert len(texts) == 6


def test_a_missing_viewer_never_blocks_logging(run, monkeypatch):
    monkeypatch.setattr(sink_mod, "FLUSH_TIMEOUT_S", 0.5)
    port = _free_port()  # nothing listens there
    sink = RerunSink.from_option(f"connect:127.0.0.1:{port}")
    rec = ObjectRecord.load(RunFolder(run).path("builtin/mug-0", "object"))
    for _ in range(20):
        sink.log_object(rec)
    # every call returned while the connection attempt was still going on
    assert sink_mod.connecting(sink.recording)
    sink.close()
    assert sink.recording is None


# ---------------------------------------------------------------------------------------------
# The CLI, as a user types it
# ---------------------------------------------------------------------------------------------
def test_cli_view(run, tmp_path):
    runner = CliRunner()
    path = tmp_path / "cli.rrd"
    res = runner.invoke(
        app,
        [
            "view",
            "--run",
            str(run),
            "--objects",
            "builtin/box-0",
            "--pairs",
            "0,2",
            "--save",
            str(path),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "2 pairs of 1 object(s)" in res.output and path.is_file()
    texts = with_component(read_rrd(path)["/pairs/current"], "TextDocument:text")
    assert [t["TextDocument:text"][0].splitlines()[0] for t in texts] == [
        "### builtin/box-0: pair 0",
        "### builtin/box-0: pair 2",
    ]
    res = runner.invoke(
        app, ["view", "--run", str(run), "--objects", "nothing/*", "--save", str(path)]
    )
    assert res.exit_code == 1 and "match no object" in res.output
    res = runner.invoke(app, ["view", "--run", str(run), "--rerun", "bogus"])
    assert res.exit_code == 1 and "unknown sink" in res.output


def test_objects_without_labels_get_one_step(run, tmp_path):
    copy = tmp_path / "unlabelled"
    shutil.copytree(run, copy)
    RunFolder(copy).path("builtin/box-0", "labels").unlink()
    path = tmp_path / "u.rrd"
    s = view(copy, sink=f"save:{path}")
    assert s.steps == {"builtin/box-0": (0, 0), "builtin/mug-0": (1, 12)}
    data = read_rrd(path)
    first = with_component(data["/pairs/current"], "TextDocument:text")[0]
    assert first["pair"] == 0 and "not labelled yet" in first["TextDocument:text"][0]
    # robot grasps are still drawn, coloured by their robot-only quality
    assert with_component(data["/world/grasps/robot/2"], "Points3D:positions")[0]["pair"] == 0


# ---------------------------------------------------------------------------------------------
# Later steps: the net's selection, pick checks, training curves
# ---------------------------------------------------------------------------------------------
def _write_selection_and_picks(run: Path, oid: str) -> tuple[np.ndarray, np.ndarray]:
    """selection.h5 with known pair scores and picks.h5 whose grasp 0 succeeds in every trial,
    grasp 1 in one of two (drop) and grasp 2 never (unreachable)."""
    from test_reader import complete_arrays

    from cograsp.labelers.picks import FAILURE_TYPES
    from cograsp.store import write_file

    folder = RunFolder(run)
    robot = read_file(folder.path(oid, "robot"), "robot")[0]
    m, n = len(robot["poses"]), len(read_file(folder.path(oid, "hands"), "hands")[0]["vertices"])
    pair_scores = np.arange(m * n, dtype=np.float32).reshape(m, n) / (m * n)
    sel = {"indices": np.arange(3), "scores": pair_scores.mean(1), "pair_scores": pair_scores,
           "poses": robot["poses"][:3], "openings": robot["openings"][:3]}
    common = {"stage": "test", "config_json": "{}", "seed": 0, "object_id": oid}
    write_file(folder.path(oid, "selection"), "selection", sel, **common,
               attrs={"checkpoint": "x.pt", "checkpoint_sha256": "0" * 64, "aggregate": "mean",
                      "top": 3, "hands": "run"})
    failure = np.zeros((3, 2), np.int8)
    failure[1, 1] = FAILURE_TYPES.index("drop")
    failure[2] = FAILURE_TYPES.index("unreachable")
    picks = complete_arrays("picks", {
        "failure": failure, "stable": failure == 0, "region_free": np.ones((3, 2), bool),
        "poses": robot["poses"][:3], "openings": robot["openings"][:3],
        "joints": np.zeros((3, 2, 6)), "slip_mm": np.zeros((3, 2)),
        "displacement_mm": np.zeros((3, 2)), "lift_m": np.zeros((3, 2)),
        "hand_index": np.zeros(2, np.int64),
        "object_from_tool0": np.tile(np.eye(4), (3, 1, 1)),
        "world_from_robot": np.tile(np.eye(4), (2, 1, 1)),
        "base_from_tool0": np.tile(np.eye(4), (3, 2, 1, 1)),
    }, {"M": 3, "T": 2})
    write_file(folder.path(oid, "picks"), "picks", picks, **common,
               attrs={"failure_types": json.dumps(FAILURE_TYPES),
                      "params": json.dumps({"gripper_id": "robotiq_2f85"})})
    return pair_scores, failure


def test_view_shows_the_runs_selection_and_pick_checks(run, tmp_path):
    copy = tmp_path / "selected"
    shutil.copytree(run, copy)
    oid = "builtin/mug-0"
    pair_scores, _ = _write_selection_and_picks(copy, oid)
    path = tmp_path / "sel.rrd"
    view(copy, objects=[oid], sink=f"save:{path}")
    data = read_rrd(path)
    table = read_file(RunFolder(copy).path(oid, "labels"), "labels")[0]
    nets = [r["Scalars:scalars"][0] for r in with_component(data["/pairs/scores/net"], "Scalars:scalars")]
    np.testing.assert_allclose(nets, pair_scores[table["robot_index"], table["hand_index"]], rtol=1e-6)
    colors = [with_component(data[f"/world/picks/cograsp/{j}"], "Points3D:colors")[0]["Points3D:colors"][0]
              for j in range(3)]
    r, g, b = (int(c) for c in rl.ramp_colors(np.array([1.0]))[0])
    assert colors[0] == (r << 24 | g << 16 | b << 8 | 255) != colors[2]  # packed RGBA, green
    (md,) = with_component(data["/picks/cograsp"], "TextDocument:text")
    text = md["TextDocument:text"][0]
    assert "| 1 | 50% | 50% | 100% | drop 1 |" in text and "unreachable 2" in text
    (rate,) = with_component(data["/picks/rates/cograsp/success"], "Scalars:scalars")
    assert rate["Scalars:scalars"] == [pytest.approx(0.5)]  # 3 of 6 picks


def test_stream_logs_picks_and_training_curves(run, tmp_path):
    from cograsp.training.train import TrainEvent

    copy = tmp_path / "streamed"
    shutil.copytree(run, copy)
    _write_selection_and_picks(copy, "builtin/box-0")
    path = tmp_path / "stream2.rrd"
    with RerunSink.from_option(f"save:{path}") as sink:
        sink.log_run_file(RunFolder(copy), "builtin/box-0", "object")
        sink.log_run_file(RunFolder(copy), "builtin/box-0", "picks")
        for step in (1, 2):
            sink.log_training(TrainEvent("step", 0, step, 2, 1.0 / step))
        sink.log_training(TrainEvent("epoch", 0, 2, 2, 0.75, {"val_auroc": 0.8, "val_f1": float("nan"),
                                                            "epoch": 0}))
    data = read_rrd(path)
    assert len(with_component(data["/world/picks/cograsp/2"], "Points3D:positions")) == 1
    assert [r["step"] for r in with_component(data["/metrics/train/loss"], "Scalars:scalars")] == [1, 2]
    (auc,) = with_component(data["/metrics/val/auroc"], "Scalars:scalars")
    assert auc["Scalars:scalars"] == [pytest.approx(0.8)] and auc["step"] == 2
    assert "/metrics/val/f1" not in data  # NaN metrics are left out, not drawn as gaps
    with pytest.raises(Exception, match="pick method"):
        rl.log_picks(None, "nobody", {}, None, failure_types=())


def test_spawn_without_a_display_is_refused_at_once(monkeypatch):
    from cograsp.viz.sink import headless, open_recording

    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert headless()
    with pytest.raises(DataError, match="needs a display .* save:FILE"):
        open_recording(parse_sink("spawn"))
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert not headless()
