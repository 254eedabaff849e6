"""The trainer's reader: list robot/hand pairs across runs or shards, split them, load them.

Three pieces, all over plain arrays:

* :class:`PairIndex` -- one row per pair, across one or more *sources* (run folders, or
  training shards written by :func:`cograsp.labelers.shards.export_shards`): columns
  ``source, object, robot_index, hand_index, label, S_d, S_a, S_n, hull_overlap``. Built by
  :meth:`PairIndex.from_sources` from every ``labels.h5`` (or shard pairs table) with one
  vectorised read per object; 100k pairs are a few numpy columns, never 100k Python objects.
* :func:`split_by_object` (hold out whole objects, by id across every source),
  :func:`split_by_pair` (hold out random pairs) and :func:`split_three_way` (train,
  validation and never-seen test objects: what training and the tables use).
* :class:`PairDataset` -- a ``torch.utils.data.Dataset`` whose items rebuild the three clouds
  of a pair from what is stored: ``PC^g`` from the grasp pose, opening and ``gripper_id`` with
  :func:`cograsp.datagen.gripper.gripper_points`; ``PC^h`` as the stored hand vertices at
  ``point_ids``; ``PC^c`` from ``completion.h5``. All points are in the **object frame**, metres,
  float32; a trainer that wants centred inputs re-centres them itself.

Worker safety: no HDF5 handle is opened in ``__init__``. Handles and the per-object caches
belong to the process that opened them (the dataset records its pid); after a ``fork`` or in a
``spawn``-ed ``DataLoader`` worker the dataset notices the new pid and reopens, and pickling a
dataset drops its handles and caches. So ``DataLoader(ds, num_workers=k)`` is safe with either
start method.

Files are checked on first use: the schema major version (:func:`cograsp.store.check_version`,
which names the file and both versions) and the file kind.
"""

from __future__ import annotations

import fnmatch
import json
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from cograsp.errors import ConfigError, DataError, SchemaError
from cograsp.run import RunFolder, check_recorded
from cograsp.seeds import rng_for
from cograsp.store import SHARD_GLOB, SHARD_INDEX, check_version, read_shard_index

# ---------------------------------------------------------------------------------------------
# Constants, in one place.
# ---------------------------------------------------------------------------------------------
SHARD_KIND = "shard"  # root attribute ``kind`` of a training shard (cograsp.labelers.shards)
DEFAULT_CACHE_OBJECTS = 64  # objects whose arrays a PairDataset keeps per worker process
OBJECT_POINTS_STAGE = "reader/object_points"  # seed salt of the fixed PC^c subset
LABEL_MODES = ("computed", "reviewed", "majority")
REVIEWS_FILE = "reviews.sqlite"

# Columns of a PairIndex, with their dtypes (one row per pair).
COLUMNS: dict[str, np.dtype] = {
    "source": np.dtype(np.int32),  # index into PairIndex.sources
    "object": np.dtype(np.int32),  # index into PairIndex.object_ids
    "robot_index": np.dtype(np.int64),  # row in robot.h5 (block row in a shard)
    "hand_index": np.dtype(np.int64),  # row in hands.h5 (block row in a shard)
    "label": np.dtype(bool),  # computed co-grasp label c
    "S_d": np.dtype(np.float32),  # metres
    "S_a": np.dtype(np.float32),  # unitless
    "S_n": np.dtype(np.float32),  # metres
    "hull_overlap": np.dtype(bool),
}


# ---------------------------------------------------------------------------------------------
# Opening files
# ---------------------------------------------------------------------------------------------
def open_checked(path: Path, kind: str) -> h5py.File:
    """Open a cograsp HDF5 file read-only after checking its schema version and kind.

    Raises
    ------
    SchemaError
        If the file is missing, unreadable, of another major version or of another kind.
    """
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"{path}: file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SchemaError(f"{path}: unreadable HDF5 file (truncated or corrupt?): {exc}") from None
    try:
        if "schema" not in f.attrs:
            raise SchemaError(f"{path}: no schema attribute; not a cograsp file")
        check_version(path, f.attrs["schema"])
        file_kind = _text(f.attrs.get("kind", ""))
        if file_kind != kind:
            raise SchemaError(f"{path}: is a {file_kind!r} file, expected {kind!r}")
        check_recorded(path)  # a run file changed since it was written is refused, not read
    except BaseException:
        f.close()
        raise
    return f


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _json_attr(f: h5py.File, name: str) -> Any:
    if name not in f.attrs:
        raise SchemaError(f"{f.filename}: missing attribute {name}")
    try:
        return json.loads(_text(f.attrs[name]))
    except ValueError:
        raise SchemaError(f"{f.filename}: attribute {name} is not JSON") from None


def _dataset(f: h5py.File, name: str, sel: Any = ()) -> np.ndarray:
    try:
        if name not in f:
            raise SchemaError(f"{f.filename}: missing dataset {name}")
        return f[name][sel]
    except (OSError, RuntimeError, KeyError) as exc:  # h5py's errors for corrupt bytes
        raise SchemaError(f"{f.filename}: dataset {name} unreadable (corrupt file?): {exc}") from None


# ---------------------------------------------------------------------------------------------
# Sources
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Source:
    """One place pairs come from: a run folder or one shard file."""

    path: Path
    kind: str  # "run" | "shard"


def expand_sources(paths: Sequence[Path | str]) -> list[Source]:
    """Sources named by ``paths``: a run folder (``manifest.json`` or ``objects/`` inside), a
    shard file, or a folder of shards (``shard-*.h5``, as :func:`export_shards` writes).

    Raises
    ------
    DataError
        If a path does not exist or is none of these.
    """
    out: list[Source] = []
    for raw in paths:
        p = Path(raw)
        if p.is_file():
            out.append(Source(p, "shard"))
        elif p.is_dir() and ((p / "manifest.json").is_file() or (p / "objects").is_dir()):
            out.append(Source(p, "run"))
        elif p.is_dir() and (p / SHARD_INDEX).is_file():  # the export's listing decides
            out += [Source(s, "shard") for s in _listed_shards(p)]
        elif p.is_dir() and sorted(p.glob(SHARD_GLOB)):
            out += [Source(s, "shard") for s in sorted(p.glob(SHARD_GLOB))]
        elif not p.exists():
            raise DataError(f"{p}: no such run folder or shard")
        else:
            raise DataError(
                f"{p}: neither a run folder (no manifest.json or objects/) nor a "
                f"shard file nor a folder of {SHARD_GLOB} files"
            )
    if not out:
        raise DataError("no sources given: pass run folders or shard files")
    return out


def _listed_shards(folder: Path) -> list[Path]:
    """The shards ``folder/shards.json`` lists, in order; DataError naming any that is missing
    (a partial copy) or an unreadable listing. ``cograsp inspect FOLDER`` checks their sha256."""
    index = folder / SHARD_INDEX
    names = [e["file"] for e in read_shard_index(folder)]
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise DataError(f"{index} lists {len(missing)} shard(s) that are not in {folder}: "
                        f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} (a partial copy?)")
    return [folder / n for n in names]


def run_label_units(root: Path) -> list[str]:
    """Object ids of a run that have a ``labels.h5`` file, sorted.

    The manifest decides (an entry whose file exists); a run whose manifest lists no labels
    files at all (assembled by hand) is scanned for ``objects/**/labels.h5`` instead.
    """
    run = RunFolder(root)
    units = [u for u in run.units("labels") if run.path(u, "labels").is_file()]
    if units or any(e.kind == "labels" for e in run.files.values()):
        return units
    base = root / "objects"
    return sorted(p.parent.relative_to(base).as_posix() for p in base.glob("**/labels.h5"))


def _category_of_run_object(root: Path, object_id: str) -> str:
    path = RunFolder(root).path(object_id, "object")
    if not path.is_file():
        return ""
    with open_checked(path, "object") as f:
        return _text(f.attrs.get("category", ""))


def select_objects(
    ids: Sequence[str], selectors: Sequence[str] | None, category_of: Callable[[str], str]
) -> list[str]:
    """The ids (in their given order) that any selector names.

    A selector is an object id (``builtin/mug-0``), a glob (``ycb/*``) or a category
    (``tools``, ``sharp``, ``household``, ``misc``); ``None`` keeps every id. Selectors that
    match nothing are not an error here (another source may hold those objects);
    :meth:`PairIndex.from_sources` reports selectors that match nothing in every source.
    """
    if selectors is None:
        return list(ids)
    from cograsp.datasets.catalog import CATEGORY_ALIASES

    keep: set[str] = set()
    for term in selectors:
        if term.lower() in CATEGORY_ALIASES:
            cat = CATEGORY_ALIASES[term.lower()]
            keep |= {o for o in ids if category_of(o) == cat}
        else:
            keep |= set(fnmatch.filter(ids, term))
    return [o for o in ids if o in keep]


def _matched_terms(
    ids: Sequence[str], selectors: Sequence[str], category_of: Callable[[str], str]
) -> set[str]:
    return {t for t in selectors if select_objects(ids, [t], category_of)}


# ---------------------------------------------------------------------------------------------
# The index
# ---------------------------------------------------------------------------------------------
class PairIndex:
    """A table of pairs, one row each, across sources.

    sources : tuple[Source, ...]
    object_ids : tuple[str, ...]      object id of each object key ``k``
    object_source : (K,) int32        source of object ``k``
    object_slot : (K,) int32          position of object ``k`` in its shard (-1 in a run)
    columns : dict name -> (P,) array, the names and dtypes of :data:`COLUMNS`

    The same object id may appear in several sources (two runs of one object); each
    (source, object) gets its own key. Rows keep source order, then object order, then the
    order of the labels table.
    """

    def __init__(
        self,
        sources: Sequence[Source],
        object_ids: Sequence[str],
        object_source: np.ndarray,
        object_slot: np.ndarray,
        columns: dict[str, np.ndarray],
    ):
        self.sources = tuple(sources)
        self.object_ids = tuple(object_ids)
        self.object_source = np.asarray(object_source, np.int32)
        self.object_slot = np.asarray(object_slot, np.int32)
        n = len(columns["source"])
        problems = [f"column {c} missing" for c in COLUMNS if c not in columns]
        problems += [
            f"column {c} has {len(v)} rows, not {n}" for c, v in columns.items() if len(v) != n
        ]
        if problems:
            raise DataError("inconsistent pair index: " + "; ".join(problems))
        self.columns = {c: np.asarray(columns[c], dt) for c, dt in COLUMNS.items()}

    def __len__(self) -> int:
        return len(self.columns["source"])

    def __getattr__(self, name: str) -> np.ndarray:
        # index.label, index.S_d ... read the columns
        columns = self.__dict__.get("columns")
        if columns is not None and name in columns:
            return columns[name]
        raise AttributeError(name)

    def __repr__(self) -> str:
        return (
            f"PairIndex({len(self)} pairs, {len(set(self.object_ids))} objects, "
            f"{len(self.sources)} sources)"
        )

    # -- building ------------------------------------------------------------------------
    @classmethod
    def from_sources(
        cls, paths: Sequence[Path | str], objects: Sequence[str] | None = None
    ) -> PairIndex:
        """List every pair of the selected objects in run folders and/or shards.

        paths : run folders, shard files or folders of shards (see :func:`expand_sources`)
        objects : selectors (ids, globs, categories); ``None`` takes every labelled object

        Raises
        ------
        SchemaError
            A labels file or shard of another major version or kind (naming it).
        SelectorError
            A selector that matches no labelled object in any source.
        """
        sources = expand_sources(paths)
        object_ids: list[str] = []
        object_source: list[int] = []
        object_slot: list[int] = []
        parts: list[dict[str, np.ndarray]] = []
        matched: set[str] = set()
        for s_i, src in enumerate(sources):
            if src.kind == "run":
                ids = run_label_units(src.path)

                def cat_of(o: str, root: Path = src.path) -> str:
                    return _category_of_run_object(root, o)

                chosen = select_objects(ids, objects, cat_of)
                if objects is not None:
                    matched |= _matched_terms(ids, objects, cat_of)
                for oid in chosen:
                    cols = _read_run_labels(RunFolder(src.path).path(oid, "labels"))
                    parts.append(_with_keys(cols, s_i, len(object_ids)))
                    object_ids.append(oid)
                    object_source.append(s_i)
                    object_slot.append(-1)
            else:
                with open_checked(src.path, SHARD_KIND) as f:
                    ids = [str(o) for o in _json_attr(f, "object_ids")]
                    cats = dict(zip(ids, _json_attr(f, "categories"), strict=True))
                    chosen = select_objects(ids, objects, lambda o, c=cats: c.get(o, ""))
                    if objects is not None:
                        matched |= _matched_terms(ids, objects, lambda o, c=cats: c.get(o, ""))
                    offsets = _dataset(f, "pairs/offsets")
                    table = {
                        c: _dataset(f, f"pairs/{c}")
                        for c in (
                            "robot_index",
                            "hand_index",
                            "label",
                            "S_d",
                            "S_a",
                            "S_n",
                            "hull_overlap",
                        )
                    }
                for oid in chosen:
                    slot = ids.index(oid)
                    lo, hi = int(offsets[slot]), int(offsets[slot + 1])
                    cols = {c: v[lo:hi] for c, v in table.items()}
                    parts.append(_with_keys(cols, s_i, len(object_ids)))
                    object_ids.append(oid)
                    object_source.append(s_i)
                    object_slot.append(slot)
        if objects is not None:
            missing = [t for t in objects if t not in matched]
            if missing:
                from cograsp.errors import SelectorError

                raise SelectorError(
                    f"selector(s) {', '.join(map(repr, missing))} match no "
                    f"labelled object in {', '.join(str(s.path) for s in sources)}"
                )
        if parts:
            columns = {
                c: np.concatenate([p[c] for p in parts]).astype(dt) for c, dt in COLUMNS.items()
            }
        else:
            columns = {c: np.zeros(0, dt) for c, dt in COLUMNS.items()}
        return cls(
            sources,
            object_ids,
            np.array(object_source, np.int32),
            np.array(object_slot, np.int32),
            columns,
        )

    # -- selecting -----------------------------------------------------------------------
    def subset(self, rows: np.ndarray) -> PairIndex:
        """The pairs at ``rows`` ((R,) int indices or (P,) bool mask), same sources and keys."""
        rows = np.asarray(rows)
        if rows.dtype == bool and len(rows) != len(self):
            raise ConfigError(f"mask of {len(rows)} rows for an index of {len(self)} pairs")
        return PairIndex(
            self.sources,
            self.object_ids,
            self.object_source,
            self.object_slot,
            {c: v[rows] for c, v in self.columns.items()},
        )

    def row_object_ids(self) -> np.ndarray:
        """(P,) object id string of each row (an object-dtype array)."""
        return np.asarray(self.object_ids, dtype=object)[self.columns["object"]]

    def positive_fraction(self) -> float:
        return float(self.columns["label"].mean()) if len(self) else 0.0


def _read_run_labels(path: Path) -> dict[str, np.ndarray]:
    """The pairs table of one ``labels.h5``, version- and kind-checked."""
    with open_checked(path, "labels") as f:
        cols = {
            c: _dataset(f, c)
            for c in ("robot_index", "hand_index", "label", "S_d", "S_a", "S_n", "hull_overlap")
        }
    n = {len(v) for v in cols.values()}
    if len(n) != 1:
        raise SchemaError(f"{path}: pairs table columns differ in length")
    return cols


def _with_keys(cols: dict[str, np.ndarray], source: int, obj: int) -> dict[str, np.ndarray]:
    n = len(cols["robot_index"])
    return {**cols, "source": np.full(n, source, np.int32), "object": np.full(n, obj, np.int32)}


# ---------------------------------------------------------------------------------------------
# Splits
# ---------------------------------------------------------------------------------------------
def _generator(rng: np.random.Generator | int) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(int(rng))


def _check_fraction(fraction: float) -> None:
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"fraction must be in [0, 1], got {fraction}")


def split_by_object(
    index: PairIndex, fraction: float = 0.2, *, rng: np.random.Generator | int
) -> tuple[PairIndex, PairIndex]:
    """(train, held_out): ``round(fraction * n_ids)`` object **ids** held out whole.

    An id is held out in every source that has it, so two runs of the same object never
    leak across the split. ``rng`` is a generator or a seed (ids are drawn from the sorted set).
    """
    _check_fraction(fraction)
    ids = np.array(sorted(set(index.object_ids[k] for k in np.unique(index.object))), dtype=object)
    n_out = int(round(fraction * len(ids)))
    held = set(_generator(rng).permutation(ids)[:n_out].tolist())
    key_held = np.array([o in held for o in index.object_ids], bool)
    mask = key_held[index.object] if len(index) else np.zeros(0, bool)
    return index.subset(~mask), index.subset(mask)


def split_three_way(
    index: PairIndex, val_fraction: float = 0.2, test_fraction: float = 0.2, *,
    mode: str = "object", rng: np.random.Generator | int,
) -> tuple[PairIndex, PairIndex, PairIndex]:
    """(train, validation, test) for honest evaluation: ``round(test_fraction * n_ids)`` object
    ids are test objects, held out whole whatever ``mode`` (reported numbers are on objects no
    training or checkpoint choice saw); then ``round(val_fraction * n_ids)`` more ids are the
    validation objects (``mode="object"``), or ``val_fraction`` of the remaining pairs
    (``mode="pair"``). One permutation of the sorted ids decides both, so the test objects of
    a seed do not depend on ``val_fraction``.

    Raises
    ------
    DataError
        The fractions leave no training object.
    """
    _check_fraction(test_fraction)
    order = _id_order(index, rng)
    n_test = int(round(test_fraction * len(order)))
    return _split_after_test(index, order[:n_test], order[n_test:], val_fraction, mode, rng,
                             f"test_fraction {test_fraction}")


def split_fold(
    index: PairIndex, fold: int, folds: int, val_fraction: float = 0.2, *,
    mode: str = "object", rng: np.random.Generator | int,
) -> tuple[PairIndex, PairIndex, PairIndex]:
    """(train, validation, test) of cross-validation fold ``fold`` of ``folds``: the sorted
    object ids in one seeded permutation, cut into ``folds`` near-equal parts; part ``fold``
    is the test objects, so over all folds every object is a test object exactly once. The
    validation objects (``round(val_fraction * n_ids)``) are the next ids after the test part
    in the permutation (``mode="pair"``: ``val_fraction`` of the training pairs)."""
    if not 0 <= fold < folds or folds < 2:
        raise ConfigError(f"fold {fold} of {folds}: need 0 <= fold < folds and folds >= 2")
    order = _id_order(index, rng)
    if folds > len(order):
        raise DataError(f"{folds} folds of {len(order)} labelled object(s): some fold would have no test object")
    parts = np.array_split(np.arange(len(order)), folds)
    test = [order[i] for i in parts[fold]]
    start, end = int(parts[fold][0]), int(parts[fold][-1]) + 1
    rest = order[end:] + order[:start]  # the ids after the test part, wrapping around
    return _split_after_test(index, test, rest, val_fraction, mode, rng, f"fold {fold} of {folds}")


def _id_order(index: PairIndex, rng: np.random.Generator | int) -> list[str]:
    ids = np.array(sorted(set(index.object_ids[k] for k in np.unique(index.object))), dtype=object)
    return _generator(rng).permutation(ids).tolist()


def _split_after_test(index: PairIndex, test_ids: list[str], rest: list[str], val_fraction: float,
                      mode: str, rng: np.random.Generator | int, what: str):
    """(train, validation, test) given the test ids and the others in permutation order."""
    _check_fraction(val_fraction)
    n_val = int(round(val_fraction * (len(test_ids) + len(rest)))) if mode == "object" else 0
    if n_val >= len(rest):
        raise DataError(f"{len(test_ids) + len(rest)} labelled object(s): {what} holds out "
                        f"{len(test_ids)} test and val_fraction {val_fraction} {n_val} validation "
                        "object(s), leaving no training object; label more objects or lower the fractions")
    test, val = set(test_ids), set(rest[:n_val])

    def rows_of(held: set) -> np.ndarray:
        key = np.array([o in held for o in index.object_ids], bool)
        return key[index.object] if len(index) else np.zeros(0, bool)

    test_mask, val_mask = rows_of(test), rows_of(val)
    remaining = index.subset(~test_mask & ~val_mask)
    if mode == "pair":
        train, val_idx = split_by_pair(remaining, val_fraction, rng=rng)
        return train, val_idx, index.subset(test_mask)
    return remaining, index.subset(val_mask), index.subset(test_mask)


def split_document(train: PairIndex, val: PairIndex, test: PairIndex, **settings: Any) -> dict:
    """What ``split.json`` records: the objects and pair counts of each side, and ``settings``
    (split mode, fractions, sources)."""

    def objects(ix: PairIndex) -> list[str]:
        return sorted(set(ix.row_object_ids().tolist()))

    return {**settings, "train_objects": objects(train), "val_objects": objects(val),
            "test_objects": objects(test), "train_pairs": len(train), "val_pairs": len(val),
            "test_pairs": len(test)}


def split_by_pair(
    index: PairIndex, fraction: float = 0.2, *, rng: np.random.Generator | int
) -> tuple[PairIndex, PairIndex]:
    """(train, held_out): ``round(fraction * P)`` random pairs held out (row order kept)."""
    _check_fraction(fraction)
    n_out = int(round(fraction * len(index)))
    mask = np.zeros(len(index), bool)
    mask[_generator(rng).permutation(len(index))[:n_out]] = True
    return index.subset(~mask), index.subset(mask)


# ---------------------------------------------------------------------------------------------
# Reviewed labels (hook)
# ---------------------------------------------------------------------------------------------
# fn(run_root, object_ids (R,) str, robot_index (R,), hand_index (R,), mode) -> (R,) float32
# label in {0, 1} per row, NaN where the row has no usable verdict. The review module
# (cograsp.viz, reviews.sqlite) registers one; until then "reviewed"/"majority" are unavailable.
ReviewReader = Callable[[Path, np.ndarray, np.ndarray, np.ndarray, str], np.ndarray]
_REVIEW_READER: ReviewReader | None = None


def register_review_reader(fn: ReviewReader | None) -> None:
    """Install (or with ``None`` remove) the function that reads annotator verdicts."""
    global _REVIEW_READER
    _REVIEW_READER = fn


def resolve_labels(index: PairIndex, labels: str = "computed") -> tuple[np.ndarray, np.ndarray]:
    """Labels of every row and where each came from.

    labels : "computed" (the label stage's ``c``), "reviewed" (an annotator's verdict where the
        run's ``reviews.sqlite`` has one) or "majority" (the majority of the verdicts); rows
        without a verdict keep the computed label.

    Returns
    -------
    label : (P,) float32 in {0, 1}
    reviewed : (P,) bool, True where the label is an annotator's

    Raises
    ------
    ConfigError
        For an unknown mode.
    DataError
        For "reviewed"/"majority" when a source is a shard, a run has no ``reviews.sqlite``, or
        no review reader is installed in this toolkit version.
    """
    if labels not in LABEL_MODES:
        raise ConfigError(f"labels must be one of {', '.join(LABEL_MODES)}, got {labels!r}")
    out = index.columns["label"].astype(np.float32)
    reviewed = np.zeros(len(index), bool)
    if labels == "computed":
        return out, reviewed
    used = np.unique(index.source)
    for s in used:
        src = index.sources[s]
        if src.kind != "run":
            raise DataError(
                f"{src.path}: shards carry computed labels only; labels={labels!r} "
                "needs the run folder and its reviews.sqlite"
            )
        if not (src.path / REVIEWS_FILE).is_file():
            raise DataError(
                f"{src.path}: labels={labels!r} is not available: the run has no "
                f"{REVIEWS_FILE} (annotate with `cograsp review start`)"
            )
    if _REVIEW_READER is None:
        raise DataError(
            f"labels={labels!r} is not available in this toolkit version: no reader "
            f"of {REVIEWS_FILE} is installed"
        )
    obj_ids = index.row_object_ids()
    for s in used:
        rows = np.flatnonzero(index.source == s)
        got = np.asarray(
            _REVIEW_READER(
                index.sources[s].path,
                obj_ids[rows],
                index.robot_index[rows],
                index.hand_index[rows],
                labels,
            ),
            np.float32,
        )
        if got.shape != rows.shape:
            raise DataError(
                f"{index.sources[s].path / REVIEWS_FILE}: review reader returned "
                f"{got.shape} labels for {len(rows)} pairs"
            )
        have = ~np.isnan(got)
        out[rows[have]] = got[have]
        reviewed[rows[have]] = True
    return out, reviewed


# ---------------------------------------------------------------------------------------------
# Per-object arrays
# ---------------------------------------------------------------------------------------------
@dataclass
class ObjectArrays:
    """What a pair needs from one object, all in the object frame, metres.

    poses : (M, 4, 4) float64       object_from_gripper of every robot grasp
    openings : (M,) float64         gripper opening, metres
    gripper_id : str                robot.h5's gripper_id
    hand_points : (N, Ph, 3) float32  PC^h of every hand (stored vertices at point_ids)
    hand_approach : (N, 3) float32    a_h, unit
    object_points : (C, 3) float32    PC^c as stored (all points)
    """

    poses: np.ndarray
    openings: np.ndarray
    gripper_id: str
    hand_points: np.ndarray
    hand_approach: np.ndarray
    object_points: np.ndarray


def read_run_object(root: Path, object_id: str) -> ObjectArrays:
    """Read one object's robot, hand and completion arrays from a run folder (files opened,
    version-checked, read and closed)."""
    run = RunFolder(root)
    with open_checked(run.path(object_id, "robot"), "robot") as f:
        poses = np.asarray(_dataset(f, "poses"), np.float64)
        openings = np.asarray(_dataset(f, "openings"), np.float64)
        gripper_id = _text(f.attrs.get("gripper_id", "robotiq_2f85"))
    with open_checked(run.path(object_id, "hands"), "hands") as f:
        point_ids = np.asarray(_dataset(f, "point_ids"), np.int64)
        vertices = _dataset(f, "vertices")
        if point_ids.size and (point_ids.min() < 0 or point_ids.max() >= vertices.shape[1]):
            raise SchemaError(f"{f.filename}: point_ids outside the {vertices.shape[1]} vertices")
        hand_points = np.ascontiguousarray(vertices[:, point_ids], np.float32)
        hand_approach = np.asarray(_dataset(f, "approach"), np.float32)
    with open_checked(run.path(object_id, "completion"), "completion") as f:
        object_points = np.asarray(_dataset(f, "points"), np.float32)
    return ObjectArrays(poses, openings, gripper_id, hand_points, hand_approach, object_points)


def read_shard_object(f: h5py.File, slot: int) -> ObjectArrays:
    """Read the ``slot``-th object of an open shard (contiguous slices of its blocks)."""

    def block(group: str, name: str) -> np.ndarray:
        o = _dataset(f, f"{group}/offsets")
        return _dataset(f, f"{group}/{name}", np.s_[int(o[slot]) : int(o[slot + 1])])

    gripper_ids = _json_attr(f, "gripper_ids")
    return ObjectArrays(
        poses=np.asarray(block("robot", "poses"), np.float64),
        openings=np.asarray(block("robot", "openings"), np.float64),
        gripper_id=str(gripper_ids[slot]),
        hand_points=np.asarray(block("hands", "points"), np.float32),
        hand_approach=np.asarray(block("hands", "approach"), np.float32),
        object_points=np.asarray(block("completion", "points"), np.float32),
    )


def object_point_ids(object_id: str, n_stored: int, n: int | None) -> np.ndarray:
    """Indices of the ``n`` points of ``PC^c`` a sample uses, (n,) int64.

    A fixed permutation seeded by the object id (the same in every process, run and shard);
    when the file holds fewer than ``n`` points the permutation repeats (points are reused).
    ``n=None`` takes every stored point in stored order.
    """
    if n is None:
        return np.arange(n_stored)
    if n_stored == 0:
        raise DataError(f"{object_id}: the completed cloud PC^c has no points")
    perm = rng_for(0, object_id, OBJECT_POINTS_STAGE).permutation(n_stored)
    return perm[np.arange(n) % n_stored]


class _Cached:
    """One object's arrays as a sample uses them (float32), PC^g computed on first use."""

    def __init__(
        self,
        object_id: str,
        arrays: ObjectArrays,
        n_gripper: int,
        n_hand: int | None,
        n_object: int | None,
    ):
        self.arrays = arrays
        n_stored = arrays.hand_points.shape[1]
        if n_hand is not None and n_hand > n_stored:
            raise ConfigError(
                f"{object_id}: n_hand_points={n_hand} but the file stores "
                f"{n_stored} hand points (point_ids)"
            )
        # PC^h: the first n of the stored subset (the hand stage's fixed point_ids order)
        self.hand_points = arrays.hand_points[:, :n_hand]
        self.object_points = np.ascontiguousarray(
            arrays.object_points[object_point_ids(object_id, len(arrays.object_points), n_object)],
            np.float32,
        )
        self.n_gripper = n_gripper
        # PC^g is rebuilt per grasp on first use and kept: one grasp costs about as much as
        # its share of a batched call, and a cache miss then costs one grasp, not all M.
        m = len(arrays.poses)
        self._gripper_points = np.empty((m, n_gripper, 3), np.float32)
        self._have = np.zeros(m, bool)

    def gripper_points(self, j: int) -> np.ndarray:
        """(Pg, 3) float32 PC^g of robot grasp ``j``, object frame, metres."""
        if not self._have[j]:
            from cograsp.datagen.gripper import gripper_points, load_gripper

            a = self.arrays
            self._gripper_points[j] = gripper_points(
                load_gripper(a.gripper_id),
                a.poses[j : j + 1],
                a.openings[j : j + 1],
                n=self.n_gripper,
            )[0]
            self._have[j] = True
        return self._gripper_points[j]


# ---------------------------------------------------------------------------------------------
# The dataset
# ---------------------------------------------------------------------------------------------
class PairDataset(Dataset):
    """A map-style torch dataset of pairs.

    index : PairIndex
    n_gripper_points : points of PC^g (the gripper's fixed sample pool prefix, at the opening)
    n_hand_points : points of PC^h, the first of the stored ``point_ids``; None = all stored
    n_object_points : points of PC^c (a fixed per-object subset, see :func:`object_point_ids`);
        None = every stored point (objects may then differ in size and not batch together)
    labels : "computed" | "reviewed" | "majority" (see :func:`resolve_labels`)
    cache_objects : objects whose arrays each worker process keeps (LRU)

    ``ds[i]`` is a dict of tensors (float32 unless said), object frame, metres:

    ``gripper_points (Pg, 3)``, ``hand_points (Ph, 3)``, ``object_points (Pc, 3)``,
    ``gripper_pose (4, 4)`` object_from_gripper, ``gripper_opening ()`` metres,
    ``hand_approach (3,)`` a_h, ``label ()`` in {0, 1}, ``reviewed ()`` bool,
    ``S_d ()``, ``S_a ()``, ``S_n ()``, ``object ()`` int64 key into ``index.object_ids``,
    ``robot_index ()``, ``hand_index ()``, ``pair ()`` int64 row of ``index``; and
    ``object_id`` (str).
    """

    def __init__(
        self,
        index: PairIndex,
        n_gripper_points: int = 256,
        n_hand_points: int | None = 256,
        n_object_points: int | None = 1024,
        labels: str = "computed",
        cache_objects: int = DEFAULT_CACHE_OBJECTS,
    ):
        if n_gripper_points < 1:
            raise ConfigError(f"n_gripper_points must be >= 1, got {n_gripper_points}")
        for name, v in (("n_hand_points", n_hand_points), ("n_object_points", n_object_points)):
            if v is not None and v < 1:
                raise ConfigError(f"{name} must be >= 1 or None, got {v}")
        if cache_objects < 1:
            raise ConfigError(f"cache_objects must be >= 1, got {cache_objects}")
        self.index = index
        self.n_gripper_points = int(n_gripper_points)
        self.n_hand_points = n_hand_points
        self.n_object_points = n_object_points
        self.labels_mode = labels
        self.cache_objects = int(cache_objects)
        self.labels, self.reviewed = resolve_labels(index, labels)
        self._reset()

    # -- per-process state ---------------------------------------------------------------
    def _reset(self) -> None:
        """Forget handles and caches (new process, or close)."""
        self._pid: int | None = None
        self._handles: dict[int, h5py.File] = {}  # source -> open shard
        self._cache: OrderedDict[int, _Cached] = OrderedDict()  # object key -> arrays

    def _ensure_process(self) -> None:
        pid = os.getpid()
        if self._pid != pid:
            # Handles inherited through fork belong to the parent: drop them without closing
            # (closing would act on the parent's file state), then open our own on demand.
            self._handles = {}
            self._cache = OrderedDict()
            self._pid = pid

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"], state["_cache"], state["_pid"] = {}, OrderedDict(), None
        return state

    def close(self) -> None:
        """Close this process's shard handles and empty the caches."""
        if self._pid == os.getpid():
            for f in self._handles.values():
                f.close()
        self._reset()

    def _shard(self, source: int) -> h5py.File:
        f = self._handles.get(source)
        if f is None:
            f = self._handles[source] = open_checked(self.index.sources[source].path, SHARD_KIND)
        return f

    def object_arrays(self, key: int) -> _Cached:
        """The cached arrays of object key ``key`` (read on first use in this process)."""
        self._ensure_process()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        s = int(self.index.object_source[key])
        src, oid = self.index.sources[s], self.index.object_ids[key]
        if src.kind == "run":
            arrays = read_run_object(src.path, oid)
        else:
            arrays = read_shard_object(self._shard(s), int(self.index.object_slot[key]))
        hit = _Cached(oid, arrays, self.n_gripper_points, self.n_hand_points, self.n_object_points)
        self._cache[key] = hit
        while len(self._cache) > self.cache_objects:
            self._cache.popitem(last=False)
        return hit

    # -- the Dataset protocol ------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def sample(self, i: int) -> dict[str, Any]:
        """Item ``i`` as numpy arrays (what ``__getitem__`` turns into tensors)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"pair {i} out of range for {len(self)} pairs")
        i = int(i) % len(self)
        cols = self.index.columns
        key, j, h = int(cols["object"][i]), int(cols["robot_index"][i]), int(cols["hand_index"][i])
        obj = self.object_arrays(key)
        a = obj.arrays
        src = self.index.sources[int(cols["source"][i])].path
        if not (0 <= j < len(a.poses)) or not (0 <= h < len(obj.hand_points)):
            raise DataError(
                f"{src}: {self.index.object_ids[key]}: pair {i} names robot {j} / "
                f"hand {h} of {len(a.poses)} / {len(obj.hand_points)}"
            )
        return {
            "gripper_points": obj.gripper_points(j),
            "hand_points": obj.hand_points[h],
            "object_points": obj.object_points,
            "gripper_pose": a.poses[j].astype(np.float32),
            "gripper_opening": np.float32(a.openings[j]),
            "hand_approach": a.hand_approach[h],
            "label": np.float32(self.labels[i]),
            "reviewed": np.bool_(self.reviewed[i]),
            "S_d": np.float32(cols["S_d"][i]),
            "S_a": np.float32(cols["S_a"][i]),
            "S_n": np.float32(cols["S_n"][i]),
            "object": np.int64(key),
            "robot_index": np.int64(j),
            "hand_index": np.int64(h),
            "pair": np.int64(i),
            "object_id": self.index.object_ids[key],
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.sample(i).items():
            out[k] = v if isinstance(v, str) else torch.as_tensor(np.array(v))
        return out
