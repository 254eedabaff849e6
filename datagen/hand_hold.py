"""Hold test of synthesised hand grasps in PyBullet (the grasp-synthesis field's usual metric,
as in DexGraspNet's evaluation).

For one object and its hands (object frame):

1. **The hand** is one fixed body per skinning bone: the convex hull of the posed vertices
   whose largest skinning weight is that bone (:func:`hand_bones`, :func:`hand_pieces`; 16
   pieces for MANO: the palm and three segments per digit), not shrunk. Its joints are
   fixed: nothing closes or squeezes. Contact with it is compliant like finger pulp
   (stiffness HAND_STIFFNESS 1e3 N/m, damping HAND_DAMPING), so an initial overlap (the
   acceptance rule allows up to 5 mm both ways) acts as a spring pressing the object with a
   few newtons, not as an impulse that throws it out; that overlap is the only source of
   grip force. The pieces have no collision margin (Bullet's default adds 1 mm).
2. **The object** is free with its collision hulls, mass, centre of mass and inertia
   (:class:`~cograsp.datagen.physics.SimObject`, the pick checks' body), lateral friction
   1.0 on object and hand (Bullet multiplies the two: 1.0), no spinning or rolling friction.
   ``friction`` sets the hand's coefficient, so the product (DexGraspNet's validator uses 3.0
   on hand and object) for comparisons with that protocol.
3. **Six runs**, each from the same initial state (object at rest at its pose in the hand,
   the simulation's world frame = the object frame): gravity 9.81 m/s^2 along +x, -x, +y,
   -y, +z, -z of the object frame in turn, for HOLD_DURATION_S (1 s) at the pick checks'
   time step and solver iterations.
4. **Rule**: a hand *holds* when in all six runs the object's centre of mass stays within
   HOLD_MAX_DISPLACEMENT_M (2 cm) of its start throughout the second (:func:`held_rule`).
   A run stops as soon as the object passes 2 cm (it has failed). DexGraspNet measures the
   displacement at the end; the maximum over the run is the stricter reading and lets
   failures stop early.

``docs/hand_grasps.md`` ("Hold test") gives the measured rates and what fails.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cograsp.datagen.physics import (
    GRAVITY,
    LATERAL_FRICTION,
    SOLVER_ITERATIONS,
    TIME_STEP_S,
    BulletSession,
    SimObject,
    create_object_body,
)
from cograsp.errors import ConfigError, DataError
from cograsp.extras import require, silence_native_output

HOLD_DURATION_S = 1.0  # each gravity direction is simulated this long
HOLD_MAX_DISPLACEMENT_M = 0.02  # held: the object's centre of mass stays this close to its start
# gravity directions, object frame, in this order: +x, -x, +y, -y, +z, -z
HOLD_DIRECTIONS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
)
# Contact with the hand is a spring: Bullet turns stiffness k and damping c into ERP/CFM, so a
# steady overlap d presses with about k d per contact point. Human finger pulp is about 1 N/mm
# at light loads, stiffening with force: with k = 1e3 N/m a 3 mm overlap presses with ~3 N, a
# hand's grip on a light object. The 2F-85 pads' 1e5 N/m (a force-limited motor keeps their
# overlap to fractions of a mm) made the 1-5 mm overlaps of synthesised hands press with
# ~1000 N on an 80 g mug and squeeze it out (docs/hand_grasps.md, "Hold test").
HAND_STIFFNESS = 1e3  # N/m, contact stiffness of the hand pieces ...
HAND_DAMPING = 20.0  # ... and damping, N s/m: 2 sqrt(k m), critical for 100 g on one contact
MAX_FRICTION = 10.0  # friction coefficients accepted (hands.hold_friction's bound too)
MIN_PIECE_VERTICES = 4  # a piece with fewer posed vertices (or a flat set) is left out
PALM_PIECES = 16  # the wrist bone's vertices (the palm and back of the hand) are split into
# this many cells on the flat template (farthest-point seeds, nearest seed): one hull of the
# whole palm is 75 x 87 x 107 mm and fills the cupped space where a held object sits


@dataclass(frozen=True)
class HoldResults:
    """Hold-test outcome of n hands of one object.

    held : (n,) bool               all six gravity directions kept the object within 2 cm
    displacement_mm : (n, 6) float64  per direction (HOLD_DIRECTIONS order), the largest
                                   distance of the object's centre of mass from its start, mm
                                   (a run stops once it passes the limit: a lower bound then)
    seconds : float                wall time (not deterministic)
    params : dict                  the settings used (JSON-serialisable)
    """

    held: np.ndarray
    displacement_mm: np.ndarray
    seconds: float
    params: dict

    @property
    def rate(self) -> float:
        """Share of the hands that held (NaN without hands)."""
        return float(np.mean(self.held)) if len(self.held) else float("nan")


def hold_params(duration_s: float = HOLD_DURATION_S,
                max_displacement_m: float = HOLD_MAX_DISPLACEMENT_M,
                friction: float = LATERAL_FRICTION) -> dict:
    """The hold test's settings as recorded with its results."""
    return {
        "duration_s": float(duration_s),
        "max_displacement_m": float(max_displacement_m),
        "directions": "+x -x +y -y +z -z (object frame)",
        "gravity": GRAVITY,
        "time_step_s": TIME_STEP_S,
        "solver_iterations": SOLVER_ITERATIONS,
        "lateral_friction": float(friction),  # hand x object (the object's is 1.0)
        "hand_stiffness": HAND_STIFFNESS,
        "hand_damping": HAND_DAMPING,
        "hand_pieces": "convex hull per skinning bone, not shrunk, fixed joints",
        "rule": "held iff the centre of mass stays within max_displacement_m in every direction",
    }


def held_rule(displacement_m: np.ndarray, max_displacement_m: float = HOLD_MAX_DISPLACEMENT_M
              ) -> np.ndarray:
    """(n,) bool from per-direction displacements (n, D), metres: every one below the limit."""
    d = np.asarray(displacement_m, np.float64)
    if d.ndim != 2:
        raise ConfigError(f"held_rule: displacements must be (n, directions), got {d.shape}")
    return (d < max_displacement_m).all(axis=1)


def hand_bones(model, palm_pieces: int = PALM_PIECES) -> np.ndarray:
    """(V,) int64 piece of every hand vertex: its skinning bone (largest skinning weight; 1-15
    the finger segments), and for the wrist bone one of ``palm_pieces`` cells numbered from
    16: the nearest of ``palm_pieces`` farthest-point seeds among the wrist vertices of the
    flat template (deterministic, the same cells for every hand)."""
    if palm_pieces < 1:
        raise ConfigError(f"hand_bones: palm_pieces must be >= 1, got {palm_pieces}")
    bone = model.weights.detach().cpu().numpy().argmax(axis=1).astype(np.int64)
    template = model.v_template.detach().cpu().double().numpy()
    wrist = np.flatnonzero(bone == 0)
    pts = template[wrist]
    seeds = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(pts - pts[seeds[0]], axis=1)
    for _ in range(1, min(palm_pieces, len(pts))):
        seeds.append(int(np.argmax(dist)))
        np.minimum(dist, np.linalg.norm(pts - pts[seeds[-1]], axis=1), out=dist)
    cell = np.linalg.norm(pts[:, None] - pts[seeds][None], axis=2).argmin(axis=1)
    bone[wrist] = 16 + cell
    return bone


def hand_pieces(vertices: np.ndarray, bones: np.ndarray) -> list[np.ndarray]:
    """Convex pieces of one posed hand: for every bone, the vertices of the convex hull of the
    posed vertices (V, 3) assigned to it by ``bones`` (V,); a bone with fewer than
    MIN_PIECE_VERTICES vertices or a flat set is left out. Returns a list of (k, 3) float64."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, np.float64)
    bones = np.asarray(bones)
    if v.ndim != 2 or v.shape[1] != 3 or len(bones) != len(v):
        raise ConfigError(f"hand_pieces: vertices (V, 3) and bones (V,), got {v.shape}, "
                          f"{bones.shape}")
    pieces = []
    for b in np.unique(bones):
        pts = v[bones == b]
        if len(pts) < MIN_PIECE_VERTICES:
            continue
        try:
            hull = ConvexHull(pts)
        except QhullError:  # flat or degenerate: no volume to collide with
            continue
        pieces.append(pts[hull.vertices])
    return pieces


class HoldSim(BulletSession):
    """A PyBullet DIRECT client with one free object at the origin of its object frame;
    :meth:`run` tests one hand (fixed pieces added, six runs, pieces removed).

    sim_object : SimObject (its collision hulls, mass, centre of mass, inertia)
    friction : the hand pieces' lateral friction (Bullet multiplies it by the object's 1.0)
    """

    def __init__(self, sim_object: SimObject, friction: float = LATERAL_FRICTION) -> None:
        self.friction = float(friction)
        pybullet = require("pybullet", extra="sim")
        from pybullet_utils.bullet_client import BulletClient

        self._p = pybullet
        with silence_native_output():
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        c = self.client
        c.setPhysicsEngineParameter(
            fixedTimeStep=TIME_STEP_S,
            numSolverIterations=SOLVER_ITERATIONS,
            deterministicOverlappingPairs=1,
        )
        self.object, self.object_from_com = create_object_body(c, sim_object, np.eye(4))

    def _add_hand(self, pieces: list[np.ndarray]) -> list[int]:
        c, p = self.client, self._p
        bodies = []
        for pts in pieces:
            # GEOM_MESH with vertices only: Bullet's convex hull of the points
            shape = c.createCollisionShape(p.GEOM_MESH, vertices=pts.tolist())
            if shape < 0:
                raise DataError("PyBullet could not build a convex piece of the hand")
            body = c.createMultiBody(0.0, shape)  # mass 0: fixed
            c.changeDynamics(body, -1, lateralFriction=self.friction, spinningFriction=0.0,
                             rollingFriction=0.0, frictionAnchor=0,
                             contactStiffness=HAND_STIFFNESS, contactDamping=HAND_DAMPING,
                             collisionMargin=0.0)  # the hull of the vertices, not 1 mm wider
            bodies.append(body)
        return bodies

    def run(self, pieces: list[np.ndarray], duration_s: float = HOLD_DURATION_S,
            max_displacement_m: float = HOLD_MAX_DISPLACEMENT_M,
            directions: np.ndarray = HOLD_DIRECTIONS) -> np.ndarray:
        """(D,) largest displacement of the object's centre of mass (metres) per gravity
        direction (``directions`` (D, 3) unit or zero vectors, object frame; default
        HOLD_DIRECTIONS) with the hand ``pieces`` fixed; a run stops once the displacement
        reaches ``max_displacement_m``. A zero direction (no gravity) shows whether the
        initial overlap alone pushes the object out."""
        c = self.client
        steps = int(round(duration_s / TIME_STEP_S))
        bodies = self._add_hand(pieces)
        c.setGravity(0.0, 0.0, 0.0)
        start = c.saveState()
        com0 = np.asarray(c.getBasePositionAndOrientation(self.object)[0])
        directions = np.asarray(directions, np.float64).reshape(-1, 3)
        out = np.zeros(len(directions))
        try:
            for k, direction in enumerate(directions):
                c.restoreState(start)
                c.setGravity(*(GRAVITY * direction).tolist())
                worst = 0.0
                for _ in range(steps):
                    c.stepSimulation()
                    com = np.asarray(c.getBasePositionAndOrientation(self.object)[0])
                    worst = max(worst, float(np.linalg.norm(com - com0)))
                    if worst >= max_displacement_m:
                        break
                out[k] = worst
        finally:
            c.restoreState(start)
            c.removeState(start)
            for body in bodies:
                c.removeBody(body)
        return out


def hold_test(
    sim_object: SimObject,
    hand_vertices: np.ndarray,
    bones: np.ndarray,
    duration_s: float = HOLD_DURATION_S,
    max_displacement_m: float = HOLD_MAX_DISPLACEMENT_M,
    friction: float = LATERAL_FRICTION,
) -> HoldResults:
    """Hold test of hands ``hand_vertices`` (n, V, 3), object frame, metres, around
    ``sim_object`` (in its object frame); ``bones`` (V,) the skinning bone of every vertex
    (:func:`hand_bones`). See the module docstring for the rule.

    Raises ConfigError for mismatched shapes or bad settings, DataError (from
    :meth:`SimObject.from_record`) for an object without hulls or mass.
    """
    t0 = time.perf_counter()
    v = np.asarray(hand_vertices, np.float64)
    problems = []
    if v.ndim != 3 or v.shape[2] != 3:
        problems.append(f"hand_vertices must be (n, V, 3), got {v.shape}")
    elif len(np.asarray(bones)) != v.shape[1]:
        problems.append(f"bones has {len(np.asarray(bones))} entries for {v.shape[1]} vertices")
    if not duration_s > 0:
        problems.append(f"duration_s must be > 0, got {duration_s}")
    if not max_displacement_m > 0:
        problems.append(f"max_displacement_m must be > 0, got {max_displacement_m}")
    if not 0 <= friction <= MAX_FRICTION:
        problems.append(f"friction must be in [0, {MAX_FRICTION:g}], got {friction}")
    if not isinstance(sim_object, SimObject):
        problems.append(f"sim_object must be a SimObject, got {type(sim_object).__name__}")
    if problems:
        raise ConfigError("hold_test: " + "; ".join(problems))
    disp = np.zeros((len(v), len(HOLD_DIRECTIONS)))
    if len(v):
        with HoldSim(sim_object, friction) as sim:
            for i, hand in enumerate(v):
                disp[i] = sim.run(hand_pieces(hand, bones), duration_s, max_displacement_m)
    return HoldResults(
        held=held_rule(disp, max_displacement_m),
        displacement_mm=disp * 1e3,
        seconds=time.perf_counter() - t0,
        params=hold_params(duration_s, max_displacement_m, friction),
    )


class HoldFilter:
    """The hold test as :func:`~cograsp.datagen.hand_grasps.synthesize_hand_grasps`'s ``keep``
    (``hands.keep_held``): called with hands' vertices (k, V, 3), returns their ``held`` (k,)
    and counts every hand it tested (``tested``, ``held``, ``seconds`` over all calls), so a
    synthesis can go on until enough hands hold. The settings as :func:`hold_test`'s."""

    def __init__(self, sim_object: SimObject, bones: np.ndarray, friction: float = LATERAL_FRICTION):
        self.sim_object, self.bones, self.friction = sim_object, bones, friction
        self.params = hold_params(friction=friction)
        self.tested = self.held = 0
        self.seconds = 0.0

    def __call__(self, hand_vertices: np.ndarray) -> np.ndarray:
        res = hold_test(self.sim_object, hand_vertices, self.bones, friction=self.friction)
        self.tested += len(res.held)
        self.held += int(res.held.sum())
        self.seconds += res.seconds
        return res.held

    @property
    def rate(self) -> float:
        """Share of the tested hands that held (NaN before any)."""
        return self.held / self.tested if self.tested else float("nan")
