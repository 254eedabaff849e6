"""Hold test of hand grasps (cograsp.datagen.hand_hold): the rule on hand-computed
displacements, gravity along the object axes, a two-sided pinch that holds and the same
"hand" off the object or not touching it that fails, pieces of the real hand, bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from cograsp.datagen.hand_hold import (
    HOLD_DIRECTIONS,
    HOLD_MAX_DISPLACEMENT_M,
    PALM_PIECES,
    hand_bones,
    hand_pieces,
    held_rule,
    hold_test,
)
from cograsp.datagen.physics import SimObject
from cograsp.errors import ConfigError, DataError

pytest.importorskip("pybullet")

BOX = SimObject.primitive("box", (0.04, 0.04, 0.04), 0.2)  # 4 cm cube, 200 g, centred


def slab(lo, hi) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box."""
    return np.array(np.meshgrid(*zip(lo, hi, strict=True))).reshape(3, -1).T


def pinch(overlap_m: float, shift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A two-piece "hand": 1 cm plates (3 x 3 cm) on either side of BOX along x, each
    ``overlap_m`` into it (negative: a gap), moved by ``shift``; (1, 16, 3) vertices and
    (16,) piece labels."""
    inner = 0.02 - overlap_m
    a = slab((-inner - 0.01, -0.015, -0.015), (-inner, 0.015, 0.015))
    b = slab((inner, -0.015, -0.015), (inner + 0.01, 0.015, 0.015))
    return (np.r_[a, b] + np.asarray(shift))[None], np.r_[np.zeros(8, int), np.ones(8, int)]


def test_the_rule_on_given_displacements():
    d = np.full((4, 6), 0.005)
    d[1, 3] = HOLD_MAX_DISPLACEMENT_M  # exactly 2 cm in one direction: moved, not held
    d[2, 0] = 0.0199
    d[3] = 0.5
    assert held_rule(d).tolist() == [True, False, True, False]
    assert held_rule(d, 0.001).tolist() == [False] * 4
    with pytest.raises(ConfigError, match="directions"):
        held_rule(np.zeros(6))


def test_six_gravity_directions_along_the_object_axes():
    assert HOLD_DIRECTIONS.shape == (6, 3)
    assert np.allclose(np.abs(HOLD_DIRECTIONS).sum(axis=1), 1.0)  # unit, along one axis
    assert np.allclose(HOLD_DIRECTIONS.sum(axis=0), 0.0)  # each axis both ways
    assert {tuple(r) for r in np.abs(HOLD_DIRECTIONS)} == {(1, 0, 0), (0, 1, 0), (0, 0, 1)}


def test_a_pinch_from_both_sides_holds_and_is_repeatable():
    v, labels = pinch(0.001)
    res = hold_test(BOX, v, labels)
    assert res.held.tolist() == [True]
    assert res.displacement_mm.shape == (1, 6) and (res.displacement_mm < 20).all()
    assert res.rate == 1.0
    again = hold_test(BOX, v, labels)
    assert np.array_equal(again.displacement_mm, res.displacement_mm)


def test_friction_decides_a_light_pinch():
    """A 0.2 mm squeeze from both sides presses too lightly for the 200 g cube at the default
    friction (1.0: it slides out under gravity across the plates), holds at 3.0 (DexGraspNet's
    validator), and nothing holds without friction; the coefficient is recorded."""
    v, labels = pinch(0.0002)
    default, rough, slick = (hold_test(BOX, v, labels, friction=f) for f in (1.0, 3.0, 0.0))
    assert default.held.tolist() == [False] and (default.displacement_mm[0, 2:] >= 20).all()
    assert rough.held.tolist() == [True] and slick.held.tolist() == [False]
    assert (default.params["lateral_friction"], rough.params["lateral_friction"]) == (1.0, 3.0)
    with pytest.raises(ConfigError, match="friction must be in"):
        hold_test(BOX, v, labels, friction=-1.0)


def test_the_same_hand_off_the_object_fails():
    v, labels = pinch(0.001, shift=(0.0, 0.0, 0.05))  # 5 cm up: both plates clear of the box
    res = hold_test(BOX, v, labels)
    assert res.held.tolist() == [False]
    # gravity -z: the box falls away from the plates, nothing stops it
    assert res.displacement_mm[0, 5] >= 20


def test_plates_that_do_not_touch_hold_only_along_their_normal():
    """With a 3 mm gap on each side nothing grips: gravity along +-x pushes the box 3 mm onto
    a plate (held that way), along +-y and +-z it falls (the directions are the object axes)."""
    v, labels = pinch(-0.003)
    res = hold_test(BOX, v, labels)
    d = res.displacement_mm[0]
    assert res.held.tolist() == [False]
    assert (d[:2] < 10).all() and (d[:2] > 1).all()
    assert (d[2:] >= 20).all()


def test_pieces_of_the_real_hand():
    from scipy.spatial import Delaunay

    from cograsp.datagen.hand_model import HandModel

    model = HandModel.default()
    labels = hand_bones(model)
    assert labels.shape == (model.n_vertices,)
    # 15 finger segments keep their bone; the wrist bone's vertices form PALM_PIECES cells
    assert set(np.unique(labels)) == set(range(1, 16)) | set(range(16, 16 + PALM_PIECES))
    assert np.array_equal(labels, hand_bones(model))  # deterministic
    v = model.v_template.detach().cpu().double().numpy()
    pieces = hand_pieces(v, labels)
    assert len(pieces) == 15 + PALM_PIECES
    for k, piece in zip(np.unique(labels), pieces, strict=True):
        own = v[labels == k]
        # a piece is the hull of its own vertices: every one inside (or on) it
        assert (Delaunay(piece).find_simplex(own, tol=1e-9) >= 0).all()
    assert len(hand_bones(model, palm_pieces=1).tolist()) == model.n_vertices
    with pytest.raises(ConfigError, match="palm_pieces"):
        hand_bones(model, palm_pieces=0)


def tiny_record(**kw):
    """An ObjectRecord with just what the physics reads: one 4 cm cube hull, 200 g."""
    from scipy.spatial import ConvexHull

    from cograsp.records import ObjectRecord

    cube = slab((-0.02, -0.02, -0.02), (0.02, 0.02, 0.02))
    faces = ConvexHull(cube).simplices.astype(np.int64)
    fields = {f.name: None for f in dataclasses.fields(ObjectRecord)}
    fields.update(object_id="test/cube", collision_hulls=((cube, faces),), mass_kg=0.2,
                  center_of_mass=np.zeros(3), inertia=np.eye(3) * 0.2 * 0.04**2 / 6)
    fields.update(kw)
    return ObjectRecord(**fields)


def test_bad_input_is_named():
    assert SimObject.from_record(tiny_record()).mass_kg == 0.2
    with pytest.raises(DataError, match="test/cube: no collision hulls"):
        SimObject.from_record(tiny_record(collision_hulls=()))
    with pytest.raises(DataError, match="must be > 0"):
        SimObject.from_record(tiny_record(mass_kg=0.0))
    v, labels = pinch(0.001)
    with pytest.raises(ConfigError, match=r"hand_vertices must be \(n, V, 3\)"):
        hold_test(BOX, v[0], labels)
    with pytest.raises(ConfigError, match="bones has 3 entries for 16 vertices"):
        hold_test(BOX, v, labels[:3])
    with pytest.raises(ConfigError, match="duration_s"):
        hold_test(BOX, v, labels, duration_s=0.0)
    assert hold_test(BOX, np.zeros((0, 16, 3)), labels).held.shape == (0,)


def test_a_record_cube_pinched_holds():
    """The record path (hulls, inertia from the record) holds like the primitive box."""
    v, labels = pinch(0.001)
    assert hold_test(SimObject.from_record(tiny_record()), v, labels).held.tolist() == [True]


def test_hold_hands_adds_held_and_the_filter_counts_every_hand_tested(monkeypatch):
    """hands.hold_test (the stage's hold_hands): every hand kept, ``held`` added, the rate over
    the hands tested; hands.keep_held (HoldFilter, the synthesiser's ``keep``): the verdicts
    of each call, counted over all calls."""
    from cograsp.datagen import hand_hold
    from cograsp.datagen.grasps import hold_hands

    verdicts = iter([np.array([True, False, True, False]), np.array([False, True])])

    def fake(sim_object, v, bones, friction=1.0):
        held = next(verdicts)
        assert len(held) == len(v) and friction == 2.0
        return hand_hold.HoldResults(held=held, displacement_mm=np.zeros((len(v), 6)), seconds=0.5,
                                     params=hand_hold.hold_params(friction=friction))

    monkeypatch.setattr(hand_hold, "hold_test", fake)

    class Model:  # hand_bones reads the skinning weights and the template only
        import torch

        weights = torch.eye(3)[[0, 1, 2, 0]]
        v_template = torch.zeros(4, 3)

    n = 4
    arrays = {"pose": np.arange(n * 2).reshape(n, 2), "vertices": np.zeros((n, 4, 3)),
              "faces": np.zeros((7, 3), np.int64)}
    out, attrs, seconds = hold_hands(tiny_record(), Model(), arrays, friction=2.0)
    assert out["held"].tolist() == [True, False, True, False] and len(out["pose"]) == n
    assert len(out["faces"]) == 7 and seconds == 0.5
    assert attrs["n_tested"] == 4 and attrs["n_held"] == 2 and attrs["hold_rate"] == 0.5
    assert json.loads(attrs["hold_params"])["lateral_friction"] == 2.0
    keep = hand_hold.HoldFilter(BOX, np.zeros(4, np.int64), friction=2.0)
    assert np.isnan(keep.rate)
    assert keep(np.zeros((2, 4, 3))).tolist() == [False, True]
    assert (keep.tested, keep.held, keep.rate, keep.seconds) == (2, 1, 0.5, 0.5)
    assert keep.params["lateral_friction"] == 2.0


def test_the_filter_runs_the_real_test():
    """HoldFilter around the primitive box: a pinch holds, the same hand 10 cm away does not."""
    from cograsp.datagen.hand_hold import HoldFilter

    v, labels = pinch(0.001)
    keep = HoldFilter(BOX, labels)
    assert keep(np.concatenate([v, v + np.array([0.1, 0.0, 0.0])])).tolist() == [True, False]
    assert (keep.tested, keep.held) == (2, 1)


@pytest.mark.slow
def test_synthesised_hands_reproduce_and_fail_away_from_the_object():
    """Real hands (the synthesiser on the built-in screwdriver, V-HACD hulls): the same held
    flags and displacements twice, and every hand moved 10 cm off the object fails, falling
    freely in every direction."""
    from cograsp.config import build_config
    from cograsp.datagen.hand_grasps import synthesize_hand_grasps
    from cograsp.datagen.hand_model import HandModel
    from cograsp.datasets.catalog import build_builtin

    model = HandModel.default()
    rec = build_builtin("builtin/screwdriver-0", build_config())  # decompose on
    hands = synthesize_hand_grasps(model, rec.volume_vertices, rec.volume_faces, 6,
                                   np.random.default_rng(0), render_vertices=rec.vertices,
                                   render_faces=rec.faces, region_mask=rec.region_mask,
                                   steps=50, batch=16)
    assert hands.n_accepted >= 3
    obj, labels = SimObject.from_record(rec), hand_bones(model)
    a = hold_test(obj, hands.vertices, labels)
    b = hold_test(obj, hands.vertices, labels)
    assert np.array_equal(a.held, b.held) and np.array_equal(a.displacement_mm, b.displacement_mm)
    away = hold_test(obj, hands.vertices + np.array([0.0, 0.0, 0.10], np.float32), labels)
    assert not away.held.any() and (away.displacement_mm >= 20).all()
