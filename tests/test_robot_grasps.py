"""The antipodal robot grasp sampler, checked independently of its own code paths.

The checks use trimesh (closest points, exact containment on the repaired volume), fresh random
samples of the gripper's collision meshes and plain geometry, never the sampler's SDF or its
collision checker.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cograsp.datagen.gripper import load_gripper
from cograsp.datagen.robot_grasps import (
    DEFAULT_OBSTACLE_MARGIN_M,
    CollisionChecker,
    antipodal_angles,
    collision_free_ref,
    ferrari_canny_epsilon,
    ferrari_canny_epsilon_ref,
    obstacle_free_ref,
    poses_from_contacts,
    sample_robot_grasps,
)
from cograsp.datagen.sdf import VoxelSDF
from cograsp.errors import ConfigError

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"
MU = 0.5
SURFACE_TOL_M = 1e-4


def _resting(mesh: trimesh.Trimesh) -> np.ndarray:
    """world_from_object: the mesh as it is, lowest point on the table (z = 0)."""
    pose = np.eye(4)
    pose[2, 3] = -mesh.vertices[:, 2].min()
    return pose


def _ycb_volume(name: str) -> trimesh.Trimesh:
    path = YCB / name / "google_16k" / "textured.obj"
    if not path.is_file():
        pytest.skip(f"YCB mirror not found at {YCB}")
    from cograsp.datasets.mesh import load_mesh, repair_volume

    volume, _ = repair_volume(load_mesh(path))
    volume.apply_translation(-volume.center_mass)
    return volume


def _ycb_resting(volume: trimesh.Trimesh, index: int = 0) -> np.ndarray:
    from cograsp.datasets.preprocess import stable_poses

    poses, _ = stable_poses(volume)
    return poses[index]


def _inside(volume: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact containment by the generalised winding number (sum of the signed solid angles
    of all triangles, Van Oosterom-Strackee), for the points inside the volume's bounding box;
    independent of trimesh's ray tests, which take seconds per 500 points on a 16k scan."""
    lo, hi = volume.bounds
    out = np.zeros(len(points), bool)
    near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    tri = volume.triangles  # (F, 3, 3)
    for start in range(0, len(near), 64):
        idx = near[start : start + 64]
        r = tri[None] - points[idx, None, None]  # (p, F, 3, 3)
        n = np.linalg.norm(r, axis=3)
        det = np.einsum("pfi,pfi->pf", r[:, :, 0], np.cross(r[:, :, 1], r[:, :, 2]))
        dots = (
            n[..., 0] * n[..., 1] * n[..., 2]
            + np.einsum("pfi,pfi->pf", r[:, :, 0], r[:, :, 1]) * n[..., 2]
            + np.einsum("pfi,pfi->pf", r[:, :, 1], r[:, :, 2]) * n[..., 0]
            + np.einsum("pfi,pfi->pf", r[:, :, 2], r[:, :, 0]) * n[..., 1]
        )
        winding = (2 * np.arctan2(det, dots)).sum(axis=1) / (4 * np.pi)
        out[idx] = winding > 0.5
    return out


def check_grasps(
    r,
    volume: trimesh.Trimesh,
    world_from_object: np.ndarray,
    gripper,
    rng: np.random.Generator,
    n_check: int = 12,
    n_points: int = 400,
) -> None:
    """Every invariant of a kept grasp, computed without the sampler's code."""
    assert volume.is_volume  # the winding-number containment needs a closed volume
    m = len(r)
    assert r.poses.shape == (m, 4, 4) and r.contacts.shape == (m, 2, 3)
    for name in ("openings", "widths", "contact_offsets", "antipodal_angle", "epsilon", "quality"):
        assert getattr(r, name).shape == (m,), name
    rot = r.poses[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    np.testing.assert_allclose(
        np.einsum("mji,mjk->mik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9
    )
    np.testing.assert_array_equal(r.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (m, 4)))
    # contacts on the surface of the volume
    _, dist, _ = trimesh.proximity.closest_point(volume, r.contacts.reshape(-1, 3))
    assert dist.max() < SURFACE_TOL_M
    # normals within the friction cone about the contact axis
    axis = r.contacts[:, 1] - r.contacts[:, 0]
    width = np.linalg.norm(axis, axis=1)
    axis /= width[:, None]
    cone = math.cos(math.atan(MU)) - 1e-9
    assert np.all(np.einsum("ij,ij->i", -r.contact_normals[:, 0], axis) >= cone)
    assert np.all(np.einsum("ij,ij->i", r.contact_normals[:, 1], axis) >= cone)
    assert np.all(r.antipodal_angle <= math.atan(MU) + 1e-9)
    # the closing axis b is the contact axis; opening within the stroke and wider than the object
    np.testing.assert_allclose(r.poses[:, :3, 0], axis, atol=1e-9)
    np.testing.assert_allclose(r.widths, width, atol=1e-12)
    assert np.all(r.openings <= gripper.stroke_m + 1e-12) and np.all(r.openings > r.widths)
    # the approach points at the object: the contact midpoint lies ahead of T along a
    mid = r.contacts.mean(axis=1)
    ahead = np.einsum("ij,ij->i", mid - r.poses[:, :3, 3], r.poses[:, :3, 2])
    assert np.all(ahead > 0.05)
    lateral = mid - r.poses[:, :3, 3] - ahead[:, None] * r.poses[:, :3, 2]
    assert np.abs(lateral).max() < 1e-4  # on the approach axis
    # quality fields
    assert np.all(r.epsilon >= 0) and np.all(np.isfinite(r.epsilon))
    np.testing.assert_array_equal(r.quality, r.epsilon)
    # gripper collision meshes at the grasp's opening: outside the volume, above the table
    for i in rng.choice(m, size=min(n_check, m), replace=False):
        meshes = gripper.meshes(r.openings[i])
        posed = trimesh.util.concatenate(meshes)
        posed.apply_transform(r.poses[i])
        pts, _ = trimesh.sample.sample_surface(posed, n_points, seed=int(rng.integers(1 << 31)))
        pts = np.concatenate([pts, posed.vertices])
        assert not _inside(volume, pts).any(), f"grasp {i} collides with the object"
        z = pts @ world_from_object[2, :3] + world_from_object[2, 3]
        assert z.min() >= 0.0, f"grasp {i} goes below the table"


@pytest.fixture(scope="module")
def robotiq():
    return load_gripper("robotiq_2f85")


@pytest.fixture(scope="module")
def box():
    mesh = trimesh.creation.box(extents=[0.05, 0.05, 0.10])
    return mesh, _resting(mesh)


@pytest.fixture(scope="module")
def box_grasps(box, robotiq):
    mesh, pose = box
    return sample_robot_grasps(
        mesh.vertices, mesh.faces, pose, robotiq, 60, np.random.default_rng(0)
    )


def test_box_grasps_hold_every_invariant(box, box_grasps, robotiq):
    mesh, pose = box
    r = box_grasps
    assert r.outcome == "ok" and len(r) == 60, r.message
    assert r.gripper_id == "robotiq_2f85" and r.source == "mesh"
    assert r.n_candidates >= r.n_checked >= len(r)
    check_grasps(r, mesh, pose, robotiq, np.random.default_rng(1))
    # a 5 cm box: every pair is 5 cm across (faces) or a diagonal within the cone
    assert np.all((r.widths > 0.0499) & (r.widths < 0.075))


def test_kept_grasps_are_diverse(box_grasps):
    r = box_grasps
    t = r.poses[:, :3, 3]
    d = np.linalg.norm(t[:, None] - t[None], axis=2) + np.eye(len(r))
    cos = (np.einsum("aij,bij->ab", r.poses[:, :3, :3], r.poses[:, :3, :3]) - 1) / 2
    angle = np.arccos(np.clip(cos, -1, 1)) + 10 * np.eye(len(r))
    flipped = r.poses[:, :3, :3] * np.array([-1, -1, 1])
    cos_f = (np.einsum("aij,bij->ab", r.poses[:, :3, :3], flipped) - 1) / 2
    angle = np.minimum(angle, np.arccos(np.clip(cos_f, -1, 1)) + 10 * np.eye(len(r)))
    duplicate = (d < r.params["dedup_translation_m"]) & (angle < r.params["dedup_rotation_rad"])
    assert not duplicate.any()
    # grasps on all four side faces and from several approach directions
    assert len(np.unique(np.round(r.poses[:, :3, 0], 1), axis=0)) >= 4


def test_seeded_runs_are_equal(box, robotiq):
    mesh, pose = box
    runs = [
        sample_robot_grasps(mesh.vertices, mesh.faces, pose, robotiq, 20, np.random.default_rng(7))
        for _ in range(2)
    ]
    for name, value in runs[0].to_arrays().items():
        np.testing.assert_array_equal(value, runs[1].to_arrays()[name], err_msg=name)
    other = sample_robot_grasps(
        mesh.vertices, mesh.faces, pose, robotiq, 20, np.random.default_rng(8)
    )
    assert not np.array_equal(other.poses, runs[0].poses)


def test_wide_cylinder_gives_no_grasp_fits(robotiq):
    can = trimesh.creation.cylinder(radius=0.051, height=0.14, sections=64)
    r = sample_robot_grasps(
        can.vertices,
        can.faces,
        _resting(can),
        robotiq,
        10,
        np.random.default_rng(0),
        max_surface_points=4000,
    )
    assert r.outcome == "no_grasp_fits" and len(r) == 0
    assert r.poses.shape == (0, 4, 4) and r.epsilon.shape == (0,)
    assert r.message.startswith("no grasp fits") and "85 mm stroke" in r.message


def test_master_chef_can_gives_no_grasp_fits(robotiq):
    volume = _ycb_volume("002_master_chef_can")
    r = sample_robot_grasps(
        volume.vertices,
        volume.faces,
        _ycb_resting(volume),
        robotiq,
        50,
        np.random.default_rng(0),
        max_surface_points=12_000,
    )
    assert r.outcome == "no_grasp_fits" and len(r) == 0, r.message
    assert r.message.startswith("no grasp fits")


@pytest.mark.parametrize("name", ["032_knife", "037_scissors", "030_fork", "021_bleach_cleanser"])
def test_thin_and_large_ycb_objects_get_grasps(name, robotiq):
    volume = _ycb_volume(name)
    pose = _ycb_resting(volume)
    r = sample_robot_grasps(
        volume.vertices, volume.faces, pose, robotiq, 12, np.random.default_rng(0)
    )
    assert r.outcome == "ok", r.message
    check_grasps(r, volume, pose, robotiq, np.random.default_rng(2), n_check=4)


def test_cracker_box_on_its_side_gets_grasps_and_flat_gets_none(robotiq):
    volume = _ycb_volume("003_cracker_box")
    flat = _ycb_resting(volume, 0)
    # lying flat, 7.2 cm is vertical and the other sides (16 and 21 cm) exceed the stroke
    r = sample_robot_grasps(
        volume.vertices,
        volume.faces,
        flat,
        robotiq,
        10,
        np.random.default_rng(0),
        max_surface_points=3000,
    )
    assert r.outcome == "no_grasp_fits" and len(r) == 0
    # standing on a long side the 7.2 cm thickness is horizontal: it fits the 85 mm stroke
    side = np.eye(4)
    side[:3, :3] = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])[:3, :3]
    side[2, 3] = -(volume.vertices @ side[2, :3]).min()
    r = sample_robot_grasps(
        volume.vertices, volume.faces, side, robotiq, 12, np.random.default_rng(0)
    )
    assert r.outcome == "ok", r.message
    check_grasps(r, volume, side, robotiq, np.random.default_rng(3), n_check=4)


def test_second_gripper_from_a_small_description(box):
    franka = load_gripper("franka_hand_box")
    mesh = trimesh.creation.box(extents=[0.04, 0.04, 0.08])
    pose = _resting(mesh)
    r = sample_robot_grasps(mesh.vertices, mesh.faces, pose, franka, 30, np.random.default_rng(0))
    assert r.outcome == "ok" and r.gripper_id == "franka_hand_box", r.message
    assert np.all(r.openings <= 0.08 + 1e-12)
    check_grasps(r, mesh, pose, franka, np.random.default_rng(4))
    # the 5 cm box fits the 85 mm Robotiq but not the 80 mm box gripper with its margin
    # when turned onto its 7 cm diagonal only; a 7.5 cm box does not fit the 80 mm stroke
    wide = trimesh.creation.box(extents=[0.075, 0.075, 0.075])
    r = sample_robot_grasps(
        wide.vertices,
        wide.faces,
        _resting(wide),
        franka,
        5,
        np.random.default_rng(0),
        max_surface_points=2000,
    )
    assert r.outcome == "no_grasp_fits"


def test_contacts_from_a_point_cloud(box, robotiq):
    mesh, pose = box
    points, faces = trimesh.sample.sample_surface_even(mesh, 3000, seed=0)
    normals = mesh.face_normals[faces]
    r = sample_robot_grasps(
        mesh.vertices,
        mesh.faces,
        pose,
        robotiq,
        20,
        np.random.default_rng(0),
        points=points,
        normals=normals,
    )
    assert r.outcome == "ok" and r.source == "cloud", r.message
    # contacts are cloud points
    d = np.linalg.norm(r.contacts.reshape(-1, 1, 3) - points[None], axis=2).min(axis=1)
    assert d.max() < 1e-12
    check_grasps(r, mesh, pose, robotiq, np.random.default_rng(5), n_check=6)


def test_pad_centre_contacts_without_offsets(box, robotiq):
    mesh, pose = box
    r = sample_robot_grasps(
        mesh.vertices,
        mesh.faces,
        pose,
        robotiq,
        20,
        np.random.default_rng(0),
        max_contact_offset_m=0.0,
    )
    assert r.outcome == "ok"
    np.testing.assert_array_equal(r.contact_offsets, 0.0)
    ahead = np.einsum("ij,ij->i", r.contacts.mean(axis=1) - r.poses[:, :3, 3], r.poses[:, :3, 2])
    np.testing.assert_allclose(ahead, robotiq.depth(r.openings), atol=1e-9)


def test_ferrari_canny_golden_box():
    """Two antipodal soft-finger contacts on a box, epsilon by hand.

    Contacts ``c = (∓L, 0, 0)`` (a box 2L wide, centre at the origin), inward normals ``±x``,
    friction ``mu``, torsion coefficient ``gamma``, torques divided by ``L``, 4 cone edges along
    ``±y, ±z``. The 16 generators, in (f; tau / L):
    contact 1: ``(1, mu c, mu s; ±g, mu s, -mu c)``, contact 2: ``(-1, mu c, mu s; ±g, -mu s,
    mu c)`` with ``(c, s)`` in ``{(±1, 0), (0, ±1)}`` and ``g = gamma / L`` (``r x f`` with
    ``|r| = L``). The isometry ``P = (f_y - tau_z)/√2, Q = (f_y + tau_z)/√2`` (same for
    ``f_z, tau_y``) splits them: contact 1 ``(1, ±a, 0, 0, 0, ±g)``, ``(1, 0, 0, ±a, 0, ±g)``;
    contact 2 ``(-1, 0, ±a, 0, 0, ±g)``, ``(-1, 0, 0, 0, ±a, ±g)`` with ``a = √2 mu`` (axes
    ``f_x, P_y, Q_y, P_z, Q_z, tau_x``). The support function in direction ``u`` is
    ``g|u_5| + max(u_0 + a max(|u_1|, |u_3|), -u_0 + a max(|u_2|, |u_4|))``; its minimum on the
    unit sphere (epsilon) is at ``u_1 = u_3 = u_5 = 0``, ``u_2 = u_4 = m``, ``u_0 = a m / 2``,
    giving ``a / √(8 + a²) = mu / √(4 + mu²)``, or at ``u = e_5`` giving ``g``. So
    ``epsilon = min(g, mu / √(4 + mu²))``: 0.242536 for ``mu = 0.5``, ``g >= 0.25``.
    """
    half = 0.03
    contacts = np.array([[[-half, 0, 0], [half, 0, 0]]])
    normals = np.array([[[-1.0, 0, 0], [1.0, 0, 0]]])  # outward
    for g, expected in ((0.5, 0.5 / math.sqrt(4.25)), (0.1, 0.1)):
        eps = ferrari_canny_epsilon(contacts, normals, np.zeros(3), 0.5, g * half, half, 4)
        assert eps[0] == pytest.approx(expected, rel=1e-9)
    assert 0.5 / math.sqrt(4.25) == pytest.approx(0.242536, abs=1e-6)
    # off-centre contacts (torque about the centre) can only lower it
    shifted = contacts + np.array([0, 0.02, 0])
    assert ferrari_canny_epsilon(shifted, normals, np.zeros(3), 0.5, 0.015, half, 4)[0] < 0.242536
    # parallel contacts without friction have no force closure
    assert ferrari_canny_epsilon(contacts, normals, np.zeros(3), 1e-12, 0.0, half, 4)[
        0
    ] == pytest.approx(0.0, abs=1e-9)


def test_ferrari_canny_equals_reference():
    rng = np.random.default_rng(9)
    c = rng.normal(scale=0.03, size=(4, 2, 3))
    axis = c[:, 1] - c[:, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    n0 = -axis + 0.3 * rng.normal(size=(4, 3))
    n1 = axis + 0.3 * rng.normal(size=(4, 3))
    normals = np.stack([n0, n1], axis=1)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    fast = ferrari_canny_epsilon(c, normals, np.zeros(3), 0.5, 0.0017, 0.06, 4)
    slow = ferrari_canny_epsilon_ref(c, normals, np.zeros(3), 0.5, 0.0017, 0.06, 4)
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    assert (fast > 0).any() and (fast == 0).any()  # both regimes occur


def test_antipodal_angles_by_hand():
    contacts = np.array([[[0, 0, 0], [0.04, 0, 0]]], float)
    tilt = math.radians(20)
    normals = np.array([[[-1, 0, 0], [math.cos(tilt), math.sin(tilt), 0]]])
    assert antipodal_angles(contacts, normals)[0] == pytest.approx(tilt)


def _box_side_pairs(rng: np.random.Generator, n: int):
    """n contact pairs across the 5 cm box fixture's x faces and random approach angles."""
    z = rng.uniform(-0.04, 0.04, n)
    c1 = np.stack([np.full(n, -0.025), rng.uniform(-0.02, 0.02, n), z], axis=1)
    return c1, c1 + np.array([0.05, 0, 0]), rng.uniform(0, 2 * np.pi, (n, 1))


def test_collision_checker_equals_reference(box, robotiq):
    mesh, pose = box
    sdf = VoxelSDF.from_mesh(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(10)
    n = 40
    c1, c2, theta = _box_side_pairs(rng, n)
    openings = np.full(n, 0.06)
    poses = poses_from_contacts(robotiq, c1, c2, theta, openings)
    poses[:, :3, 3] += rng.normal(scale=0.01, size=(n, 3))  # some collide with the box
    checker = CollisionChecker(robotiq, sdf, pose, 0.002, 0.001, 1024)
    fast = checker.free(poses, openings)
    slow = collision_free_ref(robotiq, sdf, pose, poses, openings, 0.002, 0.001, 1024)
    np.testing.assert_array_equal(fast, slow)
    assert fast.any() and not fast.all()


def test_invalid_parameters_are_reported_together(box, robotiq):
    mesh, pose = box
    with pytest.raises(ConfigError) as info:
        sample_robot_grasps(
            mesh.vertices,
            mesh.faces,
            pose,
            robotiq,
            -1,
            np.random.default_rng(0),
            friction=0.0,
            n_approach=0,
        )
    text = str(info.value)
    assert "num" in text and "friction" in text and "n_approach" in text
    with pytest.raises(ConfigError, match="points and normals"):
        sample_robot_grasps(
            mesh.vertices,
            mesh.faces,
            pose,
            robotiq,
            1,
            np.random.default_rng(0),
            points=mesh.vertices,
        )


# -- cloud-only mode, obstacles and perception-fed stage runs ---------------------------------


def _box_sdf(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Exact signed distance (negative inside) to an origin-centred box of half-extents half."""
    q = np.abs(points) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _cylinder_sdf(points: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    """Exact signed distance to an origin-centred cylinder about z (the 48-gon trimesh builds
    is within 0.06 mm of it)."""
    q = np.stack(
        [np.linalg.norm(points[:, :2], axis=1) - radius, np.abs(points[:, 2]) - half_height], 1
    )
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_cloud_only_grasps_are_collision_free_against_the_true_shape(shape, robotiq):
    """No mesh: the collision field is estimated from the cloud (face normals as a perfect
    normal estimate). Measured (2026-12-18): every one of 40 grasps of the box and of the
    cylinder keeps its gripper points outside the true shape (closest 2.8 mm and 1.7 mm)."""
    if shape == "box":
        half = np.array([0.025, 0.025, 0.05])
        mesh = trimesh.creation.box(extents=2 * half)
    else:
        mesh = trimesh.creation.cylinder(radius=0.025, height=0.10, sections=48)
    pose = _resting(mesh)
    points, faces = trimesh.sample.sample_surface_even(mesh, 2000, seed=0)
    normals = mesh.face_normals[faces]
    r = sample_robot_grasps(
        None, None, pose, robotiq, 30, np.random.default_rng(0), points=points, normals=normals
    )
    assert r.outcome == "ok" and len(r) == 30, r.message
    assert r.source == "cloud" and r.params["collision"] == "cloud"
    # epsilon's torque reference: the cloud centroid and its farthest point
    centroid = points.mean(axis=0)
    expected = np.linalg.norm(points - centroid, axis=1).max()
    assert r.params["torque_length_m"] == pytest.approx(expected, rel=1e-12)
    # contacts are cloud points
    d = np.linalg.norm(r.contacts.reshape(-1, 1, 3) - points[None], axis=2).min(axis=1)
    assert d.max() < 1e-12
    # the true signed distance of every checked gripper point
    pts = robotiq.posed_points(r.poses, r.openings, r.params["collision_points"]).reshape(-1, 3)
    true = _box_sdf(pts, half) if shape == "box" else _cylinder_sdf(pts, 0.025, 0.05)
    closest = true.reshape(len(r), -1).min(axis=1)
    assert np.mean(closest >= -0.002) >= 0.95, np.sort(closest)[:5]
    z = pts @ pose[2, :3] + pose[2, 3]
    assert z.min() >= r.params["table_clearance_m"] - 1e-6  # the table needs no mesh
    check_grasps(r, mesh, pose, robotiq, np.random.default_rng(11), n_check=4)


def _wall(x: float, spacing: float = 0.0025):
    """Obstacle points on the plane x = const, y in [-0.08, 0.08], z in [-0.05, 0.15] (object
    frame of the box fixture, whose table is at z = -0.05): a neighbour standing beside it."""
    y = np.arange(-0.08, 0.08 + 1e-9, spacing)
    z = np.arange(-0.05, 0.15 + 1e-9, spacing)
    yy, zz = np.meshgrid(y, z, indexing="ij")
    pts = np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], axis=1)
    return pts, (y[0], z[0], spacing, len(y), len(z))


def _wall_distance(points: np.ndarray, x: float, grid) -> np.ndarray:
    """Distance of points (n, 3) to the nearest wall point, by the grid's arithmetic (the
    nearest point of a regular grid is the rounded, clipped index): no KD-tree."""
    y0, z0, spacing, ny, nz = grid
    iy = np.clip(np.round((points[:, 1] - y0) / spacing), 0, ny - 1)
    iz = np.clip(np.round((points[:, 2] - z0) / spacing), 0, nz - 1)
    nearest = np.stack([np.full(len(points), x), y0 + iy * spacing, z0 + iz * spacing], axis=1)
    return np.linalg.norm(points - nearest, axis=1)


def test_an_obstacle_wall_removes_the_grasps_that_pass_through_it(box, box_grasps, robotiq):
    mesh, pose = box
    x = 0.045  # 2 cm beside the box's +x face
    wall, grid = _wall(x)
    margin = DEFAULT_OBSTACLE_MARGIN_M
    n_points = box_grasps.params["collision_points"]

    def near_wall(r) -> np.ndarray:
        pts = robotiq.posed_points(r.poses, r.openings, n_points)  # (m, k, 3)
        d = _wall_distance(pts.reshape(-1, 3), x, grid).reshape(len(r), -1).min(axis=1)
        beyond = (pts[..., 0] > x).any(axis=1)  # through the wall (it spans the gripper's reach)
        return (d < margin) | beyond

    free = sample_robot_grasps(
        mesh.vertices, mesh.faces, pose, robotiq, 60, np.random.default_rng(0)
    )
    assert near_wall(free).sum() >= 5  # without obstacles, many grasps reach past x = 4.5 cm
    r = sample_robot_grasps(
        mesh.vertices, mesh.faces, pose, robotiq, 60, np.random.default_rng(0), obstacles=wall
    )
    assert r.outcome == "ok" and len(r) == 60, r.message
    assert not near_wall(r).any()
    assert r.params["obstacle_margin_m"] == margin and r.params["n_obstacle_points"] == len(wall)
    check_grasps(r, mesh, pose, robotiq, np.random.default_rng(12), n_check=4)


def test_far_or_no_obstacles_leave_mesh_mode_as_it_was(box, box_grasps, robotiq):
    mesh, pose = box
    assert box_grasps.params["collision"] == "mesh"
    far = np.random.default_rng(0).uniform(9.0, 10.0, (50, 3))
    for obstacles in (far, np.zeros((0, 3))):
        r = sample_robot_grasps(
            mesh.vertices,
            mesh.faces,
            pose,
            robotiq,
            60,
            np.random.default_rng(0),
            obstacles=obstacles,
        )
        for name, value in box_grasps.to_arrays().items():
            np.testing.assert_array_equal(r.to_arrays()[name], value, err_msg=name)


def test_obstacle_check_equals_the_brute_force_reference(box, robotiq):
    mesh, pose = box
    sdf = VoxelSDF.from_mesh(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(13)
    n = 40
    c1, c2, theta = _box_side_pairs(rng, n)
    openings = rng.uniform(0.055, 0.08, n)
    poses = poses_from_contacts(robotiq, c1, c2, theta, openings)
    poses[:, :3, 3] += rng.normal(scale=0.01, size=(n, 3))
    # a cluster of points beside the box: some grippers reach it, some do not
    obstacles = rng.normal(scale=0.015, size=(200, 3)) + np.array([0.0, 0.07, 0.02])
    margin = 0.004
    # obstacles alone (table and object never hit): the KD-tree path vs brute force
    only = CollisionChecker(
        robotiq, sdf, pose, -10.0, -10.0, 1024, obstacles=obstacles, obstacle_margin=margin
    )
    fast = only.free(poses, openings)
    slow = obstacle_free_ref(robotiq, obstacles, poses, openings, margin, 1024)
    np.testing.assert_array_equal(fast, slow)
    assert fast.any() and not fast.all()
    # the whole check with table, object and obstacles
    full = CollisionChecker(
        robotiq, sdf, pose, 0.002, 0.001, 1024, obstacles=obstacles, obstacle_margin=margin
    )
    ref = collision_free_ref(
        robotiq,
        sdf,
        pose,
        poses,
        openings,
        0.002,
        0.001,
        1024,
        obstacles=obstacles,
        obstacle_margin=margin,
    )
    np.testing.assert_array_equal(full.free(poses, openings), ref)
    assert (
        ref.sum()
        < (collision_free_ref(robotiq, sdf, pose, poses, openings, 0.002, 0.001, 1024)).sum()
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"obstacles": np.array([[0.0, 0.1, 0.0], [np.nan, 0.0, 0.0]])},
            r"1 of 2 obstacle points are not finite \(first: row 1\)",
        ),
        ({"obstacles": np.zeros((5, 2))}, r"obstacles must be \(K, 3\) points, got \(5, 2\)"),
        ({"obstacles": np.zeros(3)}, r"obstacles must be \(K, 3\) points, got \(3,\)"),
        ({"obstacle_margin_m": -0.001}, "obstacle_margin_m must be >= 0"),
    ],
)
def test_bad_obstacles_are_config_errors(box, robotiq, kwargs, message):
    mesh, pose = box
    with pytest.raises(ConfigError, match=message):
        sample_robot_grasps(
            mesh.vertices, mesh.faces, pose, robotiq, 1, np.random.default_rng(0), **kwargs
        )


def test_no_volume_needs_a_cloud(box, robotiq):
    mesh, pose = box
    with pytest.raises(ConfigError, match="without a volume .* give the cloud"):
        sample_robot_grasps(None, None, pose, robotiq, 1, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="both volume_vertices and volume_faces"):
        sample_robot_grasps(
            mesh.vertices,
            None,
            pose,
            robotiq,
            1,
            np.random.default_rng(0),
            points=mesh.vertices,
            normals=mesh.vertex_normals,
        )


@pytest.fixture(scope="module")
def rendered_run(tmp_path_factory):
    """A tiny run with one built-in object, its record and two rendered views (no grasps)."""
    from cograsp.config import build_config
    from cograsp.run import RunFolder
    from cograsp.stages import run_stages

    root = tmp_path_factory.mktemp("cloud_robot") / "run"
    cfg = build_config(preset="tiny", sets=["run.executor=serial"])
    summaries = run_stages(RunFolder(root), ["render"], ["builtin/screwdriver-0"], cfg)
    assert all(not s.failed for s in summaries)
    return root


@pytest.mark.parametrize("source", ["partial", "complete"])
def test_robot_grasps_command_from_the_cloud_alone(source, rendered_run, tmp_path):
    """robot.source partial / complete: the stage grasps from a cloud and collides against it,
    and robot.h5 says so. A single raw view sees one side of the object: no antipodal pair
    (measured on 12 views of the tiny built-ins), so partial records "no grasp fits"."""
    import h5py
    from typer.testing import CliRunner

    from cograsp.cli import app
    from cograsp.run import RunFolder
    from cograsp.store import validate_file

    run = tmp_path / "run"
    shutil.copytree(rendered_run, run)
    res = CliRunner().invoke(
        app,
        [
            "robot-grasps",
            "--run",
            str(run),
            "--objects",
            "builtin/screwdriver-0",
            "--preset",
            "tiny",
            "--executor",
            "serial",
            "--source",
            source,
            "--num",
            "4",
        ],
    )
    assert res.exit_code == 0, res.output
    folder = RunFolder(run)
    path = folder.path("builtin/screwdriver-0", "robot")
    assert validate_file(path) == []
    with h5py.File(path) as f:
        attrs = dict(f.attrs)
        m = len(f["poses"])
    assert (
        attrs["source"] == source and attrs["contacts"] == "cloud" and attrs["collision"] == "cloud"
    )
    assert json.loads(attrs["params"])["collision"] == "cloud"
    # partial reads the views and needs no completion; complete made one
    assert folder.path("builtin/screwdriver-0", "completion").is_file() == (source == "complete")
    if source == "complete":
        assert attrs["outcome"] == "ok" and m == 4, attrs["message"]
    else:
        assert attrs["outcome"] in ("ok", "shortfall", "no_grasp_fits")


def test_partial_source_reads_views_and_hashes_the_view_it_uses():
    import dataclasses

    from cograsp.config import build_config
    from cograsp.stages import STAGES, config_hash, upstream

    cfg = {
        s: build_config(preset="tiny", sets=[f"robot.source={s}"])
        for s in ("mesh", "complete", "partial")
    }
    assert upstream(["robot-grasps"], cfg["partial"]) == ["objects", "render", "robot-grasps"]
    assert upstream(["robot-grasps"], cfg["complete"]) == ["objects", "complete", "robot-grasps"]
    assert upstream(["robot-grasps"], cfg["mesh"]) == ["objects", "complete", "robot-grasps"]
    stage = STAGES["robot-grasps"]
    bare = dataclasses.replace(stage, fingerprint=None)
    for s in ("mesh", "complete"):  # their config hashes are what they were before partial
        assert config_hash(cfg[s], stage) == config_hash(cfg[s], bare)
    other_view = build_config(preset="tiny", sets=["robot.source=partial", "complete.view=1"])
    assert config_hash(other_view, stage) != config_hash(cfg["partial"], stage)


def test_cloud_exit_lookup_equals_the_direct_search():
    from cograsp.datagen.robot_grasps import _Cloud

    mesh = trimesh.creation.cylinder(radius=0.02, height=0.08, sections=32)
    points, faces = trimesh.sample.sample_surface_even(mesh, 1500, seed=4)
    cloud = _Cloud.of(points, mesh.face_normals[faces])
    idx = np.random.default_rng(5).integers(0, len(points), 300)
    fast = cloud.exit_points(idx, 0.09)
    ref = cloud.exit_points_ref(idx, 0.09)
    np.testing.assert_array_equal(fast[2], ref[2])
    assert fast[2].mean() > 0.9
    np.testing.assert_allclose(fast[0][fast[2]], ref[0][ref[2]])
