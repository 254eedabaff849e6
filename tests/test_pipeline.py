"""End to end: the main job on tiny settings, determinism across executors, and the CLI as a
user types it (exit codes, messages, nothing half-written)."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cograsp.cli import PIPELINE_STAGES, app
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.store import read_file

runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def _selected_copy(tiny_run, dest):
    """A copy of the tiny run in which every object has a selection, as a user's
    `cograsp select --run` after the pipeline gives them."""
    shutil.copytree(tiny_run, dest)
    res = invoke("--quiet", "select", "--run", str(dest), "--executor", "serial")
    assert res.exit_code == 0, res.output
    assert RunFolder(dest).units("selection") == RunFolder(dest).units("object")
    return dest


def _datasets(path):
    """Every dataset of a file (provenance attributes excluded by construction)."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def test_pipeline_writes_a_valid_run(tiny_run):
    run = RunFolder(tiny_run)
    assert sorted(run.units("object")) == ["builtin/box-0", "builtin/mug-0", "builtin/screwdriver-0"]
    assert len(run.units("views")) == 3 and len(run.units("completion")) == 3
    assert run.units("scene") == ["scene-000"]
    assert (tiny_run / "config.toml").is_file()
    res = invoke("inspect", str(tiny_run))
    assert res.exit_code == 0 and "valid" in res.output, res.output
    # config section recorded in every file
    _, attrs = read_file(run.path("builtin/mug-0", "views"), "views")
    assert json.loads(attrs["config"])["render"]["n_views"] == 2
    # rerun is a no-op
    res = invoke("pipeline", "--out", str(tiny_run))
    assert res.exit_code == 0
    assert "up to date" in res.output


def test_objects_have_parts_regions_and_rest_on_the_table(tiny_run):
    run = RunFolder(tiny_run)
    for oid in run.units("object"):
        rec = ObjectRecord.load(run.path(oid, "object"))
        assert len(rec.face_parts) == len(rec.faces)
        assert rec.face_parts.min() >= 0 and rec.face_parts.max() < len(rec.part_names)
        assert rec.volume.is_volume
        lowest = (rec.world_from_object[:3, :3] @ rec.vertices.T).T[:, 2] + rec.world_from_object[2, 3]
        assert abs(lowest.min()) < 1e-4
    mug = ObjectRecord.load(run.path("builtin/mug-0", "object"))
    handle = mug.part_names.index("handle")
    assert mug.region_mask.any() and np.all(mug.face_parts[mug.region_mask] == handle)


def test_partial_points_lie_on_the_mesh(tiny_run):
    import trimesh

    run = RunFolder(tiny_run)
    for oid in run.units("views"):
        arrays, _ = read_file(run.path(oid, "views"), "views")
        rec = ObjectRecord.load(run.path(oid, "object"))
        pts = arrays["cloud/points_in_object"]
        assert len(pts) > 0
        sample = pts[:: max(1, len(pts) // 400)]
        _, dist, _ = trimesh.proximity.closest_point(rec.mesh, sample)
        assert dist.max() < 1e-3, f"{oid}: {dist.max() * 1000:.2f} mm off the surface"
        # points_in_object = object_from_world @ world_from_camera @ points_in_camera, view 0
        o = arrays["cloud/offsets"]
        cam = arrays["cloud/points_in_camera"][o[0]:o[1]].astype(np.float64)
        world = (arrays["cameras/world_from_camera"][0] @ np.c_[cam, np.ones(len(cam))].T).T
        obj = (np.linalg.inv(arrays["world_from_object"]) @ world.T).T[:, :3]
        np.testing.assert_allclose(obj, arrays["cloud/points_in_object"][o[0]:o[1]], atol=1e-5)
        # segmentation: object pixels per view match the cloud sizes
        seg = arrays["segmentation"]
        np.testing.assert_array_equal((seg == 1).sum(axis=(1, 2)), np.diff(o))


def test_completion_is_on_the_surface(tiny_run):
    import trimesh

    run = RunFolder(tiny_run)
    arrays, _ = read_file(run.path("builtin/mug-0", "completion"), "completion")
    assert arrays["points"].shape == (512, 3)
    rec = ObjectRecord.load(run.path("builtin/mug-0", "object"))
    _, dist, _ = trimesh.proximity.closest_point(rec.volume, arrays["points"][:200])
    assert dist.max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(arrays["normals"], axis=1), 1.0, atol=1e-5)


def test_serial_and_two_workers_give_equal_datasets(tiny_run, tmp_path):
    """The data stages (the ones spread over workers) on a 2-worker pool; the steps after them
    train in the command's process and select / check the objects the shipped net never saw
    (a slow test in test_ray.py compares the whole pipeline on the pool)."""
    pool = tmp_path / "pool"
    res = invoke("--quiet", "pipeline", "--preset", "tiny", "--out", str(pool), "--executor", "process",
                 "--workers", "2", "--until", "label")
    assert res.exit_code == 0, res.output
    a, b = RunFolder(tiny_run), RunFolder(pool)
    data = sorted(rel for rel, entry in a.files.items() if entry.stage in PIPELINE_STAGES)
    assert data and sorted(b.files) == data
    for rel in data:
        da, db = _datasets(tiny_run / rel), _datasets(pool / rel)
        assert sorted(da) == sorted(db), rel
        for name in da:
            np.testing.assert_array_equal(da[name], db[name], err_msg=f"{rel}:{name}")


def test_tampered_and_truncated_files_are_caught_and_recomputed(tiny_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(tiny_run, run)
    views = RunFolder(run).path("builtin/box-0", "views")
    data = bytearray(views.read_bytes())
    data[len(data) // 2] ^= 0xFF
    views.write_bytes(bytes(data))
    completion = RunFolder(run).path("builtin/mug-0", "completion")
    completion.write_bytes(completion.read_bytes()[:500])
    res = invoke("inspect", str(run))
    assert res.exit_code == 1
    assert "box-0/views.h5: sha256 differs" in res.output and "mug-0/completion.h5" in res.output
    res = invoke("--quiet", "pipeline", "--out", str(run))
    assert res.exit_code == 0, res.output
    assert invoke("inspect", str(run)).exit_code == 0


def test_bad_config_and_selector_fail_cleanly_and_change_nothing(tiny_run, tmp_path):
    before = {p: p.read_bytes() for p in tiny_run.rglob("*") if p.is_file()}
    bad = tmp_path / "bad.toml"
    bad.write_text("[render]\nn_views = -1\ncolour = 'red'\n")
    res = invoke("render", "--run", str(tiny_run), "--config", str(bad))
    assert res.exit_code == 1
    assert str(bad) in res.output and "render.n_views: -1 is below" in res.output and "unknown key render.colour" in res.output
    assert "Traceback" not in res.output
    res = invoke("render", "--run", str(tiny_run), "--objects", "builtin/mugg-0")
    assert res.exit_code == 1 and "unknown family" in res.output.lower() or "mugg" in res.output
    res = invoke("render", "--run", str(tiny_run), "--objects", "ycb/999_nothing")
    assert res.exit_code == 1 and "cograsp objects import ycb" in res.output
    res = invoke("render", "--run", str(tiny_run), "--set", "render.n_views=banana")
    assert res.exit_code == 1 and "expected an integer" in res.output
    # millimetres for metres: refused before anything renders
    res = invoke("render", "--run", str(tiny_run), "--set", "render.radius_min=450", "--set", "render.radius_max=700")
    assert res.exit_code == 1 and "render.radius_min: 450" in res.output and "Traceback" not in res.output
    after = {p: p.read_bytes() for p in tiny_run.rglob("*") if p.is_file()}
    assert before == after


def test_inspect_a_single_file_and_schema_doc(tiny_run, tmp_path):
    path = RunFolder(tiny_run).path("builtin/mug-0", "object")
    res = invoke("inspect", str(path))
    assert res.exit_code == 0 and "mesh/vertices" in res.output
    doc = tmp_path / "schema.md"
    assert invoke("inspect", "--schema-doc", str(doc)).exit_code == 0
    text = doc.read_text()
    assert "`views.h5`" in text and "cloud/points_in_object" in text


def test_docs_schema_is_generated_from_the_schema():
    from pathlib import Path

    from cograsp.schema import KINDS, markdown
    from cograsp.stages import load_stages

    load_stages()
    # kinds registered by the package only (test modules register toy kinds of their own)
    ours = {k: v for k, v in KINDS.items() if k not in ("toy", "toy2")}
    doc = Path(__file__).resolve().parents[1] / "docs" / "schema.md"
    assert doc.read_text() == markdown(ours), "docs/schema.md is stale: run `cograsp inspect --schema-doc docs/schema.md`"


def test_help_answers(tmp_path):
    for args in (["--help"], ["render", "--help"], ["objects", "import", "ycb", "--help"], ["pipeline", "--help"]):
        res = invoke(*args)
        assert res.exit_code == 0 and "Usage" in res.output
    assert "--objects" in invoke("render", "--help").output


def test_pipeline_streams_to_rerun_with_the_default_layout(tiny_run, tmp_path):
    """`cograsp pipeline --rerun save:FILE` (the viewer issue's done-when): the recording
    carries the default blueprint (time panel on the `object` timeline) and what the steps
    recomputed: labels, the training curves and the pick checks."""
    pytest.importorskip("rerun")
    import rerun.chunk as rrc
    from test_viz import read_rrd, with_component

    run = tmp_path / "streamed"
    shutil.copytree(tiny_run, run)
    RunFolder(run).path("builtin/mug-0", "labels").unlink()  # relabel one object
    # and check an object with robot-centric picks again (its selection, by the shipped net,
    # does not read labels)
    folder = RunFolder(run)
    tested = next(o for o in folder.units("picks_baseline")
                  if read_file(folder.path(o, "picks_baseline"), "picks_baseline")[0]["failure"].size)
    for kind in ("picks", "picks_baseline", "picks_candidates"):
        folder.path(tested, kind).unlink()
    rrd = tmp_path / "run.rrd"
    res = invoke("--quiet", "pipeline", "--out", str(run), "--rerun", f"save:{rrd}")
    assert res.exit_code == 0, res.output
    reader = rrc.RrdReader(rrd)
    (blueprint,) = reader.blueprints()
    names, timelines = set(), set()
    for chunk in reader.store(store=blueprint).stream():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:display_name" in batch.schema.names:
            names.update(v[0] for v in batch.column("ViewBlueprint:display_name").to_pylist() if v)
        if "TimePanelBlueprint:timeline" in batch.schema.names:
            timelines.update(v[0] for v in batch.column("TimePanelBlueprint:timeline").to_pylist() if v)
    assert {"current pair", "pick checks", "training curves (step)", "picks: cograsp"} <= names
    assert timelines == {"object"}
    data = read_rrd(rrd)
    assert len(with_component(data["/pairs/balance"], "BarChart:values")) == 1  # the mug's labels
    assert len(with_component(data["/metrics/train/loss"], "Scalars:scalars")) >= 2
    assert with_component(data.get("/metrics/val/auroc", []), "Scalars:scalars")
    checked = [p for p in data if p.startswith("/world/picks/cograsp/")]
    assert checked and all(with_component(data[p], "Points3D:positions") for p in checked)
    rates = with_component(data["/picks/rates/robot-centric/success"], "Scalars:scalars")
    assert len(rates) == 1  # streamed: the rates of the one object checked again


def test_check_gui_needs_a_display(tiny_run, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = invoke("check", "--run", str(tiny_run), "--gui")
    assert res.exit_code == 1 and "needs a display" in res.output and "xvfb-run" in res.output


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs Xvfb (Debian xvfb)")
def test_check_gui_watches_one_pick_on_a_virtual_screen(tiny_run):
    import subprocess
    import sys
    from pathlib import Path

    before = (tiny_run / "manifest.json").read_bytes()
    exe = Path(sys.executable).parent / "cograsp"
    oid = RunFolder(tiny_run).units("selection")[0]
    res = subprocess.run(["xvfb-run", "-a", str(exe), "check", "--run", str(tiny_run), "--gui",
                          "--objects", oid], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{oid} grasp 0:" in res.stdout and "stable" in res.stdout
    assert (tiny_run / "manifest.json").read_bytes() == before  # watching writes nothing


def test_select_and_check_default_to_the_runs_objects(tiny_run, tmp_path):
    """Without --objects, select and check work on the objects the run has, never on the
    config's default set (which would compute every upstream stage for new objects)."""
    run = tmp_path / "own"
    shutil.copytree(tiny_run, run)
    cfg = (run / "config.toml").read_text()
    import re

    cfg, n = re.subn(r'(?m)^objects = ".*"$', 'objects = "builtin/hammer-0"', cfg, count=1)
    assert n == 1
    (run / "config.toml").write_text(cfg)
    ckpt = run / "training" / "checkpoints" / "best.pt"
    for args in (("select", "--checkpoint", str(ckpt)), ("check",)):
        res = invoke("--quiet", *args, "--run", str(run))
        assert res.exit_code == 0, res.output
    assert not (run / "objects" / "builtin" / "hammer-0").exists()
    assert "builtin/hammer-0" not in RunFolder(run).units("object")


# -- a new user's first hour (the README tour's issue): each of these failed before its fix ----

def _cograsp_exe():
    import sys
    from pathlib import Path

    return str(Path(sys.executable).parent / "cograsp")


def test_every_file_kind_resolves_in_a_fresh_process(tmp_path):
    """Kinds that later stages register (picks...) resolve without their modules imported
    first: `cograsp view` on a run with pick checks used to fail with KeyError: 'picks'."""
    import subprocess
    import sys

    code = ("from cograsp.run import RunFolder; r = RunFolder('run'); "
            "print(r.rel_path('builtin/mug-0', 'picks'), r.rel_path('builtin/mug-0', 'picks_baseline'))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["objects/builtin/mug-0/picks.h5", "objects/builtin/mug-0/picks_baseline.h5"]
    from cograsp.errors import SchemaError
    from cograsp.schema import file_kind

    with pytest.raises(SchemaError, match="unknown file kind 'pickz'"):
        file_kind("pickz")


def test_select_defaults_to_the_shipped_net_and_takes_a_run_folder(tiny_run, tmp_path):
    """Without --checkpoint, select uses the shipped pretrained net (the run's config keeps
    "" for it); --checkpoint RUN uses that run's own training, and the config remembers it."""
    from cograsp.training.stage import shipped_checkpoint

    run = tmp_path / "own"
    shutil.copytree(tiny_run, run)
    res = invoke("--quiet", "select", "--run", str(run), "--objects", "builtin/mug-0")
    assert res.exit_code == 0, res.output
    _, attrs = read_file(RunFolder(run).path("builtin/mug-0", "selection"), "selection")
    assert attrs["checkpoint"] == str(shipped_checkpoint())
    assert RunFolder(run).load_config().select.checkpoint == ""
    res = invoke("--quiet", "select", "--run", str(run), "--objects", "builtin/mug-0", "--checkpoint", str(run))
    assert res.exit_code == 0, res.output
    _, attrs = read_file(RunFolder(run).path("builtin/mug-0", "selection"), "selection")
    own = str((run / "training" / "checkpoints" / "best.pt").resolve())
    assert attrs["checkpoint"] == own and RunFolder(run).load_config().select.checkpoint == own
    shutil.rmtree(run / "training")
    res = invoke("select", "--run", str(run), "--checkpoint", str(run))
    assert res.exit_code == 1 and "checkpoint not found" in res.output and "cograsp train --run" in res.output


def test_check_and_select_without_results_name_the_step_before(tmp_path):
    """Without --objects and with nothing to work on, they say which command comes first
    instead of computing every stage for the config's default objects (and failing there)."""
    run = tmp_path / "empty"
    for args, first in ((("check",), "cograsp select --run"), (("select",), "cograsp robot-grasps --run")):
        res = invoke(*args, "--run", str(run))
        assert res.exit_code == 1 and first in res.output, res.output
    assert not (run / "manifest.json").exists() and not (run / "objects").exists()


def test_a_run_that_is_a_file_is_named(tmp_path):
    path = tmp_path / "run.txt"
    path.write_text("not a folder")
    for args in (("render", "--run", str(path)), ("pipeline", "--out", str(path))):
        res = invoke(*args)
        assert res.exit_code == 1 and f"{path}: is a file, not a run folder" in res.output, res.output
    assert path.read_text() == "not a folder"


def test_unknown_set_section_is_named(tmp_path):
    res = invoke("render", "--run", str(tmp_path / "r"), "--set", "labels.nope=1")
    assert res.exit_code == 1
    assert "unknown section [labels]" in res.output and "label" in res.output, res.output


def _wait_for(predicate, seconds: float, what: str) -> None:
    import time

    deadline = time.monotonic() + seconds
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def test_ctrl_c_in_train_stops_at_a_batch_keeps_last_pt_and_resumes(tiny_run, tmp_path):
    """One epoch numbering (log lines and the final line agree); Ctrl-C stops after a batch,
    exits 130, keeps last.pt the last complete epoch and prints the --resume command."""
    import re
    import signal
    import subprocess

    from cograsp.training.train import epochs_done, load_checkpoint

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("training"))
    out = tmp_path / "train"
    cmd = [_cograsp_exe(), "train", "--run", str(run), "--out", str(out), "--epochs", "500"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: epochs_done(out / "checkpoints" / "last.pt") >= 1 or proc.poll() is not None,
                  600, "the first epoch")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "training interrupted" in stderr and "--resume" in stderr and "Traceback" not in stderr
    done = epochs_done(out / "checkpoints" / "last.pt")
    assert 1 <= done < 500
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert len(ckpt["metrics"]["history"]) == done  # no half epoch in it
    assert (out / "checkpoints" / f"epoch-{done:04d}.pt").is_file()
    assert not (out / "checkpoints" / f"epoch-{done + 1:04d}.pt").exists()
    res = subprocess.run([*cmd[:-1], str(done + 1), "--resume"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    logged = re.findall(r"epoch (\d+): loss", res.stderr)
    assert logged == [str(done + 1)]  # the resumed run logs the next epoch, numbered from 1
    best = re.search(r"\(epoch (\d+)\)", res.stdout)
    assert best and 1 <= int(best.group(1)) <= done + 1
    assert epochs_done(out / "checkpoints" / "last.pt") == done + 1


def test_the_main_job_resumes_keeps_or_sets_aside_its_training_folder(tmp_path):
    """A training killed in its first epoch (a folder, no checkpoint) starts over rather than
    being reported as trained on other labels; a checkpoint newer than the labels is kept (and
    resumed), an older one set aside."""
    import os

    from cograsp.cli import training_state

    training = tmp_path / "training"
    assert training_state(training, 100.0, False) == "new"
    (training / "checkpoints").mkdir(parents=True)
    (training / "split.json").write_text("{}")
    assert training_state(training, 100.0, False) == "empty"
    assert training_state(training, 100.0, True) == "empty"
    last = training / "checkpoints" / "last.pt"
    last.write_bytes(b"x")
    os.utime(last, (200.0, 200.0))
    assert training_state(training, 100.0, False) == "fresh"
    assert training_state(training, 300.0, False) == "stale"
    best = training / "checkpoints" / "best.pt"
    best.write_bytes(b"x")
    os.utime(best, (50.0, 50.0))  # best.pt decides when there is one
    assert training_state(training, 100.0, False) == "stale"
    os.utime(best, (150.0, 150.0))
    assert training_state(training, 100.0, False) == "fresh"
    assert training_state(training, 100.0, True) == "forced"


def test_ctrl_c_in_the_pipeline_says_what_was_kept_and_how_to_resume(tmp_path):
    import os
    import signal
    import subprocess

    run = tmp_path / "run"
    cmd = [_cograsp_exe(), "pipeline", "--preset", "tiny", "--out", str(run)]
    # in its own session, so the Ctrl-C goes to its whole process group, as from a terminal,
    # with SIGINT at its default whatever the test session inherited (Python keeps an
    # inherited "ignore")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        # mid-run in a pooled stage (the command waits on its workers): the first views.h5
        _wait_for(lambda: any(k.endswith("views.h5") for k in RunFolder(run).files)
                  or proc.poll() is not None, 600, "the first finished views.h5")
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted" in stderr and str(run / "manifest.json") in stderr
    assert "cograsp pipeline --preset tiny --out" in stderr
    res = invoke("inspect", str(run))
    assert res.exit_code == 0, res.output  # what was kept is valid


def test_selection_hands_come_from_the_predicted_region(tiny_run, tmp_path):
    """The net selects against hands made from the region predicted from the object alone
    (region.h5), never from the annotation (ground truth for scoring only); every file says
    which region its hands came from; select.hands = run is the oracle-region bound."""
    folder = RunFolder(_selected_copy(tiny_run, tmp_path / "all"))
    for oid in folder.units("selection"):
        rec = ObjectRecord.load(folder.path(oid, "object"))
        region, _ = read_file(folder.path(oid, "region"), "region")
        _, hands_attrs = read_file(folder.path(oid, "hands"), "hands")
        _, attrs = read_file(folder.path(oid, "selection"), "selection")
        assert region["predicted"].shape == (len(rec.faces),)
        # the tiny set: mug and screwdriver have part regions, the box is annotated "anywhere"
        assert hands_attrs["region_source"] == ("annotation" if rec.region_mask.any() else "anywhere")
        source = "predicted" if region["predicted"].any() else "none"
        assert attrs["hands"] in (source, f"run ({source} region)")
    run = tmp_path / "oracle"
    shutil.copytree(folder.root, run)
    oid = next(o for o in folder.units("selection")
               if ObjectRecord.load(folder.path(o, "object")).region_mask.any())
    res = invoke("--quiet", "select", "--run", str(run), "--objects", oid, "--set", "select.hands=run")
    assert res.exit_code == 0, res.output
    arrays, attrs = read_file(RunFolder(run).path(oid, "selection"), "selection")
    hands, _ = read_file(RunFolder(run).path(oid, "hands"), "hands")
    assert attrs["hands"] == "run (annotation region)" and arrays["pair_scores"].shape[1] == len(hands["vertices"])
    # the hand stage itself can be steered to the prediction (what it does for unannotated objects)
    res = invoke("--quiet", "hand-grasps", "--run", str(run), "--objects", oid, "--region", "predicted")
    assert res.exit_code == 0, res.output
    region, _ = read_file(RunFolder(run).path(oid, "region"), "region")
    _, hands_attrs = read_file(RunFolder(run).path(oid, "hands"), "hands")
    assert hands_attrs["region_source"] == ("predicted" if region["predicted"].any() else "none")
    res = invoke("--quiet", "hand-grasps", "--run", str(run), "--objects", oid, "--region", "sideways")
    assert res.exit_code != 0 and "sideways" in res.output


def test_cross_validation_selects_each_object_with_the_net_that_never_saw_it(tiny_run, tmp_path):
    """`train --folds 3` on the three tiny objects: one net per fold; `select` and `evaluate`
    take the folds map by default; every object is selected and scored by its own fold's net,
    whose training and validation objects exclude it."""
    run = tmp_path / "cv"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("training", "selection.h5"))
    res = invoke("--quiet", "train", "--run", str(run), "--folds", "3")
    assert res.exit_code == 0, res.output
    folds = json.loads((run / "training" / "folds" / "folds.json").read_text())
    assert sorted(folds["test_objects"]) == sorted(RunFolder(run).units("labels"))
    for e in folds["entries"]:
        split = json.loads((run / "training" / "folds" / f"fold-{e['fold']}" / "split.json").read_text())
        assert split["test_objects"] == e["test_objects"] and split["fold"] == [e["fold"], 3]
        assert not set(e["test_objects"]) & (set(split["train_objects"]) | set(split["val_objects"]))
    res = invoke("--quiet", "select", "--run", str(run), "--objects", ",".join(folds["test_objects"]))
    assert res.exit_code == 0, res.output
    for oid, k in folds["test_objects"].items():
        _, attrs = read_file(RunFolder(run).path(oid, "selection"), "selection")
        assert attrs["checkpoint"].endswith(f"fold-{k}/checkpoints/best.pt")
    res = invoke("--quiet", "evaluate", "--run", str(run))
    assert res.exit_code == 0, res.output
    table = json.loads((run / "reports" / "table1.json").read_text())
    assert sorted(table["settings"]["object_ids"]) == sorted(
        o for o in folds["test_objects"] if read_file(RunFolder(run).path(o, "robot"), "robot")[0]["poses"].size)
    # an object left out is listed with its reason, not hidden
    assert set(table["settings"]["object_ids"]) | set(table["settings"]["not_evaluated"]) == set(folds["test_objects"])
    for oid, why in table["settings"]["not_evaluated"].items():
        assert f"{oid} ({why})" in (run / "reports" / "table1.md").read_text()


def test_check_writes_candidates_and_table2_reports_the_named_objects(tiny_run, tmp_path):
    """`cograsp check` (here through the pipeline) also checks K seeded random candidates
    under the same trials, with execution noise; `evaluate picks --objects` reports just those
    objects, names them, and refuses one without pick checks."""
    folder = RunFolder(tiny_run)
    assert folder.units("picks_candidates") == folder.units("picks")  # every object
    for oid in folder.units("picks_candidates"):
        arrays, attrs = read_file(folder.path(oid, "picks_candidates"), "picks_candidates")
        robot, _ = read_file(folder.path(oid, "robot"), "robot")
        rows = arrays["candidate_indices"]
        assert len(rows) == min(len(robot["poses"]), 4) == len(set(rows.tolist()))  # tiny: K = 4
        np.testing.assert_array_equal(arrays["poses"], robot["poses"][rows])
        assert attrs["n_candidates"] == len(robot["poses"])
        selected, _ = read_file(folder.path(oid, "picks"), "picks")
        for name in ("object_yaw", "object_offset", "base_distance", "hand_index"):  # same trials
            np.testing.assert_array_equal(arrays[name], selected[name])
        assert json.loads(attrs["params"])["execution_noise"] == [0.002, 0.03]
    data = json.loads((tiny_run / "reports" / "table2.json").read_text())
    assert data["methods"] == ["cograsp", "robot-centric", "random", "candidates", "oracle", "oracle-held-out"]
    # the ceiling counts every robot candidate of the object, and no row leaves more free
    from cograsp.labelers.picks import region_clear

    for oid, e in data["ceiling"]["objects"].items():
        rec = ObjectRecord.load(folder.path(oid, "object"))
        robot, _ = read_file(folder.path(oid, "robot"), "robot")
        assert e["candidates"] == len(robot["poses"])
        assert e["clear"] == int(region_clear(rec, robot["poses"], robot["openings"]).sum())
        for m in data["methods"]:
            assert data["objects"][oid][m]["region_free"]["rate"] <= e["ceiling"] + 1e-12, (oid, m)
    for m in data["methods"]:
        assert data["rows"]["overall"][m]["region_free"]["rate"] <= data["ceiling"]["overall"] + 1e-12, m
    # the pipeline checks and reports what its selecting net never saw: with the shipped net,
    # every object of the run (the run's own net would report its split's test objects, below)
    test = json.loads((tiny_run / "training" / "split.json").read_text())["test_objects"]
    assert data["object_ids"] == folder.units("picks") == folder.units("object")
    run = _selected_copy(tiny_run, tmp_path / "copy")
    res = invoke("--quiet", "check", "--run", str(run))  # every object with a selection
    assert res.exit_code == 0, res.output
    assert RunFolder(run).units("picks") == RunFolder(run).units("selection") == RunFolder(run).units("object")
    # by default every checked object the selecting net never saw: the shipped net saw none of
    # these; with the run's own net, only its split's test objects
    res = invoke("evaluate", "picks", "--run", str(run))
    every = RunFolder(run).units("picks")
    text = (run / "reports" / "table2.md").read_text()
    assert res.exit_code == 0 and f"Objects ({len(every)}): {', '.join(every)}" in text
    assert "CoGrasp's selections: pruning net" in text and "pruning_net.pt" in text
    own = tmp_path / "own-net"
    shutil.copytree(run, own)
    res = invoke("--quiet", "select", "--run", str(own), "--checkpoint", str(own))
    assert res.exit_code == 0, res.output
    res = invoke("--quiet", "check", "--run", str(own))
    assert res.exit_code == 0, res.output
    res = invoke("evaluate", "picks", "--run", str(own))
    assert res.exit_code == 0 and f"Objects ({len(test)}): {', '.join(test)}" in (own / "reports" / "table2.md").read_text()
    seen = json.loads((tiny_run / "training" / "split.json").read_text())["train_objects"][0]
    res = invoke("evaluate", "picks", "--run", str(own), "--objects", seen)
    assert res.exit_code == 1 and f"trained on or chose its checkpoint with {seen}" in res.output, res.output
    res = invoke("evaluate", "picks", "--run", str(run), "--objects", "builtin/mug-0,builtin/box-*")
    assert res.exit_code == 0, res.output
    text = (run / "reports" / "table2.md").read_text()
    assert "Objects (2): builtin/mug-0, builtin/box-0" in text and "screwdriver" not in text
    assert "| oracle (best P of K" in text and "both: stable and leaves it free" in text
    res = invoke("evaluate", "picks", "--run", str(run), "--objects", "builtin/mug-0,builtin/hammer-0")
    assert res.exit_code == 1 and "no picks.h5 for builtin/hammer-0" in res.output, res.output


def test_hand_stage_hold_test_keeps_only_held_hands(tiny_run, tmp_path):
    """hands.keep_held runs the PyBullet hold test in the hand stage: hands.h5 gets held (all
    true once filtered), the hold rate over the hands tested and the test's settings; the file
    validates against the schema."""
    from cograsp.store import validate_file

    run = tmp_path / "hold"
    shutil.copytree(tiny_run, run)
    oid = "builtin/box-0"
    res = invoke("--quiet", "hand-grasps", "--run", str(run), "--objects", oid,
                 "--set", "hands.keep_held=true")
    assert res.exit_code == 0, res.output
    path = RunFolder(run).path(oid, "hands")
    arrays, attrs = read_file(path, "hands")
    assert arrays["held"].dtype == bool and arrays["held"].all()
    assert attrs["n_held"] == len(arrays["vertices"]) == len(arrays["pose"]) == attrs["n_accepted"]
    assert 0 < attrs["n_tested"] and attrs["hold_rate"] == pytest.approx(attrs["n_held"] / attrs["n_tested"])
    assert json.loads(attrs["hold_params"])["max_displacement_m"] == 0.02
    assert attrs["outcome"] == ("ok" if attrs["n_held"] >= 6 else "shortfall")
    assert validate_file(path) == []


def test_infer_round_trips_on_a_rendered_scene(tiny_run, tmp_path):
    """`cograsp infer` on the tiny run's cluttered scene, first from the scene, then from the
    files a camera would give (16-bit PNG depth in mm, PNG mask, intrinsics and camera_from_base
    JSON): valid files, consistent frames, the table under the object, grasps at the object."""
    from PIL import Image

    from cograsp.store import validate_file

    scene = tiny_run / "scenes" / "scene-000"
    arrays, attrs = read_file(scene / "scene.h5", "scene")
    ids = json.loads(attrs["object_ids"])
    oid = "builtin/screwdriver-0"
    key = ids.index(oid) + 1
    small = ["--robot-grasps", "16", "--hands", "2", "--set", "hands.steps=40", "--checkpoint", str(tiny_run)]
    out = tmp_path / "from-scene"
    res = invoke("--quiet", "infer", "--scene", str(scene), "--instance", oid, "--out", str(out), *small,
                 "--rerun", f"save:{tmp_path / 'infer.rrd'}")
    assert res.exit_code == 0, res.output
    assert validate_file(out / "inference.h5") == []
    assert (tmp_path / "infer.rrd").stat().st_size > 0
    inf, inf_attrs = read_file(out / "inference.h5", "inference")
    doc = json.loads((out / "grasps.json").read_text())
    assert len(doc["grasps"]) == len(inf["robot/ranking"]) > 0, doc["robot_message"]
    split = json.loads((tiny_run / "training" / "split.json").read_text())
    assert doc["object_id"] == oid
    assert doc["checkpoint_saw_object"] == (oid in split["train_objects"] + split["val_objects"])
    c_hat = [g["c_hat"] for g in doc["grasps"]]
    assert c_hat == sorted(c_hat, reverse=True) and all(0 <= c <= 1 for c in c_hat)
    # the net scored the quality gate's candidates only: those are the ranked ones, NaN elsewhere
    scored = ~np.isnan(inf["robot/pair_scores"]).any(axis=1)
    assert set(np.flatnonzero(scored)) == set(inf["robot/ranking"].tolist())
    assert np.isnan(inf["robot/scores"][~scored]).all()
    # frames: the scene's world is the base; the table found is its z = 0, up is its +z
    base_from_object = inf["base_from_object"]
    assert np.allclose(base_from_object[:3, 2], [0, 0, 1], atol=0.02)
    assert abs(base_from_object[2, 3]) < 0.005
    world_from_camera = arrays["cameras/world_from_camera"][0]
    np.testing.assert_allclose(world_from_camera @ inf["camera_from_object"], base_from_object, atol=1e-9)
    np.testing.assert_allclose(inf["robot/poses_in_base"], base_from_object @ inf["robot/poses"], atol=1e-9)
    first = doc["grasps"][0]
    np.testing.assert_allclose(first["base_from_gripper"], inf["robot/poses_in_base"][first["candidate"]], atol=1e-5)
    # the grasps close on the screwdriver where it lies (its settled pose in the scene), not on
    # its neighbours: the pad-centre midpoints are nearest to it (contacts may sit up to 15 mm
    # towards the fingertips, and the completion of a 160 x 120 view is rough)
    from scipy.spatial import cKDTree

    from cograsp.datagen.gripper import load_gripper

    gripper = load_gripper(inf_attrs["gripper_id"])
    ranked = inf["robot/ranking"]
    tips = (inf["robot/poses_in_base"][ranked, :3, 3]
            + gripper.depth(inf["robot/openings"][ranked])[:, None] * inf["robot/poses_in_base"][ranked, :3, 2])
    distance = []
    for i, other in enumerate(ids):
        rec = ObjectRecord.load(tiny_run / "objects" / other / "object.h5")
        world_from_object = arrays["world_from_object"][i]
        mesh_in_world = rec.volume_vertices @ world_from_object[:3, :3].T + world_from_object[:3, 3]
        distance.append(cKDTree(mesh_in_world).query(tips)[0])
    distance = np.stack(distance)
    assert np.mean(distance.argmin(axis=0) == key - 1) >= 0.9
    assert np.median(distance[key - 1]) < 0.03
    # the same frame from files, as a camera driver writes them
    depth_mm = np.round(arrays["depth"][0] * 1000).astype(np.uint16)
    Image.fromarray(depth_mm).save(tmp_path / "depth.png")
    Image.fromarray(arrays["segmentation"][0].clip(0).astype(np.uint8)).save(tmp_path / "mask.png")
    k = arrays["cameras/intrinsics"]
    (tmp_path / "k.json").write_text(json.dumps({"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2],
                                                  "width": int(attrs["width"]), "height": int(attrs["height"])}))
    (tmp_path / "cb.json").write_text(json.dumps(np.linalg.inv(world_from_camera).tolist()))
    files = ["--depth", str(tmp_path / "depth.png"), "--intrinsics", str(tmp_path / "k.json"),
             "--mask", str(tmp_path / "mask.png"), "--camera-from-base", str(tmp_path / "cb.json")]
    res = invoke("--quiet", "infer", *files, "--instance", str(key), "--out", str(tmp_path / "from-files"), *small)
    assert res.exit_code == 0, res.output
    again, _ = read_file(tmp_path / "from-files" / "inference.h5", "inference")
    np.testing.assert_allclose(again["base_from_object"], base_from_object, atol=0.005)
    # one clear error per bad input, nothing written
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(tmp_path / "small.png")
    bad = list(files)
    bad[bad.index("--mask") + 1] = str(tmp_path / "small.png")
    res = invoke("infer", *bad, "--instance", str(key), "--out", str(tmp_path / "bad"), *small)
    assert res.exit_code == 1 and "mask is 10 x 10 pixels" in res.output
    assert not (tmp_path / "bad").exists()
    res = invoke("infer", "--out", str(tmp_path / "bad"), "--depth", str(tmp_path / "depth.png"))
    assert res.exit_code == 1 and "missing --intrinsics, --mask" in res.output


def test_evaluate_scenes_checks_infer_from_the_camera_against_the_oracle_fed_rows(tiny_run, tmp_path):
    """`cograsp evaluate scenes`: infer on a cluttered view, its grasps mapped into the true
    object's frame (the fingers meet the true surface), checked under the very trials of the
    run's own checks, and reported beside them; a rerun computes nothing."""
    import trimesh
    from scipy.spatial import cKDTree

    from cograsp.datagen.gripper import gripper_points, load_gripper
    from cograsp.labelers.picks import PickResults, same_trials
    from cograsp.labelers.scene_picks import read_scene_picks

    run = tmp_path / "scenes"
    shutil.copytree(tiny_run, run)
    res = invoke("--quiet", "evaluate", "scenes", "--run", str(run), "--views", "1", "--completions",
                 "learned", "--executor", "serial", "--set", "scene_check.min_points=40")
    assert res.exit_code == 0, res.output
    folder = RunFolder(run)
    assert folder.units("scene_picks") == ["scene-000"]
    blocks, skipped, frames = read_scene_picks(folder.path("scene-000", "scene_picks"), "scene-000")
    assert frames and blocks and {b.method for b in blocks} == {"cograsp", "robot-centric", "random"}
    gripper = load_gripper("robotiq_2f85")
    for b in blocks:
        rec = ObjectRecord.from_arrays(*read_file(folder.path(b.object_id, "object"), "object"))
        own = PickResults.from_arrays(*read_file(folder.path(b.object_id, "picks"), "picks"))
        assert same_trials(b.results, own)  # the oracle-fed checks' placements and hands
        surface = trimesh.sample.sample_surface(trimesh.Trimesh(rec.volume_vertices, rec.volume_faces), 20000,
                                                seed=0)[0]
        pts = gripper_points(gripper, b.results.poses, b.results.openings, n=256)
        nearest = cKDTree(surface).query(pts.reshape(-1, 3))[0].reshape(len(pts), -1).min(axis=1)
        assert np.all(nearest < 0.015), (b.frame, b.method, nearest)  # the grasp is at the true object
    report = json.loads((run / "reports" / "scenes" / "learned" / "table2.json").read_text())
    checked = {b.frame for b in blocks}
    assert set(report["object_ids"]) == checked
    rows = report["rows"]["overall"]
    oracle = rows["CoGrasp, oracle-fed (the run's own selection; mesh)"]
    expect = sum(PickResults.from_arrays(*read_file(folder.path(f.split(" ")[-1], "picks"), "picks")).failure.size
                 for f in checked)
    assert oracle["picks"] == expect  # each frame counts its object's own checks once
    summary = json.loads((run / "reports" / "scenes" / "summary.json").read_text())
    assert summary["coverage"]["learned"]["checked"] == len(checked)
    assert summary["overall"]["learned"]["CoGrasp, oracle-fed (the run's own selection; mesh)"]["picks"] == expect
    before = (run / "manifest.json").read_bytes()
    res = invoke("--quiet", "evaluate", "scenes", "--run", str(run), "--views", "1", "--completions",
                 "learned", "--executor", "serial", "--set", "scene_check.min_points=40")
    assert res.exit_code == 0, res.output
    assert (run / "manifest.json").read_bytes() == before
    assert summary["camera_nets"] == sorted({f["checkpoint"] for f in frames})
    # another net from the camera (scene_check.checkpoint; here the run's own): infer ranks with
    # it, the oracle-fed rows stay the run's, and an object either net saw is not reported
    from cograsp.training.stage import report_objects, resolve_checkpoint

    own = resolve_checkpoint(run)
    res = invoke("--quiet", "evaluate", "scenes", "--run", str(run), "--views", "1", "--completions",
                 "learned", "--executor", "serial", "--set", "scene_check.min_points=40",
                 "--set", f"scene_check.checkpoint={run}")
    assert res.exit_code == 0 or "no frame" in res.output, res.output
    assert (run / "manifest.json").read_bytes() != before  # recomputed for the other net
    blocks2, skipped2, frames2 = read_scene_picks(folder.path("scene-000", "scene_picks"), "scene-000")
    assert {f["checkpoint"] for f in frames2} <= {str(own)}
    scene_ids = json.loads(read_file(folder.path("scene-000", "scene"), "scene")[1]["object_ids"])
    seen_by_own = set(scene_ids) - set(report_objects(own, scene_ids))
    assert seen_by_own  # the run's own net trained on part of the tiny set
    assert {b.object_id for b in blocks2}.isdisjoint(seen_by_own)
    reasons = {e["object"]: e["reason"] for e in skipped2 if e["object"] in seen_by_own}
    assert set(reasons) == seen_by_own
    assert all("camera-fed pruning net trained on it" in r for r in reasons.values())
    # a second set of scenes is named by id; an id the run never rendered is an error
    res = invoke("--quiet", "evaluate", "scenes", "--run", str(run), "--scenes", "scene-000,scene-009")
    assert res.exit_code == 1 and "scene-009 not among the run's scenes (scene-000" in res.output, res.output
    assert RunFolder(run).load_config().scene_check.scenes == ()  # nothing saved from the bad call
    res = invoke("inspect", str(run))
    assert res.exit_code == 0, res.output


def test_evaluate_scenes_without_scenes_says_how_to_render_them(tmp_path):
    res = invoke("evaluate", "scenes", "--run", str(tmp_path))
    assert res.exit_code != 0
    assert "render.scenes" in res.output


def test_check_pose_sets_the_object_on_its_nearest_resting_face(tiny_run):
    from scipy.spatial.transform import Rotation

    from cograsp.labelers.scene_picks import check_pose

    rec = ObjectRecord.from_arrays(*read_file(RunFolder(tiny_run).path("builtin/mug-0", "object"), "object"))
    rest = rec.world_from_object

    def lowest(pose):
        return (rec.volume_vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2].min()

    turned = rest.copy()  # on its resting face, turned and moved: kept as it is
    turned[:3, :3] = Rotation.from_euler("z", 1.0).as_matrix() @ rest[:3, :3]
    turned[:3, 3] += [0.3, -0.2, 0.0]
    pose, tilt = check_pose(rec, turned)
    assert tilt < 1e-6 and np.allclose(pose, turned, atol=1e-9)
    leaning = rest.copy()  # tipped 12 deg about x and lifted: set back down on that face
    leaning[:3, :3] = Rotation.from_euler("x", np.radians(12)).as_matrix() @ rest[:3, :3]
    leaning[:3, 3] += [0.1, 0.0, 0.05]
    pose, tilt = check_pose(rec, leaning)
    assert abs(tilt - 12.0) < 1e-6
    assert np.allclose(pose[:3, :3].T @ [0, 0, 1], rest[:3, :3].T @ [0, 0, 1], atol=1e-9)
    assert np.allclose(pose[:2, 3], leaning[:2, 3]) and abs(lowest(pose)) < 1e-9


def test_a_run_file_changed_in_place_is_refused_by_every_reader(tiny_run, tmp_path):
    """Bytes changed inside a file can leave HDF5 that still opens with garbage in it (indices
    of 1e16): every reader checks the file against the run's manifest and refuses it, naming
    the file, before anything is written under the name asked for."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    labels = RunFolder(run).path("builtin/mug-0", "labels")
    with h5py.File(labels, "r+") as f:
        f["hand_index"][0] = 10**16
    made = {"mcap": tmp_path / "x.mcap", "rrd": tmp_path / "x.rrd", "shards": tmp_path / "shards"}
    for args in (["export", "mcap", "--run", str(run), "--out", str(made["mcap"])],
                 ["label", "ablation", "--run", str(run), "--out", str(tmp_path / "ablation")],
                 ["view", "--run", str(run), "--save", str(made["rrd"])],
                 ["export", "shards", "--run", str(run), "--out", str(made["shards"])],
                 ["inspect", str(labels)]):
        res = invoke(*args)
        text = " ".join(res.output.split())  # the console may wrap a long path
        assert res.exit_code == 1, (args, res.output)
        assert str(labels) in text.replace(" ", "") or str(labels) in text, (args, res.output)
        assert "changed or corrupt since stage label wrote it" in text, (args, res.output)
        assert "Traceback" not in res.output
    assert not made["mcap"].exists() and not made["rrd"].exists()
    assert not (tmp_path / "x.rrd.part").exists() and not list(made["shards"].glob("*.h5"))
    assert not (tmp_path / "ablation" / "ablation.csv").exists()
    # the stage rerun recomputes it and the readers take it again
    res = invoke("label", "--run", str(run), "--objects", "builtin/mug-0")
    assert res.exit_code == 0, res.output
    assert invoke("label", "ablation", "--run", str(run), "--out", str(tmp_path / "ablation")).exit_code == 0


def test_a_camera_that_never_sees_the_object_fails_its_render(tmp_path):
    """Views with no pixel of the object (a camera far away on a tiny image, as when metres are
    read for millimetres) fail that object's render with the settings to check, rather than
    writing empty views that only a later stage trips on."""
    run = tmp_path / "far"
    res = invoke("render", "--run", str(run), "--objects", "builtin/mug-0", "--preset", "tiny",
                 "--set", "render.width=16", "--set", "render.height=16",
                 "--set", "render.radius_min=9", "--set", "render.radius_max=9.9")
    text = " ".join(res.output.split())
    assert res.exit_code == 1, res.output
    assert "builtin/mug-0: the object is in none of the 2 rendered views" in text
    assert "render.radius_min / radius_max" in text
    assert not RunFolder(run).units("views")


def test_reading_commands_say_when_the_run_folder_does_not_exist(tmp_path):
    nope = tmp_path / "nope"
    for args in (["evaluate", "--run", str(nope)], ["evaluate", "picks", "--run", str(nope)],
                 ["evaluate", "scenes", "--run", str(nope)], ["label", "ablation", "--run", str(nope)],
                 ["export", "mcap", "--run", str(nope), "--out", str(tmp_path / "x.mcap")],
                 ["objects", "list", "--run", str(nope)], ["train", "--run", str(nope)]):
        res = invoke(*args)
        assert res.exit_code == 1 and "no such run folder" in res.output, (args, res.output)
    assert not nope.exists()  # nothing made it
    (tmp_path / "empty").mkdir()
    res = invoke("evaluate", "picks", "--run", str(tmp_path / "empty"))
    assert res.exit_code == 1 and "not a run folder (no manifest.json)" in " ".join(res.output.split())


def test_command_lists_read_one_sentence_per_command():
    """The command lists give each command its docstring's first sentence on one line (the
    docstrings' own line breaks used to cut the lines mid-sentence); --help on a command gives
    all of it."""
    from cograsp.cli import _first_sentence

    assert _first_sentence("Do this, e.g. that.\n    And more here.\n\n    Details.") == "Do this, e.g. that."
    assert _first_sentence("No full stop\n    at all") == "No full stop at all"
    res = invoke("--help")
    assert res.exit_code == 0
    text = " ".join(res.output.replace("│", " ").split())
    assert "Print the toolkit version." in text and "Writes checkpoints" not in text
    res = invoke("train", "--help")
    assert "resume with --resume" in " ".join(res.output.split())
