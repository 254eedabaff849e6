"""Pick checks: finger follow mode, calibration rates, check_picks invariants, Table 2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

pytest.importorskip("pybullet")
pytest.importorskip("ur_analytic_ik")
pytest.importorskip("airo_models")

from cograsp.datagen.gripper import load_gripper  # noqa: E402
from cograsp.errors import ConfigError  # noqa: E402
from cograsp.labelers import calibration as cal  # noqa: E402
from cograsp.labelers import picks  # noqa: E402

CALIBRATION_SEED = 20261212


@pytest.fixture(scope="module")
def gripper():
    return load_gripper("robotiq_2f85")


@pytest.fixture(scope="module")
def hammer():
    from cograsp.config import build_config
    from cograsp.datasets.catalog import build_builtin

    return build_builtin("builtin/hammer-0", build_config(preset="tiny"))


@pytest.fixture(scope="module")
def hammer_grasps(hammer, gripper):
    from cograsp.datagen.robot_grasps import sample_robot_grasps

    g = sample_robot_grasps(
        hammer.volume_vertices,
        hammer.volume_faces,
        hammer.world_from_object,
        gripper,
        4,
        np.random.default_rng(0),
    )
    assert len(g) == 4
    return g.poses, g.openings


def _box_on_post():
    world = np.eye(4)
    world[2, 3] = cal.POST_HEIGHT_M + 0.02
    return picks.SimObject.primitive("box", (0.04, 0.04, 0.04), 0.2), world


def _top_grasp(gripper, center, width):
    a, b = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    opening = width + 0.01
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([b, np.cross(a, b), a])
    pose[:3, 3] = center - gripper.depth(np.array([opening]))[0] * a
    return pose, opening


def test_fingers_follow_the_mimic_ratios(gripper):
    obj, world = _box_on_post()
    pose, opening = _top_grasp(gripper, world[:3, 3], 0.04)
    with picks.GripperSim(obj, world, post=picks.Post(cal.POST_RADIUS_M, cal.POST_HEIGHT_M)) as sim:
        out, angles = sim.simulate(pose, opening, record_fingers=True)
        mult = sim.mimic_multipliers()
    assert out.stable
    assert len(mult) == 5 and set(np.round(mult).tolist()) == {1.0, -1.0}
    finger = angles[:, 0]
    assert finger[-1] - finger[0] > 0.1  # the fingers closed
    err = np.abs(angles[:, 1:] - mult * finger[:, None])
    assert err.max() < 0.05  # radians, during the whole closing phase, under load
    assert np.median(err) < 0.01


def test_trajectory_phases_and_lengths():
    base = np.eye(4)
    base[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    base[:3, 3] = (0, 0, 0.3)
    traj = picks.pick_trajectory(base, np.array([0.0, 0.0, 0.16]))
    n = len(traj["positions"])
    assert n == 72 + 12 + 108 + 36 + 96 + 6 * 60 + 72
    start, stop = traj["phases"]["approach"]
    # starts next to the pre-grasp, ends at the grasp
    assert np.allclose(traj["positions"][stop - 1], base[:3, 3])
    assert np.linalg.norm(traj["positions"][0] - (base[:3, 3] - 0.1 * base[:3, 2])) < 1e-3
    lift_end = traj["phases"]["lift"][1] - 1
    assert np.isclose(traj["positions"][lift_end][2] - base[2, 3], picks.LIFT_M)
    # shake rotations keep the pad midpoint fixed
    s, e = traj["phases"]["shake_r0"]
    centre = np.array([0.0, 0.0, 0.16 + picks.LIFT_M])
    rel0 = base[:3, :3].T @ (centre - (base[:3, 3] + [0, 0, picks.LIFT_M]))
    for k in range(s, e, 7):
        pad = traj["positions"][k] + traj["rotations"][k] @ rel0
        assert np.allclose(pad, centre, atol=1e-9)


def test_calibration_subset_holds_good_and_drops_bad(gripper):
    cases = cal.calibration_set(40, 40, np.random.default_rng(CALIBRATION_SEED), gripper)
    assert {c.kind for c in cases} == set(cal.GOOD_KINDS + cal.BAD_KINDS)
    assert all(cal.SIZE_RANGE_M[0] / 2 - 1e-9 <= min(v for v in c.size if v > 0) for c in cases)
    res = cal.run_calibration(cases)
    assert res.good_held >= 0.95, res.by_kind()
    assert res.bad_failed >= 0.95, res.by_kind()


@pytest.mark.slow
def test_calibration_full_240_240(gripper):
    cases = cal.calibration_set(240, 240, np.random.default_rng(CALIBRATION_SEED + 1), gripper)
    res = cal.run_calibration(cases)
    print(
        f"calibration 240/240: good held {res.good_held:.4f}, bad failed {res.bad_failed:.4f}, "
        f"{res.seconds_per_pick:.3f} s/pick, {res.by_kind()}"
    )
    assert res.good_held >= 0.95 and res.bad_failed >= 0.95


def test_calibration_set_is_seeded_and_approachable(gripper):
    a = cal.calibration_set(6, 8, np.random.default_rng(5), gripper)
    b = cal.calibration_set(6, 8, np.random.default_rng(5), gripper)
    assert [c.kind for c in a] == [c.kind for c in b]
    assert all(
        np.array_equal(x.object_from_gripper, y.object_from_gripper)
        for x, y in zip(a, b, strict=True)
    )
    for c in a:
        assert cal.approach_clear(gripper, c.shape, c.size, c.object_from_gripper, c.opening)
        r = c.object_from_gripper[:3, :3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0
        assert c.opening <= gripper.stroke_m


def test_check_picks_invariants_and_determinism(hammer, hammer_grasps):
    poses, openings = hammer_grasps
    hand = trimesh.creation.box(extents=(0.09, 0.03, 0.08))
    hands = (np.stack([hand.vertices + [0.12, 0, 0.02], hand.vertices + [5.0, 0, 0]]), hand.faces)
    # without execution noise (the default is on): the dynamics is shared by the trials
    quiet = (0.0, 0.0)
    res = picks.check_picks(hammer, poses, openings, hands, np.random.default_rng(3), trials=2,
                            execution_noise=quiet)
    m, t = len(poses), 2
    assert res.shape == (m, t)
    assert res.region_clear.shape == (m,) and res.joints.shape == (m, t, 6)
    assert sorted(res.hand_index.tolist()) == [0, 1]
    assert res.simulated.all()
    # dynamics shared across trials (yaw / shift do not change the physics)
    assert np.array_equal(res.stable[:, 0], res.stable[:, 1])
    # failure is the first type that applies
    f = res.failure_names()
    assert np.all((f == "unreachable") == ~res.reachable)
    assert np.all((f == "table collision") == (res.reachable & ~res.table_free))
    assert np.all((f == "hand contact") == (res.reachable & res.table_free & res.hand_contact))
    assert np.all(
        (f == "drop") == (res.reachable & res.table_free & ~res.hand_contact & ~res.stable)
    )
    assert np.all(res.region_free <= res.region_clear[:, None])
    assert np.all(np.isnan(res.joints[~res.reachable]))
    assert np.all(np.isfinite(res.slip_mm)) and np.all(res.displacement_mm >= 0)
    # the exported tool0 targets are where the arm's own joints put the flange
    from cograsp.labelers import ur5e

    ok = res.reachable
    assert ok.any()
    fk = ur5e.forward_kinematics(res.joints[ok])  # robot_from_tool0 by the URDF chain
    target = ur5e.ROBOT_FROM_IK @ res.base_from_tool0[ok]
    assert np.abs(fk[:, :3, 3] - target[:, :3, 3]).max() < 1e-3
    assert np.abs(fk[:, :3, :3] - target[:, :3, :3]).max() < 1e-2
    world_tool0 = res.world_from_robot[None] @ ur5e.ROBOT_FROM_IK @ res.base_from_tool0
    for t in range(2):  # the same grasp on the object moved by the trial's yaw and shift
        obj = picks._yaw_about(hammer.world_from_object, res.object_yaw[t], res.object_offset[t])
        assert np.allclose(world_tool0[:, t], obj @ res.object_from_tool0, atol=1e-9)
    again = picks.check_picks(hammer, poses, openings, hands, np.random.default_rng(3), trials=2,
                              execution_noise=quiet)
    for name in picks.PickResults._ARRAYS:
        assert np.array_equal(getattr(res, name), getattr(again, name), equal_nan=True), name
    # a pick's dynamics do not depend on the picks simulated before it
    alone = picks.check_picks(
        hammer, poses[2:3], openings[2:3], None, np.random.default_rng(3), trials=1,
        execution_noise=quiet,
    )
    assert alone.stable[0, 0] == res.stable[2, 0]
    assert math.isclose(alone.slip_mm[0, 0], res.slip_mm[2, 0], abs_tol=1e-9)


def test_execution_noise_by_default_simulates_every_trial(hammer, hammer_grasps):
    """The default check perturbs each (grasp, trial) and simulates it: stability then has one
    sample per pick, and the trials are distinct simulations (their slips differ)."""
    poses, openings = hammer_grasps
    res = picks.check_picks(hammer, poses[:1], openings[:1], None, np.random.default_rng(4), trials=3)
    assert res.params["execution_noise"] == list(picks.DEFAULT_EXECUTION_NOISE) and res.noisy
    assert res.simulated.all() and res.stable_samples().size == 3
    assert res.seconds["simulated_picks"] == 3
    assert len(set(np.round(res.slip_mm[0], 9).tolist())) == 3


def test_far_grasp_is_unreachable(hammer, hammer_grasps):
    poses, openings = hammer_grasps
    far = poses[:1].copy()
    far[0, 2, 3] += 3.0  # 3 m above the table
    res = picks.check_picks(
        hammer, far, openings[:1], None, np.random.default_rng(0), trials=2, dynamics="none"
    )
    assert not res.reachable.any() and np.all(res.failure_names() == "unreachable")
    assert not res.simulated.any()


def test_region_clear_matches_exact_distances(hammer, hammer_grasps, gripper):
    poses, openings = hammer_grasps
    # add grasps moved onto the middle of the region (the handle) and far away
    region_faces = np.flatnonzero(hammer.region_mask)
    centre = hammer.vertices[hammer.faces[region_faces]].mean(axis=(0, 1))
    onto = poses[:1].copy()
    onto[0, :3, 3] += centre - (onto[0] @ np.r_[gripper.pad_midpoint(openings[:1])[0], 1])[:3]
    away = poses[:1].copy()
    away[0, :3, 3] += (1.0, 1.0, 1.0)
    all_poses = np.concatenate([poses, onto, away])
    all_openings = np.concatenate([openings, openings[:1], openings[:1]])
    clear = picks.region_clear(hammer, all_poses, all_openings)
    assert not clear[-2] and clear[-1]
    # reference: exact point-to-triangle distances to the region submesh
    region = trimesh.Trimesh(hammer.vertices, hammer.faces[region_faces], process=False)
    pts = gripper.posed_points(all_poses, all_openings, picks.REGION_POINTS)
    for i in range(len(all_poses)):
        d = trimesh.proximity.closest_point(region, pts[i])[1].min()
        if d < picks.REGION_THRESHOLD_M - 0.002:
            assert not clear[i]
        elif d > picks.REGION_THRESHOLD_M:
            assert clear[i]


def test_wilson_interval_known_values():
    low, high = picks.wilson_interval(8, 10)
    assert math.isclose(low, 0.4902, abs_tol=1e-4) and math.isclose(high, 0.9433, abs_tol=1e-4)
    low, high = picks.wilson_interval(0, 10)
    assert low == 0.0 and math.isclose(high, 0.2775, abs_tol=1e-4)
    assert all(math.isnan(v) for v in picks.wilson_interval(0, 0))


def _fake_results(oid, stable, region_free):
    stable = np.asarray(stable, bool).reshape(-1, 1)
    region_free = np.asarray(region_free, bool).reshape(-1, 1)
    m = len(stable)
    ones = np.ones((m, 1), bool)
    failure = np.where(stable, 0, picks.FAILURE_TYPES.index("drop")).astype(np.int8)
    return picks.PickResults(
        object_id=oid,
        reachable=ones,
        table_free=ones,
        hand_contact=~ones,
        region_clear=region_free[:, 0],
        region_free=region_free,
        simulated=ones,
        stable=stable,
        slip_mm=np.zeros((m, 1)),
        displacement_mm=np.zeros((m, 1)),
        lift_m=np.zeros((m, 1)),
        failure=failure,
        joints=np.zeros((m, 1, 6)),
        object_yaw=np.zeros(1),
        object_offset=np.zeros((1, 2)),
        base_distance=np.full(1, 0.5),
        base_azimuth=np.zeros(1),
        hand_index=np.full(1, -1),
        poses=np.tile(np.eye(4), (m, 1, 1)),
        openings=np.full(m, 0.04),
        object_from_tool0=np.tile(np.eye(4), (m, 1, 1)),
        world_from_robot=np.eye(4)[None],
        base_from_tool0=np.tile(np.eye(4), (m, 1, 1, 1)),
    )


def test_summary_and_table2(tmp_path):
    results = {
        "a": _fake_results("a", [1, 1, 0, 1], [1, 0, 0, 0]),
        "b": _fake_results("b", [0, 0], [1, 1]),
        "c": _fake_results("c", [1], [1]),
    }
    cats = {"a": "tools", "b": "tools", "c": "household"}
    s = picks.summarise_picks(results, cats)
    tools = s["categories"]["tools"]
    assert tools["stable"]["successes"] == 3 and tools["stable"]["n"] == 6
    assert tools["region_free"]["successes"] == 3
    assert s["categories"]["sharp objects"]["picks"] == 0
    assert s["overall"]["success"]["n"] == 7
    lo, hi = tools["stable"]["ci95"]
    assert lo < 0.5 < hi
    md, js = picks.write_table2({"cograsp": s, "robot-centric": s}, tmp_path,
                                unchecked={"d": "no grasp fits"})
    text = md.read_text()
    assert "tools" in text and "50.0 [" in text and "leaves human grabbing portion" in text
    # one row per object: a's 4 picks, 1 region-free (25%), 3 stable (75%)
    assert "| a (tools) | CoGrasp | 25.0 [" in text and "| 75.0 [" in text
    assert "| c (household) | CoGrasp |" in text and "Objects (4): a, b, c, d" in text
    assert "Not checked: d (no grasp fits)" in text
    data = json.loads(js.read_text())
    assert data["rows"]["tools"]["cograsp"]["stable"]["rate"] == 0.5
    assert data["objects"]["a"]["robot-centric"]["picks"] == 4 and data["unchecked"] == {"d": "no grasp fits"}
    with pytest.raises(ConfigError):
        picks.write_table2({"cograsp": s}, tmp_path)
    with pytest.raises(ConfigError):
        picks.summarise_picks(results, {"a": "tools"})


def test_stability_counts_each_simulation_once():
    """Without execution noise a grasp's trials share one simulation: stability has one
    sample per grasp (the interval widens), the rate is unchanged; with noise, one per pick."""
    import dataclasses

    one = _fake_results("a", [1, 1, 0], [1, 1, 1])
    wide = {name: np.repeat(getattr(one, name), 4, axis=1) if getattr(one, name).ndim == 2
            and getattr(one, name).shape[1] == 1 else getattr(one, name) for name in one._ARRAYS}
    wide["object_yaw"], wide["base_distance"] = np.zeros(4), np.full(4, 0.5)
    r = dataclasses.replace(one, **{k: v for k, v in wide.items() if k in one._ARRAYS})
    s = picks.summarise_picks({"a": r}, {"a": "tools"})["overall"]
    assert s["stable"]["n"] == 3 and s["stable"]["successes"] == 2 and s["region_free"]["n"] == 12
    noisy = dataclasses.replace(r, params={"execution_noise": [0.002, 0.01]})
    s2 = picks.summarise_picks({"a": noisy}, {"a": "tools"})["overall"]
    assert s2["stable"]["n"] == 12 and s2["stable"]["rate"] == s["stable"]["rate"]
    assert s2["stable"]["ci95"][1] - s2["stable"]["ci95"][0] < s["stable"]["ci95"][1] - s["stable"]["ci95"][0]


def test_picks_file_roundtrip(tmp_path):
    from cograsp.store import read_file, write_file

    r = _fake_results("builtin/x-0", [1, 0], [0, 1])
    write_file(
        tmp_path / "picks.h5",
        "picks",
        r.to_arrays(),
        stage="check",
        config_json="{}",
        seed=0,
        object_id=r.object_id,
        attrs=r.to_attrs(),
    )
    arrays, attrs = read_file(tmp_path / "picks.h5", "picks")
    back = picks.PickResults.from_arrays(arrays, attrs)
    for name in picks.PickResults._ARRAYS:
        assert np.array_equal(getattr(back, name), getattr(r, name)), name


def test_bad_inputs_raise(hammer, hammer_grasps):
    poses, openings = hammer_grasps
    with pytest.raises(ConfigError):
        picks.check_picks(hammer, poses, openings[:2], None, np.random.default_rng(0))
    with pytest.raises(ConfigError):
        picks.check_picks(hammer, poses, openings, None, np.random.default_rng(0), trials=0)
    with pytest.raises(ConfigError):
        picks.check_picks(
            hammer,
            poses,
            openings,
            (np.zeros((1, 3, 3)), np.array([[0, 1, 7]])),
            np.random.default_rng(0),
        )
    with pytest.raises(ConfigError):
        picks.SimObject.primitive("cone", (0.1,), 1.0)
