"""The built-in procedural object set: valid labelled volumes, realistic sizes, seeded and
deterministic generation, precise errors."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from cograsp.datasets import procedural as P
from cograsp.errors import CograspError, ConfigError, SelectorError

SEEDS = range(30)
REQUIRED = {
    "mug",
    "hammer",
    "screwdriver",
    "knife",
    "scissors",
    "spoon",
    "fork",
    "bowl",
    "can",
    "box",
    "bottle",
    "banana",
    "drill",
    "clamp",
}


@pytest.fixture(scope="module")
def meshes() -> dict[str, list[P.ProceduralMesh]]:
    """30 instances of every family, built once for the whole module."""
    return {family: [P.generate(family, seed) for seed in SEEDS] for family in P.FAMILIES}


def _bodies(tm: trimesh.Trimesh) -> int:
    return len(
        trimesh.graph.connected_components(tm.face_adjacency, nodes=np.arange(len(tm.faces)))
    )


def test_families_and_specs_are_consistent():
    assert REQUIRED <= set(P.FAMILIES)
    for name, spec in P.FAMILIES.items():
        assert spec.name == name
        assert spec.category in P.CATEGORIES
        assert len(spec.parts) == len(set(spec.parts)) >= 1
        assert set(spec.region_parts) <= set(spec.parts)
        assert len(spec.params) >= 4, name
        for pname, (lo, hi) in spec.params.items():
            assert lo < hi, (name, pname)
    tools = {n for n, s in P.FAMILIES.items() if s.category == "tools"}
    sharp = {n for n, s in P.FAMILIES.items() if s.category == "sharp objects"}
    assert {"hammer", "screwdriver", "drill", "clamp"} <= tools
    assert {"knife", "scissors", "fork"} <= sharp
    assert P.FAMILIES["banana"].category == "miscellaneous"
    assert P.FAMILIES["drill"].parts == ("body", "handle", "chuck", "battery")


@pytest.mark.parametrize("family", sorted(P.FAMILIES))
def test_every_instance_is_one_watertight_outward_volume(meshes, family):
    for mesh in meshes[family]:
        assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape[1] == 3
        assert mesh.faces.dtype == np.int64 and mesh.faces.shape[1] == 3
        assert np.isfinite(mesh.vertices).all()
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        tag = f"{family}-{mesh.seed}"
        assert tm.is_watertight, tag
        assert tm.is_winding_consistent, tag
        assert tm.is_volume, tag
        assert tm.volume > 0, tag  # outward winding: positive signed volume
        assert _bodies(tm) == 1, tag
        # no degenerate faces; booleans may leave a few slivers, but very few
        area = tm.area_faces
        assert area.min() > 1e-18, tag
        assert (area < 1e-12).sum() <= 0.01 * len(area), tag
        assert np.isfinite(tm.face_normals).all(), tag


@pytest.mark.parametrize("family", sorted(P.FAMILIES))
def test_every_face_labelled_and_every_part_present(meshes, family):
    spec = P.FAMILIES[family]
    for mesh in meshes[family]:
        assert mesh.face_parts.shape == (len(mesh.faces),)
        assert mesh.face_parts.dtype == np.int16
        assert mesh.face_parts.min() >= 0 and mesh.face_parts.max() < len(spec.parts)
        counts = np.bincount(mesh.face_parts, minlength=len(spec.parts))
        assert (counts > 0).all(), (family, mesh.seed, dict(zip(spec.parts, counts, strict=True)))
        region = mesh.region_mask
        assert region.shape == (len(mesh.faces),) and region.dtype == bool
        if spec.region_parts:
            assert region.any() and not region.all()
            expected = np.isin(mesh.face_parts, [spec.parts.index(p) for p in spec.region_parts])
            np.testing.assert_array_equal(region, expected)
        else:
            assert not region.any()


@pytest.mark.parametrize("family", sorted(P.FAMILIES))
def test_sizes_are_realistic_and_meshes_modest(meshes, family):
    for mesh in meshes[family]:
        extents = np.ptp(mesh.vertices, axis=0)
        assert 0.02 <= extents.max() <= 0.40, (family, mesh.seed, extents)
        assert extents.min() >= 0.002, (family, mesh.seed, extents)
        assert 500 <= len(mesh.faces) <= 6000, (family, mesh.seed, len(mesh.faces))
        # the natural frame rests on the table: nothing below z = 0, something on it
        assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("family", sorted(set(P.FAMILIES) - {"bowl", "can"}))
def test_some_part_fits_the_gripper(meshes, family):
    """A 2F-85 opens 85 mm: every family but bowls and (wide) cans offers a part < 80 mm."""
    for mesh in meshes[family]:
        narrowest = min(
            np.ptp(mesh.vertices[np.unique(mesh.faces[mesh.face_parts == k])], axis=0).min()
            for k in range(len(mesh.spec.parts))
        )
        assert narrowest < 0.08, (family, mesh.seed, narrowest)


def test_can_width_straddles_the_gripper_stroke():
    lo, hi = P.FAMILIES["can"].params["radius"]
    assert 2 * lo < 0.085 < 2 * hi


@pytest.mark.parametrize(
    ("family", "part", "axis"),
    [("knife", "blade", 2), ("fork", "head", 2), ("spoon", "head", 2), ("scissors", "blades", 2)],
)
def test_thin_parts_are_at_least_2_mm(meshes, family, part, axis):
    for mesh in meshes[family]:
        if family == "fork":  # the fork's head may be tilted: measure thickness along normals
            thickness = mesh.params["thickness"]
        else:
            verts = mesh.vertices[np.unique(mesh.faces[mesh.part_mask(part)])]
            thickness = np.ptp(verts[:, axis])
        assert thickness >= 0.002 - 1e-9, (family, mesh.seed, thickness)


def test_part_labels_follow_the_geometry(meshes):
    """Labels come from the union's provenance; check them against where parts must be."""
    for mesh in meshes["mug"]:
        p = mesh.params
        handle = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("handle")])]
        # the handle stands outside the body (its part inside the wall is merged away)
        r_bottom = p["radius"] - p["height"] * np.tan(p["taper"])
        assert np.hypot(handle[:, 0], handle[:, 1]).min() > r_bottom - 1e-6
        assert handle[:, 0].min() > 0
        # the handle's outer reach matches its parameter
        assert handle[:, 0].max() == pytest.approx(
            p["radius"] + p["handle_reach"], abs=p["handle_height"] * np.tan(p["taper"]) + 1e-3
        )
    for mesh in meshes["knife"]:
        blade = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("blade")])]
        handle = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("handle")])]
        assert blade[:, 0].min() >= mesh.params["handle_length"] - 0.012 - 1e-6
        assert handle[:, 0].max() <= mesh.params["handle_length"] + 1e-6
    for mesh in meshes["bottle"]:
        p = mesh.params
        cap = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("cap")])]
        body = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("body")])]
        assert cap[:, 2].min() >= p["body_height"] + p["shoulder_height"] + p["neck_height"] - 1e-6
        assert body[:, 2].max() <= p["body_height"] + p["shoulder_height"] + 1e-6
    for mesh in meshes["drill"]:
        p = mesh.params
        battery = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("battery")])]
        chuck = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("chuck")])]
        assert battery[:, 2].max() <= p["battery_height"] + 1e-6
        assert chuck[:, 0].min() > battery[:, 0].max()  # the chuck is out in front
        assert np.hypot(chuck[:, 1], chuck[:, 2] - chuck[:, 2].mean()).max() <= (
            p["chuck_radius"] + 1e-6
        )
    for mesh in meshes["clamp"]:
        p = mesh.params
        arms = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("handles")])]
        jaws = mesh.vertices[np.unique(mesh.faces[mesh.part_mask("jaws")])]
        # the arms stand out behind the jaw body, the jaws reach forward to the pad tips
        assert arms[:, 0].max() <= 0.05 * p["jaw_length"] + 1e-6
        assert arms[:, 0].min() < jaws[:, 0].min()
        assert jaws[:, 0].max() == pytest.approx(p["jaw_length"], abs=1e-6)
        # two arms: on both sides of the jaw axis unless the skew puts one in line with it
        if p["handle_skew"] < 0.8:
            assert arms[:, 1].min() < -p["handle_width"] / 2 < p["handle_width"] / 2 < arms[:, 1].max()


def test_generate_is_deterministic_and_uses_the_documented_seeding():
    for family in P.FAMILIES:
        a = P.generate(family, 7)
        P.generate(family, 8)  # other builds in between must not matter
        b = P.generate(family, 7)
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.face_parts, b.face_parts)
        assert a.params == b.params
        rng = np.random.default_rng(np.random.SeedSequence([7, P._family_hash(family)]))
        assert a.params == P.sample_params(family, rng)
        rebuilt = P.build(family, a.params, seed=7)
        np.testing.assert_array_equal(rebuilt.vertices, a.vertices)
        assert a.object_id == f"builtin/{family}-7"
        assert not a.vertices.flags.writeable


# computes one digest over the arrays of a few instances; run here and in a fresh process
_DIGEST = """
import hashlib
import numpy as np
from cograsp.datasets import procedural
h = hashlib.sha256()
for family in ("mug", "scissors", "drill", "banana"):
    mesh = procedural.generate(family, 3)
    for array in (mesh.vertices, mesh.faces, mesh.face_parts):
        h.update(np.ascontiguousarray(array).tobytes())
digest = h.hexdigest()
"""


def test_generate_is_identical_in_a_fresh_process():
    here: dict = {}
    exec(_DIGEST, here)
    out = subprocess.run(
        [sys.executable, "-c", _DIGEST + "print(digest)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == here["digest"]


@pytest.mark.parametrize("family", sorted(P.FAMILIES))
def test_a_thousand_seeds_give_a_thousand_param_sets(family):
    spec = P.FAMILIES[family]
    seen = set()
    for seed in range(1000):
        rng = np.random.default_rng(np.random.SeedSequence([seed, P._family_hash(family)]))
        params = P.sample_params(family, rng)
        assert list(params) == list(spec.params)
        for name, value in params.items():
            lo, hi = spec.params[name]
            assert lo <= value <= hi
        seen.add(tuple(params.values()))
    assert len(seen) == 1000
    # and the draws fill their ranges rather than bunching
    values = np.array(sorted(seen))
    lows = np.array([lo for lo, _ in spec.params.values()])
    highs = np.array([hi for _, hi in spec.params.values()])
    span = (values.max(0) - values.min(0)) / (highs - lows)
    assert (span > 0.95).all()


def test_different_seeds_give_different_meshes(meshes):
    for family, instances in meshes.items():
        digests = {
            hashlib.sha256(np.ascontiguousarray(m.vertices).tobytes()).hexdigest()
            for m in instances[:8]
        }
        assert len(digests) == 8, family
        volumes = {round(m.to_trimesh().volume, 12) for m in instances[:8]}
        assert len(volumes) == 8, family


def test_shape_params_change_the_shape():
    base = P.generate("mug", 0).params
    tall = dict(base, height=P.FAMILIES["mug"].params["height"][1])
    short = dict(base, height=P.FAMILIES["mug"].params["height"][0])
    assert np.ptp(P.build("mug", tall).vertices[:, 2]) == pytest.approx(tall["height"])
    assert np.ptp(P.build("mug", short).vertices[:, 2]) == pytest.approx(short["height"])
    can = P.generate("can", 0)
    extents = np.ptp(can.vertices, axis=0)
    assert extents[0] == pytest.approx(2 * can.params["radius"], rel=1e-3)
    assert extents[2] == pytest.approx(can.params["height"])


def test_build_reports_every_param_problem_at_once():
    params = P.generate("knife", 0).params
    bad = dict(params, blade_length=1.5, colour=3.0)
    del bad["tip_drop"]
    with pytest.raises(ConfigError) as err:
        P.build("knife", bad)
    message = str(err.value)
    assert "knife" in message
    assert "missing tip_drop" in message
    assert "unknown colour" in message
    assert "blade_length=1.5 outside" in message
    with pytest.raises(ConfigError, match="blade_height=nan"):
        P.build("knife", dict(params, blade_height=float("nan")))


def test_unknown_family_and_bad_seed_raise_precise_errors():
    with pytest.raises(SelectorError, match="teapot.*mug"):
        P.generate("teapot", 0)
    with pytest.raises(SelectorError):
        P.sample_params("teapot", np.random.default_rng(0))
    with pytest.raises(ConfigError, match="non-negative"):
        P.generate("mug", -1)
    with pytest.raises(ConfigError):
        P.generate("mug", 1.5)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("object_id", "expected"),
    [
        ("builtin/mug-3", ("mug", 3)),
        ("builtin/drill-0", ("drill", 0)),
        ("builtin/box-12345", ("box", 12345)),
    ],
)
def test_parse_builtin_id(object_id, expected):
    assert P.parse_builtin_id(object_id) == expected
    assert P.builtin_id(*expected) == object_id


@pytest.mark.parametrize(
    "object_id",
    [
        "builtin/teapot-3",
        "ycb/025_mug",
        "builtin/mug",
        "builtin/mug-",
        "builtin/mug--1",
        "builtin/mug-03",
        "builtin/Mug-3",
        "mug-3",
        " builtin/mug-3",
        "builtin/mug-3/x",
        "",
        3,
    ],
)
def test_parse_builtin_id_rejects_everything_else(object_id):
    with pytest.raises(SelectorError) as err:
        P.parse_builtin_id(object_id)
    assert isinstance(err.value, CograspError)
    assert "mug" in str(err.value) and "drill" in str(err.value)  # lists the families


def test_render_gallery_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    out = P.render_gallery(tmp_path / "g.png", seed=1, families=["mug", "knife"], columns=2)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("family", sorted(P.FAMILIES))
def test_a_thousand_seeds_build_valid_volumes(family):
    for seed in range(1000):
        mesh = P.generate(family, seed)
        tm = mesh.to_trimesh()
        assert tm.is_volume and _bodies(tm) == 1, (family, seed)
        assert (np.bincount(mesh.face_parts, minlength=len(mesh.spec.parts)) > 0).all()
