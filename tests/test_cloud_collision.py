"""The gripper-vs-cloud collision check (cograsp.datagen.cloud_collision) against its exact
reference, and the thin-wall case that made it necessary."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cograsp.datagen.cloud_collision import CloudCollision, cloud_collision_free_ref
from cograsp.datagen.gripper import load_gripper
from cograsp.datagen.robot_grasps import sample_robot_grasps
from cograsp.errors import MeshError


@pytest.fixture(scope="module")
def robotiq():
    return load_gripper("robotiq_2f85")


def _cup(wall: float = 0.0035):
    """A 7 cm open cup with a ``wall`` thick side and a base, resting on the table (z = 0)."""
    outer = trimesh.creation.cylinder(radius=0.035, height=0.09, sections=48)
    inner = trimesh.creation.cylinder(radius=0.035 - wall, height=0.09, sections=48)
    inner.apply_translation([0, 0, 0.006])
    cup = outer.difference(inner)
    cup.apply_translation([0, 0, 0.045])
    return cup


LIFTED = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.2], [0, 0, 0, 1]])  # table out of reach


def test_the_fast_check_equals_the_exact_reference(robotiq):
    cup = _cup()
    rng = np.random.default_rng(0)
    points = cup.sample(300, seed=1)
    grasps = sample_robot_grasps(cup.vertices, cup.faces, LIFTED, robotiq, 8, rng, max_candidates=20000)
    assert len(grasps) == 8, grasps.message
    poses = np.concatenate([grasps.poses, grasps.poses])
    poses[8:, :3, 3] += rng.normal(0.0, 0.006, (8, 3))  # half of them shaken into the wall
    openings = np.concatenate([grasps.openings, grasps.openings])
    fast = CloudCollision(robotiq, points, 0.001).free(poses, openings)
    ref = cloud_collision_free_ref(robotiq, points, poses, openings, 0.001)
    assert fast.tolist() == ref.tolist()
    assert 0 < fast.sum() < len(fast)  # both outcomes occur


def test_the_link_order_changes_the_work_not_the_answer(robotiq):
    """LinkOrder: calls after the first test the links that hit most per unit of work first;
    every order gives the reference's answers. The same for the mesh-mode checker's point
    groups. Poses from the grasps of a cup, shaken into its wall."""
    from cograsp.datagen.gripper import LinkOrder
    from cograsp.datagen.robot_grasps import CollisionChecker
    from cograsp.datagen.sdf import VoxelSDF

    cup = _cup()
    rng = np.random.default_rng(4)
    points = cup.sample(400, seed=5)
    grasps = sample_robot_grasps(cup.vertices, cup.faces, LIFTED, robotiq, 8, rng, max_candidates=20000)
    assert len(grasps) == 8, grasps.message
    poses = np.repeat(grasps.poses, 3, axis=0)
    poses[:, :3, 3] += rng.normal(0.0, 0.005, (len(poses), 3))
    openings = np.repeat(grasps.openings, 3)
    ref = cloud_collision_free_ref(robotiq, points, poses, openings, 0.001)
    assert 0 < ref.sum() < len(ref)
    check = CloudCollision(robotiq, points, 0.001)
    n_links = len(check.links.fields)
    assert check.order.links().tolist() == list(range(n_links))  # first call: the gripper's order
    answers = [check.free(poses, openings)]
    assert check.order.tested.any() and check.order.work.sum() > 0
    rate = np.where(check.order.tested, check.order.hits / (check.order.work + 1), np.inf)
    order = check.order.links()
    assert (np.diff(rate[order]) <= 0).all()  # most hits per unit of work first
    answers.append(check.free(poses, openings))  # in the learned order
    for forced in (np.arange(n_links)[::-1], rng.permutation(n_links)):
        check.order.links = lambda forced=forced: forced
        answers.append(check.free(poses, openings))
    for a in answers:
        assert a.tolist() == ref.tolist()

    sdf = VoxelSDF.from_mesh(cup.vertices, cup.faces)
    mesh = [CollisionChecker(robotiq, sdf, LIFTED, 0.0, 0.001, 256, obstacles=points[:50] + 0.01)
            for _ in range(2)]
    n_groups = len(mesh[0].groups)
    mesh[1].object_order.links = lambda: np.arange(n_groups)[::-1]
    mesh[1].obstacle_order.links = lambda: np.arange(n_groups)[::-1]
    first = mesh[0].free(poses, openings)
    assert first.tolist() == mesh[1].free(poses, openings).tolist()
    assert first.tolist() == mesh[0].free(poses, openings).tolist()  # the learned order
    assert 0 < first.sum() < len(first)
    assert isinstance(mesh[0].object_order, LinkOrder) and mesh[0].object_order.tested.any()


def test_grasps_free_of_a_thin_walled_cup_are_free_of_its_cloud(robotiq):
    """The rim grasps of a 3.5 mm wall sampled at about 6 mm spacing: the cloud SDF's normal
    vote fails there (module docstring); the cloud check keeps what the mesh check keeps."""
    from cograsp.datagen.hand_grasps import cloud_sdf

    cup = _cup()
    points, faces = trimesh.sample.sample_surface_even(cup, 1024, seed=2)
    normals = cup.face_normals[faces]
    grasps = sample_robot_grasps(cup.vertices, cup.faces, LIFTED, robotiq, 40,
                                 np.random.default_rng(3), max_candidates=40000)
    assert len(grasps) >= 20, grasps.message
    free = CloudCollision(robotiq, points, 0.001).free(grasps.poses, grasps.openings)
    assert free.mean() >= 0.8, free.mean()
    field = cloud_sdf(points, normals)
    pool = robotiq.posed_points(grasps.poses, grasps.openings, 2048)
    sdf_free = (field.query(pool.reshape(-1, 3)).reshape(len(pool), -1) >= 0.001).all(axis=1)
    assert sdf_free.mean() <= 0.5 * free.mean()  # measured: 1.0 vs 0.025


def test_bad_clouds_are_refused(robotiq):
    with pytest.raises(MeshError, match="NaN"):
        CloudCollision(robotiq, np.array([[0.0, 0.0, np.nan]]), 0.001)
    with pytest.raises(MeshError, match="shape"):
        CloudCollision(robotiq, np.zeros((0, 3)), 0.001)


def test_link_fields_cache_on_disk_equals_the_built_fields(robotiq, tmp_path, monkeypatch):
    from cograsp.datagen import cloud_collision as cc

    monkeypatch.setenv("COGRASP_HOME", str(tmp_path))
    built = cc.build_link_fields(robotiq)
    path = cc.link_fields_path(robotiq)
    assert path.parent == tmp_path / "cache" and not path.exists()
    assert path.name.startswith("link_fields-robotiq_2f85-")

    def fresh():  # what a new process gets
        cc.link_fields.cache_clear()
        return cc.link_fields(robotiq.id)

    def same(a, b):
        assert len(a.fields) == len(b.fields) == len(robotiq.link_meshes)
        for fa, fb in zip(a.fields, b.fields, strict=True):
            np.testing.assert_array_equal(fa.grid, fb.grid)
            np.testing.assert_array_equal(fa.origin, fb.origin)
            assert fa.pitch == fb.pitch and fa.grid.dtype == np.float32
        np.testing.assert_array_equal(a.centres, b.centres)
        np.testing.assert_array_equal(a.radii, b.radii)

    stale = path.with_name(path.name[: path.name.rindex("-") + 1] + "0" * 16 + ".npz")
    other = path.with_name(path.name[: path.name.rindex("-") + 1] + "x-" + "0" * 16 + ".npz")
    path.parent.mkdir(parents=True)
    stale.write_bytes(b"fields of an older version")
    other.write_bytes(b"gripper robotiq_2f85-x's fields")
    try:
        same(fresh(), built)  # built and written; the older version's file removed
        assert path.is_file() and not list(path.parent.glob(".*.tmp"))
        assert not stale.exists() and other.exists()
        loaded = fresh()  # read back
        same(loaded, built)
        assert all(f.surface is None for f in loaded.fields)  # it came from the file
        # the collision check gives the same answers with the loaded fields
        pts = np.asarray(_cup().sample(1500, seed=2))
        rng = np.random.default_rng(3)
        poses = np.tile(np.eye(4), (40, 1, 1))
        poses[:, :3, 3] = rng.uniform(-0.08, 0.08, (40, 3))
        openings = np.full(40, 0.06)
        check = CloudCollision(robotiq, pts, 0.002)
        assert check.links is loaded
        monkeypatch.setattr(check, "links", built)
        want = check.free(poses, openings)
        monkeypatch.setattr(check, "links", loaded)
        np.testing.assert_array_equal(check.free(poses, openings), want)
        assert 0 < want.sum() < 40
        # a damaged file is rebuilt and replaced
        path.write_bytes(b"not an npz")
        same(fresh(), built)
        same(cc._read_link_fields(path, len(robotiq.link_meshes)), built)
        # a home it cannot write to: the fields in memory only
        path.unlink()
        monkeypatch.setenv("COGRASP_HOME", str(tmp_path / "ro"))
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro" / "cache").write_text("a file where the folder would go")
        same(fresh(), built)
    finally:
        cc.link_fields.cache_clear()
