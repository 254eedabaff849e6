"""Human grasp regions: frame equivariance, exact-mask lookup, stability, sensible parts, and
the "anywhere" entries of objects without a holding part."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cograsp.datasets import regions
from cograsp.errors import DataError, MeshError

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"
REQUIRED = {
    "025_mug",
    "032_knife",
    "043_phillips_screwdriver",
    "030_fork",
    "031_spoon",
    "037_scissors",
    "049_small_clamp",
    "050_medium_clamp",
    "051_large_clamp",
    "035_power_drill",
}
# authored for issue #16 (ground truth for evaluation): every mirror object has an entry
NEW_REGIONS = {
    "002_master_chef_can",
    "005_tomato_soup_can",
    "010_potted_meat_can",
    "011_banana",
    "021_bleach_cleanser",
    "024_bowl",
}
ANYWHERE = {
    "003_cracker_box",
    "008_pudding_box",
    "009_gelatin_box",
    "012_strawberry",
    "013_apple",
    "016_pear",
    "017_orange",
    "018_plum",
}
MIRROR = REQUIRED | NEW_REGIONS | ANYWHERE  # the 24 objects of ../shared/ycb
# descriptions that must not depend on an axis sign (small sign margins, or symmetric parts)
SIGN_FREE = NEW_REGIONS - {"021_bleach_cleanser"}

needs_ycb = pytest.mark.skipif(not YCB.is_dir(), reason=f"YCB mirror not found at {YCB}")


@cache
def scan(ycb_id: str) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(YCB / ycb_id / "google_16k" / "textured.obj", force="mesh", process=False)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def random_rigid(rng: np.random.Generator) -> np.ndarray:
    world_from_mesh = np.eye(4)
    world_from_mesh[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    world_from_mesh[:3, 3] = rng.uniform(-2.0, 2.0, 3)
    return world_from_mesh


def moved(v: np.ndarray, world_from_mesh: np.ndarray) -> np.ndarray:
    return v @ world_from_mesh[:3, :3].T + world_from_mesh[:3, 3]


def area_iou(area: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float(area[a & b].sum() / area[a | b].sum())


def test_annotated_ids_cover_the_handle_objects():
    assert REQUIRED <= set(regions.annotated_ids())
    assert regions.annotated_ids() == sorted(regions.annotated_ids())


def test_every_mirror_object_is_a_region_or_anywhere():
    assert len(MIRROR) == 24
    assert set(regions.annotated_ids()) == REQUIRED | NEW_REGIONS
    assert regions.anywhere_ids() == sorted(ANYWHERE)
    for ycb_id in MIRROR:
        kind = "anywhere" if ycb_id in ANYWHERE else "region"
        assert regions.region_kind(ycb_id) == kind
        assert regions.region_kind("ycb/" + ycb_id) == kind
        assert regions.region_info(ycb_id)["note"]
    assert regions.region_kind("077_rubiks_cube") is None
    assert regions.region_info("077_rubiks_cube") is None


@pytest.mark.skipif(not YCB.is_dir(), reason=f"YCB mirror not found at {YCB}")
def test_the_mirror_has_exactly_the_authored_objects():
    assert {p.name for p in YCB.iterdir() if (p / "google_16k").is_dir()} == MIRROR


def test_anywhere_objects_have_an_empty_mask_and_no_description():
    mesh = trimesh.creation.icosphere(2)
    for ycb_id in ANYWHERE:
        info = regions.region_info(ycb_id)
        assert info["anywhere"] is True and info["part"] == "anywhere"
        assert "description" not in info and "exact" not in info
        mask = regions.region_mask(ycb_id, mesh.vertices, mesh.faces)
        assert mask.dtype == bool and mask.shape == (len(mesh.faces),) and not mask.any()
    # the mesh is still checked
    with pytest.raises(MeshError, match=r"\(V, 3\)"):
        regions.region_mask("013_apple", np.zeros((4, 2)), mesh.faces)


def test_malformed_entries_are_all_reported():
    good = {"anywhere": True, "part": "anywhere", "note": "n"}
    bad = {
        "1_a": {"anywhere": False, "part": "anywhere", "note": "n"},
        "2_b": {"anywhere": True, "part": "anywhere", "note": "n", "description": {}},
        "3_c": {"part": "handle", "note": "n"},
        "4_d": {"part": "handle", "note": "n", "description": {}, "colour": "red"},
        "5_e": good,
    }
    with pytest.raises(DataError) as err:
        regions._check_objects(bad, "x.json")
    msg = str(err.value)
    assert "1_a: anywhere is False" in msg and "2_b: an anywhere entry has keys" in msg
    assert "3_c: a region entry lacks ['description']" in msg and "4_d" in msg and "colour" in msg
    assert "5_e" not in msg
    assert regions._check_objects({"5_e": good}, "x.json") == {"5_e": good}


def test_region_entry_hash_follows_the_entry(monkeypatch):
    h = {i: regions.region_entry_sha256(i) for i in ("025_mug", "013_apple", "077_rubiks_cube")}
    assert len(set(h.values())) == 3
    assert regions.region_entry_sha256("ycb/013_apple") == h["013_apple"]
    objects = dict(regions._load_regions())
    objects["013_apple"] = {**objects["013_apple"], "note": "changed"}
    monkeypatch.setattr(regions, "_load_regions", lambda: objects)
    assert regions.region_entry_sha256("013_apple") != h["013_apple"]
    assert regions.region_entry_sha256("025_mug") == h["025_mug"]


def test_intrinsic_frame_is_rigid_and_equivariant_on_a_synthetic_mesh():
    # An asymmetric "hammer": a long box with a heavy head at one end.
    shaft = trimesh.creation.box((0.30, 0.03, 0.02))
    head = trimesh.creation.box((0.04, 0.10, 0.03))
    head.apply_translation((0.14, 0.02, 0.0))
    mesh = trimesh.util.concatenate([shaft, head])
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    mesh_from_intrinsic = regions.intrinsic_frame(v, f)
    rot = mesh_from_intrinsic[:3, :3]
    assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(mesh_from_intrinsic[3], [0, 0, 0, 1])
    # x is the long axis and points away from the head (the wide end).
    assert abs(rot[0, 0]) > 0.99 and rot[0, 0] < 0
    rng = np.random.default_rng(7)
    for _ in range(3):
        world_from_mesh = random_rigid(rng)
        got = regions.intrinsic_frame(moved(v, world_from_mesh), f)
        assert np.allclose(got, world_from_mesh @ mesh_from_intrinsic, atol=1e-9)


def test_normalised_coordinates_span_unit_cube():
    mesh = trimesh.creation.annulus(0.02, 0.05, 0.03)
    t = regions.normalised_coordinates(mesh.vertices, mesh.faces)
    assert t.shape == (len(mesh.faces), 3)
    assert t.min() >= 0.0 and t.max() <= 1.0


def test_mesh_hash_is_exact_about_what_it_hashes():
    mesh = trimesh.creation.icosphere(2)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    h = regions._mesh_hash(v, f)
    assert h == regions._mesh_hash(v.copy(), f.astype(np.int32))  # dtype-independent
    assert h == regions._mesh_hash(np.asfortranarray(v), f)  # memory-order-independent
    w = v.copy()
    w[0, 0] += 1e-6
    assert regions._mesh_hash(w, f) != h
    assert regions._mesh_hash(v, f[::-1]) != h  # face order matters
    zero = np.zeros((3, 3))
    assert regions._mesh_hash(zero, [[0, 1, 2]]) == regions._mesh_hash(-zero, [[0, 1, 2]])
    assert regions._mesh_hash(zero + 1e-12, [[0, 1, 2]]) == regions._mesh_hash(zero, [[0, 1, 2]])


def test_object_not_in_the_file_has_no_region_and_bad_input_is_rejected():
    mesh = trimesh.creation.icosphere(1)
    assert regions.region_mask("077_rubiks_cube", mesh.vertices, mesh.faces) is None
    with pytest.raises(MeshError, match=r"\(V, 3\)"):
        regions.region_mask("025_mug", np.zeros((4, 2)), mesh.faces)
    with pytest.raises(MeshError, match="index vertices"):
        regions.region_mask("025_mug", mesh.vertices, mesh.faces + len(mesh.vertices))


@needs_ycb
@pytest.mark.parametrize("ycb_id", sorted(REQUIRED | NEW_REGIONS))
def test_region_is_stable_under_rigid_transforms(ycb_id):
    v, f = scan(ycb_id)
    exact = regions.region_mask(ycb_id, v, f)
    info = regions.region_info(ycb_id)
    assert exact.dtype == bool and exact.shape == (len(f),)
    # The mirror's scan is the annotated one, face for face, but maybe not in the pose it was
    # annotated in (its README: code must not assume its frame; the cans were re-oriented):
    # its hash then misses the exact mask and the description must find the same faces.
    stored = regions._decode_mask(info["exact"])
    assert stored.shape == exact.shape
    if regions._mesh_hash(v, f) == info["exact"]["mesh_sha256"]:
        np.testing.assert_array_equal(exact, stored)
    area = regions.face_areas(v, f)
    assert area_iou(area, stored, exact) >= 0.98
    exact = stored
    described = regions.apply_description(info["description"], regions.normalised_coordinates(v, f))
    assert area_iou(area, exact, described) >= 0.98
    rng = np.random.default_rng(abs(hash(ycb_id)) % 2**32)
    for _ in range(3):
        v_moved = moved(v, random_rigid(rng))
        assert regions._mesh_hash(v_moved, f) != info["exact"]["mesh_sha256"]
        mask = regions.region_mask(ycb_id, v_moved, f)
        assert area_iou(area, exact, mask) >= 0.98
    # Shuffled face order and a scaled copy: the description still finds the same faces.
    perm = rng.permutation(len(f))
    assert (
        area_iou(area[perm], exact[perm], regions.region_mask(ycb_id, v * 1.001, f[perm])) >= 0.98
    )


@needs_ycb
@pytest.mark.parametrize("ycb_id", sorted(REQUIRED | {"021_bleach_cleanser"}))
def test_frame_is_far_from_sign_ambiguity(ycb_id):
    margins = regions.frame_margins(*scan(ycb_id))
    # Float noise under rigid transforms is ~1e-15; these margins are orders above it.
    assert margins["sign_x"] > 1e-3
    assert margins["gap01"] > 1e-3


def _extent(t: np.ndarray, mask: np.ndarray, axis: int) -> float:
    # Robust width: 2nd to 98th percentile, so a collar or a scan spike does not count.
    lo, hi = np.percentile(t[mask, axis], [2, 98])
    return float(hi - lo)


@needs_ycb
def test_regions_are_the_expected_parts():
    t = {i: regions.normalised_coordinates(*scan(i)) for i in REQUIRED}
    m = {i: regions.region_mask(i, *scan(i)) for i in REQUIRED}
    area = {i: regions.face_areas(*scan(i)) for i in REQUIRED}
    frac = {i: area[i][m[i]].sum() / area[i].sum() for i in REQUIRED}
    for i in REQUIRED:
        assert 0.03 < frac[i] < 0.9, (i, frac[i])
    # Knife: the handle is the thicker end (thickness = extent along the thinnest axis, z).
    v, f = scan("032_knife")
    z = (v[f].mean(1) - regions.intrinsic_frame(v, f)[:3, 3]) @ regions.intrinsic_frame(v, f)[:3, 2]
    thickness = lambda sel: np.percentile(z[sel], 99) - np.percentile(z[sel], 1)  # noqa: E731
    assert thickness(m["032_knife"]) > 1.5 * thickness(~m["032_knife"])
    # Screwdriver: the handle is wider than the shaft.
    sd = "043_phillips_screwdriver"
    assert _extent(t[sd], m[sd], 1) > 2.5 * _extent(t[sd], ~m[sd], 1)
    # Fork and spoon: the tines / bowl end is wider than the handle end.
    for i in ("030_fork", "031_spoon"):
        assert _extent(t[i], ~m[i], 1) > 1.2 * _extent(t[i], m[i], 1)
    # Mug: the handle is a small lobe outside the body, far from the surface centroid.
    v, f = scan("025_mug")
    origin = regions.intrinsic_frame(v, f)[:3, 3]
    r = np.linalg.norm(v[f].mean(1) - origin, axis=1)
    assert frac["025_mug"] < 0.1
    assert np.median(r[m["025_mug"]]) > np.percentile(r[~m["025_mug"]], 75)
    # Clamps: the two handle arms are separate pieces of surface.
    for i in ("049_small_clamp", "050_medium_clamp", "051_large_clamp"):
        mesh = trimesh.Trimesh(*scan(i), process=False)
        mesh.merge_vertices()
        sub = mesh.submesh([np.flatnonzero(m[i])], append=True)
        pieces = [p for p in sub.split(only_watertight=False) if len(p.faces) > 100]
        assert len(pieces) == 2, (i, len(pieces))


def _intrinsic_geometry(ycb_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(face centroids (F, 3) metres, unit face normals (F, 3), areas (F,) m²), intrinsic frame."""
    v, f = scan(ycb_id)
    mesh_from_intrinsic = regions.intrinsic_frame(v, f)
    tri = (v[f] - mesh_from_intrinsic[:3, 3]) @ mesh_from_intrinsic[:3, :3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    return tri.mean(axis=1), n / np.maximum(length, 1e-30)[:, None], 0.5 * length


def _area_percentile(values: np.ndarray, area: np.ndarray, q: float) -> float:
    order = np.argsort(values)
    cum = np.cumsum(area[order]) / area.sum()
    return float(values[order][np.searchsorted(cum, q / 100)])


@needs_ycb
def test_new_regions_are_the_expected_parts():
    t = {i: regions.normalised_coordinates(*scan(i)) for i in NEW_REGIONS}
    m = {i: regions.region_mask(i, *scan(i)) for i in NEW_REGIONS}
    geo = {i: _intrinsic_geometry(i) for i in NEW_REGIONS}
    for i in NEW_REGIONS:
        area = geo[i][2]
        assert 0.2 < area[m[i]].sum() / area.sum() < 0.85, i
    # Cans: the side wall. Its normals are nearly perpendicular to the can's axis (intrinsic x
    # for the round cans; y for the potted meat tin, whose x and z span its rounded-rectangle
    # cross-section), no lid face (normal within 25° of the axis) is in it, and the whole
    # middle of the wall is.
    for i, axis in (
        ("002_master_chef_can", 0),
        ("005_tomato_soup_can", 0),
        ("010_potted_meat_can", 1),
    ):
        _, n, area = geo[i]
        along = np.abs(n[:, axis])
        assert _area_percentile(along[m[i]], area[m[i]], 95) < 0.2, i
        lid = along > 0.9
        assert area[lid].sum() > 0.1 * area.sum() and not (lid & m[i]).any(), i
        middle = (t[i][:, axis] > 0.3) & (t[i][:, axis] < 0.7)
        assert m[i][middle].all(), i
    # Banana: the body, without the tips: nothing within 2 cm of either end, all of the middle.
    c, _, _ = geo["011_banana"]
    mb = m["011_banana"]
    x_lo, x_hi = c[:, 0].min(), c[:, 0].max()
    assert not mb[(c[:, 0] < x_lo + 0.02) | (c[:, 0] > x_hi - 0.02)].any()
    assert mb[(t["011_banana"][:, 0] > 0.25) & (t["011_banana"][:, 0] < 0.75)].all()
    # Bleach bottle: the body. The cap and neck (the narrow end, about 3 cm wide against the
    # body's 9.5 cm) and the flat base are excluded.
    bl = "021_bleach_cleanser"
    c, n, _ = geo[bl]
    cap, neck = t[bl][:, 0] > 0.92, t[bl][:, 0] > 0.86
    assert _extent(c, m[bl], 1) > 2.5 * _extent(c, cap, 1)
    assert not (m[bl] & neck).any()
    base = (t[bl][:, 0] < 0.03) & (np.abs(n[:, 0]) > 0.9)
    assert base.sum() > 100 and not (m[bl] & base).any()
    # Bowl: the rim. Every region face is far from the axis (intrinsic z), the lip (outermost
    # faces) is in it and the bottom is not.
    c, _, area_bowl = geo["024_bowl"]
    area_bowl = area_bowl[m["024_bowl"]]
    mw = m["024_bowl"]
    centre = (c.max(axis=0) + c.min(axis=0)) / 2
    r = np.hypot(c[:, 0] - centre[0], c[:, 1] - centre[1])
    r_max = r.max()
    # (the exact mask's hole filling adds a few faces of the jagged edge down to 0.78)
    assert r[mw].min() > 0.75 * r_max and _area_percentile(r[mw], area_bowl, 1) > 0.85 * r_max
    assert mw[r > 0.97 * r_max].all() and not mw[r < 0.5 * r_max].any()


@needs_ycb
@pytest.mark.parametrize("ycb_id", sorted(SIGN_FREE))
def test_new_descriptions_do_not_depend_on_axis_signs(ycb_id):
    # Their frames' sign margins are small (cans, bowl) or the part is symmetric (banana):
    # flipping any intrinsic axis (t -> 1 - t on it) selects the same faces.
    t = regions.normalised_coordinates(*scan(ycb_id))
    description = regions.region_info(ycb_id)["description"]
    mask = regions.apply_description(description, t)
    area = regions.face_areas(*scan(ycb_id))
    for axis in range(3):
        flipped = t.copy()
        flipped[:, axis] = 1.0 - flipped[:, axis]
        assert area_iou(area, mask, regions.apply_description(description, flipped)) > 0.995


def test_plot_region_writes_a_png(tmp_path):
    mesh = trimesh.creation.capsule(height=0.1, radius=0.02)
    t = regions.normalised_coordinates(mesh.vertices, mesh.faces)
    mask = t[:, 0] > 0.7
    out = regions.plot_region("025_mug", mesh.vertices, mesh.faces, mask, tmp_path / "x.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(MeshError, match="mask has shape"):
        regions.plot_region("025_mug", mesh.vertices, mesh.faces, mask[:-1], tmp_path / "y.png")
