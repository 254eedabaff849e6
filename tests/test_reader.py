"""The trainer's reader (PairIndex, splits, PairDataset) and training shards.

The run is real for objects and completion (the tiny preset); robot.h5, hands.h5 and
labels.h5 are synthetic but schema-valid, written with ``cograsp.store.write_file`` and
recorded in the manifest.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cograsp.config import build_config
from cograsp.errors import ConfigError, DataError, SchemaError, SelectorError
from cograsp.labelers.reader import (
    PairDataset,
    PairIndex,
    register_review_reader,
    split_by_object,
    split_by_pair,
)
from cograsp.labelers.shards import export_shards
from cograsp.run import Entry, RunFolder
from cograsp.stages import run_stages
from cograsp.store import read_file, write_file

OBJECTS = ["builtin/mug-0", "builtin/box-0"]
SIZES = {"builtin/mug-0": (7, 5), "builtin/box-0": (6, 4)}  # (robot grasps m, hands n)
N_VERTS, N_FACES, N_HAND_POINTS = 96, 150, 48


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def complete_arrays(kind: str, arrays: dict, sizes: dict) -> dict:
    """``arrays`` plus zeros for every other required dataset of ``kind`` (so a dataset the
    schema gains later does not break these synthetic files). sizes : shape symbol -> int"""
    from cograsp.schema import KINDS

    out = dict(arrays)
    for d in KINDS[kind].datasets:
        if d.path not in out and not d.optional:
            shape = tuple(s if isinstance(s, int) else sizes[s] for s in d.shape)
            out[d.path] = np.zeros(shape, bool if d.dtype == "b1" else np.dtype(d.dtype))
    return out


def write_synthetic_grasps(run: RunFolder, object_id: str, m: int, n: int, seed: int) -> None:
    """robot.h5, hands.h5 and labels.h5 of one object (valid shapes, dtypes, frames, ranges)."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (m, 1, 1))
    for i in range(m):
        poses[i, :3, :3] = _rotation(rng)
        poses[i, :3, 3] = rng.uniform(-0.15, 0.15, 3)
    openings = rng.uniform(0.01, 0.08, m)
    contacts = rng.uniform(-0.05, 0.05, (m, 2, 3))
    normals = rng.normal(size=(m, 2, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    robot = {
        "poses": poses,
        "openings": openings,
        "widths": openings * 0.9,
        "contacts": contacts,
        "contact_normals": normals,
        "antipodal_angle": rng.uniform(0, 0.3, m),
        "epsilon": rng.uniform(0, 0.1, m),
        "quality": rng.uniform(0, 1, m),
    }
    common = {"stage": "test", "config_json": "{}", "seed": 0, "object_id": object_id}
    rel = {k: run.rel_path(object_id, k) for k in ("robot", "hands", "labels")}
    sha = {}
    sha["robot"] = write_file(
        run.path(object_id, "robot"),
        "robot",
        complete_arrays("robot", robot, {"M": m}),
        **common,
        attrs={
            "gripper_id": "robotiq_2f85",
            "outcome": "ok",
            "message": "synthetic",
            "n_candidates": m,
            "n_checked": m,
            "source": "mesh",
            "friction": 0.5,
        },
    )
    approach = rng.normal(size=(n, 3))
    approach /= np.linalg.norm(approach, axis=1, keepdims=True)
    hands = {
        "pose": rng.normal(size=(n, 45)).astype(np.float32),
        "betas": np.zeros((n, 10), np.float32),
        "global_orient": rng.normal(size=(n, 3)).astype(np.float32),
        "transl": rng.uniform(-0.1, 0.1, (n, 3)).astype(np.float32),
        "vertices": rng.uniform(-0.12, 0.12, (n, N_VERTS, 3)).astype(np.float32),
        "keypoints": rng.uniform(-0.12, 0.12, (n, 21, 3)).astype(np.float32),
        "approach": approach.astype(np.float32),
        "faces": rng.integers(0, N_VERTS, (N_FACES, 3)).astype(np.int64),
        "point_ids": rng.permutation(N_VERTS)[:N_HAND_POINTS].astype(np.int64),
        "penetration_mm": rng.uniform(0, 2, n).astype(np.float32),
        "contact_vertices": rng.integers(0, 50, n).astype(np.int64),
        "region_vertices": rng.integers(0, 50, n).astype(np.int64),
        "energy": rng.uniform(0, 1, n).astype(np.float32),
    }
    sha["hands"] = write_file(
        run.path(object_id, "hands"),
        "hands",
        complete_arrays("hands", hands, {"N": n, "V": N_VERTS, "F": N_FACES, "Ph": N_HAND_POINTS}),
        **common,
        attrs={
            "hand_model": "open",
            "prior": 1,
            "region_used": 1,
            "n_requested": n,
            "n_accepted": n,
            "outcome": "ok",
            "message": "synthetic",
        },
    )
    ri, hi = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    s_d = rng.uniform(0.05, 0.3, m * n).astype(np.float32)
    s_a = rng.uniform(-1, 1, m * n).astype(np.float32)
    lam_d, lam_a = float(np.median(s_d)), float(np.median(s_a))
    label = (s_d > lam_d) & (s_a > lam_a)
    labels = {
        "robot_index": ri.reshape(-1).astype(np.int64),
        "hand_index": hi.reshape(-1).astype(np.int64),
        "S_d": s_d,
        "S_a": s_a,
        "S_n": rng.uniform(0, 0.05, m * n).astype(np.float32),
        "hull_overlap": rng.uniform(size=m * n) < 0.2,
        "label": label,
    }
    sha["labels"] = write_file(
        run.path(object_id, "labels"),
        "labels",
        complete_arrays("labels", labels, {"P": m * n}),
        **common,
        attrs={
            "lambda_d": lam_d,
            "lambda_a": lam_a,
            "n_gripper_points": 256,
            "n_hand_points": N_HAND_POINTS,
            "variant": json.dumps({"angle": "paper"}),
            "positive_fraction": float(label.mean()),
        },
    )
    stage = {"robot": "robot-grasps", "hands": "hand-grasps", "labels": "label"}
    for kind in ("robot", "hands", "labels"):
        run.record(
            rel[kind],
            Entry(
                unit=object_id, stage=stage[kind], kind=kind, sha256=sha[kind], config_hash="test"
            ),
        )


def make_labelled_run(root: Path, stages: tuple[str, ...] = ("objects", "complete")) -> Path:
    """A tiny real run (objects + completion [+ render]) with synthetic grasps and labels."""
    run = RunFolder(root)
    summaries = run_stages(
        run, list(stages), OBJECTS, build_config(preset="tiny"), executor="serial"
    )
    assert all(not s.failed for s in summaries), [s.failed for s in summaries]
    run = RunFolder(root)  # re-read the manifest the stages wrote
    for i, oid in enumerate(OBJECTS):
        write_synthetic_grasps(run, oid, *SIZES[oid], seed=10 + i)
    return root


@pytest.fixture(scope="module")
def labelled_run(tmp_path_factory) -> Path:
    return make_labelled_run(tmp_path_factory.mktemp("reader") / "run")


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory, labelled_run) -> Path:
    out = tmp_path_factory.mktemp("shards") / "out"
    # 40 pairs per shard, objects in id order: box (24 pairs), then mug (35): two shards
    paths = export_shards([labelled_run], out, pairs_per_shard=40)
    assert [p.name for p in paths] == ["shard-00000.h5", "shard-00001.h5"]
    return out


def _dataset(source: Path, **kw) -> PairDataset:
    return PairDataset(PairIndex.from_sources([source]), n_hand_points=None, **kw)


# -- the index -----------------------------------------------------------------------------
def test_index_lists_every_pair_with_its_labels(labelled_run):
    index = PairIndex.from_sources([labelled_run])
    assert len(index) == sum(m * n for m, n in SIZES.values())
    assert sorted(index.object_ids) == sorted(OBJECTS)
    for k, oid in enumerate(index.object_ids):
        arrays, _ = read_file(RunFolder(labelled_run).path(oid, "labels"), "labels")
        rows = index.object == k
        for col in ("robot_index", "hand_index", "label", "S_d", "S_a", "S_n", "hull_overlap"):
            np.testing.assert_array_equal(index.columns[col][rows], arrays[col])
    assert 0.0 < index.positive_fraction() < 0.5


def test_index_selectors_and_two_runs(labelled_run):
    only_mug = PairIndex.from_sources([labelled_run], objects=["builtin/mug-*"])
    assert set(only_mug.object_ids) == {"builtin/mug-0"}
    assert len(only_mug) == 35
    household = PairIndex.from_sources([labelled_run], objects=["household"])
    assert "builtin/mug-0" in household.object_ids
    with pytest.raises(SelectorError, match="ycb"):
        PairIndex.from_sources([labelled_run], objects=["ycb/*"])
    twice = PairIndex.from_sources([labelled_run, labelled_run])
    assert len(twice) == 2 * 59 and len(twice.sources) == 2
    assert set(np.unique(twice.source)) == {0, 1}


def test_splits_partition_and_hold_out_whole_objects(labelled_run):
    twice = PairIndex.from_sources([labelled_run, labelled_run])
    train, held = split_by_object(twice, 0.5, rng=3)
    assert len(train) + len(held) == len(twice)
    held_ids, train_ids = set(held.row_object_ids()), set(train.row_object_ids())
    assert len(held_ids) == 1 and not held_ids & train_ids  # held out in both runs
    assert len(held) == 2 * 35 or len(held) == 2 * 24
    a, b = split_by_pair(twice, 0.25, rng=np.random.default_rng(1))
    assert len(b) == round(0.25 * len(twice)) and len(a) + len(b) == len(twice)
    pairs = {tuple(r) for r in np.stack([a.source, a.object, a.robot_index, a.hand_index], 1)}
    pairs_b = {tuple(r) for r in np.stack([b.source, b.object, b.robot_index, b.hand_index], 1)}
    assert not pairs & pairs_b
    again, _ = split_by_pair(twice, 0.25, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(again.robot_index, a.robot_index)
    with pytest.raises(ConfigError):
        split_by_pair(twice, 1.5, rng=0)


# -- samples -------------------------------------------------------------------------------
def test_sample_rebuilds_the_three_clouds(labelled_run):
    from cograsp.datagen.gripper import gripper_points, load_gripper

    ds = _dataset(labelled_run, n_gripper_points=128, n_object_points=1000)
    run = RunFolder(labelled_run)
    seen = set()
    for i in range(0, len(ds), 5):
        item = ds[i]
        oid, j, h = item["object_id"], int(item["robot_index"]), int(item["hand_index"])
        robot, attrs = read_file(run.path(oid, "robot"), "robot")
        hands, _ = read_file(run.path(oid, "hands"), "hands")
        completion, _ = read_file(run.path(oid, "completion"), "completion")
        want_g = gripper_points(
            load_gripper(attrs["gripper_id"]),
            robot["poses"][j : j + 1],
            robot["openings"][j : j + 1],
            n=128,
        )[0]
        assert item["gripper_points"].dtype == torch.float32
        assert item["gripper_points"].shape == (128, 3)
        np.testing.assert_allclose(item["gripper_points"].numpy(), want_g, atol=1e-6)
        np.testing.assert_array_equal(
            item["hand_points"].numpy(), hands["vertices"][h, hands["point_ids"]]
        )
        # PC^c: 1000 stored points (512 in the tiny preset, reused), all from the file
        pc = item["object_points"].numpy()
        assert pc.shape == (1000, 3)
        stored = {tuple(p) for p in completion["points"]}
        assert all(tuple(p) in stored for p in pc)
        assert len({tuple(p) for p in pc}) == len(stored)  # every stored point is used
        np.testing.assert_allclose(item["gripper_pose"].numpy(), robot["poses"][j], atol=1e-7)
        np.testing.assert_array_equal(item["hand_approach"].numpy(), hands["approach"][h])
        assert float(item["label"]) == float(ds.index.label[i])
        assert float(item["S_d"]) == float(ds.index.S_d[i])
        seen.add(oid)
    assert seen == set(OBJECTS)


def test_point_counts_are_checked(labelled_run):
    index = PairIndex.from_sources([labelled_run])
    ds = PairDataset(index, n_hand_points=N_HAND_POINTS + 1)
    with pytest.raises(ConfigError, match="hand points"):
        ds[0]
    small = PairDataset(index, n_gripper_points=16, n_hand_points=8, n_object_points=64)
    item = small[3]
    assert item["hand_points"].shape == (8, 3) and item["object_points"].shape == (64, 3)
    with pytest.raises(IndexError):
        small[len(small)]


def _batches(ds: PairDataset, workers: int, context: str | None) -> list[dict]:
    ctx = mp.get_context(context) if context else None
    loader = DataLoader(
        ds, batch_size=8, shuffle=False, num_workers=workers, multiprocessing_context=ctx
    )
    return list(loader)


def _assert_batches_match(batches: list[dict], ds: PairDataset) -> None:
    assert sum(len(b["pair"]) for b in batches) == len(ds)
    for b in batches:
        for row, i in enumerate(b["pair"].tolist()):
            item = ds[i]
            for key, value in item.items():
                if key == "object_id":
                    assert b[key][row] == value
                else:
                    torch.testing.assert_close(b[key][row], value, rtol=0, atol=0)


@pytest.mark.parametrize(("source", "context"), [("run", None), ("run", "spawn"), ("shards", None)])
def test_dataloader_workers_equal_direct_indexing(labelled_run, shard_dir, source, context):
    """2 workers, the platform's default start method (fork on Linux) and spawn."""
    ds = _dataset(
        labelled_run if source == "run" else shard_dir, n_gripper_points=64, n_object_points=256
    )
    ds[0]  # the parent opens and caches first: workers must not reuse its state
    _assert_batches_match(_batches(ds, 2, context), ds)


def test_pickled_dataset_carries_no_handles(shard_dir):
    import pickle

    ds = _dataset(shard_dir, n_gripper_points=32, n_object_points=64)
    ds[0]
    assert ds._handles and ds._cache
    clone = pickle.loads(pickle.dumps(ds))
    assert not clone._handles and not clone._cache
    torch.testing.assert_close(clone[5]["gripper_points"], ds[5]["gripper_points"])
    ds.close()


# -- versions, reviews ---------------------------------------------------------------------
def _tampered_copy(src: Path, dst: Path, kind: str, schema: str) -> Path:
    """A copy of the run whose box-0 ``kind`` file says ``schema``, recorded as written so (as
    a file another toolkit version wrote would be: its manifest entry has its sha256)."""
    import shutil

    from cograsp.store import sha256_file

    shutil.copytree(src, dst)
    run = RunFolder(dst)
    path = run.path("builtin/box-0", kind)
    with h5py.File(path, "r+") as f:
        f.attrs["schema"] = schema
    rel = run.rel_path("builtin/box-0", kind)
    entry = run.files[rel]
    entry.sha256 = sha256_file(path)
    run.record(rel, entry)
    return path


def test_unknown_major_version_is_refused(labelled_run, tmp_path):
    path = _tampered_copy(labelled_run, tmp_path / "labels2", "labels", "cograsp/2.0")
    with pytest.raises(SchemaError, match=r"labels\.h5.*cograsp/2\.0"):
        PairIndex.from_sources([tmp_path / "labels2"])
    assert "box-0" in str(path)
    path = _tampered_copy(labelled_run, tmp_path / "robot2", "robot", "cograsp/3.1")
    ds = PairDataset(
        PairIndex.from_sources([tmp_path / "robot2"], objects=["builtin/box-0"]), n_hand_points=None
    )
    with pytest.raises(SchemaError, match=rf"{path}.*cograsp/3\.1"):
        ds[0]
    # a newer minor version of the same major is read
    _tampered_copy(labelled_run, tmp_path / "minor", "hands", "cograsp/1.7")
    assert _dataset(tmp_path / "minor")[0]["hand_points"].shape == (N_HAND_POINTS, 3)


def test_reviewed_labels_need_reviews(labelled_run, tmp_path, shard_dir):
    index = PairIndex.from_sources([labelled_run])
    with pytest.raises(DataError, match="reviews.sqlite"):
        PairDataset(index, labels="reviewed")
    with pytest.raises(ConfigError):
        PairDataset(index, labels="crowd")
    with pytest.raises(DataError, match="computed labels only"):
        PairDataset(PairIndex.from_sources([shard_dir]), labels="majority")
    import shutil

    shutil.copytree(labelled_run, tmp_path / "reviewed")
    (tmp_path / "reviewed" / "reviews.sqlite").write_bytes(b"")
    index = PairIndex.from_sources([tmp_path / "reviewed"])
    with pytest.raises(DataError, match="not available"):
        PairDataset(index, labels="reviewed")

    def flip_first_robot(run, object_ids, robot_index, hand_index, mode):
        out = np.full(len(robot_index), np.nan, np.float32)
        out[robot_index == 0] = 1.0
        return out

    register_review_reader(flip_first_robot)
    try:
        ds = PairDataset(index, labels="reviewed", n_hand_points=None)
    finally:
        register_review_reader(None)
    assert np.all(ds.labels[index.robot_index == 0] == 1.0)
    np.testing.assert_array_equal(
        ds.labels[index.robot_index > 0], index.label[index.robot_index > 0]
    )
    assert bool(ds[0]["reviewed"]) and not bool(ds[len(ds) - 1]["reviewed"])


# -- shards --------------------------------------------------------------------------------
def test_shards_are_self_contained_and_valid(shard_dir, labelled_run):
    from cograsp.store import validate_file

    listing = json.loads((shard_dir / "shards.json").read_text())
    assert [s["n_pairs"] for s in listing["shards"]] == [24, 35]
    for s in listing["shards"]:
        path = shard_dir / s["file"]
        assert validate_file(path) == []
        with h5py.File(path, "r") as f:
            assert f.attrs["schema"] == "cograsp/1.6" and f.attrs["kind"] == "shard"
            points = f["hands/points"]
            assert points.shape[1:] == (N_HAND_POINTS, 3)
    assert not list(shard_dir.glob("*.tmp-*"))
    with pytest.raises(DataError, match="already holds shards"):
        export_shards([labelled_run], shard_dir)


def test_shards_yield_identical_samples(shard_dir, labelled_run):
    kw = {"n_gripper_points": 64, "n_object_points": 300}
    from_run, from_shards = _dataset(labelled_run, **kw), _dataset(shard_dir, **kw)
    assert len(from_run) == len(from_shards)
    assert from_run.index.object_ids == from_shards.index.object_ids
    for i in range(len(from_run)):
        a, b = from_run[i], from_shards[i]
        assert a["object_id"] == b["object_id"]
        for key in a:
            if key != "object_id":
                torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # shards and runs mix in one index
    mixed = PairIndex.from_sources([labelled_run, shard_dir], objects=["builtin/box-0"])
    assert len(mixed) == 48 and [s.kind for s in mixed.sources] == ["run", "shard", "shard"]


def test_shard_of_another_major_is_refused(shard_dir, tmp_path):
    import shutil

    copy = tmp_path / "shard-00000.h5"
    shutil.copy(shard_dir / "shard-00000.h5", copy)
    with h5py.File(copy, "r+") as f:
        f.attrs["schema"] = "cograsp/2.0"
    with pytest.raises(SchemaError, match="shard-00000.h5.*cograsp/2.0"):
        PairIndex.from_sources([copy])


def _index_of(n_objects: int, pairs_per_object: int = 5) -> PairIndex:
    from cograsp.labelers.reader import COLUMNS

    n = n_objects * pairs_per_object
    obj = np.repeat(np.arange(n_objects), pairs_per_object)
    cols = {c: np.zeros(n, dt) for c, dt in COLUMNS.items()}
    cols["object"] = obj
    cols["robot_index"] = np.tile(np.arange(pairs_per_object), n_objects)
    return PairIndex((), [f"t/o-{k:02d}" for k in range(n_objects)], np.zeros(n_objects),
                     np.full(n_objects, -1), cols)


def test_three_way_split_is_disjoint_seeded_and_keeps_test_objects_apart():
    from cograsp.errors import DataError
    from cograsp.labelers.reader import split_document, split_three_way

    index = _index_of(13)
    train, val, test = split_three_way(index, 0.2, 0.2, rng=7)
    ids = [set(x.row_object_ids().tolist()) for x in (train, val, test)]
    assert [len(i) for i in ids] == [7, 3, 3]  # 13 objects: round(0.2 * 13) = 3 test, 3 validation
    assert not (ids[0] & ids[1] or ids[0] & ids[2] or ids[1] & ids[2])
    assert len(train) + len(val) + len(test) == len(index)
    again = split_three_way(index, 0.2, 0.2, rng=7)
    assert [set(x.row_object_ids().tolist()) for x in again] == ids
    # the test objects of a seed do not move when the validation share changes
    _, _, test2 = split_three_way(index, 0.4, 0.2, rng=7)
    assert set(test2.row_object_ids().tolist()) == ids[2]
    # pair mode: validation pairs come from the training objects; test objects stay whole
    tr_p, va_p, te_p = split_three_way(index, 0.2, 0.2, mode="pair", rng=7)
    assert set(te_p.row_object_ids().tolist()) == ids[2]
    assert not set(va_p.row_object_ids().tolist()) & ids[2]
    doc = split_document(train, val, test, split="object")
    assert doc["test_objects"] == sorted(ids[2]) and doc["test_pairs"] == 15
    with pytest.raises(DataError, match="no training object"):
        split_three_way(_index_of(2), 0.5, 0.5, rng=0)  # one test, one validation, no training


def test_cross_validation_folds_test_every_object_once():
    from cograsp.errors import DataError
    from cograsp.labelers.reader import split_fold

    index = _index_of(10)
    tested = []
    for k in range(4):
        train, val, test = split_fold(index, k, 4, 0.2, rng=5)
        ids = [set(x.row_object_ids().tolist()) for x in (train, val, test)]
        assert not (ids[0] & ids[1] or ids[0] & ids[2] or ids[1] & ids[2])
        assert len(ids[1]) == 2 and len(ids[2]) in (2, 3) and len(ids[0]) == 10 - 2 - len(ids[2])
        tested += sorted(ids[2])
    assert sorted(tested) == sorted(index.object_ids)  # each object a test object exactly once
    with pytest.raises(DataError, match="no test object"):
        split_fold(_index_of(3), 0, 4, 0.2, rng=0)
    with pytest.raises(ConfigError):
        split_fold(index, 4, 4, rng=0)


def test_inspect_checks_a_shard_folder_against_its_index(shard_dir, tmp_path):
    import shutil

    from cograsp.inspect import inspect_path

    copy = tmp_path / "shards"
    shutil.copytree(shard_dir, copy)
    rep = inspect_path(copy)
    assert rep.problems == [] and any("pairs" in line for line in rep.lines)
    shard = sorted(copy.glob("shard-*.h5"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: the file may still open
    shard.write_bytes(bytes(data))
    assert any(f"{shard}: sha256 differs" in p for p in inspect_path(copy).problems)
    shard.unlink()
    assert any(f"{shard}: listed in" in p and "but missing" in p for p in inspect_path(copy).problems)


def test_a_shard_folder_missing_a_listed_shard_names_it(shard_dir, tmp_path):
    import shutil

    from cograsp.labelers.reader import expand_sources

    copy = tmp_path / "partial"
    shutil.copytree(shard_dir, copy)
    assert [s.path.name for s in expand_sources([copy])] == ["shard-00000.h5", "shard-00001.h5"]
    (copy / "shard-00001.h5").unlink()
    with pytest.raises(DataError, match=r"lists 1 shard\(s\) that are not in .*: shard-00001.h5"):
        expand_sources([copy])
