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
