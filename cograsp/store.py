"""The HDF5 store: atomic, schema-checked writes and version-checked reads.

A file is written to ``<name>.tmp-<pid>`` in the same folder, flushed, fsynced and renamed over
its final name, so a reader (or a rerun after a kill) sees either no file or a complete one.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cograsp import __version__
from cograsp.errors import DataError, SchemaError
from cograsp.schema import SCHEMA, SCHEMA_MAJOR, FileKind, file_kind

COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
_COMPRESS_MIN_BYTES = 64 * 1024


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def provenance(**extra: Any) -> str:
    """JSON of when/where a file was made (excluded from determinism comparisons)."""
    info = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": socket.gethostname(),
            "python": platform.python_version(), "pid": os.getpid()}
    info.update(extra)
    return json.dumps(info, sort_keys=True, default=str)


def _check_shapes(kind: FileKind, arrays: Mapping[str, np.ndarray], where: str) -> list[str]:
    """Every schema mismatch of ``arrays`` against ``kind``, as messages."""
    problems = []
    symbols: dict[str, int] = {}
    for d in kind.datasets:
        if d.path not in arrays:
            if not d.optional:
                problems.append(f"{where}: missing dataset {d.path}")
            continue
        a = np.asarray(arrays[d.path])
        want = np.dtype(d.dtype if d.dtype != "b1" else bool)
        if a.dtype != want:
            problems.append(f"{where}: {d.path} has dtype {a.dtype}, schema says {want}")
        if a.ndim != len(d.shape):
            problems.append(f"{where}: {d.path} has shape {a.shape}, schema says {d.shape}")
            continue
        for n, s in zip(a.shape, d.shape, strict=True):
            if isinstance(s, int):
                if n != s:
                    problems.append(f"{where}: {d.path} has shape {a.shape}, schema says {d.shape}")
            elif s in symbols and symbols[s] != n:
                problems.append(f"{where}: {d.path} dimension {s} = {n}, elsewhere {symbols[s]}")
            else:
                symbols[s] = n
        if a.dtype.kind == "f" and a.size and not d.allow_nan and not np.isfinite(a).all():
            problems.append(f"{where}: {d.path} holds NaN or inf")
    for name in arrays:
        if name not in {d.path for d in kind.datasets}:
            problems.append(f"{where}: dataset {name} is not in the schema of kind {kind.kind}")
    return problems


def write_file(path: Path, kind: str, arrays: Mapping[str, np.ndarray], *, stage: str,
               config_json: str, seed: int, object_id: str, attrs: Mapping[str, Any] | None = None,
               provenance_json: str | None = None) -> str:
    """Write one schema-checked HDF5 file atomically; returns its sha256.

    arrays : dataset path -> array, exactly the datasets of ``file_kind(kind)``
    attrs : kind-specific root attributes (str, numbers; dicts/lists are stored as JSON)
    """
    path = Path(path)
    fk = file_kind(kind)
    problems = _check_shapes(fk, arrays, str(path))
    if problems:
        raise SchemaError("refusing to write: " + "; ".join(problems))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=True) as f:
            root = {"schema": SCHEMA, "kind": kind, "toolkit_version": __version__, "stage": stage,
                    "config": config_json, "seed": int(seed), "object_id": object_id,
                    "provenance": provenance_json or provenance()}
            for key, value in {**root, **(attrs or {})}.items():
                f.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value
            for name, value in arrays.items():
                a = np.ascontiguousarray(value)
                opts = COMPRESSION if a.nbytes >= _COMPRESS_MIN_BYTES else {}
                f.create_dataset(name, data=a, **opts)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        digest = sha256_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return digest


SHARD_GLOB = "shard-*.h5"  # shard file names inside an export folder (cograsp export shards)
SHARD_INDEX = "shards.json"  # beside them: each shard's file name, sha256, objects and pairs


def read_shard_index(folder: Path) -> list[dict[str, Any]]:
    """The entries of ``folder/shards.json`` in order (``file``, ``sha256``, ``objects``,
    ``n_pairs``). Raises DataError naming the index when it cannot be read."""
    index = Path(folder) / SHARD_INDEX
    try:
        entries = json.loads(index.read_text())["shards"]
        for e in entries:
            e["file"] = str(e["file"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{index}: unreadable shard index ({exc})") from None
    return entries


def check_version(path: Path, schema_attr: Any) -> None:
    """Refuse a file of another major schema version, naming the file and both versions."""
    text = schema_attr.decode() if isinstance(schema_attr, bytes) else str(schema_attr)
    if not text.startswith("cograsp/"):
        raise SchemaError(f"{path}: not a cograsp file (schema attribute {text!r})")
    try:
        major = int(text.split("/", 1)[1].split(".")[0])
    except ValueError:
        raise SchemaError(f"{path}: unreadable schema version {text!r}") from None
    if major != SCHEMA_MAJOR:
        raise SchemaError(f"{path}: schema {text} is not readable by this toolkit ({SCHEMA}); "
                          "use a cograsp release of the same major version")


def read_file(path: Path, kind: str | None = None, *, verify: bool = True
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """All datasets and root attributes of one file, after checking its version and kind and,
    with ``verify``, that its run's manifest records this very file (:func:`check_recorded`:
    the sha256; off only where a file is read back before it is recorded)."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"{path}: file not found")
    try:
        with h5py.File(path, "r") as f:
            if "schema" not in f.attrs:
                raise SchemaError(f"{path}: no schema attribute; not a cograsp file")
            check_version(path, f.attrs["schema"])
            file_kind = str(f.attrs.get("kind", ""))
            if kind is not None and file_kind != kind:
                raise SchemaError(f"{path}: is a {file_kind!r} file, expected {kind!r}")
            arrays: dict[str, np.ndarray] = {}
            f.visititems(lambda name, obj: arrays.__setitem__(name, obj[()])
                         if isinstance(obj, h5py.Dataset) else None)
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except SchemaError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError) as exc:  # h5py's errors for bad bytes
        raise SchemaError(f"{path}: unreadable HDF5 file (truncated or corrupt?): {exc}") from None
    if verify:
        from cograsp.run import check_recorded

        check_recorded(path)
    return arrays, attrs


def validate_file(path: Path, *, verify: bool = True) -> list[str]:
    """Every problem of one file against the schema (empty when valid); ``verify`` as for
    :func:`read_file` (off where the caller has just compared the file with its manifest)."""
    try:
        arrays, attrs = read_file(path, verify=verify)
    except SchemaError as exc:
        return [str(exc)]
    problems = [f"{path}: missing root attribute {a}" for a in ("schema", "kind", "stage", "config", "seed", "object_id")
                if a not in attrs]
    kind = attrs.get("kind")
    try:
        fk = file_kind(str(kind))
    except SchemaError:
        return problems + [f"{path}: unknown file kind {kind!r}"]
    problems += _check_shapes(fk, arrays, str(path))
    problems += [f"{path}: missing attribute {a}" for a in fk.attrs if a not in attrs]
    problems += _index_checks(path, kind, arrays, attrs)
    return problems


def _index_checks(path: Path, kind: str, arrays: Mapping[str, np.ndarray],
                  attrs: Mapping[str, Any]) -> list[str]:
    """Cross-dataset checks the shapes alone cannot express (face indices in range...)."""
    problems = []
    pairs = [("mesh/faces", "mesh/vertices"), ("volume/faces", "volume/vertices")]
    for faces, verts in pairs:
        if faces in arrays and verts in arrays and arrays[faces].size:
            if arrays[faces].min() < 0 or arrays[faces].max() >= len(arrays[verts]):
                problems.append(f"{path}: {faces} indexes outside {verts}")
    for off, pts in (("cloud/offsets", "cloud/points_in_camera"),):
        if off in arrays and pts in arrays:
            o = arrays[off]
            if o.size and (np.any(np.diff(o, axis=-1) < 0) or o.min() < 0 or o.max() > len(arrays[pts])):
                problems.append(f"{path}: {off} are not increasing offsets into {pts}")
    if kind == "object" and "mesh/face_parts" in arrays:
        try:
            n_parts = len(json.loads(attrs.get("part_names", "[]")))
        except (TypeError, ValueError):
            return problems + [f"{path}: attribute part_names is not a JSON list"]
        fp = arrays["mesh/face_parts"]
        if fp.size and (fp.min() < 0 or fp.max() >= n_parts):
            problems.append(f"{path}: mesh/face_parts has labels outside part_names ({n_parts} parts)")
    return problems
