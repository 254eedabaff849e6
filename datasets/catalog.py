"""The object catalogue, object selectors, and the ``objects`` stage.

Object ids are stable names: ``builtin/<family>-<seed>`` (generated on demand, any seed) and
``ycb/<id>_<name>`` (imported into the catalogue). The catalogue lives in ``--catalog DIR``,
else ``$COGRASP_HOME``, else the user's cache directory; it holds one preprocessed
``object.h5`` per imported object and the cache of convex decompositions.

The ``objects`` stage materialises each selected object into ``<run>/objects/<id>/object.h5``:
built-in objects are generated and preprocessed; imported ones are copied from the catalogue,
so a run folder never depends on the catalogue once written.
"""

from __future__ import annotations

import difflib
import fnmatch
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.config import Config
from cograsp.errors import DataError, SelectorError
from cograsp.records import CATEGORIES, ObjectRecord
from cograsp.run import RunFolder, atomic_write_text
from cograsp.stages import Product, Stage, UnitContext, register
from cograsp.store import read_file, sha256_file, write_file

CATEGORY_ALIASES = {"tools": "tools", "tool": "tools", "sharp": "sharp objects",
                    "sharp objects": "sharp objects", "sharp-objects": "sharp objects",
                    "household": "household", "misc": "miscellaneous",
                    "miscellaneous": "miscellaneous"}


def catalog_root(explicit: Path | None = None) -> Path:
    """``explicit``, else ``$COGRASP_HOME``, else the user's cache directory."""
    if explicit is not None:
        return Path(explicit)
    if os.environ.get("COGRASP_HOME"):
        return Path(os.environ["COGRASP_HOME"])
    from platformdirs import user_cache_dir

    return Path(user_cache_dir("cograsp"))


@dataclass
class Catalog:
    root: Path

    @property
    def index_path(self) -> Path:
        return self.root / "catalog.json"

    @property
    def cache_dir(self) -> Path:
        return self.root / "cache"

    def path(self, object_id: str) -> Path:
        return self.root / "objects" / object_id / "object.h5"

    def index(self) -> dict[str, dict[str, Any]]:
        if not self.index_path.is_file():
            return {}
        try:
            return json.loads(self.index_path.read_text())
        except ValueError as exc:
            raise DataError(f"{self.index_path}: unreadable catalogue index ({exc})") from None

    def ids(self) -> list[str]:
        return sorted(oid for oid in self.index() if self.path(oid).is_file())

    def record_entry(self, object_id: str, entry: dict[str, Any]) -> None:
        index = self.index()
        index[object_id] = entry
        atomic_write_text(self.index_path, json.dumps(index, indent=1, sort_keys=True) + "\n")

    def is_current(self, object_id: str, source_sha: str, config_hash: str,
                   region_sha: str | None = None) -> bool:
        """Whether the imported record was made from the same scan (``source_sha``), config
        (``config_hash``) and, when given, human grasp region annotation (``region_sha``,
        :func:`cograsp.datasets.regions.region_entry_sha256`; an entry imported before the
        index recorded it is not current), and its file is intact."""
        entry = self.index().get(object_id)
        path = self.path(object_id)
        return bool(entry and path.is_file() and entry.get("source_sha256") == source_sha
                    and entry.get("config_hash") == config_hash
                    and (region_sha is None or entry.get("region_sha256") == region_sha)
                    and entry.get("sha256") == sha256_file(path))

    def category(self, object_id: str) -> str | None:
        return self.index().get(object_id, {}).get("category")

    def load(self, object_id: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        path = self.path(object_id)
        if not path.is_file():
            raise DataError(f"{object_id}: not in the catalogue at {self.root}; import it with "
                            "`cograsp objects import ycb --from DIR`")
        entry = self.index().get(object_id, {})
        if entry.get("sha256") and sha256_file(path) != entry["sha256"]:
            raise DataError(f"{path}: does not match the catalogue index (changed or truncated); "
                            "re-import it with --force")
        return read_file(path, "object")


# -- building records ------------------------------------------------------------------------

def _record_from_prepared(object_id: str, source: str, name: str, category: str, prepared: Any,
                          face_parts: np.ndarray, part_names: tuple[str, ...],
                          region_mask: np.ndarray, region_source: str,
                          params: dict[str, Any]) -> ObjectRecord:
    return ObjectRecord(
        object_id=object_id, source=source, name=name, category=category,
        vertices=prepared.vertices, faces=prepared.faces,
        face_parts=np.asarray(face_parts, np.int16), part_names=part_names,
        region_mask=np.asarray(region_mask, bool), region_source=region_source,
        volume_vertices=prepared.volume_vertices, volume_faces=prepared.volume_faces,
        collision_hulls=tuple(prepared.collision_hulls), collision_source=prepared.collision_source,
        world_from_object=prepared.world_from_object, resting_poses=prepared.resting_poses,
        resting_probs=prepared.resting_probs, object_from_source=prepared.object_from_source,
        mass_kg=prepared.mass_kg, center_of_mass=prepared.center_of_mass,
        inertia=prepared.inertia, mesh_hash=prepared.mesh_hash,
        repair_report=prepared.repair_report, params=params)


def build_builtin(object_id: str, cfg: Config, cache_dir: Path | None = None) -> ObjectRecord:
    """Generate and preprocess one built-in object, e.g. ``builtin/mug-3``."""
    import trimesh

    from cograsp.datasets.mesh import check_mesh_arrays
    from cograsp.datasets.preprocess import preprocess
    from cograsp.datasets.procedural import FAMILIES, generate, parse_builtin_id

    family, seed = parse_builtin_id(object_id)
    spec = FAMILIES[family]
    pm = generate(family, seed)
    check_mesh_arrays(pm.vertices, pm.faces, object_id)
    mesh = trimesh.Trimesh(pm.vertices, pm.faces, process=False)
    prepared = preprocess(mesh, cache_dir=cache_dir, decompose=cfg.objects.decompose,
                          **_budget(cfg))
    region = pm.region_mask
    return _record_from_prepared(object_id, "builtin", family, spec.category, prepared,
                                 pm.face_parts, tuple(spec.parts), region,
                                 "parts" if region.any() else "anywhere",
                                 {"family": family, "seed": seed, **pm.params})


def _budget(cfg: Config) -> dict[str, Any]:
    """The preprocessing settings of the objects config section."""
    return {"density": cfg.objects.density, "budget_s": cfg.objects.decompose_budget_s}


def build_ycb(source: Any, cfg: Config, cache_dir: Path | None = None) -> ObjectRecord:
    """Load, repair and preprocess one YCB scan (a :class:`cograsp.datasets.ycb.YcbSource`)."""
    from cograsp.datasets.mesh import load_mesh
    from cograsp.datasets.preprocess import preprocess
    from cograsp.datasets.regions import region_kind, region_mask

    mesh = load_mesh(source.textured, units=cfg.objects.units)
    info = source.info
    mass = info.mass_kg if info is not None else None
    prepared = preprocess(mesh, mass_kg=mass, shipped_collision=source.collision,
                          cache_dir=cache_dir, decompose=cfg.objects.decompose, **_budget(cfg))
    ycb_id = source.object_id.split("/", 1)[1]
    n_faces = len(prepared.faces)
    kind = region_kind(ycb_id)
    if kind == "region":
        region = region_mask(ycb_id, np.asarray(mesh.vertices), np.asarray(mesh.faces))
        region_source = "annotation"
        face_parts, part_names = region.astype(np.int16), ("body", "grasp_region")
    else:
        # "anywhere" (annotated: no particular holding part) and "none" (not annotated) both
        # have no region faces; region_source keeps the two apart
        region, region_source = np.zeros(n_faces, bool), "anywhere" if kind == "anywhere" else "none"
        face_parts, part_names = np.zeros(n_faces, np.int16), ("body",)
    name = info.name if info is not None else ycb_id.split("_", 1)[-1]
    category = info.category if info is not None else "miscellaneous"
    return _record_from_prepared(source.object_id, "ycb", name, category, prepared, face_parts,
                                 part_names, region, region_source,
                                 {"source_path": str(source.textured), "units": cfg.objects.units})


# -- import ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class _ImportTask:
    catalog_root: str
    source: Any
    cfg: Config
    source_sha: str
    config_hash: str
    region_sha: str


def _import_one(task: _ImportTask) -> dict[str, Any]:
    catalog = Catalog(Path(task.catalog_root))
    rec = build_ycb(task.source, task.cfg, catalog.cache_dir)
    sha = write_file(catalog.path(rec.object_id), "object", rec.to_arrays(), stage="import",
                     config_json=task.cfg.section_json("objects"), seed=task.cfg.run.seed,
                     object_id=rec.object_id, attrs=rec.to_attrs())
    return {"sha256": sha, "source_sha256": task.source_sha, "config_hash": task.config_hash,
            "region_sha256": task.region_sha, "source": str(task.source.textured), "category": rec.category,
            "repair": rec.repair_report.get("method"), "collision": rec.collision_source}


def import_ycb(catalog: Catalog, folder: Path, cfg: Config, *, ids: Iterable[str] | None = None,
               force: bool = False, executor: Any = None,
               on_done: Callable[[str, bool, str | None], None] | None = None,
               on_start: Callable[[int, int], None] | None = None) -> dict[str, str]:
    """Import the YCB objects of ``folder`` (official layout) into ``catalog``; returns the
    failures {object_id: message}. Objects already imported from the same file with the same
    config and the same human grasp region annotation are skipped unless ``force`` (an
    annotation added or changed since the import re-imports that object)."""
    from cograsp.datasets.regions import region_entry_sha256
    from cograsp.datasets.ycb import scan_folder
    from cograsp.executors import SerialExecutor

    sources = scan_folder(Path(folder), ids)
    chash = cfg.hash_of("objects")
    tasks, skipped = [], 0
    for src in sources:
        src_sha = sha256_file(src.textured)
        region_sha = region_entry_sha256(src.object_id)
        if not force and catalog.is_current(src.object_id, src_sha, chash, region_sha):
            skipped += 1
            continue
        tasks.append(_ImportTask(str(catalog.root), src, cfg, src_sha, chash, region_sha))
    if on_start:
        on_start(len(tasks), skipped)
    failures = {}
    ex = executor or SerialExecutor()
    for out in ex.map(_import_one, tasks, fail_fast=cfg.run.fail_fast):
        oid = out.item.source.object_id
        if out.ok:
            catalog.record_entry(oid, out.value)
        else:
            failures[oid] = out.error or "failed"
        if on_done:
            on_done(oid, out.ok, out.error)
    return failures


# -- selectors -------------------------------------------------------------------------------

def _category_of(object_id: str, catalog: Catalog, run: RunFolder | None) -> str | None:
    if object_id.startswith("builtin/"):
        from cograsp.datasets.procedural import FAMILIES, parse_builtin_id

        return FAMILIES[parse_builtin_id(object_id)[0]].category
    cat = catalog.category(object_id)
    if cat is None and object_id.startswith("ycb/"):
        from cograsp.datasets.ycb import ycb_table

        info = ycb_table().get(object_id.split("/", 1)[1])
        cat = info.category if info else None
    if cat is None and run is not None and run.path(object_id, "object").is_file():
        cat = read_file(run.path(object_id, "object"), "object")[1].get("category")
    return cat


def known_ids(cfg: Config, catalog: Catalog, run: RunFolder | None = None) -> list[str]:
    ids = set(cfg.objects.builtin) | set(catalog.ids())
    if run is not None:
        ids |= set(run.units("object"))
    return sorted(ids)


def resolve(selector: str, cfg: Config, catalog: Catalog, run: RunFolder | None = None) -> list[str]:
    """Object ids a selector names, sorted. A selector is a comma-separated list of ids
    (``builtin/mug-3``, ``ycb/025_mug``), globs (``ycb/*``, ``builtin/*``: the embedded set) and
    categories (``tools``, ``sharp``, ``household``, ``misc``)."""
    from cograsp.datasets.procedural import parse_builtin_id

    universe = known_ids(cfg, catalog, run)
    chosen: set[str] = set()
    for term in (t.strip() for t in selector.split(",")):
        if not term:
            continue
        if term.lower() in CATEGORY_ALIASES:
            cat = CATEGORY_ALIASES[term.lower()]
            matches = [o for o in universe if _category_of(o, catalog, run) == cat]
        elif any(c in term for c in "*?["):
            matches = fnmatch.filter(universe, term)
        elif term in universe:
            matches = [term]
        elif term.startswith("builtin/"):
            parse_builtin_id(term)  # raises SelectorError naming the families
            matches = [term]
        else:
            close = difflib.get_close_matches(term, universe, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            if term.startswith("ycb/"):
                hint += " (import YCB objects with `cograsp objects import ycb --from DIR`)"
            raise SelectorError(f"unknown object {term!r}{hint}")
        if not matches:
            extra = ""
            if term.startswith("ycb"):
                extra = (f"; the catalogue at {catalog.root} has no such objects: import them with "
                         "`cograsp objects import ycb --from DIR`")
            raise SelectorError(f"selector {term!r} matches no object{extra} "
                                f"(categories: {', '.join(CATEGORIES)})")
        chosen.update(matches)
    if not chosen:
        raise SelectorError(f"selector {selector!r} is empty")
    return sorted(chosen)


# -- the objects stage -----------------------------------------------------------------------

def object_stage(ctx: UnitContext) -> Product:
    catalog = Catalog(catalog_root())
    if ctx.unit.startswith("builtin/"):
        rec = build_builtin(ctx.unit, ctx.cfg, catalog.cache_dir)
        return Product(rec.to_arrays(), rec.to_attrs(), {"catalog": None})
    arrays, attrs = catalog.load(ctx.unit)
    from cograsp.schema import OBJECT

    kind_attrs = {k: attrs[k] for k in OBJECT.attrs}
    return Product(arrays, kind_attrs, {"catalog": str(catalog.path(ctx.unit))})


register(Stage(name="objects", kind="object", sections=("objects",), reads=(),
               compute="cograsp.datasets.catalog:object_stage",
               help="normalised object records (mesh, volume, parts, region, resting pose, physics)"))
