"""Training shards: a run (or several) packed into a few large, self-contained HDF5 files.

A shard holds whole objects (an object's pairs never span two shards). Per object it keeps
exactly what :class:`cograsp.labelers.reader.PairDataset` needs to rebuild a sample, nothing
that needs the run folder, the MANO model or the mesh:

* the robot grasp poses (object_from_gripper) and openings, and the gripper id (``PC^g`` is
  rebuilt from the gripper model, as from a run);
* ``PC^h`` of every hand -- the stored vertices at ``point_ids`` only -- and the approach ``a_h``;
* the completed cloud ``PC^c``, every stored point;
* the pairs table (robot/hand index, ``S_d, S_a, S_n``, hull overlap, label).

Objects are concatenated along the first axis with ``<group>/offsets`` (object ``k`` owns rows
``[o[k], o[k+1])``), so the file has a fixed set of datasets that the schema declares (kind
``shard``). Large datasets are chunked along the first axis (a chunk holds whole rows, about
:data:`CHUNK_BYTES`) and gzip-compressed with byte shuffling, so reading one object's block
touches only the chunks it overlaps. A shard is written to a temporary name and renamed when
complete, like every cograsp file; ``shards.json`` beside the shards lists them with their
sha256 and counts for checking a copy on a cluster.

The reader reads a shard with the same API as a run: ``PairIndex.from_sources([out_dir])``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cograsp import __version__
from cograsp.errors import ConfigError, DataError, SchemaError
from cograsp.labelers.reader import (
    SHARD_GLOB,
    SHARD_KIND,
    PairIndex,
    open_checked,
    read_run_object,
)
from cograsp.run import RunFolder, atomic_write_text
from cograsp.schema import SCHEMA, Dataset, FileKind, register
from cograsp.store import COMPRESSION, SHARD_INDEX, _check_shapes, provenance, sha256_file

# ---------------------------------------------------------------------------------------------
# Constants, in one place.
# ---------------------------------------------------------------------------------------------
DEFAULT_PAIRS_PER_SHARD = 2_000_000  # pairs before a new shard is started (whole objects)
CHUNK_BYTES = 256 * 1024  # target size of one HDF5 chunk (whole rows along axis 0)
COMPRESS_MIN_BYTES = 64 * 1024  # smaller datasets are stored contiguous, uncompressed
SHARD_NAME = "shard-{:05d}.h5"  # matches store.SHARD_GLOB
INDEX_NAME = SHARD_INDEX

SHARD = FileKind(
    kind=SHARD_KIND,
    filename="shard-NNNNN.h5",
    stage="export",
    doc="A training shard: whole objects of one or more runs, self-contained for the trainer's "
    "reader (`cograsp.labelers.reader`). Objects are concatenated along axis 0; "
    "`<group>/offsets` gives object k the rows [o[k], o[k+1]) of that group. Pair "
    "`robot_index` / `hand_index` count rows within the object's block.",
    datasets=(
        Dataset(
            "robot/poses", "f8", ("M", 4, 4), "robot grasp poses of every object", "object<-gripper"
        ),
        Dataset("robot/openings", "f8", ("M",), "gripper opening at the grasp, metres"),
        Dataset("robot/offsets", "i8", ("O1",), "object k owns robot rows [o[k], o[k+1])"),
        Dataset("hands/points", "f4", ("N", "Ph", 3), "PC^h: hand vertices at point_ids", "object"),
        Dataset("hands/approach", "f4", ("N", 3), "a_h, mean palm-face normal", "object"),
        Dataset("hands/offsets", "i8", ("O1",), "object k owns hand rows [o[k], o[k+1])"),
        Dataset("completion/points", "f4", ("C", 3), "PC^c, every stored point", "object"),
        Dataset("completion/offsets", "i8", ("O1",), "object k owns PC^c rows [o[k], o[k+1])"),
        Dataset("pairs/robot_index", "i8", ("P",), "row within the object's robot block"),
        Dataset("pairs/hand_index", "i8", ("P",), "row within the object's hand block"),
        Dataset("pairs/S_d", "f4", ("P",), "mean pairwise distance, metres"),
        Dataset("pairs/S_a", "f4", ("P",), "angle score"),
        Dataset("pairs/S_n", "f4", ("P",), "minimum distance, 0 where the hulls intersect, metres"),
        Dataset("pairs/hull_overlap", "b1", ("P",), "hulls of PC^g and PC^h intersect"),
        Dataset("pairs/label", "b1", ("P",), "computed co-grasp label c"),
        Dataset("pairs/offsets", "i8", ("O1",), "object k owns pairs [o[k], o[k+1])"),
    ),
    attrs={
        "object_ids": "JSON list, object k's id",
        "gripper_ids": "JSON list, object k's gripper",
        "categories": "JSON list, object k's category ('' if unknown)",
        "origins": "JSON list per object: run folder, sha256 of its labels/robot/hands/completion "
        "files, labels attributes (lambda_d, lambda_a, variant, point counts)",
        "shard_index": "position of this shard in the export",
        "n_shards": "shards in the export",
        "n_pairs": "pairs in this shard",
        "n_objects": "objects in this shard",
    },
)
register(SHARD)


def _chunks(shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    """Whole-row chunks along axis 0 of about CHUNK_BYTES."""
    row = itemsize * int(np.prod(shape[1:], dtype=np.int64))
    rows = max(1, min(shape[0], CHUNK_BYTES // max(row, 1)))
    return (rows, *shape[1:])


def write_shard(
    path: Path, arrays: dict[str, np.ndarray], attrs: dict[str, Any], config: dict[str, Any]
) -> str:
    """Write one schema-checked shard atomically (chunked, compressed); returns its sha256.

    arrays : exactly the datasets of :data:`SHARD`
    attrs : the kind's attributes (lists/dicts stored as JSON)
    config : the export options, stored as the ``config`` root attribute
    """
    path = Path(path)
    problems = _check_shapes(SHARD, arrays, str(path))
    problems += [f"{path}: missing attribute {a}" for a in SHARD.attrs if a not in attrs]
    if problems:
        raise SchemaError("refusing to write: " + "; ".join(problems))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=True) as f:
            root = {
                "schema": SCHEMA,
                "kind": SHARD_KIND,
                "toolkit_version": __version__,
                "stage": SHARD.stage,
                "config": json.dumps(config, sort_keys=True),
                "seed": 0,
                "object_id": path.stem,
                "provenance": provenance(),
            }
            for key, value in {**root, **attrs}.items():
                f.attrs[key] = (
                    json.dumps(value) if isinstance(value, (dict, list, tuple)) else value
                )
            for name, value in arrays.items():
                a = np.ascontiguousarray(value)
                if a.nbytes >= COMPRESS_MIN_BYTES:
                    f.create_dataset(
                        name, data=a, chunks=_chunks(a.shape, a.itemsize), **COMPRESSION
                    )
                else:
                    f.create_dataset(name, data=a)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        digest = sha256_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return digest


def _offsets(lengths: Sequence[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int64)


def _plan(counts: Sequence[int], pairs_per_shard: int) -> list[list[int]]:
    """Group object positions into shards of whole objects, in order, each of at most
    ``pairs_per_shard`` pairs unless a single object alone has more."""
    groups: list[list[int]] = [[]]
    total = 0
    for k, n in enumerate(counts):
        if groups[-1] and total + n > pairs_per_shard:
            groups.append([])
            total = 0
        groups[-1].append(k)
        total += n
    return [g for g in groups if g]


def _origin(run: Path, object_id: str) -> dict[str, Any]:
    """Where an object came from: the run, its files' sha256 and the labels attributes."""
    rf = RunFolder(run)
    shas = {}
    for kind in ("labels", "robot", "hands", "completion"):
        entry = rf.files.get(rf.rel_path(object_id, kind))
        shas[kind] = entry.sha256 if entry is not None else sha256_file(rf.path(object_id, kind))
    with open_checked(rf.path(object_id, "labels"), "labels") as f:
        label_attrs = {
            k: (
                v.item()
                if isinstance(v, np.generic)
                else (v.decode() if isinstance(v, bytes) else v)
            )
            for k, v in f.attrs.items()
            if k
            in (
                "lambda_d",
                "lambda_a",
                "variant",
                "n_gripper_points",
                "n_hand_points",
                "positive_fraction",
            )
        }
        seed = int(f.attrs.get("seed", 0))
    return {"run": str(Path(run).resolve()), "sha256": shas, "labels": label_attrs, "seed": seed}


def _category(run: Path, object_id: str) -> str:
    path = RunFolder(run).path(object_id, "object")
    if not path.is_file():
        return ""
    with open_checked(path, "object") as f:
        v = f.attrs.get("category", "")
        return v.decode() if isinstance(v, bytes) else str(v)


def export_shards(
    runs: Sequence[Path],
    out_dir: Path,
    *,
    pairs_per_shard: int = DEFAULT_PAIRS_PER_SHARD,
    objects: Sequence[str] | None = None,
) -> list[Path]:
    """Pack the labelled objects of ``runs`` into training shards in ``out_dir``.

    runs : run folders (shards cannot be re-sharded)
    out_dir : created if missing; must not already hold shards
    pairs_per_shard : whole objects are added to a shard until the next would pass this
    objects : selectors (ids, globs, categories) as in :meth:`PairIndex.from_sources`

    Returns the shard paths in order. Objects with no pairs are left out. ``out_dir/shards.json``
    lists every shard with its sha256, objects and pair count.

    Raises
    ------
    ConfigError
        ``pairs_per_shard < 1``.
    DataError
        ``out_dir`` already holds shards, a source is not a run folder, or the objects of
        one shard store different numbers of hand points.
    """
    if pairs_per_shard < 1:
        raise ConfigError(f"pairs_per_shard must be >= 1, got {pairs_per_shard}")
    out_dir = Path(out_dir)
    if out_dir.is_dir() and (sorted(out_dir.glob(SHARD_GLOB)) or (out_dir / INDEX_NAME).exists()):
        raise DataError(f"{out_dir}: already holds shards; export into an empty folder")
    index = PairIndex.from_sources(list(runs), objects)
    not_runs = [str(s.path) for s in index.sources if s.kind != "run"]
    if not_runs:
        raise DataError(f"export_shards reads run folders, not shards: {', '.join(not_runs)}")
    keys = [k for k in range(len(index.object_ids)) if np.any(index.object == k)]
    counts = np.bincount(index.object, minlength=len(index.object_ids))
    groups = _plan([int(counts[k]) for k in keys], pairs_per_shard)
    config = {
        "runs": [str(Path(r).resolve()) for r in runs],
        "objects": list(objects or []),
        "pairs_per_shard": int(pairs_per_shard),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    paths, listing = [], []
    for s_i, group in enumerate(groups):
        ks = [keys[g] for g in group]
        arrays, attrs = _pack(index, ks)
        attrs.update(shard_index=s_i, n_shards=len(groups))
        path = out_dir / SHARD_NAME.format(s_i)
        sha = write_shard(path, arrays, attrs, config)
        paths.append(path)
        listing.append(
            {
                "file": path.name,
                "sha256": sha,
                "objects": attrs["object_ids"],
                "n_pairs": attrs["n_pairs"],
            }
        )
    atomic_write_text(
        out_dir / INDEX_NAME,
        json.dumps(
            {"schema": SCHEMA, "kind": "shard-index", "config": config, "shards": listing}, indent=1
        )
        + "\n",
    )
    return paths


def _pack(index: PairIndex, keys: Sequence[int]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Arrays and attributes of one shard holding the objects ``keys`` of ``index``."""
    robot_poses, robot_open, hand_pts, hand_app, comp = [], [], [], [], []
    pair_cols: dict[str, list[np.ndarray]] = {
        c: [] for c in ("robot_index", "hand_index", "S_d", "S_a", "S_n", "hull_overlap", "label")
    }
    ids, grippers, cats, origins = [], [], [], []
    n_hand_points: set[int] = set()
    for k in keys:
        src = index.sources[int(index.object_source[k])].path
        oid = index.object_ids[k]
        a = read_run_object(src, oid)
        robot_poses.append(a.poses)
        robot_open.append(a.openings)
        hand_pts.append(a.hand_points)
        hand_app.append(a.hand_approach)
        comp.append(a.object_points)
        n_hand_points.add(a.hand_points.shape[1])
        rows = index.object == k
        for c in pair_cols:
            pair_cols[c].append(index.columns[c][rows])
        ids.append(oid)
        grippers.append(a.gripper_id)
        cats.append(_category(src, oid))
        origins.append(_origin(src, oid))
    if len(n_hand_points) > 1:
        raise DataError(
            f"objects {', '.join(ids)} store different numbers of hand points "
            f"({sorted(n_hand_points)}); export them into separate shards"
        )
    arrays = {
        "robot/poses": np.concatenate(robot_poses).astype(np.float64).reshape(-1, 4, 4),
        "robot/openings": np.concatenate(robot_open).astype(np.float64),
        "robot/offsets": _offsets([len(x) for x in robot_poses]),
        "hands/points": np.concatenate(hand_pts).astype(np.float32),
        "hands/approach": np.concatenate(hand_app).astype(np.float32).reshape(-1, 3),
        "hands/offsets": _offsets([len(x) for x in hand_pts]),
        "completion/points": np.concatenate(comp).astype(np.float32).reshape(-1, 3),
        "completion/offsets": _offsets([len(x) for x in comp]),
        "pairs/offsets": _offsets([len(x) for x in pair_cols["label"]]),
    }
    dtypes = {
        "robot_index": np.int64,
        "hand_index": np.int64,
        "S_d": np.float32,
        "S_a": np.float32,
        "S_n": np.float32,
        "hull_overlap": bool,
        "label": bool,
    }
    for c, parts in pair_cols.items():
        arrays[f"pairs/{c}"] = np.concatenate(parts).astype(dtypes[c])
    attrs = {
        "object_ids": ids,
        "gripper_ids": grippers,
        "categories": cats,
        "origins": origins,
        "n_pairs": int(len(arrays["pairs/label"])),
        "n_objects": len(ids),
    }
    return arrays, attrs
