"""Collision of a gripper with a point cloud: a pose is free when no cloud point lies inside, or
within a margin of, the convex hull of any gripper link.

This is the check that grasp detectors working on clouds use (GPD, Contact-GraspNet test the
observed points against the gripper's volume), turned around from the mesh mode's check (gripper
surface samples against the object's signed distance field). It needs no inside/outside
estimate of the object, so it holds where a cloud's signed distance cannot: a mug's wall is
3-4 mm thick while 1,024 points on a mug lie about 6 mm apart, so the normals of the nearest
points vote both ways and a signed field built from them (``cloud_sdf``) calls the space just
outside the wall "inside" and rejects every grasp of the rim (measured on builtin/mug-0: 50 of
50 grasps that are collision-free against the mesh fail the cloud-SDF check, at points 1-10 mm
outside the true surface). A finger that enters a dense enough cloud's object holds cloud
points, so the test also catches penetration; it cannot see a part the cloud misses.

Each link's hull has a voxel SDF in its own frame (2 mm pitch; built once per gripper and kept
in the catalogue's cache, :func:`link_fields`); cloud
points near a posed link (a KD-tree ball around its bounding sphere) are moved into the link
frame and looked up. A link is tested only on the poses no earlier link hit, and the links go
in :class:`~cograsp.datagen.gripper.LinkOrder`'s order (most poses hit per point looked up
first; the same answers in any order). :func:`cloud_collision_free_ref` is the slow reference
(exact distances to each posed hull by trimesh, one grasp at a time).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy
import trimesh
from scipy.spatial import cKDTree

from cograsp.datagen.gripper import Gripper, LinkOrder, load_gripper
from cograsp.datagen.sdf import VoxelSDF
from cograsp.errors import MeshError

LINK_PITCH_M = 0.002  # grid spacing of the link hulls' fields (1 mm: 7 s to build, 2 mm: see BENCHMARKS)
LINK_PADDING_M = 0.008  # field margin around each hull (at least the largest margin used)


@dataclass(frozen=True)
class LinkFields:
    """Per geometry link of a gripper (``Gripper.link_names`` order): the signed distance field
    of its convex hull in the link frame, and the hull's bounding sphere (centre (L, 3), radius
    (L,), link frame, metres)."""

    fields: tuple[VoxelSDF, ...]
    centres: np.ndarray
    radii: np.ndarray


@functools.lru_cache(maxsize=4)
def link_fields(gripper_id: str) -> LinkFields:
    """The hull fields of a registered gripper (cached per id in the process, and on disk:
    :func:`link_fields_path`; building them takes 1-2 s, which every ``cograsp infer`` call
    paid at its start). A missing, unreadable or mismatched file is rebuilt and replaced; a
    home that cannot be written to leaves the fields in memory only."""
    gripper = load_gripper(gripper_id)
    path = link_fields_path(gripper)
    cached = _read_link_fields(path, len(gripper.link_meshes))
    if cached is not None:
        return cached
    fields = build_link_fields(gripper)
    _write_link_fields(path, fields)
    return fields


def link_fields_path(gripper: Gripper) -> Path:
    """Where :func:`link_fields` keeps a gripper's fields: ``$COGRASP_HOME/cache/``, named by
    the gripper id and a hash of everything the fields are computed from (the link meshes,
    LINK_PITCH_M, LINK_PADDING_M, the source of this module and of the SDF module, and the
    versions of numpy, scipy and trimesh), so that a change to any of them builds new ones."""
    from cograsp.datagen import sdf as sdf_module
    from cograsp.datasets.catalog import catalog_root

    h = hashlib.sha256()
    for v, f in gripper.link_meshes:
        h.update(np.ascontiguousarray(v, np.float64).tobytes())
        h.update(np.ascontiguousarray(f, np.int64).tobytes())
    h.update(repr((LINK_PITCH_M, LINK_PADDING_M, np.__version__, scipy.__version__,
                   trimesh.__version__)).encode())
    for module_file in (__file__, sdf_module.__file__):
        h.update(Path(module_file).read_bytes())
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in gripper.id)
    return catalog_root() / "cache" / f"link_fields-{safe}-{h.hexdigest()[:16]}.npz"


def _read_link_fields(path: Path, n_links: int) -> LinkFields | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            grids = [np.array(z[f"grid_{k}"]) for k in range(n_links)]
            origins, pitches = np.array(z["origins"]), np.array(z["pitches"])
            centres, radii = np.array(z["centres"]), np.array(z["radii"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # missing or damaged: rebuilt
    if not (origins.shape == (n_links, 3) and pitches.shape == (n_links,)
            and centres.shape == (n_links, 3) and radii.shape == (n_links,)
            and all(g.ndim == 3 and g.dtype == np.float32 for g in grids)):
        return None
    fields = tuple(VoxelSDF(grid=g, origin=o, pitch=float(p), surface=None)
                   for g, o, p in zip(grids, origins, pitches, strict=True))
    return LinkFields(fields, centres, radii)


def _write_link_fields(path: Path, fields: LinkFields) -> None:
    arrays = {f"grid_{k}": f.grid for k, f in enumerate(fields.fields)}
    arrays.update(origins=np.stack([f.origin for f in fields.fields]),
                  pitches=np.array([f.pitch for f in fields.fields]),
                  centres=fields.centres, radii=fields.radii)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)  # whole or not at all: a killed run leaves no half file behind
    except OSError:  # a home it cannot write to: the fields stay in memory only
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        return
    prefix = path.name[: path.name.rindex("-") + 1]  # link_fields-<gripper>-
    for old in path.parent.glob(f"{prefix}*.npz"):  # fields of older code or meshes: stale
        key = old.name[len(prefix) : -len(".npz")]
        if old != path and len(key) == 16 and all(c in "0123456789abcdef" for c in key):
            with contextlib.suppress(OSError):
                old.unlink()


def build_link_fields(gripper: Gripper) -> LinkFields:
    """The hull fields of ``gripper``, built (the reference the disk cache is tested against)."""
    fields, centres, radii = [], [], []
    for v, f in gripper.link_meshes:
        hull = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f, np.int64), process=False).convex_hull
        fields.append(VoxelSDF.from_mesh(hull.vertices, hull.faces, pitch=LINK_PITCH_M, padding=LINK_PADDING_M))
        c = hull.vertices.mean(axis=0)
        centres.append(c)
        radii.append(float(np.linalg.norm(hull.vertices - c, axis=1).max()))
    return LinkFields(tuple(fields), np.asarray(centres), np.asarray(radii))


def _check_points(points: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise MeshError(f"{what}: need (K >= 1, 3) points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise MeshError(f"{what}: points hold NaN or inf")
    return p


class CloudCollision:
    """Gripper poses against a fixed cloud. points : (K, 3), the frame of the poses, metres;
    margin : a point closer than this to a link hull (or inside it) collides, metres."""

    def __init__(self, gripper: Gripper, points: np.ndarray, margin: float):
        if not margin < LINK_PADDING_M:
            raise MeshError(f"cloud collision: margin {margin} m must be below {LINK_PADDING_M} m")
        self.gripper = gripper
        self.points = _check_points(points, "cloud collision")
        self.margin = float(margin)
        self.tree = cKDTree(self.points)
        self.links = link_fields(gripper.id)
        self.n_queries = 0  # point lookups in link fields (a cost counter)
        # the order the links are tested in (the same answers in any order, less work)
        self.order = LinkOrder(len(self.links.fields))

    def free(self, frame_from_gripper: np.ndarray, openings: np.ndarray) -> np.ndarray:
        """(m,) bool: no cloud point within ``margin`` of any link of each pose (m, 4, 4) at
        its opening (m,)."""
        poses = np.asarray(frame_from_gripper, np.float64).reshape(-1, 4, 4)
        m = len(poses)
        hit = np.zeros(m, bool)
        if m == 0:
            return ~hit
        frame_from_link = poses[:, None] @ self.gripper.link_transforms(openings)  # (m, L, 4, 4)
        for link in self.order.links():
            field = self.links.fields[link]
            alive = np.flatnonzero(~hit)  # a pose one link hits needs no other link's test
            if len(alive) == 0:
                break
            t = frame_from_link[alive, link]
            centres = np.einsum("mij,j->mi", t[:, :3, :3], self.links.centres[link]) + t[:, :3, 3]
            # every (pose, cloud point) pair within the link's bounding sphere, as flat arrays
            pairs = cKDTree(centres).sparse_distance_matrix(
                self.tree, self.links.radii[link] + self.margin, output_type="ndarray")
            if len(pairs) == 0:
                self.order.record(link, 0, 0)
                continue
            owner, idx = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
            # link frame: p_link = R^T (p - t)
            rel = self.points[idx] - t[owner, :3, 3]
            p_link = np.einsum("nji,nj->ni", t[owner, :3, :3], rel)
            lo, hi = field.bounds
            inside_grid = np.all((p_link >= lo) & (p_link <= hi), axis=1)
            d = np.full(len(p_link), np.inf)
            d[inside_grid] = field.query(p_link[inside_grid])
            self.n_queries += int(inside_grid.sum())
            newly = np.zeros(len(alive), bool)  # the alive poses this link hits
            newly[owner[d < self.margin]] = True
            hit[alive[newly]] = True
            self.order.record(link, len(pairs), int(newly.sum()))
        return ~hit


def cloud_collision_free_ref(gripper: Gripper, points: np.ndarray, frame_from_gripper: np.ndarray,
                             openings: np.ndarray, margin: float) -> np.ndarray:
    """Slow reference of :meth:`CloudCollision.free`: for each pose, every link hull posed by
    the exact forward kinematics and the exact distance of every cloud point to it (trimesh's
    signed distance, positive inside), one grasp at a time."""
    pts = _check_points(points, "cloud collision")
    poses = np.asarray(frame_from_gripper, np.float64).reshape(-1, 4, 4)
    openings = np.asarray(openings, np.float64).reshape(-1)
    out = np.ones(len(poses), bool)
    hulls = [trimesh.Trimesh(v, f, process=False).convex_hull for v, f in gripper.link_meshes]
    for j in range(len(poses)):
        transforms = gripper.link_transforms_exact(openings[j : j + 1])[0]
        for hull, gripper_from_link in zip(hulls, transforms, strict=True):
            frame_from_link = poses[j] @ gripper_from_link
            link_from_frame = np.linalg.inv(frame_from_link)
            p_link = pts @ link_from_frame[:3, :3].T + link_from_frame[:3, 3]
            signed = trimesh.proximity.signed_distance(hull, p_link)  # > 0 inside
            if np.any(signed > -margin):
                out[j] = False
                break
    return out
