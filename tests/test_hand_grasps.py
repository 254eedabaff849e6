"""Hand grasp synthesis: fast kernels against their references, and the grasps themselves
checked independently of the optimiser (trimesh closest points on the repaired mesh and on
the region submesh, never the voxel SDF)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from cograsp.config import build_config
from cograsp.datagen.hand_grasps import (
    BETA_CLIP,
    CONTACT_DISTANCE_M,
    FC_LENGTH_M,
    PARITY_CELL_FRACTION,
    FastHand,
    HandGrasps,
    RayParity,
    Threads,
    _parity_near,
    _Surface,
    accepted_mask,
    cloud_sdf,
    cloud_signed_distance,
    field_normals,
    force_closure_energy,
    hand_capsules,
    hand_interior_radii,
    hand_point_ids,
    measure_hands,
    mesh_region_index,
    object_in_hand,
    object_in_hand_certified,
    object_in_hand_ref,
    object_samples,
    optimisation_ids,
    region_contact_share,
    sample_betas,
    synthesize_hand_grasps,
    trilinear_torch,
    trilinear_torch_ref,
    vertex_groups,
    with_object_in_hand,
)
from cograsp.datagen.hand_model import HandModel
from cograsp.datagen.sdf import VoxelSDF
from cograsp.errors import ConfigError
from cograsp.records import ObjectRecord

YCB_IDS = ["025_mug", "032_knife", "037_scissors", "043_phillips_screwdriver"]
BUILTIN = ["builtin/mug-0", "builtin/screwdriver-0"]
FAST = {"num": 6, "steps": 50, "batch": 16, "rounds": 4}
MUGS = ["builtin/mug-0", "ycb/025_mug"]  # regions (handles) that are < 25% of the surface


@pytest.fixture(scope="module")
def model() -> HandModel:
    return HandModel.default()


@pytest.fixture(scope="module")
def builtin_records() -> dict[str, ObjectRecord]:
    from cograsp.datasets.catalog import build_builtin

    cfg = build_config(preset="tiny")
    return {
        name: build_builtin(name, cfg) for name in BUILTIN + ["builtin/box-0", "builtin/knife-0"]
    }


@pytest.fixture(scope="module")
def ycb_records(tmp_path_factory, ycb_root) -> dict[str, ObjectRecord]:
    from cograsp.datasets.catalog import Catalog, import_ycb

    cat = Catalog(tmp_path_factory.mktemp("hand_grasps_ycb"))
    assert import_ycb(cat, ycb_root, build_config(preset="tiny"), ids=YCB_IDS) == {}
    return {f"ycb/{i}": ObjectRecord.from_arrays(*cat.load(f"ycb/{i}")) for i in YCB_IDS}


@pytest.fixture(scope="module")
def six(builtin_records, ycb_records) -> dict[str, ObjectRecord]:
    return {**{k: builtin_records[k] for k in BUILTIN}, **ycb_records}


def run(model, rec, seed=0, **kw) -> HandGrasps:
    opts = {**FAST, **kw}
    return synthesize_hand_grasps(
        model,
        rec.volume_vertices,
        rec.volume_faces,
        opts.pop("num"),
        np.random.default_rng(seed),
        render_vertices=rec.vertices,
        render_faces=rec.faces,
        region_mask=rec.region_mask,
        **opts,
    )


# --- independent measurements (trimesh, exact closest points) ------------------------------
def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (n,) of a closed mesh at points: 1 inside, 0 outside; the
    library's slow exact reference (:func:`cograsp.datagen.hand_grasps.winding_number`)."""
    from cograsp.datagen.hand_grasps import winding_number as reference

    return reference(mesh.vertices, mesh.faces, np.asarray(points, np.float64))


def exact_depth_mm(rec: ObjectRecord, vertices: np.ndarray) -> np.ndarray:
    """(n,) deepest vertex inside the repaired volume, mm: trimesh's exact closest point;
    inside by the closest face's normal where the closest point is inside that face, by the
    generalised winding number where it lies on an edge or a vertex (there the face normal
    can give the wrong side) more than 0.5 mm away (closer, the depth is below 0.5 mm either
    way)."""
    mesh = rec.volume
    flat = vertices.reshape(-1, 3).astype(np.float64)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, flat)
    against = np.einsum("nc,nc->n", flat - closest, mesh.face_normals[tri]) < 0
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
    on_edge = bary.min(axis=1) < 1e-6
    inside = against & ~on_edge
    unsure = against & on_edge & (dist >= 5e-4)
    inside[unsure] = winding_number(mesh, flat[unsure]) > 0.5
    return (np.where(inside, dist, 0.0).reshape(len(vertices), -1).max(axis=1)) * 1e3


def region_touching(rec: ObjectRecord, vertices: np.ndarray) -> np.ndarray:
    """(n,) hand vertices within 5 mm of the region faces (trimesh on the region submesh)."""
    sub = trimesh.Trimesh(rec.vertices, rec.faces[rec.region_mask], process=False)
    _, dist, _ = trimesh.proximity.closest_point(sub, vertices.reshape(-1, 3).astype(np.float64))
    return (dist <= 0.005).reshape(len(vertices), -1).sum(axis=1)


# --- kernels against references ------------------------------------------------------------
def test_trilinear_torch_equals_voxel_sdf(builtin_records):
    rec = builtin_records["builtin/mug-0"]
    sdf = VoxelSDF.from_mesh(rec.volume_vertices, rec.volume_faces)
    rng = np.random.default_rng(3)
    lo, hi = sdf.bounds
    pts = rng.uniform(lo - 0.03, hi + 0.03, size=(4000, 3))  # inside and outside the grid
    ref = sdf.query(pts)
    got = trilinear_torch(
        torch.as_tensor(sdf.grid),
        torch.as_tensor(sdf.origin),
        sdf.pitch,
        torch.as_tensor(pts, dtype=torch.float64),
    ).numpy()
    np.testing.assert_allclose(got, ref, atol=2e-5)
    # the gradient of the lookup is the interpolant's (inside the grid, away from cell faces)
    inner = rng.uniform(lo + 0.005, hi - 0.005, size=(300, 3))
    p = torch.as_tensor(inner, dtype=torch.float64).requires_grad_()
    (g,) = torch.autograd.grad(
        trilinear_torch(
            torch.as_tensor(sdf.grid, dtype=torch.float64),
            torch.as_tensor(sdf.origin),
            sdf.pitch,
            p,
        ).sum(),
        p,
    )
    np.testing.assert_allclose(g.numpy(), sdf.gradient(inner), atol=1e-3)


def test_trilinear_gradient_equals_autograd_reference(builtin_records):
    rec = builtin_records["builtin/knife-0"]
    sdf = VoxelSDF.from_mesh(rec.volume_vertices, rec.volume_faces)
    lo, hi = sdf.bounds
    pts = np.random.default_rng(4).uniform(lo - 0.02, hi + 0.02, size=(2000, 3))
    grid, origin = torch.as_tensor(sdf.grid, dtype=torch.float64), torch.as_tensor(sdf.origin)
    grads = []
    for fn in (trilinear_torch, trilinear_torch_ref):
        p = torch.as_tensor(pts).requires_grad_()
        value = fn(grid, origin, sdf.pitch, p)
        (g,) = torch.autograd.grad((value * torch.linspace(-1, 2, len(pts))).sum(), p)
        grads.append((value.detach().numpy(), g.numpy()))
    np.testing.assert_allclose(grads[0][0], grads[1][0], atol=1e-9)
    np.testing.assert_allclose(grads[0][1], grads[1][1], atol=1e-7)


def test_fast_hand_equals_forward(model):
    ids, cand, valid = optimisation_ids(model)
    assert np.all(np.diff(ids) > 0) and valid.any(axis=1).all()
    assert np.all(cand[valid] < len(ids))
    fast = FastHand(model, ids)
    rng = np.random.default_rng(1)
    pose = torch.as_tensor(model.joint_limits.sample(rng, 6), dtype=model.dtype)
    ref = model.forward(pose=pose).vertices[:, torch.as_tensor(ids)]
    torch.testing.assert_close(fast.vertices(pose), ref, atol=1e-6, rtol=0)
    betas = torch.as_tensor(sample_betas(rng, 6, model.n_betas, 1.0), dtype=model.dtype)
    out = model.forward(pose=pose, betas=betas)
    torch.testing.assert_close(
        fast.vertices(pose, betas), out.vertices[:, torch.as_tensor(ids)], atol=1e-6, rtol=0
    )
    _, rots, joints = fast.pose(pose, fast.shaped(betas))
    torch.testing.assert_close(joints, out.joints, atol=1e-6, rtol=0)
    torch.testing.assert_close(rots, out.joint_transforms[..., :3, :3], atol=1e-6, rtol=0)
    alone = fast.posed_joints(pose, fast.shaped(betas))  # the refresh step's: the same numbers
    assert torch.equal(alone[0], rots) and torch.equal(alone[1], joints)


def _posed_hands(model, n, rng, betas_scale=1.0):
    """(n, V', 3) closed hand surfaces at random poses within the limits and random betas,
    at zero global orientation and translation (float64 numpy)."""
    pose = torch.as_tensor(model.joint_limits.sample(rng, n), dtype=model.dtype)
    betas = torch.as_tensor(sample_betas(rng, n, model.n_betas, betas_scale), dtype=model.dtype)
    v = model.forward(pose=pose, betas=betas).vertices.double().numpy()
    return model.closed_vertices(v)


def test_hand_capsules_lie_inside_the_hand(model):
    joint, a, b, radius = hand_capsules(model)
    assert len(joint) == 20 and np.all(radius > 0.002)
    rng = np.random.default_rng(2)
    v = model.closed_vertices(model.v_template.double().numpy())
    pts = []
    for k in range(len(joint)):  # uniform in each capsule's cylinder and caps
        t = rng.random(300)
        d = rng.normal(size=(300, 3))
        d *= (radius[k] * rng.random(300) ** (1 / 3) / np.linalg.norm(d, axis=1))[:, None]
        pts.append(a[k] + t[:, None] * (b[k] - a[k]) + d)
    inside = RayParity(v, model.closed_faces.numpy()).contains(np.concatenate(pts))
    assert inside.mean() >= 0.999, inside.mean()


def test_interior_radii_bound_the_posed_hands(model):
    """Every point inside a posed, shaped hand (betas at the clip) lies within radii[i] of
    its nearest hand vertex i (the bound object_in_hand prefilters with)."""
    radii = hand_interior_radii(model)
    faces = model.closed_faces.numpy()
    rng = np.random.default_rng(3)
    hands = _posed_hands(model, 2, rng)
    extreme = model.forward(betas=torch.full((1, model.n_betas), BETA_CLIP, dtype=model.dtype))
    hands = np.concatenate([hands, model.closed_vertices(extreme.vertices.double().numpy())])
    for v in hands:
        lo, hi = v.min(axis=0), v.max(axis=0)
        grid = np.stack(
            np.meshgrid(*[np.arange(lo[k], hi[k], 0.002) + 3.1e-4 for k in range(3)],
                        indexing="ij"), axis=-1).reshape(-1, 3)
        inner = grid[RayParity(v, faces).contains(grid)]
        dist, nearest = cKDTree(v).query(inner)
        assert np.all(dist <= radii[nearest]), (dist / radii[nearest]).max()


def _hands_pushed_into(model, rec, n, rng, seed):
    """``n`` posed, shaped closed hands (:func:`_posed_hands`), each moved so that its palm
    centre sits on a random point (``seed``) of ``rec``'s surface."""
    hands = _posed_hands(model, n, rng)
    palm = model.faces[model.palm_faces].reshape(-1).numpy()
    targets = rec.volume.sample(n, seed=seed)
    return hands + (targets - hands[:, palm].mean(axis=1))[:, None]


def test_object_in_hand_equals_reference(model, builtin_records):
    """The fast object-in-hand depth (prefilter, batched ray parity, bounded exact distances)
    equals the slow one (winding number, trimesh closest point) on hands pushed into a mug."""
    rec = builtin_records["builtin/mug-0"]
    rng = np.random.default_rng(6)
    hands = _hands_pushed_into(model, rec, 6, rng, seed=6)
    samples = object_samples(rec.volume_vertices, rec.volume_faces, rng)[::4]  # ref is slow
    faces = model.closed_faces.numpy()
    fast = object_in_hand(hands, faces, samples, cKDTree(samples), hand_interior_radii(model))
    ref = object_in_hand_ref(hands, faces, samples)
    assert (ref[1] > 0).sum() >= 3, ref  # most hands hold part of the mug
    np.testing.assert_array_equal(fast[1], ref[1])
    # within 1 um: trimesh's closest point can miss the nearest triangle by a hair; ours
    # tests every triangle that the bound cannot exclude
    np.testing.assert_allclose(fast[0], ref[0], atol=1e-6)


@pytest.mark.parametrize("n_threads", [2, 3])
def test_object_in_hand_on_threads_gives_the_same_answers(model, builtin_records, n_threads):
    """The object-in-hand test in parts side by side (samples, rays and depths of whole hands
    per part): the same depths and counts, bit for bit, as on one thread, for hands that hold
    part of the mug and hands that hold none; the same for the exact acceptance measures."""
    rec = builtin_records["builtin/mug-0"]
    rng = np.random.default_rng(6)
    hands = _hands_pushed_into(model, rec, 7, rng, seed=6)
    hands[-1] += 0.5  # far away: no sample near it
    samples = object_samples(rec.volume_vertices, rec.volume_faces, rng)
    faces = model.closed_faces.numpy()
    radii = hand_interior_radii(model)
    one = object_in_hand(hands, faces, samples, cKDTree(samples), radii)
    threads = Threads(n_threads)
    try:
        many = object_in_hand(hands, faces, samples, cKDTree(samples), radii, threads=threads)
        assert (one[1] > 0).sum() >= 3 and one[1][-1] == 0, one  # both kinds of hand
        np.testing.assert_array_equal(many[0], one[0])
        np.testing.assert_array_equal(many[1], one[1])
        surface = _Surface(rec.volume_vertices, rec.volume_faces, samples=samples)
        posed = hands[:, : model.n_vertices]  # the open hand's vertices come first
        field = surface.signed(posed.reshape(-1, 3)).reshape(len(hands), -1)
        index = mesh_region_index(rec.vertices, rec.faces, rec.region_mask, 0.003)
        groups = vertex_groups(model)
        m1 = measure_hands(posed, field, surface, groups, index)
        m2 = measure_hands(posed, field, surface, groups, index, threads=threads)
        assert m1.inside.sum() > 0 and m1.region.sum() > 0
        for f in dataclasses.fields(m1):
            np.testing.assert_array_equal(getattr(m2, f.name), getattr(m1, f.name), err_msg=f.name)
    finally:
        threads.close()


def test_parity_near_meets_the_same_triangles_as_the_whole_batch(model):
    """object_in_hand's ray parity asks, per point, only the triangles of its own hand near
    that hand's points (``_parity_near``): the crossings along every axis equal the full
    batch's, bit for bit, for points inside, outside, on the far side and beyond a hand, a
    hand with no points, and no points at all."""
    rng = np.random.default_rng(11)
    faces = model.closed_faces.numpy()
    hands = _posed_hands(model, 4, rng)
    n, nv = hands.shape[:2]
    spread = float(np.ptp(hands.reshape(-1, 3), axis=0).max()) + 1.0
    offset = np.arange(n)[:, None] * spread * np.ones(3)
    all_v = (hands + offset[:, None]).reshape(-1, 3)
    all_f = (faces[None] + nv * np.arange(n)[:, None, None]).reshape(-1, 3)
    tri = hands[0][faces]
    parity = RayParity(all_v, all_f, cell=PARITY_CELL_FRACTION * float(
        np.median(np.ptp(tri, axis=1).max(axis=1))))
    pts, owner = [], []
    for h in range(3):  # hand 3 gets no points
        lo, hi = hands[h].min(axis=0), hands[h].max(axis=0)
        for k, (a, b) in enumerate([(lo, hi), (lo - 0.03, hi + 0.03), (hi, hi + 0.01)]):
            m = 400 if k < 2 else 50
            pts.append(a + rng.random((m, 3)) * (b - a) + offset[h])
            owner.append(np.full(m, h))
        # a small cluster: most of the hand's triangles are left out
        pts.append(hands[h][rng.integers(nv)] + offset[h] + rng.normal(0, 0.004, (30, 3)))
        owner.append(np.full(30, h))
    pts, owner = np.concatenate(pts), np.concatenate(owner)
    inside = parity.contains(pts)
    assert 0.05 < inside.mean() < 0.6, inside.mean()  # both outcomes, many of each
    for axis in range(3):
        full = parity._parity(pts, axis)
        np.testing.assert_array_equal(_parity_near(parity, len(faces), pts, owner, axis), full)
        one = owner == 1  # a subset of points (the y and z votes' case)
        np.testing.assert_array_equal(
            _parity_near(parity, len(faces), pts[one], owner[one], axis), full[one])
        assert len(_parity_near(parity, len(faces), pts[:0], owner[:0], axis)) == 0
        for i in np.flatnonzero(inside)[::40]:  # one point alone: its box is the point itself
            np.testing.assert_array_equal(
                _parity_near(parity, len(faces), pts[i : i + 1], owner[i : i + 1], axis),
                full[i : i + 1])


def _rod_through_the_palm(model):
    """The flat hand resting palm down 1 mm above a box (its thumb and palm reach lowest),
    its fingers 1 mm above a second box beyond the thumb's reach, and a 3 mm rod standing on
    the first box and passing up through the palm 15 mm proximal of the palm centre (so the
    palm centre is nearest the box below it): closed hand vertices, object vertices, faces."""
    v = model.closed_vertices(model.v_template.double().numpy())
    palm = model.faces[model.palm_faces].reshape(-1).numpy()
    thumb = vertex_groups(model) == 0
    lo, hi = v.min(axis=0), v.max(axis=0)
    top = lo[2] - 0.001
    box = trimesh.creation.box(bounds=[[lo[0] - 0.02, lo[1] - 0.02, top - 0.03],
                                       [hi[0] + 0.02, hi[1] + 0.02, top]])
    start = v[: model.n_vertices][thumb, 0].max() + 0.005  # fingers only beyond the thumb
    fingers = v[v[:, 0] > start]
    finger_top = fingers[:, 2].min() - 0.001
    pad = trimesh.creation.box(bounds=[[start, lo[1] - 0.02, finger_top - 0.005],
                                       [hi[0] + 0.01, hi[1] + 0.02, finger_top]])
    centre = v[palm].mean(axis=0)
    x, y = centre[0] - 0.015, centre[1]
    rod = trimesh.creation.cylinder(radius=0.003, segment=[[x, y, top + 5e-4],
                                                           [x, y, hi[2] + 0.03]])
    both = trimesh.util.concatenate([box, pad, rod])
    return v, np.asarray(both.vertices), np.asarray(both.faces)


def test_a_rod_through_the_palm_passes_one_way_and_fails_two_way(model):
    """The old one-way rule (hand vertices inside the object) accepts a hand pierced by a
    thin rod; the object-in-hand test rejects it, and the slow reference agrees."""
    hand, ov, of = _rod_through_the_palm(model)
    sdf = VoxelSDF.from_mesh(ov, of)
    surface = _Surface(ov, of, pitch=sdf.pitch, index=sdf.surface,
                       samples=object_samples(ov, of, np.random.default_rng(0)))
    verts = hand[None, : model.n_vertices]
    palm = model.faces[model.palm_faces].reshape(-1).numpy()
    approach = model.approach(torch.as_tensor(verts)).numpy()
    m = measure_hands(verts, sdf.query(verts), surface, vertex_groups(model), None,
                      palm_centres=verts[:, palm].mean(axis=1), approach=approach)
    assert m.penetration_mm[0] <= 5.0  # the rod is thinner than the allowed depth
    assert accepted_mask(m, model.n_vertices, 5.0, 3)[0]  # one way: accepted
    m = with_object_in_hand(m, hand[None], model.closed_faces.numpy(), hand_interior_radii(model),
                            surface)
    assert m.object_in_hand_mm[0] > 8.0, m.object_in_hand_mm  # half a palm deep
    assert not accepted_mask(m, model.n_vertices, 5.0, 3, 5.0)[0]  # two way: rejected
    rod_xy = hand[palm].mean(0)[:2] - [0.015, 0.0]
    near = surface.samples[np.linalg.norm(surface.samples[:, :2] - rod_xy, axis=1) < 0.004]
    ref = object_in_hand_ref(hand[None], model.closed_faces.numpy(), near)
    np.testing.assert_allclose(ref[0][0] * 1e3, m.object_in_hand_mm[0], atol=1e-6)


def _fine_samples_near(mesh, hand, spacing=3e-4, reach=0.03, seed=0):
    """Uniform samples, one per ``spacing`` squared, of the faces of ``mesh`` whose centroid
    lies within ``reach`` of a vertex of ``hand`` (every object point inside the hand lies
    within the hand's interior radii, under 2.7 cm, of a hand vertex)."""
    d, _ = cKDTree(hand).query(mesh.triangles_center)
    near = np.flatnonzero(d < reach)
    if len(near) == 0:
        return np.zeros((0, 3))
    sub = mesh.submesh([near], append=True)
    return sub.sample(max(100, int(sub.area / spacing**2)), seed=seed)


def _fine_depth(hand, faces, radii, mesh, seed=0):
    """Object-in-hand depth on 0.3 mm random samples near the hand (object_in_hand, tested
    equal to its winding-number reference): a lower bound of the true depth."""
    pts = _fine_samples_near(mesh, hand, seed=seed)
    if len(pts) == 0:
        return 0.0
    return float(object_in_hand(hand[None], faces, pts, cKDTree(pts), radii)[0][0])


def test_the_certified_check_is_sound_and_catches_what_the_samples_miss(model, builtin_records):
    """Hands pushed into a mug: at a limit below the depth that 0.3 mm samples find (a lower
    bound of the truth) every hand is rejected, with a witness deeper than the limit; at that
    depth plus 1 mm it is accepted, and its deepest exact depth never exceeds the truth's lower
    bound by more than the samples' gap. The rod through the palm with its surface samples
    removed: the samples see nothing inside the hand, the certified check finds the rod."""
    rec = builtin_records["builtin/mug-0"]
    rng = np.random.default_rng(6)
    hands = _hands_pushed_into(model, rec, 4, rng, seed=7)
    faces = model.closed_faces.numpy()
    radii = hand_interior_radii(model)
    fine = np.array([_fine_depth(hands[h], faces, radii, rec.volume, seed=h) for h in range(len(hands))])
    deep = np.flatnonzero(fine > 2e-3)
    assert len(deep) >= 2, fine
    for h in deep:
        ok, witness = object_in_hand_certified(hands[h : h + 1], faces, rec.volume_vertices,
                                               rec.volume_faces, radii, limit=fine[h] - 5e-4)
        assert not ok[0] and witness[0] > fine[h] - 5e-4, (h, fine[h], witness)
        ok, deepest = object_in_hand_certified(hands[h : h + 1], faces, rec.volume_vertices,
                                               rec.volume_faces, radii, limit=fine[h] + 1e-3)
        assert ok[0] and fine[h] - 1e-3 <= deepest[0] <= fine[h] + 1e-3, (h, fine[h], deepest)
    hand, ov, of = _rod_through_the_palm(model)
    closed = hand[None]
    boxes = np.flatnonzero(ov[of].mean(axis=1)[:, 2] < hand[:, 2].min())  # the two boxes' faces
    samples = object_samples(ov, of[boxes], np.random.default_rng(0))
    miss, _ = object_in_hand(closed, faces, samples, cKDTree(samples), radii)
    ok, witness = object_in_hand_certified(closed, faces, ov, of, radii, limit=5e-3)
    assert miss[0] == 0.0 and not ok[0] and witness[0] > 5e-3


def test_the_dense_check_accepts_no_hand_holding_the_mug_deeper_than_the_limit(model, builtin_records):
    """Synthesis with ``object_in_hand_check="dense"``: every accepted hand's object-in-hand
    depth on 0.3 mm random samples of the mug is within 5 mm; the params
    say which check ran; an unknown check is refused."""
    rec = builtin_records["builtin/mug-0"]
    hands = run(model, rec, seed=3, object_in_hand_check="dense")
    assert hands.n_accepted == FAST["num"], hands.message
    assert hands.params["object_in_hand_check"] == "dense"
    closed = model.closed_vertices(np.asarray(hands.vertices, np.float64))
    faces, radii = model.closed_faces.numpy(), hand_interior_radii(model)
    for h in range(len(closed)):
        assert _fine_depth(closed[h], faces, radii, rec.volume, seed=h) <= 5e-3, h
        assert hands.object_in_hand_mm[h] <= 5.0
    assert run(model, rec, seed=3).params["object_in_hand_check"] == "samples"
    with pytest.raises(ConfigError, match="object_in_hand_check"):
        run(model, rec, object_in_hand_check="exact")


def test_hand_point_ids(model):
    a, b = hand_point_ids(model, 256), hand_point_ids(model, 256)
    assert a.dtype == np.int64 and a.shape == (256,) and len(np.unique(a)) == 256
    np.testing.assert_array_equal(a, b)
    assert a.max() < model.n_vertices
    np.testing.assert_array_equal(hand_point_ids(model, 10**6), np.arange(model.n_vertices))
    # farthest-point spread: no two chosen vertices closer than a few mm
    v = model.v_template.numpy()[a]
    d = np.linalg.norm(v[:, None] - v[None], axis=2) + np.eye(len(a))
    assert d.min() > 0.004


@pytest.mark.parametrize("name", ["builtin/mug-0", "ycb/025_mug"])
def test_ray_parity_equals_winding_number(name, builtin_records, ycb_records):
    rec = {**builtin_records, **ycb_records}[name]
    mesh = rec.volume
    rng = np.random.default_rng(5)
    pts = mesh.sample(300, seed=5) + rng.normal(0, 0.003, (300, 3))
    got = RayParity(rec.volume_vertices, rec.volume_faces).contains(pts)
    np.testing.assert_array_equal(got, winding_number(mesh, pts) > 0.5)


def test_cloud_sdf_grid_equals_pointwise_estimate(builtin_records):
    rec = builtin_records["builtin/screwdriver-0"]
    pts, fid = trimesh.sample.sample_surface_even(rec.volume, 1500, seed=2)
    nrm = rec.volume.face_normals[fid]
    sdf = cloud_sdf(pts, nrm)
    idx = np.random.default_rng(0).integers(0, np.array(sdf.shape), size=(200, 3))
    np.testing.assert_allclose(
        sdf.grid[idx[:, 0], idx[:, 1], idx[:, 2]],
        cloud_signed_distance(pts, nrm, sdf.origin + idx * sdf.pitch),
        atol=1e-6,
    )
    # the sign agrees with the mesh away from the surface
    probe = np.random.default_rng(1).uniform(*rec.volume.bounds, size=(400, 3))
    _, dist, _ = trimesh.proximity.closest_point(rec.volume, probe)
    far = dist > 0.004
    est = sdf.query(probe[far])
    assert np.mean((est < 0) == rec.volume.contains(probe[far])) > 0.97


def _cloud_signed_distance_ref(points, normals, query, k):
    """cloud_signed_distance by brute force: every query against every point."""
    d = np.linalg.norm(query[:, None] - points[None], axis=2)
    near = np.argsort(d, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(d, near, axis=1)
    along = ((query[:, None] - points[near]) * normals[near]).sum(-1)
    sign = np.where((along / np.maximum(dist, 1e-6)).sum(1) < 0, -1.0, 1.0)
    nn = np.sort(np.linalg.norm(points[:, None] - points[None], axis=2), axis=1)[:, 1]
    near_plane = dist[:, 0] < 2.0 * np.median(nn)
    return sign * np.where(near_plane, np.abs(along[:, 0]), dist[:, 0])


def test_cloud_signed_distance_chunks_and_threads_change_nothing(builtin_records, monkeypatch):
    import cograsp.datagen.hand_grasps as hg

    rec = builtin_records["builtin/mug-0"]
    pts, fid = trimesh.sample.sample_surface_even(rec.volume, 400, seed=3)
    nrm = rec.volume.face_normals[fid]
    query = np.random.default_rng(4).uniform(rec.volume.bounds[0] - 0.02, rec.volume.bounds[1] + 0.02,
                                             size=(1000, 3))
    whole = cloud_signed_distance(pts, nrm, query, workers=1)  # one chunk, one thread
    np.testing.assert_allclose(whole, _cloud_signed_distance_ref(pts, nrm, query, hg.CLOUD_NEIGHBOURS),
                               rtol=0, atol=1e-12)
    monkeypatch.setattr(hg, "CLOUD_CHUNK", 97)  # 11 chunks, the last one short
    for workers in (1, 2, 3, -1):
        got = cloud_signed_distance(pts, nrm, query, workers=workers)
        assert got.dtype == np.float64 and got.shape == (1000,)
        np.testing.assert_array_equal(got, whole)  # bit for bit
    # the grid: 97-query chunks on two threads against one chunk on one thread
    monkeypatch.setattr(hg, "CLOUD_QUERY_WORKERS", 2)
    split = cloud_sdf(pts, nrm, pitch=0.004).grid
    monkeypatch.setattr(hg, "CLOUD_CHUNK", 1 << 30)
    monkeypatch.setattr(hg, "CLOUD_QUERY_WORKERS", 1)
    assert split.size > 97 * 10
    np.testing.assert_array_equal(split, cloud_sdf(pts, nrm, pitch=0.004).grid)


# --- the grasps ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(model, six):
    """Prior on for the six objects, off for the mugs (FAST settings)."""
    out = {(name, True): run(model, rec) for name, rec in six.items()}
    out.update({(name, False): run(model, six[name], prior=False) for name in MUGS})
    return out


def region_area_fraction(rec: ObjectRecord) -> float:
    area = rec.mesh.area_faces
    return float(area[rec.region_mask].sum() / area.sum())


def test_prior_puts_hands_on_the_region(runs, six):
    """>= 80% of hands touch the region with the prior on, on every object; with it off the
    rate drops by >= 25 points pooled over the mugs, whose handles are a small part of the
    surface. (The knife's, scissors' and screwdrivers' regions cover 50-86% of their surface
    and an 18 cm hand anywhere on them touches the region: the slow test and
    docs/hand_grasps.md compare those.)"""
    for name, rec in six.items():
        on = runs[(name, True)]
        assert on.outcome == "ok" and on.n_accepted == FAST["num"], (name, on.message)
        assert on.region_used and on.prior
        on_touch = region_touching(rec, on.vertices) >= 3
        assert on_touch.mean() >= 0.8, (name, on_touch.mean())
        # the synthesiser's own count agrees with the independent one
        np.testing.assert_array_equal(on.region_vertices >= 3, on_touch)
    on_rate = np.mean(
        [(region_touching(six[n], runs[(n, True)].vertices) >= 3).mean() for n in MUGS]
    )
    off = [runs[(n, False)] for n in MUGS]
    assert not any(h.region_used for h in off) and all(h.n_accepted > 0 for h in off)
    off_rate = np.mean(
        [(region_touching(six[n], h.vertices) >= 3).mean() for n, h in zip(MUGS, off, strict=True)]
    )
    assert off_rate <= on_rate - 0.25, (on_rate, off_rate)


def test_accepted_hands_are_valid(runs, six, model):
    for (name, _prior), hg in runs.items():
        if hg.n_accepted == 0:
            continue
        rec = six[name]
        n = hg.n_accepted
        assert hg.vertices.shape == (n, model.n_vertices, 3) and hg.vertices.dtype == np.float32
        assert hg.pose.shape == (n, 45) and hg.keypoints.shape == (n, 21, 3)
        assert np.all(np.diff(hg.energy) >= 0)
        depth = exact_depth_mm(rec, hg.vertices)
        assert depth.max() <= hg.params["max_penetration_mm"] + 0.05, (name, depth)
        np.testing.assert_allclose(hg.penetration_mm, np.maximum(depth, 0.5), atol=0.5)
        assert np.all(hg.contact_vertices >= hg.params["min_contacts"])
        assert model.joint_limits.contains(hg.pose.astype(np.float64), atol=1e-4).all()
        # a_h points from the palm towards the object
        palm = model.faces[model.palm_faces].reshape(-1).numpy()
        centre = hg.vertices[:, palm].mean(axis=1).astype(np.float64)
        nearest, _, _ = trimesh.proximity.closest_point(rec.volume, centre)
        assert np.all(np.einsum("nc,nc->n", hg.approach, nearest - centre) > 0), name


def test_mano_parameters_reproduce_the_vertices(runs, model):
    hg = runs[("ycb/025_mug", True)]
    out = model.forward(
        pose=torch.as_tensor(hg.pose),
        betas=torch.as_tensor(hg.betas),
        global_orient=torch.as_tensor(hg.global_orient),
        transl=torch.as_tensor(hg.transl),
    )
    np.testing.assert_allclose(out.vertices.numpy(), hg.vertices, atol=1e-5)
    np.testing.assert_allclose(out.keypoints.numpy(), hg.keypoints, atol=1e-5)
    np.testing.assert_allclose(model.approach(out.vertices).numpy(), hg.approach, atol=1e-5)


def test_seeded_runs_are_equal(model, builtin_records):
    rec = builtin_records["builtin/mug-0"]
    a = run(model, rec, seed=7, num=4, steps=40, batch=16, rounds=2)
    b = run(model, rec, seed=7, num=4, steps=40, batch=16, rounds=2)
    for field in (
        "pose",
        "global_orient",
        "transl",
        "vertices",
        "energy",
        "penetration_mm",
        "contact_vertices",
        "region_vertices",
    ):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.n_accepted == b.n_accepted and a.message == b.message


FIELDS = ("pose", "betas", "global_orient", "transl", "vertices", "energy", "penetration_mm",
          "object_in_hand_mm", "contact_vertices", "region_vertices")


@pytest.mark.parametrize("num", [1, 200])  # enough after the first batch / never enough
def test_batches_side_by_side_give_the_same_hands_and_draws(model, builtin_records, num):
    rec = builtin_records["builtin/mug-0"]
    got = {}
    for parallel in (1, 2):  # 2 of 3 batches at a time: the third is started when the first is taken
        rng = np.random.default_rng(3)
        hg = synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, num, rng, render_vertices=rec.vertices,
            render_faces=rec.faces, region_mask=rec.region_mask, steps=40, batch=8, rounds=3,
            parallel_rounds=parallel)
        got[parallel] = (hg, rng.random(4))  # what the caller draws next
    (one, after_one), (two, after_two) = got[1], got[2]
    # the first batch delivers the one hand; 200 are never delivered: all three batches run
    assert one.stats["n_tried"] == (8 if num == 1 else 24) and one.n_accepted >= 1
    for field in FIELDS:
        np.testing.assert_array_equal(getattr(two, field), getattr(one, field), err_msg=field)
    assert two.message == one.message and two.stats["n_tried"] == one.stats["n_tried"]
    np.testing.assert_array_equal(after_two, after_one)  # the batches drawn ahead were put back


@pytest.mark.parametrize("threads, parallel", [(2, 1), (3, 1), (2, 2)])
def test_batches_in_parts_give_the_same_hands_and_draws(model, builtin_records, threads, parallel):
    """Each batch optimised in parts side by side (``threads``; 8 hands in 3 parts is uneven),
    alone or with batches side by side, and measured in parts: the same hands as one thread
    up to rounding (parts of 4 or 3 hands round differently from 8), the same accepted hands,
    reasons and counts, and what the caller draws next bit for bit."""
    rec = builtin_records["builtin/mug-0"]
    got = {}
    for t, p in ((1, 1), (threads, parallel)):
        rng = np.random.default_rng(3)
        hg = synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, 200, rng, render_vertices=rec.vertices,
            render_faces=rec.faces, region_mask=rec.region_mask, steps=40, batch=8, rounds=3,
            parallel_rounds=p, threads=t)
        got[t, p] = (hg, rng.random(4))
    (one, after_one), (many, after_many) = got[1, 1], got[threads, parallel]
    assert one.n_accepted >= 2 and one.stats["n_tried"] == 24
    assert np.isfinite(one.object_in_hand_mm).all() and (one.object_in_hand_mm > 0).any()
    for field in FIELDS:  # metres, radians, mm, counts: rounding, not another optimum
        np.testing.assert_allclose(getattr(many, field), getattr(one, field), rtol=1e-4, atol=1e-4,
                                   err_msg=field)
    np.testing.assert_array_equal(many.contact_vertices, one.contact_vertices)
    assert many.message == one.message and many.stats["rejections"] == one.stats["rejections"]
    np.testing.assert_array_equal(after_many, after_one)


def test_batches_side_by_side_refuse_a_bad_count(model, builtin_records):
    rec = builtin_records["builtin/mug-0"]
    for name in ("parallel_rounds", "threads"):
        with pytest.raises(ConfigError, match=name):
            synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 2,
                                   np.random.default_rng(0), **{name: 0})


def test_keep_tests_accepted_hands_lowest_energy_first_until_num_pass(model, builtin_records):
    """``keep`` (the hold test of hands.keep_held): it sees only accepted hands, at most as many
    as are still missing, lowest energy first; the hands it passes are the ones delivered, and
    rounds go on until ``num`` pass. Here a stand-in fails every hand of its first call."""
    rec = builtin_records["builtin/screwdriver-0"]
    opts = dict(render_vertices=rec.vertices, render_faces=rec.faces, region_mask=rec.region_mask,
                steps=40, batch=8, rounds=3)
    calls, missing = [], []

    def keep(v):
        missing.append(3 - sum(int(c[1].sum()) for c in calls))
        verdict = np.full(len(v), len(calls) > 0)
        calls.append((v.copy(), verdict))
        return verdict

    hg = synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 3,
                                np.random.default_rng(3), keep=keep, **opts)
    # the same draws without keep, every accepted hand of the three rounds delivered
    ref = synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 200,
                                 np.random.default_rng(3), **opts)
    assert hg.outcome == "ok" and hg.n_accepted == 3 and len(calls) >= 2
    assert hg.stats["keep"]["tested"] == sum(len(c[0]) for c in calls) > 3
    assert hg.stats["keep"]["passed"] == 3 and "3 of the" in hg.message
    assert hg.stats["n_tried"] > 8  # the first round's passes were not enough: a second ran
    assert all(0 < len(c[0]) <= m for c, m in zip(calls, missing, strict=True))
    flat = ref.vertices.reshape(len(ref.vertices), -1)
    for v, _ in calls:  # accepted hands (bit for bit the reference's), lowest energy first
        rows = [int(np.flatnonzero((flat == h.reshape(-1)).all(axis=1))[0]) for h in v]
        assert np.all(np.diff(ref.energy[rows]) >= 0)
    passed = np.concatenate([v[ok] for v, ok in calls])
    np.testing.assert_array_equal(np.sort(hg.vertices.reshape(3, -1), axis=0),
                                  np.sort(passed.reshape(3, -1), axis=0))
    # never enough: every accepted hand tested, a shortfall that says so
    short = synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 3,
                                   np.random.default_rng(3), keep=lambda v: np.zeros(len(v), bool),
                                   **{**opts, "rounds": 2})
    assert short.outcome == "shortfall" and short.n_accepted == 0
    assert short.stats["keep"]["tested"] == short.stats["n_accepted_total"] > 0
    assert "only 0 of 3 hand grasps passed" in short.message and "passed the keep test" in short.message
    with pytest.raises(ConfigError, match="keep returned shape"):
        synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 3, np.random.default_rng(3),
                               keep=lambda v: np.ones(len(v) + 1, bool), **opts)


def test_cloud_only_mode(model, builtin_records):
    rec = builtin_records["builtin/screwdriver-0"]
    pts, fid = trimesh.sample.sample_surface_even(rec.volume, 1024, seed=4)
    hg = synthesize_hand_grasps(
        model,
        None,
        None,
        4,
        np.random.default_rng(2),
        points=pts,
        normals=rec.volume.face_normals[fid],
        steps=80,
        batch=32,
        rounds=3,
    )
    assert hg.n_accepted >= 1 and hg.params["source"] == "cloud" and not hg.region_used
    # measured against the true mesh: shallow, and touching it
    assert exact_depth_mm(rec, hg.vertices).max() <= hg.params["max_penetration_mm"] + 2.0
    _, dist, _ = trimesh.proximity.closest_point(
        rec.volume, hg.vertices.reshape(-1, 3).astype(float)
    )
    touching = (dist <= CONTACT_DISTANCE_M + 0.002).reshape(hg.n_accepted, -1).sum(axis=1)
    assert np.all(touching >= 3)


def test_no_region_and_shortfall(model, builtin_records):
    box = builtin_records["builtin/box-0"]
    assert not box.region_mask.any()
    hg = run(model, box, num=3, steps=40, batch=16, rounds=2)
    assert not hg.region_used and hg.prior and np.all(hg.region_vertices == 0)
    short = run(
        model,
        builtin_records["builtin/mug-0"],
        num=3,
        steps=5,
        batch=8,
        rounds=1,
        min_contacts=10**6,
    )
    assert short.outcome == "shortfall" and short.n_accepted == 0
    assert short.vertices.shape == (0, model.n_vertices, 3)
    assert "only 0 of 3" in short.message and "contacts 8" in short.message


def test_invalid_parameters_raise(model, builtin_records):
    rec = builtin_records["builtin/mug-0"]
    with pytest.raises(ConfigError, match="num must be >= 1"):
        run(model, rec, num=0)
    with pytest.raises(ConfigError, match="region_mask needs"):
        synthesize_hand_grasps(
            model,
            rec.volume_vertices,
            rec.volume_faces,
            2,
            np.random.default_rng(0),
            region_mask=rec.region_mask,
        )
    with pytest.raises(ConfigError, match="need a volume mesh or a cloud"):
        synthesize_hand_grasps(model, None, None, 2, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="off_region must be one of near, strict"):
        run(model, rec, off_region="far")


def test_strict_off_region_puts_the_mugs_contacts_on_the_handle(runs, model, six):
    """hands.off_region = "strict" penalises every hand vertex touching the object more than
    5 mm from the region, not only palmar contacts 10 mm from it: on the YCB mug, whose handle
    is 5 % of the surface, most of the contact moves onto the handle (measured at these
    settings: near 0.39, strict 0.79; builtin/mug-0 0.32 and 0.71, left to the benchmark for
    time), and the hands stay valid."""
    name = "ycb/025_mug"
    rec = six[name]
    near = runs[(name, True)]
    strict = run(model, rec, off_region="strict", rounds=8)
    assert strict.outcome == "ok", strict.message
    assert strict.params["off_region"] == "strict" and near.params["off_region"] == "near"
    args = (rec.vertices, rec.faces, rec.region_mask)
    share_near = region_contact_share(*args, near.vertices)
    share_strict = region_contact_share(*args, strict.vertices)
    assert share_strict >= 0.6 and share_strict >= share_near + 0.2, (share_near, share_strict)
    assert (region_touching(rec, strict.vertices) >= 3).mean() >= 0.8
    assert exact_depth_mm(rec, strict.vertices).max() <= 5.0 + 1e-6
    assert (strict.contact_vertices >= 3).all()


class _FCStub:
    """What force_closure_energy reads of a problem: candidate mask, group weights, the
    centre and a normal field (here radial about the origin: a sphere's, or a constant one)."""

    def __init__(self, weights, normal=None):
        self.group_w = torch.tensor(weights, dtype=torch.float64)
        self.cand_valid = torch.ones((len(weights), 2), dtype=torch.bool)
        self.centre = torch.zeros(3, dtype=torch.float64)
        self._normal = normal

    def normals(self, pts):
        if self._normal is None:
            return pts / pts.norm(dim=-1, keepdim=True)
        return self._normal(pts)


def _fc(stub, points, dist_mm):
    return float(force_closure_energy(stub, torch.tensor([points], dtype=torch.float64),
                                      torch.tensor([dist_mm], dtype=torch.float64))[0])


def test_force_closure_energy_on_hand_computed_contacts():
    """DexGraspNet's E_fc on contacts worked out by hand: |sum w n|^2 + |sum w x x n / L|^2,
    w the group weights normalised to sum 1, each group's contact its soft-min candidate."""
    r = 0.03
    far = 100.0  # mm: a candidate this much farther than its group's other one does not count
    # two equal groups at opposite poles of a sphere: the pushes cancel, no torque
    two = _FCStub([1.0, 1.0])
    assert _fc(two, [[[r, 0, 0], [0, r, 0]], [[-r, 0, 0], [0, 0, r]]],
               [[0.0, far], [0.0, far]]) == pytest.approx(0.0, abs=1e-12)
    # the soft-min picks the near candidate: with the first group's contact at (0, r, 0) the
    # normals are (0, 1, 0) and (-1, 0, 0): F = (-1/2, 1/2, 0), |F|^2 = 1/2 (radial: no torque)
    assert _fc(two, [[[r, 0, 0], [0, r, 0]], [[-r, 0, 0], [0, 0, r]]],
               [[far, 0.0], [0.0, far]]) == pytest.approx(0.5, abs=1e-9)
    # one group only (the other's weight 0): a unit push, |F|^2 = 1
    one = _FCStub([1.0, 0.0])
    assert _fc(one, [[[r, 0, 0]] * 2, [[0, r, 0]] * 2], [[0.0, 0.0], [0.0, 0.0]]) == pytest.approx(1.0)
    # a couple: +y at (L, 0, 0) and -y at (-L, 0, 0) cancel in force, torque 1/2 (0, 0, L) + 1/2
    # (0, 0, L) = (0, 0, L), over L: 1
    couple = _FCStub([2.0, 2.0], normal=lambda p: torch.stack(
        [torch.zeros_like(p[..., 0]), torch.sign(p[..., 0]), torch.zeros_like(p[..., 0])], dim=-1))
    L = FC_LENGTH_M
    assert _fc(couple, [[[L, 0, 0]] * 2, [[-L, 0, 0]] * 2], [[0.0, 0.0], [0.0, 0.0]]) == pytest.approx(1.0)


def test_field_normals_equal_interpolated_gradient_grids(builtin_records):
    """field_normals (gradients at the cell's nodes only) against its reference: the whole
    normalised np.gradient grids, interpolated by trilinear_torch per axis; and its autograd
    gradient against finite differences; on the mug's SDF, inside and outside the grid."""
    rec = builtin_records["builtin/mug-0"]
    sdf = VoxelSDF.from_mesh(rec.volume_vertices, rec.volume_faces)
    grid = torch.as_tensor(sdf.grid, dtype=torch.float64)
    origin = torch.as_tensor(sdf.origin, dtype=torch.float64)
    g = np.stack(np.gradient(np.asarray(sdf.grid, np.float64), sdf.pitch), axis=0)
    g /= np.maximum(np.linalg.norm(g, axis=0, keepdims=True), 1e-12)
    hi = sdf.origin + sdf.pitch * (np.array(sdf.grid.shape) - 1)
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(sdf.origin, hi, (400, 3)),
                          rng.uniform(sdf.origin - 0.01, hi + 0.01, (100, 3)),  # some outside
                          rec.volume_vertices[:100] + 1e-4])
    p = torch.as_tensor(pts)
    ref = torch.stack([trilinear_torch(torch.as_tensor(g[k]), origin, sdf.pitch,
                                       torch.minimum(torch.maximum(p, origin), torch.as_tensor(hi)))
                       for k in range(3)], dim=-1)
    ref = ref / ref.norm(dim=-1, keepdim=True)
    got = field_normals(grid, origin, sdf.pitch, p)
    assert torch.allclose(got, ref, atol=1e-9)
    assert torch.allclose(got.norm(dim=-1), torch.ones(len(p), dtype=torch.float64))
    # the gradient of a projection of the normal, against central finite differences
    q = torch.as_tensor(pts[:50] + 0.3 * sdf.pitch, dtype=torch.float64).requires_grad_()
    d = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    (auto,) = torch.autograd.grad((field_normals(grid, origin, sdf.pitch, q) @ d).sum(), q)
    eps = 1e-7
    for a in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[a] = eps
        num = ((field_normals(grid, origin, sdf.pitch, q.detach() + e) @ d)
               - (field_normals(grid, origin, sdf.pitch, q.detach() - e) @ d)) / (2 * eps)
        inside = ((q.detach() > origin + sdf.pitch) & (q.detach() < torch.as_tensor(hi) - sdf.pitch)).all(1)
        assert torch.allclose(auto[inside, a], num[inside], atol=1e-4, rtol=1e-4)


def test_force_closure_term_balances_the_contacts(model, builtin_records):
    """hands.force_closure on: the delivered hands' force-closure energy (measured either way,
    stats["force_closure_median"]) falls, recorded in params; a negative weight is refused."""
    rec = builtin_records["builtin/screwdriver-0"]
    off = run(model, rec)
    on = run(model, rec, force_closure=100.0)
    assert off.outcome == on.outcome == "ok", (off.message, on.message)
    assert "force_closure" not in off.params
    assert on.params["force_closure"] == {"weight": 100.0, "length_m": FC_LENGTH_M}
    e_off, e_on = off.stats["force_closure_median"], on.stats["force_closure_median"]
    assert e_on < 0.8 * e_off, (e_off, e_on)  # measured 0.24 -> 0.17 at these settings
    assert exact_depth_mm(rec, on.vertices).max() <= 5.0 + 1e-6
    with pytest.raises(ConfigError, match="force_closure must be a finite number >= 0"):
        run(model, rec, force_closure=-1.0)


def test_off_region_option_keeps_existing_hashes_and_marks_the_stages_that_read_it():
    """hands.off_region is left out of the section digest (opt(digest=False)): the default
    leaves every stage's hash as it was, and "strict" changes those that synthesise hands
    (hand-grasps, select, check-scenes) through their fingerprints, and no other."""
    from cograsp.config import build_config
    from cograsp.stages import STAGES, config_hash, load_stages

    load_stages()
    near = build_config(preset="tiny")
    strict = build_config(preset="tiny", sets=["hands.off_region=strict"])
    assert near.hash_of("hands") == strict.hash_of("hands")
    for name, stage in STAGES.items():
        changes = name in ("hand-grasps", "select", "check-scenes")
        assert (config_hash(near, stage) != config_hash(strict, stage)) == changes, name
    assert '"off_region": "strict"' in strict.section_json("hands")  # recorded in the files
    # hands.force_closure the same way: 0 (the default) keeps the hashes, a weight marks them
    fc = build_config(preset="tiny", sets=["hands.force_closure=100"])
    assert near.hash_of("hands") == fc.hash_of("hands")
    for name, stage in STAGES.items():
        changes = name in ("hand-grasps", "select", "check-scenes")
        assert (config_hash(near, stage) != config_hash(fc, stage)) == changes, name
    # hands.hold_friction (also out of the digest) matters only where a hold test runs
    rough = build_config(preset="tiny", sets=["hands.hold_friction=3"])
    tested = build_config(preset="tiny", sets=["hands.hold_test=true"])
    tested_rough = build_config(preset="tiny", sets=["hands.hold_test=true", "hands.hold_friction=3"])
    for name, stage in STAGES.items():
        assert config_hash(near, stage) == config_hash(rough, stage), name
        changes = name in ("hand-grasps", "select", "check-scenes")
        assert (config_hash(tested, stage) != config_hash(tested_rough, stage)) == changes, name
    # hands.keep_held (in the digest) is marked too: since it synthesises until num hands hold,
    # runs made when it only filtered the delivered hands are stale
    held = build_config(preset="tiny", sets=["hands.keep_held=true"])
    from cograsp.datagen.grasps import hands_fingerprint

    assert "keep_held=until_num" in hands_fingerprint(held) and hands_fingerprint(near) is None


@pytest.mark.slow
def test_twenty_hands_on_six_objects(model, six):
    on_rates, off_rates, minority, shares = [], [], [], []
    for name, rec in six.items():
        on = run(model, rec, num=20, steps=80, batch=64, rounds=4)
        off = run(model, rec, num=20, steps=80, batch=64, rounds=4, prior=False)
        assert on.outcome == "ok", (name, on.message)
        on_rates.append((region_touching(rec, on.vertices) >= 3).mean())
        off_rates.append(
            (region_touching(rec, off.vertices) >= 3).mean() if off.n_accepted else 0.0
        )
        assert on_rates[-1] >= 0.8, (name, on_rates[-1])
        assert exact_depth_mm(rec, on.vertices).max() <= 5.05
        minority.append(region_area_fraction(rec) < 0.25)
        args = (rec.vertices, rec.faces, rec.region_mask)
        shares.append((region_contact_share(*args, on.vertices),
                       region_contact_share(*args, off.vertices) if off.n_accepted else 0.0))
    on_rates, off_rates, minority = map(np.array, (on_rates, off_rates, minority))
    assert off_rates[minority].mean() <= on_rates[minority].mean() - 0.25
    assert off_rates.mean() <= on_rates.mean()
    # where the region is most of the surface nearly every hand touches it either way; the
    # share of the contact vertices on the region still drops without the prior (measured
    # quiet: mugs 0.19-0.27 -> 0.09-0.10, knife 0.82 -> 0.45, screwdrivers 0.99 -> 0.84-0.92;
    # scissors 0.94 -> 0.93, whose rings take most of a hand's contact wherever it holds)
    shares = np.array(shares)
    assert np.all(shares[:, 0] >= shares[:, 1] - 0.03), shares
    assert (shares[:, 0] - shares[:, 1]).mean() >= 0.1, shares


# --- hand shapes -----------------------------------------------------------------------------
def test_betas_are_drawn_as_documented():
    from scipy.stats import norm

    betas = sample_betas(np.random.default_rng(0), 40_000, 10, 1.0)
    assert np.abs(betas).max() <= BETA_CLIP and np.abs(betas).max() == BETA_CLIP
    # N(0, 1) clipped at +-2: variance = int_{-2}^{2} x^2 phi(x) dx + 2 * 4 * Phi(-2)
    x = np.linspace(-BETA_CLIP, BETA_CLIP, 200_001)
    var = np.trapezoid(x * x * norm.pdf(x), x) + 2 * BETA_CLIP**2 * norm.cdf(-BETA_CLIP)
    np.testing.assert_allclose(betas.std(axis=0), np.sqrt(var), atol=0.015)
    np.testing.assert_allclose(betas.mean(axis=0), 0.0, atol=0.02)
    half = sample_betas(np.random.default_rng(0), 40_000, 10, 0.5)
    np.testing.assert_allclose(half, 0.5 * betas)
    assert not sample_betas(np.random.default_rng(0), 5, 10, 0.0).any()


def _hand_lengths(model, betas: np.ndarray) -> np.ndarray:
    """(n,) wrist joint to middle fingertip, metres, of the rest hands with these betas."""
    out = model.forward(betas=torch.as_tensor(betas, dtype=model.dtype))
    kp = out.keypoints.double().numpy()
    return np.linalg.norm(kp[:, 18] - kp[:, 0], axis=1)  # 16 + TIP_ORDER.index("middle")


def test_hand_shapes_vary_and_not_at_scale_zero(runs, model, builtin_records):
    betas = np.concatenate([hg.betas for hg in runs.values()])
    assert len(betas) >= 40 and np.abs(betas).max() <= BETA_CLIP + 1e-6
    assert 0.6 <= betas.std() <= 1.1, betas.std()  # clipped N(0, 1): 0.88 before selection
    lengths = _hand_lengths(model, betas)
    # betas 0, 1, 3 (size, finger and palm length) move the length by ~10 mm per SD
    assert 0.004 <= lengths.std() <= 0.015, lengths.std()
    mean = run(model, builtin_records["builtin/knife-0"], num=3, steps=40, batch=16, rounds=2,
               betas_scale=0.0)
    assert mean.n_accepted >= 1 and not mean.betas.any()
    assert np.ptp(_hand_lengths(model, mean.betas)) == 0.0


# --- the region as points (cloud mode: what a robot that sees only a cloud has) -------------
def test_point_region_index_equals_brute_force():
    from cograsp.datagen.hand_grasps import PointRegionIndex, point_region_distance_ref

    rng = np.random.default_rng(5)
    region = rng.uniform(-0.05, 0.05, size=(300, 3))
    query = rng.uniform(-0.08, 0.08, size=(2000, 3))
    index = PointRegionIndex(region)
    d = np.linalg.norm(region[:, None] - region[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert index.radius == pytest.approx(0.5 * np.median(d.min(axis=1)))  # half the spacing
    for radius in (index.radius, 0.0):
        got = PointRegionIndex(region, radius).distance(query)
        np.testing.assert_allclose(got, point_region_distance_ref(region, radius, query), atol=1e-12)
    near, dist, _ = index.closest(query)
    np.testing.assert_allclose(dist, index.distance(query))
    # the nearest region point is the one the distance is measured to (0 inside its ball)
    np.testing.assert_allclose(
        np.maximum(np.linalg.norm(near - query, axis=1) - index.radius, 0.0), dist, atol=1e-12
    )
    assert np.all(dist >= 0) and np.any(dist == 0)


def test_region_points_and_region_mask_are_exclusive(model, builtin_records):
    rec = builtin_records["builtin/mug-0"]
    with pytest.raises(ConfigError, match="region_mask .* or region_points, not both"):
        synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, 2, np.random.default_rng(0),
            render_vertices=rec.vertices, render_faces=rec.faces, region_mask=rec.region_mask,
            region_points=rec.vertices[:10],
        )
    with pytest.raises(ConfigError, match=r"region_points must be \(R, 3\)"):
        synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, 2, np.random.default_rng(0),
            region_points=np.zeros((4, 2)),
        )


@pytest.fixture(scope="module")
def mug_cloud(builtin_records):
    """builtin/mug-0 as a cloud of 2048 surface points with normals, and the cloud points on
    its annotated region (the handle: 3 % of the surface) by nearest face."""
    from cograsp.datagen.hand_grasps import region_points_from_faces

    rec = builtin_records["builtin/mug-0"]
    pts, fid = trimesh.sample.sample_surface_even(rec.volume, 2048, seed=4)
    on = region_points_from_faces(rec.vertices, rec.faces, rec.region_mask, pts)
    return rec, pts, rec.volume.face_normals[fid], on


def test_region_points_steer_cloud_hands_onto_the_region(model, mug_cloud):
    """Cloud mode, no mesh: hands steered to the region points touch the region (exact share
    of their contact vertices on the annotated faces, region_contact_share) far more than
    hands with the prior off. Measured (seed 2, 6 hands, 60 steps): 0.17 vs 0.03."""
    rec, pts, nrm, on = mug_cloud
    assert 40 <= on.sum() <= 120  # the handle's share of an even cloud

    def cloud_hands(**kw):
        return synthesize_hand_grasps(
            model, None, None, 6, np.random.default_rng(2), points=pts, normals=nrm,
            region_points=pts[on], steps=60, batch=32, rounds=2, **kw,
        )

    on_hands, off_hands = cloud_hands(), cloud_hands(prior=False)
    assert on_hands.region_used and not off_hands.region_used
    assert on_hands.params["region_points"] == on.sum() and on_hands.params["source"] == "cloud"
    assert on_hands.n_accepted >= 4 and off_hands.n_accepted >= 4
    share_on = region_contact_share(rec.vertices, rec.faces, rec.region_mask, on_hands.vertices)
    share_off = region_contact_share(rec.vertices, rec.faces, rec.region_mask, off_hands.vertices)
    assert share_on >= 0.10 and share_on >= share_off + 0.05, (share_on, share_off)
    # the synthesiser's own count: hand vertices near the region points
    assert on_hands.region_vertices.mean() > off_hands.region_vertices.mean()


def test_hands_region_on_a_cloud(builtin_records, mug_cloud):
    """hands.source = complete: the region comes as cloud points; the annotation (an oracle)
    is carried from its faces to the cloud points within 5 mm of them; the prediction is
    region.h5's points at or above its threshold."""
    from cograsp.datagen.grasps import hands_region, predicted_region_points

    rec, pts, _, on = mug_cloud
    region, source = hands_region(rec, None, "auto", cloud=pts)
    assert source == "annotation" and np.array_equal(region, pts[on])
    # every transferred point lies within 5 mm of an annotated face, and most such points are on
    sub = trimesh.Trimesh(rec.vertices, rec.faces[rec.region_mask], process=False)
    _, dist, _ = trimesh.proximity.closest_point(sub, region)
    assert dist.max() <= 0.005
    _, dist_all, _ = trimesh.proximity.closest_point(sub, pts)
    assert on.sum() >= 0.8 * (dist_all <= 0.002).sum()
    prob = np.linspace(0.0, 1.0, len(pts))
    picked = predicted_region_points(prob, 0.9)
    region, source = hands_region(rec, None, "predicted", cloud=pts, predicted_points=picked)
    assert source == "predicted" and np.array_equal(region, pts[prob >= 0.9])
    # under MIN_REGION_SHARE of the points: no region, as for faces
    assert not predicted_region_points(prob, 0.995).any()
    assert hands_region(rec, None, "predicted", cloud=pts, predicted_points=picked & False) == (
        None, "none")
    box = builtin_records["builtin/box-0"]  # annotated "anywhere"
    assert hands_region(box, None, "auto", cloud=pts) == (None, "anywhere")
    # auto on an object nobody annotated: the predicted points
    unannotated = dataclasses.replace(rec, region_source="none")
    region, source = hands_region(unannotated, None, "auto", cloud=pts, predicted_points=picked)
    assert source == "predicted" and len(region) == picked.sum()


def test_hand_stage_on_the_completed_cloud(tmp_path):
    """hands.source = complete: the hand stage reads completion.h5 (its inputs in the
    manifest), makes the hands on that cloud alone, steered to region.h5's predicted points,
    and says so in hands.h5 (source, region_points, region_oracle); the file validates."""
    from cograsp.run import RunFolder
    from cograsp.stages import STAGES, load_stages, run_stages
    from cograsp.store import read_file, validate_file

    load_stages()
    cfg = build_config(preset="tiny", sets=[
        "hands.source=complete", "hands.region=predicted", "complete.n_points=2048",
        "hands.num=2", "hands.steps=40", "hands.batch=16", "hands.rounds=2"])
    assert "completion" in STAGES["hand-grasps"].reads_of(cfg)
    assert "completion" not in STAGES["hand-grasps"].reads_of(build_config(preset="tiny"))
    oid = "builtin/mug-0"
    run = RunFolder(tmp_path / "run")
    summaries = run_stages(run, ["hand-grasps"], [oid], cfg, executor="serial")
    assert all(not s.failed for s in summaries), [s.failed for s in summaries]
    run = RunFolder(run.root)
    path = run.path(oid, "hands")
    arrays, attrs = read_file(path, "hands")
    assert validate_file(path) == []
    assert attrs["source"] == "complete" and json.loads(attrs["params"])["source"] == "cloud"
    assert run.rel_path(oid, "completion") in run.files[run.rel_path(oid, "hands")].inputs
    region, region_attrs = read_file(run.path(oid, "region"), "region")
    cloud, _ = read_file(run.path(oid, "completion"), "completion")
    assert region["point_prob"].shape == (len(cloud["points"]),)
    n_pred = int((region["point_prob"] >= region_attrs["threshold"]).sum())
    if attrs["region_source"] == "predicted":
        assert attrs["region_points"] == n_pred > 0 and attrs["region_used"]
    else:
        assert attrs["region_source"] == "none" and attrs["region_points"] == 0
    assert not attrs["region_oracle"]
    assert len(arrays["vertices"]) == attrs["n_accepted"] >= 1
    # an object annotated "held anywhere" under hands.region auto: nothing steers, nothing breaks
    auto = build_config(base=cfg, sets=["hands.region=auto"])
    summaries = run_stages(run, ["hand-grasps"], ["builtin/box-0"], auto, executor="serial")
    assert all(not s.failed for s in summaries), [s.failed for s in summaries]
    _, box_attrs = read_file(RunFolder(run.root).path("builtin/box-0", "hands"), "hands")
    assert box_attrs["region_source"] == "anywhere" and box_attrs["region_points"] == 0
    # the hands CoGrasp selects against come from the same cloud, never the mesh
    from cograsp.datagen.hand_model import HandModel
    from cograsp.records import ObjectRecord
    from cograsp.training.stage import blind_hands

    rec = ObjectRecord.load(run.path(oid, "object"))
    for source, mode in (("complete", "cloud"), ("mesh", "mesh")):
        c = build_config(base=cfg, sets=[f"hands.source={source}"])
        made, steer = blind_hands(rec, c, lambda kind: read_file(run.path(oid, kind), kind), 2,
                                  np.random.default_rng(0), "predicted", HandModel.default())
        assert made.params["source"] == mode, made.params
        assert steer in ("predicted", "none")
