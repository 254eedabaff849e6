"""Summaries and validation of runs, files and objects (``cograsp inspect``, ``objects list/show``)."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cograsp.config import Config
from cograsp.errors import DataError, SchemaError
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.store import SHARD_GLOB, SHARD_INDEX, read_shard_index, sha256_file, validate_file


@dataclass
class Report:
    path: Path
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def inspect_path(path: Path) -> Report:
    from cograsp.stages import load_stages

    load_stages()  # every stage module registers its file kinds
    path = Path(path)
    if path.is_dir() and not (path / "manifest.json").is_file() and (path / SHARD_INDEX).is_file():
        return inspect_shards(path)
    if path.is_dir():
        return inspect_run(path)
    if path.is_file():
        return inspect_file(path)
    raise DataError(f"{path}: no such file or folder")


def _summary_line(path: Path) -> str:
    try:
        with h5py.File(path, "r") as f:
            parts = []
            f.visititems(lambda n, o: parts.append(f"{n} {o.dtype}{list(o.shape)}")
                         if isinstance(o, h5py.Dataset) else None)
            kind = f.attrs.get("kind", "?")
        return f"{kind}: " + ", ".join(parts)
    except (OSError, RuntimeError, KeyError) as exc:  # h5py's errors for bad bytes
        return f"unreadable: {exc}"


def inspect_file(path: Path) -> Report:
    rep = Report(path)
    rep.problems += validate_file(path)
    summary = _summary_line(path)
    if not summary.startswith("unreadable"):  # else the problem above says it, once
        rep.lines.append(summary)
    if not rep.problems:
        with h5py.File(path, "r") as f:
            for key in ("schema", "stage", "object_id", "seed", "toolkit_version"):
                if key in f.attrs:
                    rep.lines.append(f"{key}: {f.attrs[key]}")
            if f.attrs.get("kind") == "views" and "cloud/occluded" in f:
                occ = f["cloud/occluded"][()]
                rep.lines.append(f"views: {len(occ)}, occluded: {int(occ.sum())}, "
                                 f"points: {len(f['cloud/points_in_camera'])}")
    return rep


def inspect_shards(folder: Path) -> Report:
    """Validate a folder of training shards (``cograsp export shards``) against its
    ``shards.json``: every listed shard present with its sha256 and valid; none unlisted."""
    rep = Report(folder)
    index = folder / SHARD_INDEX
    try:
        entries = {e["file"]: e for e in read_shard_index(folder)}
    except DataError as exc:
        rep.problems.append(str(exc))
        return rep
    pairs = 0
    for name, entry in sorted(entries.items()):
        path = folder / name
        if not path.is_file():
            rep.problems.append(f"{path}: listed in {index} but missing")
            continue
        if sha256_file(path) != entry.get("sha256"):
            rep.problems.append(f"{path}: sha256 differs from {index} (modified, truncated or "
                                "corrupt since it was written); export the shards again")
            continue
        problems = validate_file(path)
        rep.problems += problems
        if not problems:
            pairs += int(entry.get("n_pairs", 0))
            rep.lines.append(f"{name}: {entry.get('n_pairs', '?')} pairs, "
                             f"{len(entry.get('objects', []))} object(s)")
    for path in sorted(folder.glob(SHARD_GLOB)):
        if path.name not in entries:
            rep.problems.append(f"{path}: not listed in {index} (from another export?)")
    rep.lines.append(f"shards: {len(entries)}, pairs in the valid ones: {pairs}")
    return rep


def inspect_run(root: Path) -> Report:
    """Validate every file of a run against the schema and the manifest."""
    run = RunFolder(root)
    rep = Report(root)
    if not run.manifest_path.is_file():
        rep.problems.append(f"{run.manifest_path}: missing (not a run folder, or nothing finished yet)")
        return rep
    try:
        files = run.files
    except DataError as exc:
        rep.problems.append(str(exc))
        return rep
    if not run.config_path.is_file():
        rep.problems.append(f"{run.config_path}: missing")
    else:
        try:
            run.load_config()
        except Exception as exc:  # noqa: BLE001 - reported as a problem of the run
            rep.problems.append(str(exc))
    per_stage: Counter[str] = Counter()
    for rel, entry in sorted(files.items()):
        path = root / rel
        per_stage[entry.stage] += 1
        if not path.is_file():
            rep.problems.append(f"{path}: in the manifest but missing")
            continue
        if sha256_file(path) != entry.sha256:
            rep.problems.append(f"{path}: sha256 differs from the manifest (modified, truncated or "
                                "tampered); rerun the stage to recompute it")
            continue
        rep.problems += validate_file(path, verify=False)  # just compared with the manifest
    # files the manifest does not know (interrupted writes leave only *.tmp-* names)
    known = {root / rel for rel in files}
    for p in sorted(root.rglob("*.h5")):
        if p not in known:
            rep.problems.append(f"{p}: not in the manifest (written by an interrupted run?)")
    for stage, count in per_stage.items():
        rep.lines.append(f"{stage}: {count} file(s)")
    for rel, entry in sorted(files.items()):
        if entry.kind == "labels" and (root / rel).is_file():
            try:
                with h5py.File(root / rel, "r") as f:
                    labels = f["label"][()]
            except (OSError, RuntimeError, KeyError):  # already reported as a problem above
                continue
            share = f"{labels.mean():.1%}" if labels.size else "n/a"
            rep.lines.append(f"label balance {entry.unit}: {int(labels.sum())}/{labels.size} positive ({share})")
    for stage, fails in run.failures.items():
        for unit, msg in sorted(fails.items()):
            rep.lines.append(f"failed {stage} {unit}: {msg}")
    objects = run.units("object")
    rep.lines.append(f"objects: {len(objects)}" + (f" ({', '.join(objects[:8])}{' ...' if len(objects) > 8 else ''})" if objects else ""))
    return rep


def print_report(rep: Report, console: Any) -> None:
    for line in rep.lines:
        console.print(line, highlight=False, soft_wrap=True)
    if rep.problems:
        console.print(f"[bold red]{len(rep.problems)} problem(s):[/]")
        for p in rep.problems:
            console.print(f"  - {p}", highlight=False, soft_wrap=True)
    else:
        console.print("[green]valid[/]")


# -- objects ---------------------------------------------------------------------------------

def load_object(object_id: str, cfg: Config, catalog: Any, run: RunFolder | None) -> ObjectRecord:
    if run is not None and run.path(object_id, "object").is_file():
        return ObjectRecord.load(run.path(object_id, "object"))
    if object_id.startswith("builtin/"):
        from cograsp.datasets.catalog import build_builtin

        return build_builtin(object_id, cfg, catalog.cache_dir)
    if not catalog.path(object_id).is_file():  # a typo or a short name: say what is there
        import difflib

        from cograsp.config import DEFAULT_BUILTIN

        known = [*DEFAULT_BUILTIN, *catalog.ids()]
        close = difflib.get_close_matches(object_id, known, n=3, cutoff=0.5) or [
            k for k in known if object_id.lower() in k.lower()][:3]
        if close:
            raise DataError(f"{object_id}: no such object; did you mean {', '.join(close)}? "
                            "(`cograsp objects list` shows every id)")
    return ObjectRecord.from_arrays(*catalog.load(object_id))


def _volume_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    return f"ok {m.volume * 1e6:.0f} cm3" if m.is_volume else "INVALID"


def _region_text(vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray,
                 source: str = "none") -> str:
    """The human grasp region's share of the surface area; "anywhere" for an object annotated
    as having no particular holding part (``region_source`` "anywhere", an empty mask)."""
    if source == "anywhere":
        return "anywhere"
    if not mask.any():
        return "none"
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return f"{area[mask].sum() / area.sum():.0%} of area"


def object_rows(cfg: Config, catalog: Any, run: RunFolder | None) -> list[dict[str, Any]]:
    """One row per object: the run's objects, or the embedded set plus the catalogue."""
    rows = []
    if run is not None:
        records = [ObjectRecord.load(run.path(o, "object")) for o in run.units("object")]
    else:
        from cograsp.datasets.procedural import FAMILIES, generate, parse_builtin_id

        records = []
        for oid in cfg.objects.builtin:
            family, seed = parse_builtin_id(oid)
            pm = generate(family, seed)
            ext = pm.vertices.max(0) - pm.vertices.min(0)
            spec = FAMILIES[family]
            rows.append({"id": oid, "source": "builtin", "category": spec.category,
                         "faces": len(pm.faces), "size": "x".join(f"{e * 100:.1f}" for e in ext),
                         "volume": _volume_text(pm.vertices, pm.faces), "parts": ",".join(spec.parts),
                         "region": _region_text(pm.vertices, pm.faces, pm.region_mask)})
        for oid in catalog.ids():
            try:
                records.append(ObjectRecord.from_arrays(*catalog.load(oid)))
            except (DataError, SchemaError) as exc:
                rows.append({"id": oid, "source": "?", "category": "?", "faces": "?", "size": "?",
                             "volume": f"unreadable: {exc}", "parts": "?", "region": "?"})
    for rec in records:
        rows.append({"id": rec.object_id, "source": rec.source, "category": rec.category,
                     "faces": len(rec.faces), "size": "x".join(f"{e * 100:.1f}" for e in rec.extents),
                     "volume": _volume_text(rec.volume_vertices, rec.volume_faces),
                     "parts": ",".join(rec.part_names),
                     "region": _region_text(rec.vertices, rec.faces, rec.region_mask,
                                            rec.region_source)})
    return rows


def _describe_region(rec: ObjectRecord) -> str:
    if rec.region_source == "anywhere":
        return "anywhere (annotated: no particular holding part; no faces kept free)"
    if not rec.region_mask.any():
        return "none (anywhere plausible)"
    return (f"{int(rec.region_mask.sum())} faces, "
            f"{_region_text(rec.vertices, rec.faces, rec.region_mask)} ({rec.region_source})")


def describe_object(rec: ObjectRecord) -> dict[str, Any]:
    counts = np.bincount(rec.face_parts, minlength=len(rec.part_names))
    return {
        "id": rec.object_id, "name": rec.name, "source": rec.source, "category": rec.category,
        "size (cm)": " x ".join(f"{e * 100:.1f}" for e in rec.extents),
        "render mesh": f"{len(rec.vertices)} vertices, {len(rec.faces)} faces",
        "volume": f"{len(rec.volume_faces)} faces, watertight volume " + _volume_text(rec.volume_vertices, rec.volume_faces),
        "repair": json.dumps(rec.repair_report, default=float),
        "parts": ", ".join(f"{n} ({c} faces)" for n, c in zip(rec.part_names, counts, strict=True)),
        "human grasp region": _describe_region(rec),
        "mass": f"{rec.mass_kg:.3f} kg",
        "collision": f"{len(rec.collision_hulls)} convex parts ({rec.collision_source})",
        "resting pose (world_from_object)": np.array2string(rec.world_from_object, precision=3),
        "params": json.dumps(rec.params, default=float),
    }
