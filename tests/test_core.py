"""The shared mechanism: config layering, the HDF5 store, manifests, freshness, executors."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import toy_stages  # noqa: F401 - registers the toy file kinds

from cograsp.config import Config, build_config, from_toml_text, merge, parse_sets, to_toml
from cograsp.errors import ConfigError, SchemaError
from cograsp.run import RunFolder
from cograsp.seeds import rng_for, stable_hash
from cograsp.stages import STAGES, register, run_stages
from cograsp.store import read_file, validate_file, write_file


@pytest.fixture(autouse=True)
def _toy_registry():
    register(toy_stages.TOY_STAGE)
    register(toy_stages.TOY2_STAGE)
    yield
    STAGES.pop("toy", None)
    STAGES.pop("toy2", None)


# -- config ------------------------------------------------------------------------------------

def test_config_layers_and_roundtrip(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[render]\nn_views = 5\n[run]\nseed = 7\n")
    cfg = build_config(preset="tiny", file=f, sets=["render.width=200"], explicit={"run": {"seed": 9, "workers": None}})
    assert cfg.render.n_views == 5  # file over preset
    assert cfg.render.height == 120  # preset over default
    assert cfg.render.width == 200  # --set over file
    assert cfg.run.seed == 9  # explicit over --set
    again = from_toml_text(to_toml(cfg), "roundtrip")
    assert again == cfg
    assert "# partial views rendered per object" in to_toml(cfg)


def test_config_reports_every_problem_at_once(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[render]\nn_views = 0\nwidht = 3\nrenderer = 'vulkan'\n[nope]\nx = 1\n")
    with pytest.raises(ConfigError) as err:
        build_config(file=f)
    msg = str(err.value)
    assert str(f) in msg
    for part in ("render.n_views: 0 is below the minimum 1", "unknown key render.widht",
                 "'vulkan' is not one of", "unknown section [nope]"):
        assert part in msg


def test_config_rejects_bad_types_and_presets():
    with pytest.raises(ConfigError, match="expected an integer"):
        merge(Config(), {"render": {"n_views": "many"}}, "x")
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config(preset="huge")
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_sets(["n_views=3"])
    with pytest.raises(ConfigError, match="not valid TOML"):
        from_toml_text("[render\n", "f.toml")
    assert parse_sets(["render.noise=true", "objects.builtin=['builtin/mug-1']"]) == {
        "render": {"noise": True}, "objects": {"builtin": ["builtin/mug-1"]}}


def test_seeds_are_stable_and_independent():
    assert stable_hash("ycb/025_mug") == stable_hash("ycb/025_mug")
    a = rng_for(0, "builtin/mug-0", "render").random(4)
    b = rng_for(0, "builtin/mug-0", "render").random(4)
    c = rng_for(0, "builtin/mug-1", "render").random(4)
    d = rng_for(0, "builtin/mug-0", "complete").random(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, d)


# -- store -------------------------------------------------------------------------------------

def test_store_roundtrip_and_schema_checks(tmp_path):
    p = tmp_path / "a" / "toy.h5"
    write_file(p, "toy", {"values": np.arange(5.0)}, stage="toy", config_json="{}", seed=1, object_id="o")
    arrays, attrs = read_file(p, "toy")
    np.testing.assert_array_equal(arrays["values"], np.arange(5.0))
    assert attrs["schema"] == "cograsp/1.6" and attrs["object_id"] == "o"
    assert validate_file(p) == []
    assert not list(p.parent.glob("*.tmp-*"))
    with pytest.raises(SchemaError, match="dtype int64"):
        write_file(tmp_path / "b.h5", "toy", {"values": np.arange(5)}, stage="toy", config_json="{}", seed=1, object_id="o")
    with pytest.raises(SchemaError, match="NaN"):
        write_file(tmp_path / "b.h5", "toy", {"values": np.array([np.nan])}, stage="toy", config_json="{}", seed=1, object_id="o")
    assert not (tmp_path / "b.h5").exists()
    with pytest.raises(SchemaError, match="is a 'toy' file, expected 'views'"):
        read_file(p, "views")


def test_a_run_file_is_read_only_as_its_manifest_records_it(tmp_path):
    from cograsp.run import Entry

    run = RunFolder(tmp_path / "run")
    rel = "objects/fam/o-0/toy.h5"
    sha = write_file(run.root / rel, "toy", {"values": np.arange(5.0)}, stage="toy", config_json="{}",
                     seed=1, object_id="fam/o-0")
    run.record(rel, Entry(unit="fam/o-0", stage="toy", kind="toy", sha256=sha, config_hash="h"))
    assert read_file(run.root / rel, "toy")[0]["values"].sum() == 10.0
    with h5py.File(run.root / rel, "r+") as f:  # still valid HDF5, another number inside
        f["values"][0] = 100.0
    with pytest.raises(SchemaError, match=r"toy.h5: changed or corrupt since stage toy wrote it"):
        read_file(run.root / rel, "toy")
    assert read_file(run.root / rel, "toy", verify=False)[0]["values"][0] == 100.0
    # outside a run, or under a manifest.json that is not a run's, nothing is checked
    other = tmp_path / "site" / "objects" / "x.h5"
    write_file(other, "toy", {"values": np.arange(2.0)}, stage="toy", config_json="{}", seed=1, object_id="o")
    (tmp_path / "site" / "manifest.json").write_text('{"name": "a web app"}')
    assert len(read_file(other, "toy")[0]["values"]) == 2


def test_store_refuses_other_major_version_and_truncation(tmp_path):
    p = tmp_path / "toy.h5"
    write_file(p, "toy", {"values": np.arange(3.0)}, stage="toy", config_json="{}", seed=1, object_id="o")
    with h5py.File(p, "a") as f:
        f.attrs["schema"] = "cograsp/2.0"
    with pytest.raises(SchemaError, match=r"cograsp/2.0 is not readable by this toolkit \(cograsp/1.6\)"):
        read_file(p)
    q = tmp_path / "trunc.h5"
    write_file(q, "toy", {"values": np.arange(3.0)}, stage="toy", config_json="{}", seed=1, object_id="o")
    data = q.read_bytes()
    q.write_bytes(data[: len(data) // 2])
    problems = validate_file(q)
    assert problems and str(q) in problems[0]


# -- stages, manifest, executors -----------------------------------------------------------------

def _values(run: RunFolder, unit: str, kind: str = "toy") -> np.ndarray:
    return read_file(run.path(unit, kind))[0]["values"]


def test_stage_skips_fresh_recomputes_changed_and_records_failures(tmp_path):
    run = RunFolder(tmp_path / "run")
    cfg = build_config(preset="tiny", explicit={"run": {"executor": "serial"}})
    ids = ["a/one", "a/two", "a/bad"]
    s1, s2 = run_stages(run, ["toy2"], ids, cfg)
    assert (s1.stage, sorted(s1.done), list(s1.failed)) == ("toy", ["a/one", "a/two"], ["a/bad"])
    assert "0 faces after cleaning" in s1.failed["a/bad"]
    assert "upstream failure" in s2.failed["a/bad"] and sorted(s2.done) == ["a/one", "a/two"]
    np.testing.assert_array_equal(_values(run, "a/one", "toy2"), 2 * _values(run, "a/one"))
    manifest = json.loads(run.manifest_path.read_text())
    assert "a/bad" in manifest["failures"]["toy"]
    # second run: everything fresh
    again = run_stages(RunFolder(run.root), ["toy2"], ids[:2], cfg)
    assert [len(s.done) for s in again] == [0, 0] and [len(s.skipped) for s in again] == [2, 2]
    # a config change of toy's section recomputes toy, and toy2 because its input changed
    cfg2 = merge(cfg, {"render": {"n_views": 3}}, "test")
    changed = run_stages(RunFolder(run.root), ["toy2"], ids[:2], cfg2)
    assert [len(s.done) for s in changed] == [2, 2]
    # a change of toy2's own section only recomputes toy2
    cfg3 = merge(cfg2, {"complete": {"n_points": 99}}, "test")
    only2 = run_stages(RunFolder(run.root), ["toy2"], ids[:2], cfg3)
    assert [len(s.done) for s in only2] == [0, 2]
    # --force recomputes the named stage only
    forced = run_stages(RunFolder(run.root), ["toy2"], ids[:2], cfg3, force=True)
    assert [len(s.done) for s in forced] == [0, 2]


def test_tampered_or_unrecorded_file_is_recomputed(tmp_path):
    run = RunFolder(tmp_path / "run")
    cfg = build_config(preset="tiny", explicit={"run": {"executor": "serial"}})
    run_stages(run, ["toy"], ["x/1", "x/2"], cfg)
    good = _values(run, "x/1")
    path = run.path("x/1", "toy")
    data = path.read_bytes()
    path.write_bytes(data[:-100])  # truncated
    # a killed run: file renamed into place but the manifest never recorded it
    fresh = RunFolder(run.root)
    fresh.forget(fresh.rel_path("x/2", "toy"))
    s = run_stages(RunFolder(run.root), ["toy"], ["x/1", "x/2"], cfg)[0]
    assert sorted(s.done) == ["x/1", "x/2"]
    np.testing.assert_array_equal(_values(run, "x/1"), good)


def test_unexpected_exception_is_isolated(tmp_path):
    run = RunFolder(tmp_path / "run")
    cfg = build_config(preset="tiny", explicit={"run": {"executor": "serial"}})
    s = run_stages(run, ["toy"], ["c/crash", "c/ok"], cfg)[0]
    assert s.done == ["c/ok"] and "ZeroDivisionError" in s.failed["c/crash"]


def test_fail_fast_stops_early(tmp_path):
    run = RunFolder(tmp_path / "run")
    cfg = build_config(preset="tiny", explicit={"run": {"executor": "serial", "fail_fast": True}})
    s = run_stages(run, ["toy2"], ["a/bad", "b/ok", "c/ok"], cfg)
    assert len(s) == 1 and list(s[0].failed) == ["a/bad"] and s[0].done == []


def test_process_pool_equals_serial(tmp_path):
    ids = [f"p/{i}" for i in range(5)]
    serial = RunFolder(tmp_path / "serial")
    pool = RunFolder(tmp_path / "pool")
    cfg = build_config(preset="tiny")
    run_stages(serial, ["toy2"], ids, cfg, executor="serial")
    summaries = run_stages(pool, ["toy2"], ids, cfg, executor="process", workers=2)
    assert all(not s.failed for s in summaries)
    for unit in ids:
        np.testing.assert_array_equal(_values(serial, unit, "toy2"), _values(pool, unit, "toy2"))


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_ctrl_c_before_a_finished_unit_is_recorded_keeps_it_recorded(tmp_path, monkeypatch, executor):
    """The race of a Ctrl-C: a unit's file is renamed into place but the signal lands before
    the command records it (here: the first record raises it). The interrupted stage stops its
    workers, then records every file they finished, so the run stays valid; a rerun computes
    only what is missing and ends with the uninterrupted run's values."""
    from cograsp.inspect import inspect_run

    ids = [f"k/{i}" for i in range(4)]
    cfg = build_config(preset="tiny")
    run = RunFolder(tmp_path / "run")
    real_record, calls = RunFolder.record, []

    def record(self, rel, entry):
        calls.append(rel)
        if len(calls) == 1:
            raise KeyboardInterrupt
        real_record(self, rel, entry)

    monkeypatch.setattr(RunFolder, "record", record)
    with pytest.raises(KeyboardInterrupt):
        run_stages(run, ["toy"], ids, cfg, executor=executor, workers=2)
    monkeypatch.setattr(RunFolder, "record", real_record)
    written = {u for u in ids if run.path(u, "toy").is_file()}
    assert written  # at least the unit whose record was interrupted
    on_disk = RunFolder(run.root)
    assert {e.unit for e in on_disk.files.values()} == written
    assert inspect_run(run.root).problems == []
    again = run_stages(RunFolder(run.root), ["toy"], ids, cfg, executor="serial")[0]
    assert sorted(again.skipped) == sorted(written) and sorted(again.done) == sorted(set(ids) - written)
    reference = RunFolder(tmp_path / "reference")
    run_stages(reference, ["toy"], ids, cfg, executor="serial")
    for unit in ids:
        np.testing.assert_array_equal(_values(run, unit), _values(reference, unit))
