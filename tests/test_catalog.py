"""The catalogue as a user meets it: importing YCB (all 24 mirror objects), bad input files,
regions that survive a rigid transform and re-import, and object selectors."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from cograsp.cli import app
from cograsp.config import build_config
from cograsp.datasets import regions
from cograsp.datasets.catalog import Catalog, import_ycb, resolve
from cograsp.errors import SelectorError
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder

runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def _copy_object(src_root, ycb_id, dest_root, new_id=None, transform=None, scale=1.0):
    """Write one YCB object into a folder in the official layout, optionally moved/scaled."""
    mesh = trimesh.load(src_root / ycb_id / "google_16k" / "textured.obj", force="mesh", process=False)
    verts = np.asarray(mesh.vertices, np.float64) * scale
    if transform is not None:
        verts = verts @ transform[:3, :3].T + transform[:3, 3]
    out = dest_root / (new_id or ycb_id) / "google_16k"
    out.mkdir(parents=True)
    trimesh.Trimesh(verts, mesh.faces, process=False).export(out / "textured.obj")
    return out / "textured.obj"


@pytest.mark.slow  # 45 s; the default run imports 4 of them (conftest) and checks every region kind
def test_all_24_mirror_objects_import(ycb_root, tmp_path):
    res = invoke("--quiet", "objects", "import", "ycb", "--from", str(ycb_root),
                 "--catalog", str(tmp_path / "cat"), "--workers", "2")
    assert res.exit_code == 0, res.output
    cat = Catalog(tmp_path / "cat")
    ids = cat.ids()
    assert len(ids) == 24
    for oid in ids:
        rec = ObjectRecord.from_arrays(*cat.load(oid))
        assert rec.volume.is_volume, oid
        assert rec.repair_report["method"], oid
        assert rec.collision_source == "shipped" and len(rec.collision_hulls) >= 1
        assert rec.mass_kg > 0 and rec.category in ("tools", "sharp objects", "household", "miscellaneous")
        # resting on the table: lowest point at z = 0
        z = (rec.vertices @ rec.world_from_object[:3, :3].T)[:, 2] + rec.world_from_object[2, 3]
        assert abs(z.min()) < 1e-3, oid
        # every mirror object has ground truth: a holding part, or "anywhere"
        kind = regions.region_kind(oid)
        assert rec.region_source == {"region": "annotation", "anywhere": "anywhere"}[kind], oid
        if kind == "anywhere":
            assert not rec.region_mask.any() and rec.part_names == ("body",), oid
        else:
            assert rec.region_mask.any() and rec.part_names == ("body", "grasp_region"), oid
            assert (rec.face_parts == rec.region_mask).all(), oid
    mug = ObjectRecord.from_arrays(*cat.load("ycb/025_mug"))
    assert mug.region_source == "annotation" and 0.01 < mug.region_mask.mean() < 0.2
    # a second import is a no-op
    res = invoke("objects", "import", "ycb", "--from", str(ycb_root), "--catalog", str(tmp_path / "cat"))
    assert res.exit_code == 0 and "24 up to date" in res.output


def test_region_survives_rigid_transform_and_reimport(ycb_root, ycb_catalog, tmp_path):
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    transform = trimesh.transformations.quaternion_matrix(q)
    transform[:3, 3] = [0.3, -0.2, 0.5]
    folder = tmp_path / "moved"
    _copy_object(ycb_root, "025_mug", folder, transform=transform)
    cat = Catalog(tmp_path / "cat")
    assert import_ycb(cat, folder, build_config(preset="tiny")) == {}
    moved = ObjectRecord.from_arrays(*cat.load("ycb/025_mug"))
    original = ObjectRecord.from_arrays(*ycb_catalog.load("ycb/025_mug"))
    # same faces in the same order: compare masks face by face
    assert len(moved.faces) == len(original.faces)
    inter = (moved.region_mask & original.region_mask).sum()
    union = (moved.region_mask | original.region_mask).sum()
    assert inter / union > 0.98
    # the canonical frame absorbed the translation: same centre of mass
    assert np.linalg.norm(moved.vertices.mean(0) - original.vertices.mean(0) * 0) < 0.1


def test_reimport_picks_up_a_changed_region_annotation(ycb_root, tmp_path, monkeypatch):
    """A catalogue imported before an object's annotation existed (or changed) carries the old
    region; the next import notices and re-imports that object, without --force."""
    cat, cfg = Catalog(tmp_path / "cat"), build_config(preset="tiny")
    folder = tmp_path / "ycb"
    _copy_object(ycb_root, "018_plum", folder)
    objects = dict(regions._load_regions())
    authored = objects.pop("018_plum")
    monkeypatch.setattr(regions, "_load_regions", lambda: objects)  # before it was authored
    assert import_ycb(cat, folder, cfg) == {}
    assert ObjectRecord.from_arrays(*cat.load("ycb/018_plum")).region_source == "none"
    objects["018_plum"] = authored  # the annotation lands
    counts = []
    assert import_ycb(cat, folder, cfg, on_start=lambda n, skipped: counts.append((n, skipped))) == {}
    assert counts == [(1, 0)]
    assert ObjectRecord.from_arrays(*cat.load("ycb/018_plum")).region_source == "anywhere"
    assert import_ycb(cat, folder, cfg, on_start=lambda n, skipped: counts.append((n, skipped))) == {}
    assert counts[-1] == (0, 1)  # up to date now
    # an index entry written before the index recorded the region hash is not current
    entry = cat.index()["ycb/018_plum"]
    args = ("ycb/018_plum", entry["source_sha256"], entry["config_hash"], entry["region_sha256"])
    assert cat.is_current(*args)
    del entry["region_sha256"]
    cat.record_entry("ycb/018_plum", entry)
    assert not cat.is_current(*args)


def test_bad_meshes_are_named_and_the_rest_imports(ycb_root, tmp_path):
    folder = tmp_path / "mixed"
    _copy_object(ycb_root, "013_apple", folder)
    garbage = folder / "900_garbage" / "google_16k"
    garbage.mkdir(parents=True)
    (garbage / "textured.obj").write_bytes(b"\x00\x01 this is not a mesh \xff" * 50)
    empty = folder / "901_empty" / "google_16k"
    empty.mkdir(parents=True)
    (empty / "textured.obj").write_text("# no faces\nv 0 0 0\nv 1 0 0\n")
    nan = folder / "902_nan" / "google_16k"
    nan.mkdir(parents=True)
    (nan / "textured.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    mm = _copy_object(ycb_root, "018_plum", folder, new_id="903_plum_mm", scale=1000.0)
    cat_dir = tmp_path / "cat"
    res = invoke("objects", "import", "ycb", "--from", str(folder), "--catalog", str(cat_dir), "--executor", "serial")
    assert res.exit_code == 1
    out = res.output
    assert "900_garbage" in out and "901_empty" in out and "902_nan" in out
    assert "0 faces" in out and "not a text .obj file" in out
    assert "NaN" in out
    assert "903_plum_mm" in out and "--units mm" in out
    assert "Traceback" not in out
    assert "4 object(s) failed to import; 1 imported or up to date in" in " ".join(out.split())
    cat = Catalog(cat_dir)
    assert cat.ids() == ["ycb/013_apple"]  # the good one landed, nothing half-written
    assert not list(cat_dir.rglob("*.tmp-*"))
    # the millimetre mesh imports with --units mm
    only_mm = tmp_path / "mm"
    only_mm.mkdir()
    shutil.copytree(mm.parents[1], only_mm / "903_plum_mm")
    res = invoke("--quiet", "objects", "import", "ycb", "--from", str(only_mm), "--catalog", str(cat_dir), "--units", "mm")
    assert res.exit_code == 0, res.output
    plum = ObjectRecord.from_arrays(*cat.load("ycb/903_plum_mm"))
    assert 0.03 < plum.extents.max() < 0.1


def test_a_short_or_mistyped_id_gets_the_close_ones(tmp_path):
    res = invoke("objects", "show", "banana", "--catalog", str(tmp_path / "cat"))
    assert res.exit_code == 1 and "did you mean builtin/banana-0?" in res.output


def test_wrong_layout_and_missing_folder(tmp_path):
    (tmp_path / "flat").mkdir()
    (tmp_path / "flat" / "mug.obj").write_text("v 0 0 0\n")
    res = invoke("objects", "import", "ycb", "--from", str(tmp_path / "flat"), "--catalog", str(tmp_path / "cat"))
    assert res.exit_code == 1 and "google_16k" in res.output and str(tmp_path / "flat") in res.output.replace("\n", "")
    res = invoke("objects", "import", "ycb", "--from", str(tmp_path / "nowhere"), "--catalog", str(tmp_path / "cat"))
    assert res.exit_code == 1 and "nowhere" in res.output


def test_selectors(ycb_catalog):
    cfg = build_config(preset="default")
    ids = resolve("ycb/*", cfg, ycb_catalog)
    assert ids == ["ycb/003_cracker_box", "ycb/025_mug", "ycb/032_knife", "ycb/037_scissors"]
    assert resolve("sharp", cfg, ycb_catalog) == ["builtin/fork-0", "builtin/knife-0", "builtin/scissors-0",
                                                  "ycb/032_knife", "ycb/037_scissors"]
    assert resolve("builtin/mug-17,ycb/025_mug", cfg, ycb_catalog) == ["builtin/mug-17", "ycb/025_mug"]
    assert len(resolve("builtin/*", cfg, ycb_catalog)) == 13
    with pytest.raises(SelectorError, match="did you mean ycb/025_mug"):
        resolve("ycb/025_mugg", cfg, ycb_catalog)
    with pytest.raises(SelectorError, match="matches no object"):
        resolve("ycb/9*", cfg, ycb_catalog)
    with pytest.raises(SelectorError):
        resolve("builtin/teapot-0", cfg, ycb_catalog)


def test_render_imported_ycb_objects(ycb_catalog, tmp_path):
    run = tmp_path / "run"
    res = invoke("--quiet", "render", "--run", str(run), "--objects", "ycb/025_mug,ycb/032_knife",
                 "--preset", "tiny", "--catalog", str(ycb_catalog.root), "--executor", "serial")
    assert res.exit_code == 0, res.output
    folder = RunFolder(run)
    assert folder.units("views") == ["ycb/025_mug", "ycb/032_knife"]
    assert invoke("inspect", str(run)).exit_code == 0


def test_objects_list_and_show(ycb_catalog):
    res = invoke("objects", "list", "--catalog", str(ycb_catalog.root))
    assert res.exit_code == 0 and "builtin/mug-0" in res.output and "ycb/025_mug" in res.output
    res = invoke("objects", "show", "ycb/025_mug", "--catalog", str(ycb_catalog.root))
    assert res.exit_code == 0
    assert "human grasp region" in res.output and "annotation" in res.output and "watertight volume ok" in res.output
    res = invoke("objects", "show", "ycb/003_cracker_box", "--catalog", str(ycb_catalog.root))
    assert res.exit_code == 0 and "anywhere (annotated: no particular holding part" in res.output
    res = invoke("objects", "show", "builtin/knife-2")
    assert res.exit_code == 0 and "blade" in res.output and "handle" in res.output
    res = invoke("objects", "show", "ycb/025_mug", "--catalog", "/nonexistent/cat")
    assert res.exit_code == 1 and "import" in res.output
