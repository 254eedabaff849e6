"""The built-in procedural object set: everyday objects for robot/human co-grasping.

Fourteen families (mug, hammer, screwdriver, knife, scissors, spoon, fork, bowl, can, box,
bottle, banana, drill, clamp), each a few solid primitives (revolved profiles, extrusions, swept
tubes, hulls) unioned with ``manifold3d`` into one watertight volume. Every face carries a
part label (``"handle"``, ``"blade"``, ...) that survives the booleans: each part is marked
as a manifold3d *original* before the union, and the union's triangle runs name the original
each triangle came from.

Every family has continuous shape parameters with realistic ranges (metres or radians; see
``docs/procedural.md`` for the ranges and their sources). ``generate(family, seed)`` draws
them from a generator seeded by ``(seed, crc32(family))`` and builds the mesh, so an object id
``builtin/<family>-<seed>`` always names the same mesh.

Frames (all z up, the object in a nominal resting pose on a table at z = 0):

- standing objects (mug, bowl, can, box, bottle, drill): origin at the centre of the base;
  the mug handle points along +x, the drill's chuck along +x.
- lying objects (hammer, screwdriver, knife, spoon, fork): x along the long axis from the
  handle's butt (x = 0) to the working end; y across, z = 0 the table. The hammer head
  runs along y (face +y, claw -y); the knife's spine is at +y, its edge at -y; the spoon's
  bowl opens to +z.
- scissors: lying flat, the pivot at x = y = 0, blades towards +x, rings towards -x.
- clamp: lying flat, the pivot at x = y = 0, the closed jaws towards +x, the two handle arms
  towards -x, opening in the xy plane.
- banana: lying on its side, the centre line an arc in the xy plane whose midpoint is at
  x = y = 0, bending towards +y; the stem at the -x end.
"""

from __future__ import annotations

import math
import os
import re
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import manifold3d as m3d
import numpy as np

from cograsp.errors import ConfigError, MeshError, SelectorError

__all__ = [
    "CATEGORIES",
    "FAMILIES",
    "FamilySpec",
    "ProceduralMesh",
    "build",
    "builtin_id",
    "generate",
    "parse_builtin_id",
    "render_gallery",
    "sample_params",
]

# The CoGrasp paper's Table 2 object categories.
CATEGORIES = ("tools", "sharp objects", "household", "miscellaneous")

# Tolerances and resolution, in one place.
_SEGMENTS = 48  # circular segments of revolved bodies
_TUBE_SEGMENTS = 20  # segments around swept tubes (handles, banana)
_OVERLAP = 0.003  # m, how far a part reaches into the part it joins (no coincident faces)


@dataclass(frozen=True)
class FamilySpec:
    """What a procedural family is: its parts, where people hold it, and its parameters.

    Attributes:
        name: family name, e.g. ``"mug"``.
        category: one of ``CATEGORIES`` (the CoGrasp paper's Table 2 categories).
        parts: part names; a face's part label is an index into this tuple.
        region_parts: parts where a person holds the object (the human grasp region); empty
            means the person may hold it anywhere.
        params: parameter name -> (low, high), inclusive range; metres for lengths, radians
            for angles, 1 for the dimensionless ones (bowl ``flare``, clamp ``throat`` and
            ``handle_skew``).
    """

    name: str
    category: str
    parts: tuple[str, ...]
    region_parts: tuple[str, ...]
    params: dict[str, tuple[float, float]]


@dataclass(frozen=True, eq=False)
class ProceduralMesh:
    """One procedural object instance (arrays are read-only).

    Attributes:
        family: family name, a key of ``FAMILIES``.
        seed: the seed it was generated from (0 for meshes built from explicit params).
        vertices: (V, 3) float64, metres, the family's natural frame (see module docstring).
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside (outward
            normals); one watertight, connected volume.
        face_parts: (F,) int16, index into ``FAMILIES[family].parts`` for every face.
        params: the shape parameters it was built from (metres / radians).
    """

    family: str
    seed: int
    vertices: np.ndarray
    faces: np.ndarray
    face_parts: np.ndarray
    params: dict[str, float]

    @property
    def spec(self) -> FamilySpec:
        """The family's ``FamilySpec``."""
        return FAMILIES[self.family]

    @property
    def object_id(self) -> str:
        """The stable object id, ``builtin/<family>-<seed>``."""
        return builtin_id(self.family, self.seed)

    @property
    def region_mask(self) -> np.ndarray:
        """(F,) bool: faces whose part is a human grasp region part (all False if none)."""
        spec = self.spec
        region = [spec.parts.index(name) for name in spec.region_parts]
        return np.isin(self.face_parts, np.asarray(region, dtype=np.int16))

    def part_mask(self, part: str) -> np.ndarray:
        """(F,) bool: faces labelled ``part``; raises ``ConfigError`` for an unknown part."""
        parts = self.spec.parts
        if part not in parts:
            raise ConfigError(f"{self.family}: no part {part!r}; parts are {', '.join(parts)}")
        return self.face_parts == parts.index(part)

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (not processed, so faces keep their order)."""
        import trimesh

        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)


# --------------------------------------------------------------------------------------
# Geometry helpers. Every builder works in metres in the family's frame.
# --------------------------------------------------------------------------------------


def _affine(rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(3, 4) float64 affine matrix ``[R | t]`` as manifold3d's ``transform`` takes it."""
    out = np.zeros((3, 4))
    out[:, :3] = np.eye(3) if rotation is None else rotation
    out[:, 3] = translation
    return out


def _rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +z onto the unit vector along ``direction`` (3,)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s, c = np.linalg.norm(axis), float(np.dot(z, d))
    if s < 1e-12:  # parallel or anti-parallel: identity or a half turn about x
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    # Rodrigues: R = I + sin θ K + (1 - cos θ) K²
    return np.eye(3) + s * kx + (1.0 - c) * kx @ kx


def _rotation_y(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about +y (right-handed)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _polygon(points: np.ndarray) -> m3d.CrossSection:
    """A cross-section from one simple polygon (N, 2), in either orientation."""
    pts = np.asarray(points, dtype=float)
    x, y = pts[:, 0], pts[:, 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    if signed_area < 0:  # the Positive fill rule wants counter-clockwise outlines
        pts = pts[::-1]
    return m3d.CrossSection([np.ascontiguousarray(pts)])


def _revolve(profile_rz: np.ndarray, segments: int = _SEGMENTS) -> m3d.Manifold:
    """Solid of revolution about +z of a profile polygon (N, 2) of (radius, z), metres."""
    # positional: manifold3d 3.x names it circular_segments, 4.x quality
    return m3d.Manifold.revolve(_polygon(profile_rz), segments)


def _extrude_xy(section: m3d.CrossSection, z0: float, z1: float) -> m3d.Manifold:
    """Prism of an xy cross-section between heights ``z0 < z1`` (metres)."""
    return m3d.Manifold.extrude(section, z1 - z0).translate((0.0, 0.0, z0))


def _rod(start, end, radius_start: float, radius_end: float, segments: int) -> m3d.Manifold:
    """Cylinder or cone frustum from ``start`` (3,) to ``end`` (3,), radii in metres."""
    start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    axis = end - start
    rod = m3d.Manifold.cylinder(float(np.linalg.norm(axis)), radius_start, radius_end, segments)
    return rod.transform(_affine(_rotation_z_to(axis), start))


def _ellipsoid(semi_axes, center, segments: int = 32) -> m3d.Manifold:
    """Ellipsoid with semi-axes (3,) metres about ``center`` (3,)."""
    return m3d.Manifold.sphere(1.0, segments).scale(tuple(semi_axes)).translate(tuple(center))


def _sphere_points(radius: float, segments: int) -> np.ndarray:
    """(N, 3) float64 vertices of a geodesic sphere of ``radius`` metres about the origin."""
    mesh = m3d.Manifold.sphere(radius, segments).to_mesh64()
    return np.asarray(mesh.vert_properties, dtype=float)[:, :3]


def _rounded_box(size, radius: float, center, segments: int = 24) -> m3d.Manifold:
    """Box of full extents ``size`` (3,) metres with edges rounded to ``radius``."""
    half = np.asarray(size, dtype=float) / 2.0 - radius
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    # a slight fixed turn of the corner balls keeps their vertex rings off the box's face
    # planes: exactly coplanar hull points give zero-area triangles (faces move < 0.3 % of r)
    ball = _sphere_points(radius, segments) @ _rotation_z_to((0.04, 0.05, 1.0)).T
    points = (corners * half)[:, None, :] + ball[None, :, :]
    return m3d.Manifold.hull_points(points.reshape(-1, 3)).translate(tuple(center))


def _sweep(
    path: np.ndarray,
    semi_axes: np.ndarray,
    plane_normal,
    closed: bool,
    segments: int = _TUBE_SEGMENTS,
    radial: Callable[[np.ndarray], np.ndarray] | None = None,
) -> m3d.Manifold:
    """A tube swept along a planar path, as a manifold3d solid.

    Args:
        path: (N, 3) float64 centre-line points, metres, all in one plane.
        semi_axes: (N, 2) cross-section semi-axes at each point, metres: the first in the
            path's plane (across the path), the second along ``plane_normal``.
        plane_normal: (3,) normal of the path's plane.
        closed: True for a loop (no caps), False for an open tube with flat end caps.
        segments: vertices around each cross-section.
        radial: optional f(theta (S,)) -> (S,) factor that shapes the cross-section
            (1 = ellipse).
    """
    path = np.asarray(path, dtype=float)
    semi_axes = np.broadcast_to(np.asarray(semi_axes, dtype=float), (len(path), 2))
    normal = np.asarray(plane_normal, dtype=float)
    normal = normal / np.linalg.norm(normal)
    # tangents by central differences (wrapping round a loop)
    if closed:
        tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    else:
        tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    across = np.cross(normal, tangent)
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    theta = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    shape = np.ones_like(theta) if radial is None else radial(theta)
    cos_t, sin_t = np.cos(theta) * shape, np.sin(theta) * shape
    rings = (
        path[:, None, :]
        + (semi_axes[:, 0, None] * cos_t[None, :])[..., None] * across[:, None, :]
        + (semi_axes[:, 1, None] * sin_t[None, :])[..., None] * normal[None, None, :]
    )
    n = len(path)
    vertices = rings.reshape(-1, 3)
    idx = np.arange(n * segments).reshape(n, segments)
    i_next = np.roll(idx, -1, axis=0) if closed else idx[1:]
    i_here = idx if closed else idx[:-1]
    j_next = np.roll(i_here, -1, axis=1)
    j_next_n = np.roll(i_next, -1, axis=1)
    quads_a = np.stack([i_here, i_next, j_next_n], axis=-1).reshape(-1, 3)
    quads_b = np.stack([i_here, j_next_n, j_next], axis=-1).reshape(-1, 3)
    faces = [quads_a, quads_b]
    if not closed:
        # flat caps: a fan round a centre vertex at each end
        first, last = len(vertices), len(vertices) + 1
        vertices = np.vstack([vertices, path[0], path[-1]])
        ring0, ring1 = idx[0], idx[-1]
        faces.append(np.stack([np.full(segments, first), ring0, np.roll(ring0, -1)], axis=-1))
        faces.append(np.stack([np.full(segments, last), np.roll(ring1, -1), ring1], axis=-1))
    faces = np.vstack(faces)
    # orient outwards: flip every face if the signed volume came out negative
    tri = vertices[faces]
    signed_volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    if signed_volume < 0:
        faces = faces[:, ::-1]
    mesh = m3d.Mesh64(
        vert_properties=np.ascontiguousarray(vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(faces, dtype=np.uint64),
    )
    solid = m3d.Manifold(mesh)
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        raise MeshError(f"swept tube of {n} points is not a manifold ({solid.status()})")
    return solid


class _Assembly:
    """Union of labelled solids, then labelled cuts; keeps a part label on every face."""

    def __init__(self, family: str):
        self.family = family
        self.parts = FAMILIES[family].parts
        self._adds: list[m3d.Manifold] = []
        self._cuts: list[m3d.Manifold] = []
        self._label_of_original: dict[int, int] = {}

    def _mark(self, part: str, solid: m3d.Manifold) -> m3d.Manifold:
        if solid.is_empty():
            raise MeshError(f"{self.family}: the {part!r} solid is empty ({solid.status()})")
        original = solid.as_original()
        self._label_of_original[original.original_id()] = self.parts.index(part)
        return original

    def add(self, part: str, solid: m3d.Manifold) -> None:
        """Union ``solid`` into the object; its faces are labelled ``part``."""
        self._adds.append(self._mark(part, solid))

    def cut(self, part: str, solid: m3d.Manifold) -> None:
        """Subtract ``solid`` after all unions; the faces it leaves are labelled ``part``."""
        self._cuts.append(self._mark(part, solid))

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V, 3) float64, faces (F, 3) int64, face_parts (F,) int16), translated
        along z so the lowest point lies on the table plane z = 0."""
        solid = m3d.Manifold.batch_boolean(self._adds, m3d.OpType.Add)
        if self._cuts:
            solid = m3d.Manifold.batch_boolean([solid, *self._cuts], m3d.OpType.Subtract)
        bodies = len(solid.decompose())
        if bodies != 1:
            raise MeshError(f"{self.family}: the parts form {bodies} separate bodies, not one")
        mesh = solid.to_mesh64()
        vertices = np.array(mesh.vert_properties, dtype=np.float64)[:, :3]
        faces = np.array(mesh.tri_verts, dtype=np.int64)
        run_index = np.asarray(mesh.run_index, dtype=np.int64) // 3  # triangle offsets
        face_parts = np.full(len(faces), -1, dtype=np.int16)
        for k, original in enumerate(np.asarray(mesh.run_original_id)):
            label = self._label_of_original.get(int(original))
            if label is None:
                raise MeshError(f"{self.family}: faces from an unlabelled solid ({original})")
            face_parts[run_index[k] : run_index[k + 1]] = label
        if (face_parts < 0).any():
            raise MeshError(f"{self.family}: {(face_parts < 0).sum()} faces have no part label")
        missing = [p for i, p in enumerate(self.parts) if not (face_parts == i).any()]
        if missing:
            raise MeshError(f"{self.family}: part(s) {', '.join(missing)} have no faces")
        vertices[:, 2] -= vertices[:, 2].min()
        return vertices, faces, face_parts


# --------------------------------------------------------------------------------------
# Families. Each builder takes validated params (metres / radians) and returns the
# finished arrays; the frame of each is described in the module docstring.
# --------------------------------------------------------------------------------------


def _build_mug(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r, h, wall, base = p["radius"], p["height"], p["wall"], p["base"]
    slope = math.tan(p["taper"])  # the wall leans out by this much per metre of height
    r_bottom = r - h * slope

    def outer(z: float) -> float:  # outer radius at height z
        return r_bottom + z * slope

    inset = wall * math.sqrt(1.0 + slope**2)  # horizontal offset for a normal thickness `wall`
    top = h + 0.01  # the cavity pokes out of the rim so the cut is clean
    asm = _Assembly("mug")
    asm.add("body", _revolve(np.array([(0, 0), (r_bottom, 0), (r, h), (0, h)])))
    # handle: a round bar swept round an ellipse in the xz plane whose centre sits on the
    # outer wall; the half inside the wall merges with it, the part in the cavity is cut away
    bar = p["handle_bar"]
    semi_x = p["handle_reach"] - bar  # centre line reaches this far out from the wall
    semi_z = p["handle_height"] / 2.0 - bar
    z_c = h - p["handle_drop"] - p["handle_height"] / 2.0
    t = np.linspace(0.0, 2.0 * math.pi, 44, endpoint=False)
    path = np.stack(
        [outer(z_c) + semi_x * np.cos(t), np.zeros_like(t), z_c + semi_z * np.sin(t)], 1
    )
    asm.add("handle", _sweep(path, [bar, bar * 1.15], (0.0, 1.0, 0.0), closed=True, segments=16))
    cavity = np.array([(0, base), (outer(base) - inset, base), (outer(top) - inset, top), (0, top)])
    asm.cut("body", _revolve(cavity))
    return asm.finish()


def _build_hammer(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    length, hr = p["handle_length"], p["head_radius"]
    asm = _Assembly("hammer")
    # handle: an oval bar along x, wider (y) than thick (z), slimmer at the neck
    s = np.linspace(0.0, 1.0, 14)
    x_end = length - _OVERLAP - 0.001  # the handle ends inside the head
    path = np.stack([s * x_end, np.zeros_like(s), np.zeros_like(s)], 1)
    profile = np.interp(s, [0.0, 0.04, 0.15, 0.7, 0.9, 1.0], [0.86, 1.0, 1.0, 0.8, 0.74, 0.8])
    semi = np.stack([profile * p["handle_width"] / 2, profile * p["handle_thickness"] / 2], 1)
    asm.add("handle", _sweep(path, semi, (0.0, 0.0, 1.0), closed=False, segments=24))
    # head: a round striking side along +y (with a chamfered face) and a tapering claw
    # along -y that curls back towards the handle by claw_angle
    x_h = length - hr
    face = p["head_length"] * 0.45
    asm.add("head", _rod((x_h, -0.012, 0), (x_h, face - 0.004, 0), hr, hr, 32))
    asm.add("head", _rod((x_h, face - 0.0045, 0), (x_h, face, 0), hr, hr * 0.85, 32))
    claw = p["head_length"] * 0.55
    tip = np.array([x_h - claw * math.sin(p["claw_angle"]), -claw * math.cos(p["claw_angle"])])
    base_rect = [(x_h + dx * 0.85 * hr, -0.006, dz * 0.9 * hr) for dx in (-1, 1) for dz in (-1, 1)]
    tip_rect = [
        (tip[0] + dx * 0.3 * hr, tip[1], dz * 0.75 * hr) for dx in (-1, 1) for dz in (-1, 1)
    ]
    asm.add("head", m3d.Manifold.hull_points(np.array(base_rect + tip_rect)))
    return asm.finish()


def _build_screwdriver(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lh, rh = p["handle_length"], p["handle_radius"]
    rs, ls, tip = p["shaft_radius"], p["shaft_length"], p["tip_length"]
    asm = _Assembly("screwdriver")
    # handle: revolved about z (then laid along x), domed butt, fluted grip, taper to ferrule
    u = np.linspace(0.0, 1.0, 16)
    radius = rh * np.interp(
        u, [0.0, 0.03, 0.1, 0.55, 0.8, 0.92, 1.0], [0.6, 0.86, 1.0, 0.97, 0.8, 0.55, 0.45]
    )
    profile = np.vstack([[0.0, 0.0], np.stack([radius, u * lh], 1), [0.0, lh]])
    handle = _revolve(profile, segments=36)
    depth = p["flute_depth"]

    def flutes(xyz: np.ndarray) -> np.ndarray:
        # six shallow grooves along the grip, fading out at both ends
        out = np.array(xyz, dtype=float)
        theta = np.arctan2(out[:, 1], out[:, 0])
        along = np.clip(out[:, 2] / lh, 0.0, 1.0)
        fade = np.clip(np.minimum((along - 0.08) / 0.1, (0.78 - along) / 0.1), 0.0, 1.0)
        r_xy = np.hypot(out[:, 0], out[:, 1])
        groove = depth * fade * 0.5 * (1.0 - np.cos(6.0 * theta))
        scale = np.where(r_xy > 1e-9, (r_xy - groove) / np.maximum(r_xy, 1e-9), 1.0)
        out[:, :2] *= scale[:, None]
        return out

    if depth > 0:
        handle = handle.warp_batch(flutes)
    z_to_x = _rotation_z_to((1.0, 0.0, 0.0))
    asm.add("handle", handle.transform(_affine(z_to_x)))
    # shaft and a flat-blade tip (a hull from the round shaft to a thin blade)
    x_tip0 = lh + ls - tip
    asm.add("shaft", _rod((lh - 0.012, 0, 0), (x_tip0 + 0.0005, 0, 0), rs, rs, 20))
    ring = np.linspace(0.0, 2.0 * math.pi, 20, endpoint=False)
    round_end = np.stack([np.full(20, x_tip0), rs * np.cos(ring), rs * np.sin(ring)], 1)
    half_t = max(0.0005, 0.15 * rs)
    blade = [(lh + ls, sy * rs * 1.05, sz * half_t) for sy in (-1, 1) for sz in (-1, 1)]
    asm.add("shaft", m3d.Manifold.hull_points(np.vstack([round_end, blade])))
    return asm.finish()


def _stadium_section(width: float, height: float, n: int = 28) -> np.ndarray:
    """(n, 2) points of a rounded rectangle ``width`` x ``height`` (metres), ends round."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    # superellipse: flat sides with rounded corners
    e = 2.0 / 5.0
    x = np.sign(np.cos(t)) * np.abs(np.cos(t)) ** e * width / 2.0
    y = np.sign(np.sin(t)) * np.abs(np.sin(t)) ** e * height / 2.0
    return np.stack([x, y], 1)


def _build_knife(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lh, hh, ht = p["handle_length"], p["handle_height"], p["handle_thickness"]
    lb, hb, tb = p["blade_length"], p["blade_height"], p["blade_thickness"]
    asm = _Assembly("knife")
    # handle: convex hull of rounded-rectangle sections (y height, z thickness) along x
    sec = _stadium_section(hh, ht)
    sections = []
    for x, scale in ((0.0, 0.82), (0.008, 1.0), (lh * 0.6, 1.0), (lh, 0.93)):
        sections.append(np.stack([np.full(len(sec), x), sec[:, 0] * scale, sec[:, 1] * scale], 1))
    asm.add("handle", m3d.Manifold.hull_points(np.vstack(sections)))
    # blade: an xy outline extruded to its thickness; straight-ish spine dropping to the
    # tip, a curved edge (belly) rising to meet it; the tang reaches into the handle
    s = np.linspace(0.0, 1.0, 56)
    x = lh - 0.012 + s * (lb + 0.012)
    y_top = hh / 2.0 - 0.0015
    spine = y_top - p["tip_drop"] * s**2
    edge = spine - hb * (1.0 - s**2.2)
    outline = np.vstack([np.stack([x, spine], 1), np.stack([x[-2::-1], edge[-2::-1]], 1)])
    asm.add("blade", _extrude_xy(_polygon(outline), -tb / 2.0, tb / 2.0))
    return asm.finish()


def _build_scissors(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lb, wb, tb = p["blade_length"], p["blade_width"], p["blade_thickness"]
    rr, wall, th = p["ring_radius"], p["ring_wall"], p["handle_thickness"]
    asm = _Assembly("scissors")
    # one piece: blade above the axis (y > 0), shank and finger ring below it; the other
    # piece is its mirror image one layer up; the pieces open by +-opening/2 at the pivot
    s = np.linspace(0.0, 1.0, 24)
    x = -0.008 + s * (lb + 0.008)
    spine = -0.001 + wb * (1.0 - s**1.8) + 0.0025 * s
    blade = _polygon(np.vstack([[(-0.008, -0.001), (lb, -0.001)], np.stack([x, spine], 1)[::-1]]))
    ring_c = np.array([-(p["shank_length"] + rr), -(rr + 0.0015)])
    to_pivot = -ring_c / np.linalg.norm(ring_c)
    attach = ring_c + to_pivot * (rr - wall / 2.0)
    shank = m3d.CrossSection.hull(
        m3d.CrossSection.circle(0.0055, 24).translate((0.0, -0.001))
        + m3d.CrossSection.circle(0.0035, 16).translate(tuple(attach))
    )
    ring = (m3d.CrossSection.circle(rr, 40) - m3d.CrossSection.circle(rr - wall, 40)).translate(
        tuple(ring_c)
    )
    half = p["opening"] / 2.0
    for mirrored, z0, turn in ((False, 0.0, half), (True, 0.75 * tb, -half)):
        z_mid = z0 + tb / 2.0
        blade_3d = _extrude_xy(blade, z0, z0 + tb)
        handle_3d = _extrude_xy(shank + ring, z_mid - th / 2.0, z_mid + th / 2.0)
        if mirrored:  # the second piece: reflected across the xz plane (y -> -y)
            blade_3d = blade_3d.mirror((0.0, 1.0, 0.0))
            handle_3d = handle_3d.mirror((0.0, 1.0, 0.0))
        c, s_ = math.cos(turn), math.sin(turn)
        about_z = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        asm.add("blades", blade_3d.transform(_affine(about_z)))
        asm.add("rings", handle_3d.transform(_affine(about_z)))
    # the pivot screw joins the two pieces
    asm.add("blades", _rod((0, 0, -0.0005), (0, 0, 1.75 * tb + 0.0005), 0.004, 0.004, 20))
    return asm.finish()


def _flat_handle(
    length: float, width: float, neck: float, thickness: float, rise: float
) -> m3d.Manifold:
    """A flat cutlery handle along x from a rounded butt (x = 0) to its neck (x = length).

    Widest (``width``) near the butt, narrowing to ``neck``; top face at z = 0; the butt end
    rises by ``rise`` metres (a gentle parabolic bend). All metres.
    """
    x_side = np.linspace(width / 2.0, length, 48)
    half_w = np.interp(x_side, [width / 2.0, 0.3 * length, length], [width, width * 0.9, neck]) / 2
    arc = np.linspace(math.pi / 2.0, 3.0 * math.pi / 2.0, 13)
    butt = np.stack([width / 2.0 + np.cos(arc) * width / 2.0, np.sin(arc) * width / 2.0], 1)
    outline = np.vstack(
        [np.stack([x_side[::-1], half_w[::-1]], 1)[:-1], butt, np.stack([x_side, -half_w], 1)[1:]]
    )
    bar = _extrude_xy(_polygon(outline), -thickness, 0.0)

    def bend(xyz: np.ndarray) -> np.ndarray:
        out = np.array(xyz, dtype=float)
        out[:, 2] += rise * np.clip(1.0 - out[:, 0] / length, 0.0, 1.0) ** 2
        return out

    return bar.warp_batch(bend) if rise > 0 else bar


def _build_spoon(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lh, t = p["handle_length"], p["wall"]
    a, b, c = p["head_length"] / 2.0, p["head_width"] / 2.0, p["head_depth"]
    asm = _Assembly("spoon")
    # the ellipsoids' vertex rings at their equators sit just above the rim plane z = 0 and
    # the handle's top just below it, so no cut runs along existing edges (no slivers)
    centre = (lh + a, 0.0, 0.0004)
    inner = _ellipsoid((a - t, b - t, c - t), centre, 40)
    # bowl: the lower part of an ellipsoid, hollowed by a smaller one; rim at z = 0
    shell = _ellipsoid((a, b, c), centre, 40).trim_by_plane((0.0, 0.0, -1.0), 0.0) - inner
    asm.add("head", shell)
    handle = _flat_handle(
        lh + t + 0.002, p["handle_width"], p["neck_width"], p["handle_thickness"], p["handle_rise"]
    ).translate((0.0, 0.0, -0.0006))
    asm.add("handle", handle - inner)
    return asm.finish()


def _build_fork(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lh, hl, hw, tl = p["handle_length"], p["head_length"], p["head_width"], p["tine_length"]
    t, neck = p["thickness"], p["neck_width"]
    asm = _Assembly("fork")
    asm.add("handle", _flat_handle(lh, p["handle_width"], neck, t, p["handle_rise"]))
    # head outline from the neck (x = 0 here) to the tine tips, then three slots
    shoulder = hl - tl
    outline = np.array(
        [
            (-_OVERLAP, -neck / 2),
            (0.35 * shoulder, -0.8 * hw / 2),
            (0.8 * shoulder, -hw / 2),
            (hl, -hw / 2),
            (hl, hw / 2),
            (0.8 * shoulder, hw / 2),
            (0.35 * shoulder, 0.8 * hw / 2),
            (-_OVERLAP, neck / 2),
        ]
    )
    head = _polygon(outline)
    tine = 0.16 * hw
    gap = (hw - 4.0 * tine) / 3.0
    for k in range(3):
        y = -hw / 2 + tine + gap / 2 + k * (tine + gap)
        slot = m3d.CrossSection.square((tl, gap), center=True).translate((hl - tl / 2 + 0.001, y))
        slot = slot + m3d.CrossSection.circle(gap / 2, 12).translate((hl - tl + 0.001, y))
        head = head - slot
    head_3d = _extrude_xy(head, -t, 0.0)
    # tilt the head up about the neck (a rotation about -y lifts +x towards +z)
    tilt = _rotation_y(-p["head_tilt"])
    pivot = np.array([lh, 0.0, -t / 2.0])
    head_3d = head_3d.transform(_affine(tilt, pivot - tilt @ np.array([0.0, 0.0, -t / 2.0])))
    asm.add("head", head_3d)
    return asm.finish()


def _build_bowl(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rim, h, foot, wall, flare = (
        p["rim_radius"],
        p["height"],
        p["foot_radius"],
        p["wall"],
        p["flare"],
    )
    # outer wall z(r) = h * u**flare, u = (r - foot) / (rim - foot): flat near the foot,
    # steep at the rim; the inner wall is the outer one offset by `wall` along its normal
    u = np.linspace(0.0, 1.0, 18)
    r = foot + u * (rim - foot)
    z = h * u**flare
    dz = h * flare * u ** (flare - 1.0) / (rim - foot)  # dz/dr
    norm = np.sqrt(1.0 + dz**2)
    r_in, z_in = r - wall * dz / norm, z + wall / norm
    keep = z_in < h
    # end the inner wall exactly on the rim plane z = h
    k = int(np.argmin(keep))  # first inner point above the rim
    f = (h - z_in[k - 1]) / (z_in[k] - z_in[k - 1])
    r_rim = r_in[k - 1] + f * (r_in[k] - r_in[k - 1])
    inner = np.vstack([np.stack([r_in[keep], z_in[keep]], 1), [(r_rim, h)]])
    profile = np.vstack([[(0.0, 0.0)], np.stack([r, z], 1), inner[::-1], [(0.0, wall)]])
    asm = _Assembly("bowl")
    asm.add("body", _revolve(profile, segments=48))
    return asm.finish()


def _build_can(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r, h, lid, bevel = p["radius"], p["height"], p["lid_height"], p["bottom_bevel"]
    r_lid = r - p["lid_inset"]
    asm = _Assembly("can")
    # the base (bottom and its bevel) and the side wall, where a person holds a can: two
    # revolves with the same segments that overlap by 0.5 mm on the same cylinder, so their
    # faces there are coplanar and merge (touching at one ring instead leaves slivers)
    base = np.array([(0, 0), (r - bevel, 0), (r, bevel), (r, bevel + 0.001), (0, bevel + 0.001)])
    asm.add("base", _revolve(base, segments=64))
    wall = np.array([(0, bevel + 0.0005), (r, bevel + 0.0005), (r, h - lid), (0, h - lid)])
    asm.add("wall", _revolve(wall, segments=64))
    asm.add("lid", _rod((0, 0, h - lid - _OVERLAP), (0, 0, h), r_lid, r_lid, 64))
    # the recessed lid panel inside the seam
    recess = _rod((0, 0, h - 0.6 * lid), (0, 0, h + 0.01), r_lid - 0.003, r_lid - 0.003, 64)
    asm.cut("lid", recess)
    return asm.finish()


def _build_box(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    size = (p["size_x"], p["size_y"], p["size_z"])
    asm = _Assembly("box")
    asm.add("body", _rounded_box(size, p["edge_radius"], (0.0, 0.0, size[2] / 2.0), 32))
    return asm.finish()


def _build_bottle(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r, hb, hs = p["body_radius"], p["body_height"], p["shoulder_height"]
    rn, hn, hc = p["neck_radius"], p["neck_height"], p["cap_height"]
    asm = _Assembly("bottle")
    # body: bevelled base, straight wall, cosine shoulder ending just outside the neck
    bevel = 0.004
    u = np.linspace(0.0, 1.0, 12)
    r_top = rn + 0.0015
    shoulder = np.stack([r_top + (r - r_top) * 0.5 * (1 + np.cos(math.pi * u)), hb + u * hs], 1)
    profile = np.vstack([[(0, 0), (r - bevel, 0), (r, bevel)], shoulder, [(0, hb + hs)]])
    asm.add("body", _revolve(profile))
    z_neck = hb + hs + hn + 0.6 * hc  # neck_height is the neck left bare below the cap
    asm.add("neck", _rod((0, 0, hb + hs - _OVERLAP), (0, 0, z_neck), rn, rn, 32))
    rc = rn + p["cap_extra"]
    asm.add("cap", _rod((0, 0, z_neck - 0.6 * hc), (0, 0, z_neck + 0.4 * hc), rc, rc, 32))
    return asm.finish()


def _build_banana(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    length, bend, rmax = p["length"], p["bend_radius"], p["radius"]
    phi = length / bend  # arc angle of the centre line, radians
    u = np.linspace(0.0, 1.0, 40)
    alpha = (u - 0.5) * phi
    path = np.stack([bend * np.sin(alpha), bend * (1.0 - np.cos(alpha)), np.zeros_like(u)], 1)
    taper = rmax * (0.35 + 0.65 * np.sin(math.pi * u) ** 0.5)
    asm = _Assembly("banana")

    def ridges(theta: np.ndarray) -> np.ndarray:  # a banana's five soft ridges
        return 1.0 + 0.05 * np.cos(5.0 * theta)

    body = _sweep(path, np.stack([taper, taper], 1), (0.0, 0.0, 1.0), False, 20, ridges)
    asm.add("body", body)
    # stem: continues the centre line out of the u = 0 end
    out = -np.array([math.cos(alpha[0]), math.sin(alpha[0]), 0.0])
    start = path[0] - out * 0.004
    rs = p["stem_radius"]
    asm.add("stem", _rod(start, path[0] + out * p["stem_length"], rs, rs * 0.85, 12))
    return asm.finish()


def _build_drill(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bl, bw, bh = p["battery_length"], p["battery_width"], p["battery_height"]
    hl, angle, br = p["handle_length"], p["handle_angle"], p["body_radius"]
    asm = _Assembly("drill")
    asm.add("battery", _rounded_box((bl, bw, bh), 0.006, (0.0, 0.0, bh / 2.0), 16))
    # pistol grip: an oval bar from the battery, raked forward towards the top
    axis = np.array([math.sin(angle), 0.0, math.cos(angle)])
    g0 = np.array([0.0, 0.0, bh - 0.005])
    top = g0 + axis * hl
    s = np.linspace(0.0, 1.0, 10)
    path = g0[None, :] + (s * (hl + 0.8 * br))[:, None] * axis[None, :]
    bulge = np.interp(s, [0.0, 0.5, 1.0], [0.92, 1.0, 0.95])
    semi = np.stack([bulge * p["handle_depth"] / 2, bulge * p["handle_width"] / 2], 1)
    asm.add("handle", _sweep(path, semi, (0.0, 1.0, 0.0), closed=False, segments=24))
    # motor body: a cylinder along x over the grip, a domed rear, a nose tapering forward
    z_b = top[2] + 0.7 * br
    x_rear = top[0] - 0.4 * p["body_length"]
    x_front = x_rear + p["body_length"]
    asm.add("body", _rod((x_rear, 0, z_b), (x_front, 0, z_b), br, br, 40))
    asm.add("body", _ellipsoid((0.5 * br, br, br), (x_rear, 0.0, z_b), 40))
    rc = p["chuck_radius"]
    asm.add("body", _rod((x_front - 0.001, 0, z_b), (x_front + 0.02, 0, z_b), br, rc * 1.25, 40))
    chuck_start = x_front + 0.02 - _OVERLAP
    asm.add(
        "chuck",
        _rod((chuck_start, 0, z_b), (chuck_start + p["chuck_length"], 0, z_b), rc, rc * 0.75, 32),
    )
    return asm.finish()


def _build_clamp(p: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lj, wj, hj, wt = p["jaw_length"], p["jaw_width"], p["jaw_height"], p["tip_width"]
    lh, spread = p["handle_length"], p["handle_spread"]
    asm = _Assembly("clamp")
    # jaws, closed: a wedge from a broad body behind the pivot (x = 0) to the pad tips at
    # x = jaw_length, hollowed by the throat between the two jaws (a slot through z)
    back = -0.25 * lj
    sec_back = _stadium_section(wj, hj)
    sec_mid = _stadium_section(0.92 * wj, 0.95 * hj)
    sec_tip = _stadium_section(wt, p["tip_height"])
    sections = [
        np.stack([np.full(len(sec), x), sec[:, 0], sec[:, 1]], 1)
        for x, sec in ((back, 0.8 * sec_back), (back + 0.1 * lj, sec_back),
                       (0.3 * lj, sec_mid), (lj, sec_tip))
    ]
    asm.add("jaws", m3d.Manifold.hull_points(np.vstack(sections)))
    throat = m3d.CrossSection.circle(1.0, 32).scale((0.22 * lj, p["throat"] * wj / 2.0))
    asm.cut("jaws", _extrude_xy(throat.translate((0.32 * lj, 0.0)), -hj, hj))
    # two handle arms from inside the body, diverging by handle_spread, bowed outwards;
    # an oval bar (handle_width in the plane, handle_thickness along z), thinning at the butt
    s = np.linspace(0.0, 1.0, 16)
    start = 0.05 * lj
    for side in (1.0, -1.0):
        # pointing backwards (-x), opened by +-spread/2 and turned by the skew (skew 1: one
        # arm in line with the jaws, as on many spring clamps)
        angle = math.pi + (p["handle_skew"] - side) * spread / 2.0
        direction = np.array([math.cos(angle), math.sin(angle), 0.0])
        outward = np.array([-direction[1], direction[0], 0.0]) * -side
        length = lh + start
        path = (np.array([start, 0.0, 0.0])[None, :] + (s * length)[:, None] * direction
                + (p["handle_bow"] * np.sin(math.pi * s))[:, None] * outward)
        profile = np.interp(s, [0.0, 0.85, 1.0], [1.0, 0.95, 0.75])
        semi = np.stack([profile * p["handle_width"] / 2, profile * p["handle_thickness"] / 2], 1)
        asm.add("handles", _sweep(path, semi, (0.0, 0.0, 1.0), closed=False, segments=20))
    return asm.finish()


# --------------------------------------------------------------------------------------
# The family table: parts, regions and parameter ranges (sources in docs/procedural.md).
# --------------------------------------------------------------------------------------

FAMILIES: dict[str, FamilySpec] = {
    spec.name: spec
    for spec in (
        FamilySpec(
            "mug",
            "household",
            ("body", "handle"),
            ("handle",),
            {
                "radius": (0.036, 0.048),  # outer rim radius
                "height": (0.075, 0.11),
                "wall": (0.003, 0.006),
                "base": (0.005, 0.01),  # bottom thickness
                "taper": (0.0, 0.12),  # wall lean, rad (narrower at the foot)
                "handle_height": (0.04, 0.056),  # outer vertical extent of the loop
                "handle_reach": (0.022, 0.034),  # how far the loop stands off the wall
                "handle_bar": (0.004, 0.0065),  # bar radius
                "handle_drop": (0.004, 0.01),  # gap between rim and loop top
            },
        ),
        FamilySpec(
            "hammer",
            "tools",
            ("head", "handle"),
            ("handle",),
            {
                "handle_length": (0.25, 0.33),  # butt to top of head
                "handle_width": (0.026, 0.034),  # along the head axis (y)
                "handle_thickness": (0.018, 0.025),  # z
                "head_length": (0.09, 0.13),  # face to claw tip
                "head_radius": (0.011, 0.015),
                "claw_angle": (0.15, 0.45),  # rad, claw curl towards the handle
            },
        ),
        FamilySpec(
            "screwdriver",
            "tools",
            ("shaft", "handle"),
            ("handle",),
            {
                "handle_length": (0.08, 0.12),
                "handle_radius": (0.012, 0.018),
                "shaft_length": (0.06, 0.15),  # exposed shaft incl. tip
                "shaft_radius": (0.0025, 0.0045),
                "tip_length": (0.005, 0.012),
                "flute_depth": (0.0, 0.0015),
            },
        ),
        FamilySpec(
            "knife",
            "sharp objects",
            ("blade", "handle"),
            ("handle",),
            {
                "blade_length": (0.08, 0.2),
                "blade_height": (0.016, 0.045),  # at the heel
                "blade_thickness": (0.002, 0.003),
                "tip_drop": (0.0, 0.008),  # how far the spine falls to the tip
                "handle_length": (0.09, 0.125),
                "handle_height": (0.017, 0.026),
                "handle_thickness": (0.012, 0.018),
            },
        ),
        FamilySpec(
            "scissors",
            "sharp objects",
            ("blades", "rings"),
            ("rings",),
            {
                "blade_length": (0.06, 0.11),  # pivot to tip
                "blade_width": (0.01, 0.018),
                "blade_thickness": (0.002, 0.003),
                "ring_radius": (0.014, 0.022),  # outer radius of a finger ring
                "ring_wall": (0.004, 0.007),
                "shank_length": (0.01, 0.025),  # pivot to ring
                "handle_thickness": (0.004, 0.007),
                "opening": (0.05, 0.5),  # rad between the blades
            },
        ),
        FamilySpec(
            "spoon",
            "household",
            ("head", "handle"),
            ("handle",),
            {
                "head_length": (0.045, 0.07),
                "head_width": (0.028, 0.045),
                "head_depth": (0.006, 0.012),
                "wall": (0.002, 0.0025),
                "handle_length": (0.11, 0.15),  # butt to bowl
                "handle_width": (0.01, 0.02),
                "neck_width": (0.005, 0.008),
                "handle_thickness": (0.0025, 0.004),
                "handle_rise": (0.0, 0.015),  # butt raised by a gentle bend
            },
        ),
        FamilySpec(
            "fork",
            "sharp objects",
            ("head", "handle"),
            ("handle",),
            {
                "head_length": (0.04, 0.06),
                "head_width": (0.02, 0.03),
                "tine_length": (0.02, 0.032),
                "handle_length": (0.11, 0.15),
                "handle_width": (0.01, 0.018),
                "neck_width": (0.005, 0.008),
                "thickness": (0.002, 0.0035),
                "head_tilt": (0.0, 0.25),  # rad, head bent up at the neck
                "handle_rise": (0.0, 0.015),
            },
        ),
        FamilySpec(
            "bowl",
            "household",
            ("body",),
            (),
            {
                "rim_radius": (0.06, 0.095),
                "height": (0.04, 0.075),
                "foot_radius": (0.025, 0.045),
                "wall": (0.003, 0.006),
                "flare": (1.3, 2.5),  # 1, wall shape exponent (flat foot to steep rim)
            },
        ),
        FamilySpec(
            "can",
            "household",
            ("wall", "base", "lid"),
            ("wall",),
            {
                "radius": (0.025, 0.045),
                "height": (0.06, 0.16),
                "lid_height": (0.003, 0.008),  # the seam rim above the wall
                "lid_inset": (0.0005, 0.003),  # seam radius below the wall radius
                "bottom_bevel": (0.002, 0.006),
            },
        ),
        FamilySpec(
            "box",
            "household",
            ("body",),
            (),
            {
                "size_x": (0.03, 0.08),  # the thin side, what a gripper spans
                "size_y": (0.06, 0.17),
                "size_z": (0.05, 0.22),
                "edge_radius": (0.001, 0.005),
            },
        ),
        FamilySpec(
            "bottle",
            "household",
            ("body", "neck", "cap"),
            ("body",),
            {
                "body_radius": (0.025, 0.045),
                "body_height": (0.1, 0.2),  # straight wall
                "shoulder_height": (0.02, 0.05),
                "neck_radius": (0.01, 0.016),
                "neck_height": (0.012, 0.03),
                "cap_height": (0.01, 0.022),
                "cap_extra": (0.001, 0.004),  # cap radius beyond the neck
            },
        ),
        FamilySpec(
            "banana",
            "miscellaneous",
            ("body", "stem"),
            ("body",),
            {
                "length": (0.14, 0.22),  # along the centre line
                "bend_radius": (0.09, 0.2),  # of the centre line
                "radius": (0.016, 0.021),  # thickest cross-section
                "stem_length": (0.012, 0.03),
                "stem_radius": (0.003, 0.0045),
            },
        ),
        FamilySpec(
            "drill",
            "tools",
            ("body", "handle", "chuck", "battery"),
            ("handle",),
            {
                "body_length": (0.13, 0.19),
                "body_radius": (0.026, 0.034),
                "handle_length": (0.08, 0.11),  # battery top to body
                "handle_depth": (0.038, 0.05),  # front to back
                "handle_width": (0.028, 0.036),  # side to side
                "handle_angle": (0.1, 0.3),  # rad, forward rake of the grip
                "chuck_length": (0.03, 0.05),
                "chuck_radius": (0.012, 0.02),
                "battery_length": (0.075, 0.11),
                "battery_width": (0.055, 0.075),
                "battery_height": (0.03, 0.05),
            },
        ),
        FamilySpec(
            "clamp",
            "tools",
            ("jaws", "handles"),
            ("handles",),
            {
                "jaw_length": (0.035, 0.1),  # pivot to the pad tips
                "jaw_width": (0.028, 0.065),  # across the closed jaws at the pivot (y)
                "jaw_height": (0.015, 0.036),  # thickness of the jaw body (z)
                "tip_width": (0.008, 0.02),  # across the pads
                "tip_height": (0.008, 0.02),
                "throat": (0.3, 0.6),  # width of the slot between the jaws, share of jaw_width
                "handle_length": (0.04, 0.11),  # pivot to the butt of an arm
                "handle_spread": (0.35, 0.9),  # rad between the two arms
                "handle_skew": (0.0, 1.0),  # 1, turn of both arms, share of half the spread
                "handle_bow": (0.0, 0.006),  # outward bow of an arm's centre line
                "handle_width": (0.008, 0.016),  # in the clamp's plane
                "handle_thickness": (0.006, 0.014),  # along z
            },
        ),
    )
}

_BUILDERS: dict[str, Callable[[dict[str, float]], tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
    "mug": _build_mug,
    "hammer": _build_hammer,
    "screwdriver": _build_screwdriver,
    "knife": _build_knife,
    "scissors": _build_scissors,
    "spoon": _build_spoon,
    "fork": _build_fork,
    "bowl": _build_bowl,
    "can": _build_can,
    "box": _build_box,
    "bottle": _build_bottle,
    "banana": _build_banana,
    "drill": _build_drill,
    "clamp": _build_clamp,
}


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------


def _spec(family: str) -> FamilySpec:
    try:
        return FAMILIES[family]
    except (KeyError, TypeError):
        raise SelectorError(
            f"unknown procedural family {family!r}; families are {', '.join(FAMILIES)}"
        ) from None


def _family_hash(family: str) -> int:
    """Stable 32-bit hash of a family name (zlib.crc32 of its UTF-8 bytes)."""
    return zlib.crc32(family.encode("utf-8"))


def sample_params(family: str, rng: np.random.Generator) -> dict[str, float]:
    """Draw a family's shape parameters, each uniform in its range (metres / radians).

    Args:
        family: a key of ``FAMILIES``.
        rng: the generator to draw from; parameters are drawn in the spec's order.

    Returns:
        parameter name -> value, in the order of ``FAMILIES[family].params``.
    """
    spec = _spec(family)
    return {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in spec.params.items()}


def _check_params(spec: FamilySpec, params: dict[str, float]) -> dict[str, float]:
    """Validate once, reporting every problem in one ``ConfigError``."""
    problems = []
    missing = [name for name in spec.params if name not in params]
    unknown = [name for name in params if name not in spec.params]
    if missing:
        problems.append(f"missing {', '.join(missing)}")
    if unknown:
        problems.append(f"unknown {', '.join(map(str, unknown))}")
    clean = {}
    for name, (lo, hi) in spec.params.items():
        if name not in params:
            continue
        try:
            value = float(params[name])
        except (TypeError, ValueError):
            problems.append(f"{name}={params[name]!r} is not a number")
            continue
        if not math.isfinite(value) or not lo <= value <= hi:
            problems.append(f"{name}={value!r} outside [{lo}, {hi}]")
        clean[name] = value
    if problems:
        raise ConfigError(f"{spec.name} params: {'; '.join(problems)}")
    return clean


def build(family: str, params: dict[str, float], seed: int = 0) -> ProceduralMesh:
    """Build one instance of a family from explicit shape parameters (deterministic).

    Args:
        family: a key of ``FAMILIES``.
        params: every parameter of the family, each within its range (metres / radians).
        seed: recorded on the result (the seed the params were drawn from, if any).

    Raises:
        SelectorError: unknown family. ConfigError: missing, unknown or out-of-range
        parameters (all listed). MeshError: the primitives did not form one labelled
        volume (a bug; please report the family and params).
    """
    spec = _spec(family)
    clean = _check_params(spec, params)
    vertices, faces, face_parts = _BUILDERS[family](clean)
    for array in (vertices, faces, face_parts):
        array.setflags(write=False)
    return ProceduralMesh(family, int(seed), vertices, faces, face_parts, clean)


def generate(family: str, seed: int) -> ProceduralMesh:
    """The instance ``builtin/<family>-<seed>``: params drawn from a generator seeded by
    ``SeedSequence([seed, crc32(family)])``, then ``build``. Same inputs, same arrays."""
    spec = _spec(family)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{family}: seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _family_hash(spec.name)]))
    return build(family, sample_params(family, rng), seed=int(seed))


def builtin_id(family: str, seed: int) -> str:
    """The stable object id ``builtin/<family>-<seed>``."""
    _spec(family)
    return f"builtin/{family}-{int(seed)}"


_BUILTIN_ID = re.compile(r"builtin/([a-z_]+)-(0|[1-9][0-9]*)")


def parse_builtin_id(object_id: str) -> tuple[str, int]:
    """``"builtin/mug-3"`` -> ``("mug", 3)``.

    Raises:
        SelectorError: anything but ``builtin/<family>-<seed>`` with a known family and a
            non-negative decimal seed without leading zeros; the message lists the families.
    """
    match = _BUILTIN_ID.fullmatch(object_id) if isinstance(object_id, str) else None
    families = ", ".join(FAMILIES)
    if match is None:
        raise SelectorError(
            f"{object_id!r} is not a built-in object id; expected builtin/<family>-<seed> "
            f"(e.g. builtin/mug-3) with family one of {families}"
        )
    family, seed = match.group(1), int(match.group(2))
    if family not in FAMILIES:
        raise SelectorError(f"{object_id!r}: unknown family {family!r}; families are {families}")
    return family, seed


# --------------------------------------------------------------------------------------
# Gallery
# --------------------------------------------------------------------------------------

_PART_COLOURS = ("#8fa3b8", "#6b7f99", "#b8b08f", "#9aa58a")  # non-region parts
_REGION_COLOUR = "#e8883a"  # human grasp region


def render_gallery(
    path: str | os.PathLike,
    seed: int = 0,
    families: Sequence[str] | None = None,
    columns: int = 4,
) -> Path:
    """Draw one instance of each family into a PNG, faces coloured by part, the human grasp
    region in orange. Needs matplotlib (imported here, only when called).

    Args:
        path: output PNG file.
        seed: the seed of every instance drawn (``builtin/<family>-<seed>``).
        families: which families, default all.
        columns: panels per row.

    Returns:
        the path written.
    """
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    names = list(FAMILIES) if families is None else list(families)
    rows = math.ceil(len(names) / columns)
    fig = Figure(figsize=(3.2 * columns, 3.2 * rows), dpi=110)
    light = np.array([0.4, -0.5, 0.8])
    light /= np.linalg.norm(light)
    elev, azim = math.radians(28.0), math.radians(-60.0)
    # unit vector from the scene towards matplotlib's camera at (elev, azim)
    to_camera = np.array(
        [math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)]
    )
    for k, name in enumerate(names):
        mesh = generate(name, seed)
        ax = fig.add_subplot(rows, columns, k + 1, projection="3d")
        tri = mesh.vertices[mesh.faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        # cull faces turned away from the camera: matplotlib sorts faces by depth only, so
        # long back faces would otherwise paint over the front ones
        front = normals @ to_camera > 0.0
        tri, normals = tri[front], normals[front]
        shade = 0.45 + 0.55 * np.clip(normals @ light, 0.0, 1.0)
        region = mesh.region_mask[front]
        labels = mesh.face_parts[front]
        base = np.array(
            [_REGION_COLOUR if region[i] else _PART_COLOURS[labels[i] % 4] for i in range(len(tri))]
        )
        rgb = np.array([to_rgb(c) for c in base]) * shade[:, None]
        # edges in the face colour hide the hairline seams between triangles
        ax.add_collection3d(Poly3DCollection(tri, facecolors=rgb, edgecolors=rgb, linewidths=0.2))
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        centre, half = (lo + hi) / 2.0, (hi - lo).max() / 2.0
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=math.degrees(elev), azim=math.degrees(azim))
        ax.set_axis_off()
        size = (hi - lo) * 100
        ax.set_title(
            f"{name}-{seed}  ({size[0]:.0f}x{size[1]:.0f}x{size[2]:.0f} cm)\n"
            f"{', '.join(mesh.spec.parts)}",
            fontsize=8,
        )
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out
