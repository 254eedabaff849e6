"""`cograsp infer` inputs and geometry: loading depth, masks, intrinsics and transforms, one
error per bad input, the table fit and the object frame. The round trip on a rendered scene is
in test_pipeline.py (it reuses the tiny run)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from cograsp.datagen.camera import Intrinsics, backproject
from cograsp.errors import ConfigError, DataError
from cograsp.infer import (
    MAX_TILT_DEG,
    camera_from_object_frame,
    check_inputs,
    fit_table,
    infer,
    load_depth,
    load_intrinsics,
    load_mask,
    load_transform,
    object_mask,
)

INTR = {"fx": 100.0, "fy": 100.0, "cx": 39.5, "cy": 29.5, "width": 80, "height": 60}


def _intr() -> Intrinsics:
    return load_intrinsics(INTR)


def _look_down_frame(tilt_deg: float = 40.0, height: float = 0.5):
    """A depth image of a table (z = 0 in the base) with a 6 cm cube on it, seen by a camera
    ``height`` m above, tilted ``tilt_deg`` from straight down; returns depth, mask,
    camera_from_base."""
    from cograsp.datagen.camera import look_at

    t = np.radians(tilt_deg)
    eye = np.array([-height * np.tan(t), 0.0, height])
    world_from_camera = look_at(eye, np.zeros(3), up=(1.0, 0.0, 0.0) if tilt_deg == 0 else (0.0, 0.0, 1.0))
    camera_from_base = np.linalg.inv(world_from_camera)
    intr = _intr()
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    rays_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    r = world_from_camera[:3, :3]
    rays = rays_cam @ r.T  # world directions of rays with camera z = 1
    o = world_from_camera[:3, 3]
    depth = np.zeros((intr.height, intr.width))
    mask = np.zeros_like(depth, bool)
    # table z = 0: o_z + s * d_z = 0
    s_table = -o[2] / rays[..., 2]
    depth[s_table > 0] = s_table[s_table > 0]
    # the cube [-0.03, 0.03]^2 x [0, 0.06]: slab intersection
    lo, hi = np.array([-0.03, -0.03, 0.0]), np.array([0.03, 0.03, 0.06])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / rays, (hi - o) / rays
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (near <= far) & (near > 0)
    depth[hit] = near[hit]
    mask[hit] = True
    return depth, mask, camera_from_base


# -- loading ---------------------------------------------------------------------------------

def test_a_16_bit_png_in_mm_and_a_npy_in_metres_load_the_same(tmp_path):
    depth_mm = np.array([[0, 500, 1234], [65535, 7, 800]], np.uint16)
    Image.fromarray(depth_mm).save(tmp_path / "d.png")
    np.save(tmp_path / "d.npy", depth_mm / 1000.0)
    assert np.allclose(load_depth(tmp_path / "d.png"), depth_mm / 1000.0)
    assert np.allclose(load_depth(tmp_path / "d.npy"), depth_mm / 1000.0)


def test_depth_files_that_cannot_be_metres_are_refused(tmp_path):
    Image.fromarray(np.full((4, 4), 200, np.uint8)).save(tmp_path / "d8.png")
    with pytest.raises(DataError, match="16-bit"):
        load_depth(tmp_path / "d8.png")
    np.save(tmp_path / "int.npy", np.full((4, 4), 500, np.int32))
    with pytest.raises(DataError, match="ambiguous"):
        load_depth(tmp_path / "int.npy")
    with pytest.raises(DataError, match="not found"):
        load_depth(tmp_path / "missing.png")
    (tmp_path / "d.jpg").write_bytes(b"x")
    with pytest.raises(DataError, match="16-bit PNG"):
        load_depth(tmp_path / "d.jpg")


def test_masks_load_from_png_and_one_instance_is_chosen(tmp_path):
    ids = np.array([[0, 1, 1], [2, 2, 0]], np.uint16)
    Image.fromarray(ids).save(tmp_path / "m.png")
    mask = load_mask(tmp_path / "m.png")
    assert mask.tolist() == ids.tolist()
    assert object_mask(mask, 2).tolist() == (ids == 2).tolist()
    with pytest.raises(DataError, match="2 instance ids"):
        object_mask(mask, None)
    assert object_mask((ids == 1).astype(np.uint8), None).tolist() == (ids == 1).tolist()
    with pytest.raises(DataError, match=r"m.png: no pixel has instance id 9; its ids are 1, 2"):
        object_mask(mask, 9, where="m.png")
    assert not object_mask(np.zeros_like(mask), None).any()  # check_inputs says it is empty


def test_a_depth_png_holding_metres_is_refused(tmp_path):
    metres = np.array([[0, 1, 1], [1, 2, 0]], np.uint16)  # 1-2 m rounded, stored as "mm"
    Image.fromarray(metres).save(tmp_path / "d.png")
    with pytest.raises(DataError, match=r"d.png: the largest depth .* is 2 mm: a depth PNG holds millimetres"):
        load_depth(tmp_path / "d.png")
    Image.fromarray(metres * 600).save(tmp_path / "mm.png")
    assert load_depth(tmp_path / "mm.png").max() == pytest.approx(1.2)


def test_intrinsics_name_every_missing_key(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps({"fx": 1.0, "cx": 2.0}))
    with pytest.raises(ConfigError, match="missing fy, cy, width, height"):
        load_intrinsics(tmp_path / "k.json")
    with pytest.raises(ConfigError, match="width must be an integer"):
        load_intrinsics({**INTR, "width": 80.5})
    assert load_intrinsics(INTR).matrix()[0, 2] == 39.5


def test_transforms_must_be_rigid_and_in_metres(tmp_path):
    t = np.eye(4)
    t[:3, 3] = [0.1, 0.2, 0.9]
    (tmp_path / "t.json").write_text(json.dumps({"camera_from_base": t.tolist()}))
    assert np.allclose(load_transform(tmp_path / "t.json"), t)
    with pytest.raises(ConfigError, match="not a rigid transform"):
        load_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    mm = t.copy()
    mm[:3, 3] *= 1000
    with pytest.raises(ConfigError, match="millimetres"):
        load_transform(mm)


# -- one error per bad input -------------------------------------------------------------------

def test_each_bad_input_gets_its_own_error():
    depth, mask, _ = _look_down_frame()
    intr = _intr()
    check_inputs(depth, intr, mask)  # the good frame passes
    with pytest.raises(DataError, match="mask is 80 x 59 pixels but the depth is 80 x 60"):
        check_inputs(depth, intr, mask[:-1])
    with pytest.raises(DataError, match="intrinsics say 40 x 60"):
        check_inputs(depth, load_intrinsics({**INTR, "width": 40}), mask)
    with pytest.raises(DataError, match="mask is empty"):
        check_inputs(depth, intr, np.zeros_like(mask))
    with pytest.raises(DataError, match="millimetres"):
        check_inputs(depth * 1000.0, intr, mask)
    bad = depth.copy()
    bad[0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        check_inputs(bad, intr, mask)
    with pytest.raises(DataError, match="have depth"):
        check_inputs(np.where(mask, 0.0, depth), intr, mask)


def test_infer_refuses_missing_intrinsics_and_checkpoint(tmp_path):
    depth, mask, _ = _look_down_frame()
    with pytest.raises(ConfigError, match="intrinsics missing"):
        infer(depth, None, mask, checkpoint=tmp_path / "x.pt")
    with pytest.raises(DataError, match="checkpoint not found"):
        infer(depth, INTR, mask, checkpoint=tmp_path / "x.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="bad.pt: unreadable checkpoint") as err:  # before any step
        infer(depth, INTR, mask, checkpoint=tmp_path / "bad.pt", progress=lambda step: pytest.fail(step))
    assert "\n" not in str(err.value) and len(str(err.value)) < 400  # not torch's page of advice
    with pytest.raises(DataError, match=r"^frame.png \(mask m.png\): the object's mask is empty"):
        infer(depth, INTR, np.zeros_like(mask), checkpoint=tmp_path / "bad.pt", source="frame.png (mask m.png)")


# -- the table and the object frame -------------------------------------------------------------

@pytest.mark.parametrize("tilt", [0.0, 35.0, 60.0])
def test_the_table_is_found_and_the_object_frame_sits_on_it(tilt):
    depth, mask, camera_from_base = _look_down_frame(tilt)
    intr = _intr()
    scene = backproject(depth, ~mask, intr).astype(float)
    partial = backproject(depth, mask, intr).astype(float)
    up = camera_from_base[:3, 2]
    rng = np.random.default_rng(0)
    for hint in (None, up):
        table = fit_table(scene, rng, up_in_camera=hint)
        assert table is not None and table.method == "ransac"
        assert np.degrees(np.arccos(min(1.0, table.normal @ up))) < 0.5
        # the plane through the base origin: normal . p = offset
        assert abs(table.offset - up @ camera_from_base[:3, 3]) < 1e-3
        base_from_object = np.linalg.inv(camera_from_base) @ camera_from_object_frame(partial, table)
        assert np.allclose(base_from_object[:3, 2], [0, 0, 1], atol=1e-2)  # z up
        assert abs(base_from_object[2, 3]) < 1e-3  # origin on the table
        assert np.linalg.norm(base_from_object[:2, 3]) < 0.03  # under the seen part of the cube
        assert abs(base_from_object[2, 0]) < 1e-2  # x horizontal
        assert np.isclose(np.linalg.det(base_from_object[:3, :3]), 1.0)


def test_no_table_is_found_in_a_wall_seen_edge_on_when_up_is_known():
    rng = np.random.default_rng(1)
    # a vertical wall (normal along camera x) and the up axis along -y: no admissible plane
    wall = np.stack([np.zeros(2000), rng.uniform(-0.2, 0.2, 2000), rng.uniform(0.4, 0.8, 2000)], 1)
    assert fit_table(wall, rng, up_in_camera=np.array([0.0, -1.0, 0.0])) is None
    assert fit_table(wall, rng) is not None  # without a hint the wall is the plane
    assert MAX_TILT_DEG < 90


def test_the_command_refuses_a_file_for_out_and_bad_counts_before_any_work(tmp_path):
    from typer.testing import CliRunner

    from cograsp.cli import app

    (tmp_path / "afile").write_text("x")
    args = ["infer", "--depth", "d.png", "--intrinsics", "k.json", "--mask", "m.png"]  # never read
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "afile")])
    assert res.exit_code == 1 and "a file is there" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "o"), "--top", "-1"])
    assert res.exit_code == 1 and "--top must be at least 0, got -1" in res.output
    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "o"), "--hands", "0"])
    assert res.exit_code == 1 and "--hands must be at least 1, got 0" in res.output
    assert not (tmp_path / "o").exists()
