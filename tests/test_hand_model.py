"""The MANO layer: equations, gradients, approach vector, and the restricted loader."""

from __future__ import annotations

import io
import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp

torch = pytest.importorskip("torch")

from cograsp.datagen import hand_asset as ha  # noqa: E402
from cograsp.datagen.hand_model import (  # noqa: E402
    MANO_ENV,
    HandModel,
    axis_angle_to_matrix,
    load_mano_pickle,
    resolve_model_path,
)
from cograsp.errors import ConfigError, DataError  # noqa: E402

ATOL = 1e-9  # float64 comparisons


@pytest.fixture(scope="session")
def asset_path():
    return ha.ensure_asset()  # the session COGRASP_HOME (tests/conftest.py), built once


@pytest.fixture(scope="session")
def model64(asset_path):
    return HandModel.from_file(asset_path, dtype=torch.float64)


def _rot(axis, angle):
    return axis_angle_to_matrix(torch.tensor(axis, dtype=torch.float64) * angle)


def test_rodrigues_matches_scipy_and_is_smooth_at_zero():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    aa = rng.normal(size=(50, 3))
    aa[:5] *= 1e-6  # the small-angle branch
    ours = axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    assert np.allclose(ours, Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)
    x = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_matrix(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_zero_pose_and_shape_give_the_template(model64):
    out = model64.forward()
    assert torch.allclose(out.vertices[0], model64.v_template, atol=ATOL)
    # rest joints are the regressor applied to the template, keypoints append fingertips
    assert torch.allclose(out.joints[0], model64.J_regressor @ model64.v_template, atol=ATOL)
    assert torch.allclose(out.keypoints[0, 16:], model64.v_template[model64.fingertip_ids])
    assert out.keypoints.shape == (1, 21, 3) and out.joint_transforms.shape == (1, 16, 4, 4)


def test_global_orientation_rotates_about_the_root_joint(model64):
    rng = np.random.default_rng(2)
    pose = torch.as_tensor(model64.joint_limits.sample(rng, 2))
    betas = torch.as_tensor(rng.normal(size=(2, 10)))
    orient = torch.as_tensor(rng.normal(size=(2, 3)))
    transl = torch.as_tensor(rng.normal(size=(2, 3)) * 0.1)
    base = model64.forward(pose=pose, betas=betas)
    moved = model64.forward(pose=pose, betas=betas, global_orient=orient, transl=transl)
    root = model64.rest_joints(betas)[:, :1]
    rot = axis_angle_to_matrix(orient)
    expect = torch.einsum("bij,bvj->bvi", rot, base.vertices - root) + root + transl[:, None]
    assert torch.allclose(moved.vertices, expect, atol=1e-12)
    expect_j = torch.einsum("bij,bvj->bvi", rot, base.joints - root) + root + transl[:, None]
    assert torch.allclose(moved.joints, expect_j, atol=1e-12)


def test_posed_joints_follow_the_kinematic_chain(model64):
    """MANO's posed joints are G_j's translations: the rest joints carried along the chain
    (posed J_regressor @ vertices is *not* the posed joint in general, and we do not claim
    it); a vertex fully skinned to joint j moves rigidly with joint_transforms[j]."""
    rng = np.random.default_rng(3)
    pose = torch.as_tensor(model64.joint_limits.sample(rng, 3))
    betas = torch.as_tensor(rng.normal(size=(3, 10)))
    out = model64.forward(pose=pose, betas=betas)
    rest = model64.rest_joints(betas)
    rots = axis_angle_to_matrix(pose.reshape(3, 15, 3))
    for b in range(3):
        glob = [torch.eye(3, dtype=torch.float64)]
        pos = [rest[b, 0]]
        for j in range(1, 16):
            p = int(ha.PARENTS[j])
            pos.append(pos[p] + glob[p] @ (rest[b, j] - rest[b, p]))
            glob.append(glob[p] @ rots[b, j - 1])
        assert torch.allclose(out.joints[b], torch.stack(pos), atol=1e-12)
    # bone lengths are preserved by posing
    bones = rest[:, 1:] - rest[:, ha.PARENTS[1:]]
    posed = out.joints[:, 1:] - out.joints[:, ha.PARENTS[1:]]
    assert torch.allclose(bones.norm(dim=-1), posed.norm(dim=-1), atol=1e-12)
    # the documented meaning of joint_transforms: skinning is their weighted sum applied to
    # rest points relative to each rest joint (the asset's posedirs are zero)
    assert float(model64.posedirs.abs().max()) == 0.0
    v_shaped = model64.v_template + torch.einsum("vck,bk->bvc", model64.shapedirs, betas)
    tf = out.joint_transforms  # (B, 16, 4, 4)
    rel = v_shaped[:, :, None] - rest[:, None]  # (B, V, 16, 3)
    per_joint = torch.einsum("bjrc,bvjc->bvjr", tf[..., :3, :3], rel) + tf[:, None, :, :3, 3]
    lbs = torch.einsum("vj,bvjr->bvr", model64.weights, per_joint)
    assert torch.allclose(lbs, out.vertices, atol=1e-12)


def test_gradients_reach_every_parameter(asset_path):
    model = HandModel.from_file(asset_path)
    rng = np.random.default_rng(4)
    params = {
        "pose": torch.as_tensor(model.joint_limits.sample(rng, 2), dtype=torch.float32),
        "betas": torch.zeros(2, 10),
        "global_orient": torch.full((2, 3), 0.3),
        "transl": torch.zeros(2, 3),
    }
    for p in params.values():
        p.requires_grad_(True)
    out = model.forward(**params)
    target = torch.as_tensor(rng.normal(size=out.keypoints.shape), dtype=torch.float32)
    loss = ((out.keypoints - target) ** 2).sum() + ((out.vertices - 0.05) ** 2).sum()
    loss = (
        loss
        + model.approach(out.vertices).sum()
        + model.joint_limits.penalty(params["pose"] * 3).sum()
    )
    loss.backward()
    for name, p in params.items():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
        assert (p.grad.abs() > 0).float().mean() > 0.9, name


def test_pca_pose_space_and_hands_mean(asset_path):
    flat = HandModel.from_file(asset_path, dtype=torch.float64)
    meaned = HandModel.from_file(asset_path, dtype=torch.float64, flat_hand_mean=False)
    coeffs = torch.as_tensor(np.random.default_rng(5).normal(size=(2, 6)))
    aa = coeffs @ flat.hands_components[:6]
    a = flat.forward(pose=coeffs, pose_space="pca").vertices
    b = flat.forward(pose=aa).vertices
    assert torch.allclose(a, b, atol=1e-12)
    # without the flat-hand option a zero pose is hands_mean, the grasp-prototype mean
    zero = meaned.forward(pose=torch.zeros(1, 45)).vertices
    mean = flat.forward(pose=flat.hands_mean[None]).vertices
    assert torch.allclose(zero, mean, atol=1e-12)
    assert not torch.allclose(zero, flat.v_template[None], atol=1e-3)
    with pytest.raises(ConfigError, match="pose_space"):
        flat.forward(pose=coeffs, pose_space="euler")
    with pytest.raises(ConfigError, match="45"):
        flat.forward(pose=coeffs)


def test_approach_points_out_of_the_palm_and_flips_with_the_hand(model64):
    # the template's palm faces -z; any rotation of the hand rotates a_h with it
    out = model64.forward()
    a_h = model64.approach(out.vertices)[0]
    assert torch.rad2deg(torch.arccos(-a_h[2])) < 5.0
    rng = np.random.default_rng(6)
    for _ in range(3):
        orient = torch.as_tensor(rng.normal(size=(1, 3)))
        rot = axis_angle_to_matrix(orient)[0]
        moved = model64.approach(model64.forward(global_orient=orient).vertices)[0]
        assert torch.allclose(moved, rot @ a_h, atol=1e-9)
    # flip the hand palm-up: a_h flips to +z; the palm normal points at what lies below
    up = model64.approach(
        model64.forward(
            global_orient=torch.tensor([[np.pi, 0.0, 0.0]], dtype=torch.float64)
        ).vertices
    )
    assert torch.rad2deg(torch.arccos(up[0, 2])) < 5.0
    # palm-down over a plane: the palm side is the side nearer the plane
    v = out.vertices[0]
    centre = v[model64.faces[model64.palm_faces]].mean(dim=(0, 1))
    assert centre[2] < v[:, 2].mean()


def test_joint_limit_penalty_is_zero_inside_and_positive_outside(model64):
    lim = model64.joint_limits
    rng = np.random.default_rng(7)
    inside = lim.sample(rng, 5)
    assert lim.contains(inside).all()
    assert torch.allclose(lim.penalty(torch.as_tensor(inside)), torch.zeros(5, dtype=torch.float64))
    local = lim.to_local(inside)
    local[:, 4, 0] = lim.upper[4, 0] + 0.2  # middle PIP over-flexed by 0.2 rad
    outside = lim.from_local(local)
    assert not lim.contains(outside).any()
    assert torch.allclose(
        lim.penalty(torch.as_tensor(outside)),
        torch.full((5,), 0.04, dtype=torch.float64),
        atol=1e-12,
    )
    for name in ha.GRASP_TYPES:
        assert lim.contains(model64.grasp_pose(name)), name


def _official_structure_pickle(data: dict, path) -> None:
    """Write ``data`` as MANO's file does: protocol 2, shapedirs as a chumpy ``Ch`` whose
    value sits under 'x' in its state, J_regressor as scipy csc, no cograsp keys."""
    fake = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

        def __getstate__(self):
            return {"x": self.x, "_dirty_vars": set(), "_depends_on_deps": {}}

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    fake.Ch = Ch
    official = {
        k: v
        for k, v in data.items()
        if k not in ("palm_faces", "fingertip_ids", "hands_std", "cograsp_asset")
    }
    official["shapedirs"] = Ch(np.asarray(data["shapedirs"]))
    official["J_regressor"] = sp.csc_matrix(data["J_regressor"])
    sys.modules["chumpy"] = types.ModuleType("chumpy")
    sys.modules["chumpy.ch"] = fake
    try:
        with open(path, "wb") as fh:
            pickle.dump(official, fh, protocol=2)
    finally:
        del sys.modules["chumpy.ch"], sys.modules["chumpy"]


def test_official_structure_pickle_loads_like_the_asset(asset_path, model64, tmp_path):
    data = load_mano_pickle(asset_path)
    path = tmp_path / "MANO_RIGHT.pkl"
    _official_structure_pickle(data, path)
    assert b"chumpy.ch" in path.read_bytes()
    assert "chumpy" not in sys.modules
    other = HandModel.from_file(path, dtype=torch.float64)
    assert "chumpy" not in sys.modules
    assert other.is_official and not model64.is_official
    for name in (
        "v_template",
        "shapedirs",
        "posedirs",
        "J_regressor",
        "weights",
        "faces",
        "parents",
        "palm_faces",
        "fingertip_ids",
        "hands_components",
        "hands_mean",
    ):
        assert torch.equal(getattr(other, name), getattr(model64, name)), name
    assert np.array_equal(other.joint_limits.frames, model64.joint_limits.frames)
    rng = np.random.default_rng(8)
    pose = torch.as_tensor(model64.joint_limits.sample(rng, 2))
    assert torch.equal(other.forward(pose=pose).vertices, model64.forward(pose=pose).vertices)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_a_pickle_that_runs_code_is_refused(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(DataError, match=r"MANO_RIGHT\.pkl.*(posix|os)\.system"):
        load_mano_pickle(path)
    # any other global (here a builtin function) is refused as well
    buf = io.BytesIO()
    pickle.dump({"x": print}, buf, protocol=2)
    path.write_bytes(buf.getvalue())
    with pytest.raises(DataError, match=r"(__builtin__|builtins)\.print"):
        load_mano_pickle(path)


def test_missing_or_malformed_model_files_name_the_file(tmp_path, monkeypatch):
    missing = tmp_path / "nope.pkl"
    with pytest.raises(DataError, match="mano.is.tue.mpg.de"):
        HandModel.from_file(missing)
    monkeypatch.setenv(MANO_ENV, str(missing))
    with pytest.raises(DataError, match="nope.pkl"):
        resolve_model_path()
    monkeypatch.delenv(MANO_ENV)
    assert resolve_model_path() is None
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))}, protocol=2))
    with pytest.raises(DataError, match="missing"):
        load_mano_pickle(bad)


def test_default_uses_the_env_file_when_set(asset_path, tmp_path, monkeypatch):
    data = load_mano_pickle(asset_path)
    path = tmp_path / "MANO_RIGHT.pkl"
    _official_structure_pickle(data, path)
    monkeypatch.setenv(MANO_ENV, str(path))
    model = HandModel.default(cache_dir=tmp_path / "unused")
    assert model.source == path and model.is_official
    assert not (tmp_path / "unused").exists()


def _open_at_wrist(data: dict, extra_hole: bool = False) -> dict:
    """The asset's arrays with the faces of its proximal end (all vertices within 6 mm of the
    most proximal one along +x) removed, as MANO's surface is open at the wrist; with
    ``extra_hole`` one face at the index fingertip removed too."""
    v = np.asarray(data["v_template"])
    f = np.asarray(data["f"])
    drop = (v[f][:, :, 0] < v[:, 0].min() + 0.006).all(axis=1)
    if extra_hole:
        tip = int(np.asarray(data["fingertip_ids"])[1])
        drop |= np.arange(len(f)) == int(np.flatnonzero((f == tip).any(axis=1))[0])
    return {**data, "f": f[~drop]}


def test_wrist_opening_is_capped_to_a_watertight_surface(asset_path, model64, tmp_path):
    import trimesh

    # the asset is closed: no cap
    assert len(model64.wrist_loop) == 0 and torch.equal(model64.closed_faces, model64.faces)
    data = load_mano_pickle(asset_path)
    path = tmp_path / "MANO_RIGHT.pkl"
    _official_structure_pickle(_open_at_wrist(data), path)
    model = HandModel.from_file(path, dtype=torch.float64)
    open_mesh = trimesh.Trimesh(model.v_template.numpy(), model.faces.numpy(), process=False)
    assert not open_mesh.is_watertight
    loop = model.wrist_loop.numpy()
    assert len(loop) >= 6 and float(model.weights[loop, 0].mean()) > 0.5
    assert len(model.closed_faces) == len(model.faces) + len(loop)
    pose = torch.as_tensor(model.joint_limits.sample(np.random.default_rng(4), 2))
    v = model.closed_vertices(model.forward(pose=pose).vertices)
    assert v.shape == (2, model.n_vertices + 1, 3)
    np.testing.assert_allclose(v[:, -1].numpy(), v[:, loop].mean(dim=1).numpy())
    np.testing.assert_allclose(model.closed_vertices(v[:, :-1].numpy()), v.numpy())
    for b in range(2):
        mesh = trimesh.Trimesh(v[b].numpy(), model.closed_faces.numpy(), process=False)
        mesh.remove_unreferenced_vertices()
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_a_hand_with_a_hole_besides_the_wrist_is_refused(asset_path, tmp_path):
    from cograsp.errors import MeshError

    data = load_mano_pickle(asset_path)
    path = tmp_path / "holed.pkl"
    _official_structure_pickle(_open_at_wrist(data, extra_hole=True), path)
    with pytest.raises(MeshError, match=r"holed\.pkl: the hand surface cannot be closed: 1 "
                       r"hole\(s\) other than the wrist \(3 open edges: \d+-\d+, \d+-\d+, \d+-\d+\)"):
        HandModel.from_file(path)
    # a fingertip hole and a closed wrist: the one hole is not the wrist opening
    holed = _open_at_wrist(data, extra_hole=True)["f"]
    wrist = _open_at_wrist(data)["f"]
    keep = {tuple(t) for t in holed.tolist()}
    data["f"] = np.concatenate(
        [holed, [t for t in np.asarray(data["f"]).tolist() if tuple(t) not in keep
                 and tuple(t) not in {tuple(w) for w in wrist.tolist()}]]
    )
    _official_structure_pickle(data, path)
    with pytest.raises(MeshError, match=r"1 hole\(s\) other than the wrist \(3 open edges"):
        HandModel.from_file(path)
