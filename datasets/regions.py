"""Human grasp regions of YCB objects: where a person would naturally hold the object.

``cograsp.datasets/data/ycb_regions.json`` has one entry per authored object, of one of two
kinds (:func:`region_kind`):

- ``"region"``: the object has a natural holding part (a handle, a can's side wall, a bowl's
  rim). The entry is ``{"part": str, "note": str, "description": {...}, "exact": {...}}``;
- ``"anywhere"``: the object has no particular holding part (fruit, boxes): a person may hold
  it anywhere. The entry is exactly ``{"anywhere": true, "part": "anywhere", "note": str}``,
  with no description and no mask; :func:`region_mask` gives it an all-False mask (no face is
  *the* region, so nothing is kept free for the hand).

An object not in the file is unknown (``region_kind`` None, ``region_mask`` None).

A region object has two forms of the same annotation:

- a **description**: a rule over face centroids written in the object's *intrinsic frame*
  (below), in coordinates normalised to the object's extent, so it applies to the scan in any
  pose, position or file order;
- an **exact mask**: one bit per face of the scan as shipped, keyed by :func:`_mesh_hash` of
  that scan; used whenever the hash matches.

Intrinsic frame (``mesh_from_intrinsic``, computed by :func:`intrinsic_frame`):

- origin: the area-weighted centroid of the surface;
- axes: eigenvectors of the area-weighted second moment of the surface about that centroid
  (exact per-triangle integrals), sorted by decreasing variance, so x is the longest axis;
- signs: x points to where ``skew(x) - coskew(x)`` is positive, with
  ``skew(x) = E[x^3] / sx^3`` and ``coskew(x) = E[x (y^2 + z^2)] / (sx (sy^2 + sz^2))``
  (area-weighted over face centroids): the long axis points away from the wider end, towards
  the long tail. y points to where ``skew(y)`` is positive. z = x × y (right-handed).

Normalised coordinates ``t`` (dimensionless, per face): the face centroid in the intrinsic
frame, mapped per axis so that the extent of the mesh's referenced vertices is ``[0, 1]``.

A description is ``{"include": [shape...], "exclude": [shape...]}``; a face is in the region
when its ``t`` lies in any included shape and in no excluded shape. A shape is the
intersection of an optional axis-aligned ``box`` (``{"lo": [3], "hi": [3]}``) and optional
``halfspaces`` (rows ``[n0, n1, n2, d]`` meaning ``n · t <= d``).

Regenerate the pictures in ``docs/img/regions`` with::

    python -m cograsp.datasets.regions --plot-all ../shared/ycb docs/img/regions
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.errors import DataError, MeshError

__all__ = [
    "REGIONS_SCHEMA",
    "annotated_ids",
    "anywhere_ids",
    "apply_description",
    "face_areas",
    "frame_margins",
    "intrinsic_frame",
    "normalised_coordinates",
    "plot_region",
    "region_entry_sha256",
    "region_info",
    "region_kind",
    "region_mask",
    "write_exact_masks",
]

# 1.1: entries may be {"anywhere": true, ...} (no holding part); 1.0 had region entries only.
REGIONS_SCHEMA = "cograsp-regions/1.1"

# Tolerances, in one place.
_HASH_DECIMALS = 9  # vertices are rounded to 1e-9 m before hashing
_MIN_AREA = 1e-18  # m^2; a surface with less total area has no frame
_MIN_REGION_PART = 0.01  # authoring: region components below this share of its faces are dropped
_MAX_HOLE = 40  # authoring: non-region components below this many faces are filled


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"faces must have shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise MeshError("mesh has 0 faces")
    if not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"faces must be integers, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"faces index vertices 0..{len(v) - 1}, found {f.min()}..{f.max()}")
    v = v.astype(np.float64, copy=False)
    if not np.isfinite(v).all():
        raise MeshError("vertices contain NaN or inf")
    return v, f.astype(np.int64, copy=False)


def _mesh_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 identifying a scan: its vertices and faces exactly as loaded.

    Hashed, in order: the ASCII header ``"V,F;"`` (counts), the C-order bytes of the vertices
    as float64 rounded to 1e-9 (negative zero folded to zero), then the C-order bytes of the
    faces as int64. The arrays are those of
    ``trimesh.load(path, force="mesh", process=False)`` (``.vertices``, ``.faces``).
    """
    v = np.round(np.asarray(vertices, dtype=np.float64), _HASH_DECIMALS) + 0.0
    f = np.asarray(faces, dtype=np.int64)
    digest = hashlib.sha256(f"{len(v)},{len(f)};".encode())
    digest.update(np.ascontiguousarray(v).tobytes())
    digest.update(np.ascontiguousarray(f).tobytes())
    return digest.hexdigest()


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas. vertices (V, 3) float, metres; faces (F, 3) int → (F,) float64, m²."""
    v, f = _check_mesh(vertices, faces)
    tri = v[f]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _frame_and_stats(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (mesh_from_intrinsic (4,4), eigenvalues (3,) m², sign statistics (2,))."""
    tri = v[f]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if total < _MIN_AREA:
        raise MeshError(f"surface area {total:.3g} m^2 is too small for an intrinsic frame")
    centroids = tri.mean(axis=1)
    origin = (area[:, None] * centroids).sum(axis=0) / total
    # Exact second moment of each triangle about the origin:
    # integral of d d^T over the triangle = area / 12 * (sum_i d_i d_i^T + s s^T), s = sum_i d_i.
    d = tri - origin
    s = d.sum(axis=1)
    second = (np.einsum("f,fvi,fvj->ij", area, d, d) + np.einsum("f,fi,fj->ij", area, s, s)) / (
        12.0 * total
    )
    eigval, eigvec = np.linalg.eigh(second)
    order = np.argsort(eigval)[::-1]
    eigval, axes = eigval[order], eigvec[:, order]
    # Sign statistics over area-weighted face centroids in the (unsigned) principal frame.
    x = (centroids - origin) @ axes
    w = area / total
    sigma = np.sqrt(np.maximum(eigval, 1e-300))
    skew = (w[:, None] * x**3).sum(axis=0) / sigma**3
    radial_x = x[:, 1] ** 2 + x[:, 2] ** 2
    coskew_x = (w * x[:, 0] * radial_x).sum() / (sigma[0] * (eigval[1] + eigval[2]))
    stats = np.array([skew[0] - coskew_x, skew[1]])
    if stats[0] < 0:
        axes[:, 0] = -axes[:, 0]
    if stats[1] < 0:
        axes[:, 1] = -axes[:, 1]
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])  # right-handed by construction
    mesh_from_intrinsic = np.eye(4)
    mesh_from_intrinsic[:3, :3] = axes
    mesh_from_intrinsic[:3, 3] = origin
    return mesh_from_intrinsic, eigval, stats


def intrinsic_frame(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The mesh's intrinsic frame (see the module docstring).

    vertices : (V, 3) float, metres, mesh frame; faces : (F, 3) int.
    Returns ``mesh_from_intrinsic`` : (4, 4) float64, a proper rigid transform (det +1).
    It is equivariant: for a rigid ``T`` (4, 4), the frame of ``T``-moved vertices is
    ``T @ mesh_from_intrinsic``.
    """
    v, f = _check_mesh(vertices, faces)
    return _frame_and_stats(v, f)[0]


def frame_margins(vertices: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """How far the intrinsic frame is from an ambiguity (dimensionless; larger is stabler).

    ``gap01``/``gap12``: ``1 - λ1/λ0`` and ``1 - λ2/λ1`` of the sorted second-moment
    eigenvalues (0 means two axes are interchangeable); ``sign_x``/``sign_y``: magnitude of
    the statistic that fixes each axis sign (0 means the sign is arbitrary).
    """
    v, f = _check_mesh(vertices, faces)
    _, eigval, stats = _frame_and_stats(v, f)
    return {
        "gap01": float(1.0 - eigval[1] / eigval[0]),
        "gap12": float(1.0 - eigval[2] / eigval[1]),
        "sign_x": float(abs(stats[0])),
        "sign_y": float(abs(stats[1])),
    }


def normalised_coordinates(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Face centroids in the intrinsic frame, scaled so the mesh's extent is [0, 1] per axis.

    vertices : (V, 3) float, metres; faces : (F, 3) int → (F, 3) float64, dimensionless.
    """
    v, f = _check_mesh(vertices, faces)
    mesh_from_intrinsic = _frame_and_stats(v, f)[0]
    rot, origin = mesh_from_intrinsic[:3, :3], mesh_from_intrinsic[:3, 3]
    used = np.unique(f)
    v_in_intrinsic = (v[used] - origin) @ rot
    lo, hi = v_in_intrinsic.min(axis=0), v_in_intrinsic.max(axis=0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    centroids_in_intrinsic = (v[f].mean(axis=1) - origin) @ rot
    return (centroids_in_intrinsic - lo) / span


def _shape_contains(shape: dict[str, Any], t: np.ndarray, where: str) -> np.ndarray:
    inside = np.ones(len(t), dtype=bool)
    unknown = set(shape) - {"box", "halfspaces"}
    if unknown or not shape:
        raise DataError(
            f"{where}: a shape has keys {sorted(shape)}; expected box and/or halfspaces"
        )
    if "box" in shape:
        lo = np.asarray(shape["box"]["lo"], dtype=float)
        hi = np.asarray(shape["box"]["hi"], dtype=float)
        inside &= np.all((t >= lo) & (t <= hi), axis=1)
    for row in shape.get("halfspaces", []):
        n, d = np.asarray(row[:3], dtype=float), float(row[3])
        inside &= t @ n <= d
    return inside


def apply_description(
    description: dict[str, Any], t: np.ndarray, where: str = "region"
) -> np.ndarray:
    """Evaluate a region description on normalised face coordinates.

    description : ``{"include": [shape...], "exclude": [shape...]}`` (module docstring).
    t : (F, 3) float, normalised intrinsic coordinates. Returns (F,) bool.
    """
    mask = np.zeros(len(t), dtype=bool)
    for shape in description.get("include", []):
        mask |= _shape_contains(shape, t, where)
    for shape in description.get("exclude", []):
        mask &= ~_shape_contains(shape, t, where)
    return mask


_ANYWHERE_KEYS = {"anywhere", "part", "note"}
_REGION_KEYS = {"part", "note", "description", "exact"}


def _entry_problems(ycb_id: str, entry: Any) -> list[str]:
    """What is wrong with one entry of the region file (empty when it is well formed)."""
    if not isinstance(entry, dict):
        return [f"{ycb_id}: entry is {type(entry).__name__}, expected an object"]
    keys = set(entry)
    if "anywhere" in entry:
        problems = []
        if entry["anywhere"] is not True:
            problems.append(f"{ycb_id}: anywhere is {entry['anywhere']!r}, expected true")
        if keys != _ANYWHERE_KEYS:
            problems.append(
                f"{ycb_id}: an anywhere entry has keys {sorted(keys)}, "
                f"expected exactly {sorted(_ANYWHERE_KEYS)}"
            )
        if entry.get("part") != "anywhere":
            problems.append(
                f"{ycb_id}: an anywhere entry has part {entry.get('part')!r}, expected 'anywhere'"
            )
        return problems
    missing = {"part", "note", "description"} - keys
    unknown = keys - _REGION_KEYS
    problems = []
    if missing:
        problems.append(f"{ycb_id}: a region entry lacks {sorted(missing)}")
    if unknown:
        problems.append(f"{ycb_id}: a region entry has unknown keys {sorted(unknown)}")
    return problems


def _check_objects(objects: dict[str, Any], where: str) -> dict[str, Any]:
    """``objects`` when every entry is well formed; else DataError naming every problem."""
    problems = [p for i, e in sorted(objects.items()) for p in _entry_problems(i, e)]
    if problems:
        raise DataError(f"{where}: malformed region entries: " + "; ".join(problems))
    return objects


@lru_cache(maxsize=1)
def _load_regions() -> dict[str, Any]:
    ref = resources.files("cograsp.datasets").joinpath("data", "ycb_regions.json")
    try:
        data = json.loads(ref.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{ref}: unreadable region file: {exc}") from None
    if data.get("schema") != REGIONS_SCHEMA:
        raise DataError(f"{ref}: schema {data.get('schema')!r}, expected {REGIONS_SCHEMA!r}")
    return _check_objects(data["objects"], str(ref))


def annotated_ids() -> list[str]:
    """Official ids (``"025_mug"``) of the objects with a human grasp region (a holding part),
    sorted. Objects annotated as "anywhere" are not among them (:func:`anywhere_ids`)."""
    return sorted(i for i, e in _load_regions().items() if "anywhere" not in e)


def anywhere_ids() -> list[str]:
    """Official ids of the objects annotated as held anywhere (no particular holding part),
    sorted."""
    return sorted(i for i, e in _load_regions().items() if "anywhere" in e)


def region_kind(ycb_id: str) -> str | None:
    """``"region"`` (a holding part), ``"anywhere"`` (no particular part) or ``None`` (the
    object is not in the region file). ycb_id : ``"025_mug"`` or ``"ycb/025_mug"``."""
    info = region_info(ycb_id)
    if info is None:
        return None
    return "anywhere" if "anywhere" in info else "region"


def region_info(ycb_id: str) -> dict[str, Any] | None:
    """The stored entry of one object: part name, note, and for a region object its
    description and exact mask; ``None`` when the object is not in the file."""
    return _load_regions().get(ycb_id.removeprefix("ycb/"))


def region_entry_sha256(ycb_id: str) -> str:
    """sha256 of the object's entry in the region file (canonical JSON, with the schema), or
    of ``null`` when it has none: it changes whenever the object's annotation does, so a
    catalogue can tell that an imported record carries an outdated region."""
    blob = json.dumps([REGIONS_SCHEMA, region_info(ycb_id)], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _decode_mask(exact: dict[str, Any]) -> np.ndarray:
    bits = np.frombuffer(base64.b64decode(exact["mask_b64"]), dtype=np.uint8)
    return np.unpackbits(bits, count=int(exact["n_faces"])).astype(bool)


def _encode_mask(mask: np.ndarray) -> str:
    return base64.b64encode(np.packbits(mask.astype(bool)).tobytes()).decode("ascii")


def region_mask(ycb_id: str, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """Faces of a YCB scan in the human grasp region.

    ycb_id : ``"025_mug"`` or ``"ycb/025_mug"``.
    vertices : (V, 3) float, metres, any frame; faces : (F, 3) int.
    Returns (F,) bool: for a region object, the stored exact mask when the mesh hash equals
    the annotated scan's, else the description evaluated in the intrinsic frame; for an
    "anywhere" object, all False; ``None`` when the object is not in the region file.
    """
    info = region_info(ycb_id)
    if info is None:
        return None
    v, f = _check_mesh(vertices, faces)
    if "anywhere" in info:
        return np.zeros(len(f), dtype=bool)
    exact = info.get("exact")
    if (
        exact is not None
        and len(f) == exact["n_faces"]
        and _mesh_hash(v, f) == exact["mesh_sha256"]
    ):
        return _decode_mask(exact)
    return apply_description(info["description"], normalised_coordinates(v, f), where=ycb_id)


def plot_region(
    ycb_id: str, vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray, path: Path
) -> Path:
    """Write a PNG of a mesh with its region: faces grey, region red, two views.

    The mesh is drawn in its intrinsic frame (x longest). vertices (V, 3) float, metres;
    faces (F, 3) int; mask (F,) bool. Returns ``path``. matplotlib is imported here only.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v, f = _check_mesh(vertices, faces)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (len(f),):
        raise MeshError(f"{ycb_id}: mask has shape {mask.shape}, expected ({len(f)},)")
    mesh_from_intrinsic = _frame_and_stats(v, f)[0]
    v_in_intrinsic = (v - mesh_from_intrinsic[:3, 3]) @ mesh_from_intrinsic[:3, :3]
    tri = v_in_intrinsic[f]
    # Simple Lambert shading from a fixed light so the shape reads in a still image.
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    light = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])
    shade = 0.45 + 0.55 * np.abs(normals @ light)
    base = np.where(mask[:, None], [[0.85, 0.1, 0.1]], [[0.72, 0.72, 0.72]])
    colours = np.clip(base * shade[:, None], 0, 1)
    half = (v_in_intrinsic.max(axis=0) - v_in_intrinsic.min(axis=0)).max() / 2
    centre = (v_in_intrinsic.max(axis=0) + v_in_intrinsic.min(axis=0)) / 2
    fig = Figure(figsize=(10, 5), dpi=90)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.9, wspace=0)
    FigureCanvasAgg(fig)
    for k, (elev, azim) in enumerate([(25, -60), (-30, 120)]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors="none"))
        for axis_set, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            axis_set(c - half, c + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.5)
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
        ax.set_title(f"view {k + 1} (elev {elev}°, azim {azim}°)", fontsize=9)
    fraction = float((face_areas(v, f) * mask).sum() / face_areas(v, f).sum())
    part = (region_info(ycb_id) or {}).get("part", "region")
    fig.suptitle(f"{ycb_id}: {part} (red, {100 * fraction:.1f}% of area)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def _load_scan(root: Path, ycb_id: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    from cograsp.datasets.ycb import scan_folder

    (source,) = scan_folder(root, [ycb_id])
    mesh = trimesh.load(source.textured, force="mesh", process=False)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _clean_mask(vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Authoring clean-up of a description's mask on one scan (used for the exact masks).

    On the face graph of the scan with coincident vertices merged: drop region components
    smaller than ``_MIN_REGION_PART`` of the region's faces, and fill holes (non-region
    components) smaller than ``_MAX_HOLE`` faces.
    """
    import scipy.sparse
    import scipy.sparse.csgraph
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices()
    pairs = mesh.face_adjacency
    n = len(faces)
    out = mask.copy()
    for value, keep in (
        (True, lambda size, total: size >= _MIN_REGION_PART * total),
        (False, lambda size, total: size >= _MAX_HOLE),
    ):
        sel = out == value
        edges = pairs[sel[pairs[:, 0]] & sel[pairs[:, 1]]]
        graph = scipy.sparse.coo_matrix(
            (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)
        )
        _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
        sizes = np.bincount(labels[sel], minlength=labels.max() + 1)
        total = int(sel.sum())
        small = sel & ~keep(sizes[labels], total)
        out[small] = not value
    return out


def write_exact_masks(root: Path, json_path: Path) -> dict[str, int]:
    """Recompute every exact mask from its description on the scans under ``root``.

    Loads ``<root>/<id>/google_16k`` scans, evaluates each description, cleans the mask
    (:func:`_clean_mask`) and rewrites ``json_path`` with the new hashes and masks. Returns
    the number of faces changed by the clean-up per region object ("anywhere" entries have no
    mask and are left as they are). An authoring tool for maintainers.
    """
    data = json.loads(Path(json_path).read_text(encoding="utf-8"))
    _check_objects(data["objects"], str(json_path))
    changed = {}
    for ycb_id, entry in sorted(data["objects"].items()):
        if "anywhere" in entry:
            continue
        v, f = _load_scan(root, ycb_id)
        raw = apply_description(entry["description"], normalised_coordinates(v, f), where=ycb_id)
        mask = _clean_mask(v, f, raw)
        changed[ycb_id] = int((mask != raw).sum())
        entry["exact"] = {
            "scan": f"{ycb_id}/google_16k/{_load_scan_name(root, ycb_id)}",
            "mesh_sha256": _mesh_hash(v, f),
            "n_faces": len(f),
            "mask_b64": _encode_mask(mask),
        }
    tmp = Path(json_path).with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    tmp.replace(json_path)
    _load_regions.cache_clear()
    return changed


def _load_scan_name(root: Path, ycb_id: str) -> str:
    from cograsp.datasets.ycb import scan_folder

    return scan_folder(root, [ycb_id])[0].textured.name


def _main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m cograsp.datasets.regions", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--plot-all",
        nargs=2,
        metavar=("YCB_ROOT", "OUT_DIR"),
        help="write <id>.png for every annotated object",
    )
    parser.add_argument(
        "--fractions",
        metavar="YCB_ROOT",
        help="print the table of every entry: region fractions, frame margins",
    )
    parser.add_argument(
        "--write-exact",
        nargs=2,
        metavar=("YCB_ROOT", "REGIONS_JSON"),
        help="recompute exact masks from the descriptions (authoring)",
    )
    args = parser.parse_args(argv)
    if args.write_exact:
        changed = write_exact_masks(Path(args.write_exact[0]), Path(args.write_exact[1]))
        for ycb_id, n in changed.items():
            print(f"{ycb_id}: clean-up changed {n} faces")
    if args.plot_all:
        root, out = Path(args.plot_all[0]), Path(args.plot_all[1])
        for ycb_id in annotated_ids():
            v, f = _load_scan(root, ycb_id)
            mask = region_mask(ycb_id, v, f)
            print(plot_region(ycb_id, v, f, mask, out / f"{ycb_id}.png"))
    if args.fractions:
        root = Path(args.fractions)
        print(
            "| object | kind | part | faces in region | area fraction "
            "| gap01 | gap12 | sign_x | sign_y |"
        )
        print("|---|---|---|---:|---:|---:|---:|---:|---:|")
        for ycb_id in sorted(annotated_ids() + anywhere_ids()):
            v, f = _load_scan(root, ycb_id)
            m = frame_margins(v, f)
            if region_kind(ycb_id) == "anywhere":
                faces_text, fraction_text = "—", "—"  # no mask: held anywhere
            else:
                mask = region_mask(ycb_id, v, f)
                area = face_areas(v, f)
                faces_text = f"{mask.sum()} / {len(f)}"
                fraction_text = f"{(area * mask).sum() / area.sum():.3f}"
            print(
                f"| {ycb_id} | {region_kind(ycb_id)} | {region_info(ycb_id)['part']} "
                f"| {faces_text} | {fraction_text} | {m['gap01']:.3f} | {m['gap12']:.3f} "
                f"| {m['sign_x']:.3f} | {m['sign_y']:.3f} |"
            )


if __name__ == "__main__":
    _main()
