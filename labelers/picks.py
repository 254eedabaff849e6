"""Simulated UR5e + Robotiq 2F-85 pick checks: kinematics gate, free-floating gripper dynamics.

A pick check answers, for each robot grasp of one object (object frame, ``R = [b, a x b, a]``,
``T`` = gripper base) and each trial (object yaw and position, robot base placement, human
hand):

1. **Kinematics** (:mod:`cograsp.labelers.ur5e`): can the UR5e reach the pre-grasp (0.10 m back
   along ``a``) and the grasp with an elbow-up, continuous, analytic-IK path; do the arm and
   gripper stay clear of the table; do they touch the human hand at its predicted pose.
2. **Dynamics** (:class:`GripperSim`): does the grasp hold? A free-floating airo-models 2F-85
   in a PyBullet DIRECT client, moved by a fixed world constraint, approaches, closes in
   "follow" mode, lifts, shakes and holds (every number below is DESIGN.md's measured setup,
   "A pick check that earned trust"). Stable = the object touches a pad or inner finger on
   both sides and its centre ended >= 7.5 cm above its start.
3. **Region** (:func:`region_clear`): no gripper surface point within ``region_threshold_m``
   (1 cm) of the object's human grasp region at the grasp; with the hand free of the gripper at
   the grasp this is *leaves the human grasp region free*.

Yaw about the world vertical and a shift on the table change neither gravity nor the contact
with the table, so the dynamics runs once per grasp (object in its resting pose) and its
outcome is shared by all trials; with ``execution_noise`` (on by default) it runs per trial
on a perturbed grasp instead. ``docs/picks.md`` gives the reasons for every number.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cograsp.datagen.gripper import Gripper, load_gripper
from cograsp.datagen.physics import (  # noqa: F401  (re-exported: labelers.picks.SimObject)
    CYLINDER_SIDES,
    GRAVITY,
    LATERAL_FRICTION,
    SOLVER_ITERATIONS,
    TIME_STEP_S,
    BulletSession,
    SimObject,
    create_object_body,
    write_hulls_obj,
)
from cograsp.errors import ConfigError, DataError
from cograsp.extras import require, silence_native_output
from cograsp.labelers.ur5e import (
    PREGRASP_DISTANCE_M,
    ROBOT_FROM_IK,
    TOOL0_FROM_GRIPPER_BASE,
    ArmScene,
    Placement,
    approach_path,
    pose_from_pybullet,
    robot_placement,
)
from cograsp.records import CATEGORIES, ObjectRecord
from cograsp.schema import Dataset, FileKind, register

# ---------------------------------------------------------------------------------------------
# Physics and phases (DESIGN.md, "A pick check that earned trust"), in one place; time step,
# solver iterations, gravity and friction are cograsp.datagen.physics's (shared).
# ---------------------------------------------------------------------------------------------
CONSTRAINT_FORCE_N = 2000.0  # fixed world constraint that carries the free gripper
PAD_MASS_KG = 0.01  # the airo pad links have no <inertial>; PyBullet would make them 1 kg
ROOT_MASS_KG = 0.1  # the gripper's root link (no <inertial> either)
ROOT_INERTIA = (1e-4, 1e-4, 1e-4)  # kg m^2, a 0.1 kg body of about 5 cm
PAD_STIFFNESS = 1e5  # pads only: contact stiffness (N/m) ...
PAD_DAMPING = 1e3  # ... and damping (N s/m); rigid pads held 92-96% of good grasps
FINGER_CLOSED_RAD = 0.8  # finger_joint target when closing (its URDF upper limit)
FINGER_FORCE_NM = 5.0  # finger_joint motor: ~56 N per pad
FINGER_MAX_VELOCITY = 2.0  # rad/s
FINGER_GAIN = 1.0  # position gain of every finger motor
MIMIC_FORCE_NM = 100.0  # the five mimic joints follow multiplier x measured finger_joint
OPEN_MARGIN_M = 0.005  # start this much wider than the grasp's opening (clipped to the stroke)
APPROACH_S = 0.30  # pre-grasp -> grasp, smoothstep
PAUSE_S = 0.05
CLOSE_S = 0.45
SETTLE_S = 0.15
LIFT_M = 0.15
LIFT_S = 0.40  # smoothstep
SHAKE_CYCLE_S = 0.25  # six single sine cycles:
SHAKE_TRANSLATION_M = 0.01  # along world x, y, z
SHAKE_ROTATION_RAD = 0.12  # about the gripper's closing, lateral and approach axes
HOLD_S = 0.30
LIFT_SUCCESS_M = 0.075  # object centre at least this far above its start at the end
REGION_THRESHOLD_M = 0.01  # gripper points closer than this to the human region occupy it
REGION_POINTS = 2048  # gripper surface samples in the region test
REGION_SAMPLE_SPACING_M = 0.001  # region surface samples this dense (KD-tree distances)
REGION_MAX_SAMPLES = 200_000
PARK_POSITION = (0.0, 0.0, 3.0)  # gripper parked here while the scene is set up
SETTLE_OBJECT_S = 0.25  # the object settles on its support once before any pick
TABLE_HALF_EXTENTS_M = (1.0, 1.0, 0.05)
LEFT_LINKS = ("left_inner_finger", "left_inner_finger_pad")
RIGHT_LINKS = ("right_inner_finger", "right_inner_finger_pad")
PAD_LINKS = ("left_inner_finger_pad", "right_inner_finger_pad")
FAILURE_TYPES = ("none", "unreachable", "table collision", "hand contact", "drop")
DEFAULT_TRIALS = 3
# Execution noise of a pick, uniform +- per axis on the grasp pose (metres; radians of each
# rotation-vector component, |rotation| <= 3 deg): the noise the calibration's good grasps were
# drawn with, so every trial is its own simulation and the calibrated accuracy still holds
# (docs/picks.md, "Execution noise"); the default of check.execution_noise too.
DEFAULT_EXECUTION_NOISE = (0.002, 0.03)


def _steps(seconds: float) -> int:
    return int(round(seconds / TIME_STEP_S))


# ---------------------------------------------------------------------------------------------
# Objects in the simulation (SimObject and its body: cograsp.datagen.physics, shared with the
# hand-grasp hold test)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Post:
    """A narrow cylindrical post standing on the table (calibration objects rest on it):
    radius and height in metres; its top is at ``z = height``."""

    radius_m: float
    height_m: float


# ---------------------------------------------------------------------------------------------
# The dynamics scene
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DynamicsOutcome:
    """One simulated grasp.

    stable : both sides touch the object at the end and its centre rose >= LIFT_SUCCESS_M
    contact_left, contact_right : a left / right pad or inner finger touches the object at the end
    lift_m : rise of the object's centre of mass from the start to the end, metres
    slip_mm : motion of the object's centre in the gripper frame from the end of the settle
        (grasp established) to the end of the hold, millimetres
    displacement_mm : motion of the object's centre in the world from the start to the end of
        the settle (how far approach and closing pushed it), millimetres
    seconds : wall time of the simulation (not deterministic)
    """

    stable: bool
    contact_left: bool
    contact_right: bool
    lift_m: float
    slip_mm: float
    displacement_mm: float
    seconds: float


def smoothstep(s: np.ndarray) -> np.ndarray:
    """3 s^2 - 2 s^3 of s clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _axis_rotation(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()


def pick_trajectory(world_from_base: np.ndarray, pad_mid_world: np.ndarray) -> dict[str, Any]:
    """Gripper-base targets for every step of a pick (world frame).

    world_from_base : (4, 4) gripper base at the grasp; its z axis is the approach ``a`` and
        its x axis (within 0.05 deg) the closing axis ``b``.
    pad_mid_world : (3,) pad-centre midpoint at the grasp: the centre of the shake rotations.

    Returns ``positions`` (N, 3), ``rotations`` (N, 3, 3) and the first step of each phase
    (``phases``: name -> (start, stop)).
    """
    g = np.asarray(world_from_base, np.float64)
    r0, t0 = g[:3, :3], g[:3, 3]
    a = r0[:, 2]
    segments, rots, phases = [], [], {}

    def add(name, pos, rot):
        start = sum(len(s) for s in segments)
        segments.append(pos)
        rots.append(rot)
        phases[name] = (start, start + len(pos))

    def hold(n, pos):
        return np.repeat(pos[None], n, 0), np.repeat(r0[None], n, 0)

    n = _steps(APPROACH_S)
    s = smoothstep(np.arange(1, n + 1) / n)
    add("approach", t0 - (1.0 - s)[:, None] * PREGRASP_DISTANCE_M * a, np.repeat(r0[None], n, 0))
    for name, sec in (("pause", PAUSE_S), ("close", CLOSE_S), ("settle", SETTLE_S)):
        add(name, *hold(_steps(sec), t0))
    n = _steps(LIFT_S)
    s = smoothstep(np.arange(1, n + 1) / n)
    up = np.array([0.0, 0.0, 1.0])
    add("lift", t0 + s[:, None] * LIFT_M * up, np.repeat(r0[None], n, 0))
    lifted, centre = t0 + LIFT_M * up, np.asarray(pad_mid_world, np.float64) + LIFT_M * up
    n = _steps(SHAKE_CYCLE_S)
    wave = np.sin(2.0 * math.pi * np.arange(1, n + 1) / n)
    for i, axis in enumerate(np.eye(3)):
        add(
            f"shake_t{i}",
            lifted + SHAKE_TRANSLATION_M * wave[:, None] * axis,
            np.repeat(r0[None], n, 0),
        )
    for i, axis in enumerate((r0[:, 0], r0[:, 1], r0[:, 2])):  # b, a x b, a
        rot = _axis_rotation(axis, SHAKE_ROTATION_RAD * wave)
        add(f"shake_r{i}", centre + np.einsum("nij,j->ni", rot, lifted - centre), rot @ r0)
    add("hold", *hold(_steps(HOLD_S), lifted))
    return {
        "positions": np.concatenate(segments),
        "rotations": np.concatenate(rots),
        "phases": phases,
    }


class GripperSim(BulletSession):
    """A PyBullet DIRECT client with the free-floating airo 2F-85, the table (and an optional
    post) and one object; :meth:`simulate` runs one pick from the same saved start state.

    sim_object : SimObject
    world_from_object : (4, 4) the object's resting pose (it settles once, for
        ``SETTLE_OBJECT_S``, before the start state is saved)
    post : Post, optional
    gui : connect ``pybullet.GUI`` and run in real time (for watching one pick)
    """

    def __init__(
        self,
        sim_object: SimObject,
        world_from_object: np.ndarray,
        post: Post | None = None,
        gui: bool = False,
    ) -> None:
        pybullet = require("pybullet", extra="sim")
        from pybullet_utils.bullet_client import BulletClient

        self._p = pybullet
        self.gui = bool(gui)
        self.gripper_model: Gripper = load_gripper("robotiq_2f85")
        with silence_native_output():
            self.client = BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
            c = self.client
            c.setPhysicsEngineParameter(
                fixedTimeStep=TIME_STEP_S,
                numSolverIterations=SOLVER_ITERATIONS,
                deterministicOverlappingPairs=1,
            )
            c.setGravity(0.0, 0.0, -GRAVITY)
            self.gripper = c.loadURDF(
                str(self.gripper_model.description.urdf_path),
                basePosition=PARK_POSITION,
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
            )
        self._setup_gripper()
        table = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS_M)
        self.table = c.createMultiBody(0.0, table, basePosition=[0, 0, -TABLE_HALF_EXTENTS_M[2]])
        self.post = None
        if post is not None:
            shape = c.createCollisionShape(
                pybullet.GEOM_CYLINDER, radius=post.radius_m, height=post.height_m
            )
            self.post = c.createMultiBody(
                0.0, shape, basePosition=[*np.asarray(world_from_object)[:2, 3], post.height_m / 2]
            )
        self.sim_object = sim_object
        self.object, self.object_from_com = self._create_object(sim_object, world_from_object)
        self._constraint = c.createConstraint(
            self.gripper,
            -1,
            -1,
            -1,
            pybullet.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            PARK_POSITION,
            [0, 0, 0, 1],
        )
        c.changeConstraint(
            self._constraint, PARK_POSITION, [0, 0, 0, 1], maxForce=CONSTRAINT_FORCE_N
        )
        for _ in range(_steps(SETTLE_OBJECT_S)):
            c.stepSimulation()
        self._start_state = c.saveState()

    # -- set-up -----------------------------------------------------------------------------
    def _setup_gripper(self) -> None:
        c, p, g = self.client, self._p, self.gripper
        joints = {c.getJointInfo(g, i)[1].decode(): i for i in range(c.getNumJoints(g))}
        links = {c.getJointInfo(g, i)[12].decode(): i for i in range(c.getNumJoints(g))}
        tree = self.gripper_model.tree
        actuated = self.gripper_model.description.actuated_joint
        self._finger = joints[actuated]
        self._mimic = [
            (joints[j.name], j.mimic[1], j.mimic[2])
            for j in tree.joints
            if j.mimic is not None and j.mimic[0] == actuated and j.name in joints
        ]
        self._left = {links[n] for n in LEFT_LINKS}
        self._right = {links[n] for n in RIGHT_LINKS}
        # switch off the default velocity motors of every joint
        n = c.getNumJoints(g)
        c.setJointMotorControlArray(g, list(range(n)), p.VELOCITY_CONTROL, forces=[0.0] * n)
        c.changeDynamics(g, -1, mass=ROOT_MASS_KG, localInertiaDiagonal=ROOT_INERTIA)
        for link in range(-1, n):
            c.changeDynamics(
                g,
                link,
                lateralFriction=LATERAL_FRICTION,
                spinningFriction=0.0,
                rollingFriction=0.0,
                frictionAnchor=0,
            )
        for name in PAD_LINKS:
            size = np.array([0.022, 0.00635, 0.0375])  # the URDF pad box
            inertia = PAD_MASS_KG / 12.0 * (size[[1, 0, 0]] ** 2 + size[[2, 2, 1]] ** 2)
            c.changeDynamics(
                g,
                links[name],
                mass=PAD_MASS_KG,
                localInertiaDiagonal=inertia.tolist(),
                contactStiffness=PAD_STIFFNESS,
                contactDamping=PAD_DAMPING,
            )

    def _create_object(self, obj: SimObject, world_from_object: np.ndarray):
        return create_object_body(self.client, obj, world_from_object)

    # -- state ------------------------------------------------------------------------------
    def object_pose(self) -> np.ndarray:
        """``world_from_object`` (4, 4) now."""
        pos, quat = self.client.getBasePositionAndOrientation(self.object)
        return pose_from_pybullet(pos, quat) @ np.linalg.inv(self.object_from_com)

    def object_center(self) -> np.ndarray:
        """(3,) world position of the object's centre of mass now."""
        return np.asarray(self.client.getBasePositionAndOrientation(self.object)[0])

    def gripper_pose(self) -> np.ndarray:
        """``world_from_base`` (4, 4) of the gripper base now."""
        pos, quat = self.client.getBasePositionAndOrientation(self.gripper)
        return pose_from_pybullet(pos, quat)

    def finger_angles(self) -> np.ndarray:
        """(1 + k,) measured finger_joint then mimic-joint angles, radians."""
        joints = [self._finger] + [j for j, _, _ in self._mimic]
        return np.array([s[0] for s in self.client.getJointStates(self.gripper, joints)])

    def mimic_multipliers(self) -> np.ndarray:
        """(k,) URDF ``<mimic>`` multipliers of the joints returned after finger_joint."""
        return np.array([m for _, m, _ in self._mimic])

    def contacts(self) -> tuple[bool, bool]:
        """(a left pad or inner finger touches the object, a right one does)."""
        pts = self.client.getContactPoints(bodyA=self.object, bodyB=self.gripper)
        links = {p[4] for p in pts}
        return bool(links & self._left), bool(links & self._right)

    # -- one pick ---------------------------------------------------------------------------
    def _drive_finger(self, target_rad: float) -> None:
        """Position-control the actuated finger joint towards ``target_rad`` (the mimic joints
        follow it step by step in :meth:`simulate`)."""
        self.client.setJointMotorControl2(
            self.gripper,
            self._finger,
            self._p.POSITION_CONTROL,
            targetPosition=target_rad,
            force=FINGER_FORCE_NM,
            maxVelocity=FINGER_MAX_VELOCITY,
            positionGain=FINGER_GAIN,
        )

    def simulate(
        self, world_from_gripper: np.ndarray, opening: float, record_fingers: bool = False
    ) -> DynamicsOutcome | tuple[DynamicsOutcome, np.ndarray]:
        """Run one pick from the saved start state.

        world_from_gripper : (4, 4) grasp pose in the world, gripper frame ``[b, a x b, a]``,
            origin the gripper base.
        opening : the grasp's opening, metres; the gripper starts ``OPEN_MARGIN_M`` wider.
        record_fingers : also return (N_close, 1 + k) measured finger angles during closing.
        """
        t_start = time.perf_counter()
        c, p, g = self.client, self._p, self.gripper
        model = self.gripper_model
        c.restoreState(self._start_state)
        world_from_gripper = np.asarray(world_from_gripper, np.float64)
        world_from_base = world_from_gripper @ np.linalg.inv(model.base_from_gripper)
        q_open = float(model.joint_from_opening(np.array([opening + OPEN_MARGIN_M]))[0])
        pad_mid = world_from_gripper @ np.append(model.pad_midpoint(np.array([opening]))[0], 1.0)
        traj = pick_trajectory(world_from_base, pad_mid[:3])
        quats = Rotation.from_matrix(traj["rotations"]).as_quat()
        positions = traj["positions"]
        start = world_from_base.copy()
        start[:3, 3] -= PREGRASP_DISTANCE_M * world_from_base[:3, 2]  # the pre-grasp
        start_quat = Rotation.from_matrix(start[:3, :3]).as_quat().tolist()
        c.resetBasePositionAndOrientation(g, start[:3, 3].tolist(), start_quat)
        c.resetBaseVelocity(g, [0, 0, 0], [0, 0, 0])
        c.resetJointState(g, self._finger, q_open, 0.0)
        for j, mult, offset in self._mimic:
            c.resetJointState(g, j, mult * q_open + offset, 0.0)
        c.changeConstraint(
            self._constraint, start[:3, 3].tolist(), start_quat, maxForce=CONSTRAINT_FORCE_N
        )
        mimic_joints = [j for j, _, _ in self._mimic]
        mults = [m for _, m, _ in self._mimic]
        offsets = [o for _, _, o in self._mimic]
        forces = [MIMIC_FORCE_NM] * len(mimic_joints)
        gains = [FINGER_GAIN] * len(mimic_joints)
        close_start, close_stop = traj["phases"]["close"]
        settle_stop = traj["phases"]["settle"][1]
        self._drive_finger(q_open)
        center0 = self.object_center()
        settled_rel = settled_center = None
        fingers = []
        for k in range(len(positions)):
            if k == close_start:
                self._drive_finger(FINGER_CLOSED_RAD)
            c.changeConstraint(
                self._constraint,
                positions[k].tolist(),
                quats[k].tolist(),
                maxForce=CONSTRAINT_FORCE_N,
            )
            q = c.getJointState(g, self._finger)[0]
            targets = [m * q + o for m, o in zip(mults, offsets, strict=True)]
            c.setJointMotorControlArray(
                g,
                mimic_joints,
                p.POSITION_CONTROL,
                targetPositions=targets,
                forces=forces,
                positionGains=gains,
            )
            c.stepSimulation()
            if record_fingers and close_start <= k < close_stop:
                fingers.append(self.finger_angles())
            if k == settle_stop - 1:
                settled_center = self.object_center()
                settled_rel = np.linalg.inv(self.gripper_pose()) @ np.append(settled_center, 1.0)
            if self.gui:
                time.sleep(TIME_STEP_S)
        center = self.object_center()
        rel = np.linalg.inv(self.gripper_pose()) @ np.append(center, 1.0)
        left, right = self.contacts()
        lift = float(center[2] - center0[2])
        out = DynamicsOutcome(
            stable=bool(left and right and lift >= LIFT_SUCCESS_M),
            contact_left=left,
            contact_right=right,
            lift_m=lift,
            slip_mm=float(np.linalg.norm(rel[:3] - settled_rel[:3]) * 1e3),
            displacement_mm=float(np.linalg.norm(settled_center - center0) * 1e3),
            seconds=time.perf_counter() - t_start,
        )
        if record_fingers:
            return out, np.array(fingers)
        return out


# ---------------------------------------------------------------------------------------------
# The human grasp region
# ---------------------------------------------------------------------------------------------
def region_samples(record: ObjectRecord, spacing_m: float = REGION_SAMPLE_SPACING_M) -> np.ndarray:
    """(k, 3) points on the human grasp region faces (object frame), about ``spacing_m``
    apart, plus the region's vertices; (0, 3) when the object has no region."""
    mask = np.asarray(record.region_mask, bool)
    if not mask.any():
        return np.zeros((0, 3))
    v, f = np.asarray(record.vertices, np.float64), np.asarray(record.faces, np.int64)[mask]
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    count = int(min(REGION_MAX_SAMPLES, max(1, area.sum() / spacing_m**2)))
    rng = np.random.default_rng(0)  # a fixed, even-ish sample of a fixed surface
    face = (
        rng.choice(len(f), size=count, p=area / area.sum())
        if area.sum() > 0
        else np.zeros(count, np.int64)
    )
    r1, r2 = rng.random(count), rng.random(count)
    fold = r1 + r2 > 1.0
    r1[fold], r2[fold] = 1.0 - r1[fold], 1.0 - r2[fold]
    t = tri[face]
    pts = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    return np.concatenate([pts, v[np.unique(f)]])


def region_clear(
    record: ObjectRecord,
    poses: np.ndarray,
    openings: np.ndarray,
    threshold_m: float = REGION_THRESHOLD_M,
    n_points: int = REGION_POINTS,
    gripper: Gripper | None = None,
) -> np.ndarray:
    """(m,) bool: no gripper surface point within ``threshold_m`` of the human grasp region.

    poses : (m, 4, 4) object_from_gripper; openings : (m,) metres (the gripper is posed at
    the grasp's opening). Distances go to dense region samples (:func:`region_samples`), so
    they overestimate the true distance by at most about the sample spacing (1 mm). An object
    without a region is clear for every grasp.
    """
    poses, openings = _check_grasps(poses, openings)
    samples = region_samples(record)
    if len(samples) == 0 or len(poses) == 0:
        return np.ones(len(poses), bool)
    gripper = gripper or load_gripper("robotiq_2f85")
    tree = cKDTree(samples)
    pts = gripper.posed_points(poses, openings, n_points)  # (m, n, 3) object frame
    dist, _ = tree.query(pts.reshape(-1, 3), distance_upper_bound=threshold_m)
    return ~np.isfinite(dist.reshape(len(poses), -1)).any(axis=1)


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------
# per-trial arrays of a check: where the object and the robot were put and which hand was there
TRIAL_ARRAYS = ("object_yaw", "object_offset", "base_distance", "base_azimuth", "hand_index")


@dataclass(frozen=True)
class PickResults:
    """Pick-check outcomes of one object: m grasps x T trials (``picks.h5``).

    reachable : (m, T) bool           IK path (pre-grasp -> grasp), elbow-up, continuous
    table_free : (m, T) bool          arm >= 1 cm and gripper out of the table along it
    hand_contact : (m, T) bool        arm or gripper touches the trial's hand along it
    region_clear : (m,) bool          no gripper point within region_threshold_m of the region
    region_free : (m, T) bool         region_clear and the gripper off the hand at the grasp
                                      (*leaves the human grasp region free*)
    simulated : (m, T) bool           the dynamics ran for this pick
    stable : (m, T) bool              the grasp held (False where not simulated)
    slip_mm : (m, T) float            object motion in the gripper frame, settle -> hold end
    displacement_mm : (m, T) float    object motion in the world, start -> end of settle
    lift_m : (m, T) float             rise of the object's centre at the end, metres
    failure : (m, T) int8             index into FAILURE_TYPES (first that applies)
    joints : (m, T, 6) float          UR5e joints at the grasp, radians (NaN if unreachable)
    object_yaw : (T,) rad, object_offset : (T, 2) m      the trial's object placement
    base_distance : (T,) m, base_azimuth : (T,) rad      the trial's robot placement
    hand_index : (T,) int             hand of the trial (-1: no hands)
    poses : (m, 4, 4), openings : (m,)  the checked grasps (object_from_gripper, metres)
    object_from_tool0 : (m, 4, 4)     each grasp as the UR5e tool0 (flange) pose, object frame
    world_from_robot : (T, 4, 4)      the trial's UR5e ``base_link`` on the table
    base_from_tool0 : (m, T, 4, 4)    tool0 at the grasp in the UR controller's ``base`` frame
                                      (the pose a real UR5e is commanded to; zero TCP offset)
    params : dict                     effective parameters (JSON)
    seconds : dict                    wall times (not deterministic)
    """

    object_id: str
    reachable: np.ndarray
    table_free: np.ndarray
    hand_contact: np.ndarray
    region_clear: np.ndarray
    region_free: np.ndarray
    simulated: np.ndarray
    stable: np.ndarray
    slip_mm: np.ndarray
    displacement_mm: np.ndarray
    lift_m: np.ndarray
    failure: np.ndarray
    joints: np.ndarray
    object_yaw: np.ndarray
    object_offset: np.ndarray
    base_distance: np.ndarray
    base_azimuth: np.ndarray
    hand_index: np.ndarray
    poses: np.ndarray
    openings: np.ndarray
    object_from_tool0: np.ndarray
    world_from_robot: np.ndarray
    base_from_tool0: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict, compare=False)

    _ARRAYS = (
        "reachable",
        "table_free",
        "hand_contact",
        "region_clear",
        "region_free",
        "simulated",
        "stable",
        "slip_mm",
        "displacement_mm",
        "lift_m",
        "failure",
        "joints",
        "object_yaw",
        "object_offset",
        "base_distance",
        "base_azimuth",
        "hand_index",
        "poses",
        "openings",
        "object_from_tool0",
        "world_from_robot",
        "base_from_tool0",
    )
    # arrays whose first axis is the grasp: all but the trials' placements and hands
    _PER_GRASP = tuple(n for n in _ARRAYS if n not in (*TRIAL_ARRAYS, "world_from_robot"))

    @property
    def shape(self) -> tuple[int, int]:
        """(m, T)."""
        return tuple(self.reachable.shape)

    @property
    def success(self) -> np.ndarray:
        """(m, T) bool: no failure of any type."""
        return self.failure == 0

    @property
    def both(self) -> np.ndarray:
        """(m, T) bool: the paper's Table-2 success, *stable and leaves the human grabbing
        portion free*: the pick went through (reachable, clear of the table and the hand), the
        grasp held, and the gripper leaves the region free."""
        return (self.failure == 0) & self.stable & self.region_free

    @property
    def noisy(self) -> bool:
        """The check ran with execution noise: every (grasp, trial) is its own simulation."""
        return any(float(x) > 0 for x in self.params.get("execution_noise", [0.0, 0.0]))

    def subset(self, rows: Sequence[int] | np.ndarray) -> PickResults:
        """These grasps (rows, in this order) with all their trials; the trials are unchanged."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.shape[0]):
            raise ConfigError(f"{self.object_id}: rows {rows.tolist()} outside 0..{self.shape[0] - 1}")
        picked = {name: np.asarray(getattr(self, name))[rows] for name in self._PER_GRASP}
        return replace(self, **picked)

    def stable_samples(self) -> np.ndarray:
        """Independent stability outcomes, for rates and their intervals: one per simulated
        (grasp, trial) when the check ran with execution noise, else one per simulated grasp
        (its trials share one simulation, so counting each would overstate the sample)."""
        if self.noisy:
            return self.stable[self.simulated]
        sim = self.simulated.any(axis=1)
        return self.stable[sim, np.argmax(self.simulated[sim], axis=1)]

    def failure_names(self) -> np.ndarray:
        """(m, T) str: the failure type of every pick."""
        return np.asarray(FAILURE_TYPES, dtype=object)[self.failure]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Datasets for ``picks.h5``."""
        return {name: np.asarray(getattr(self, name)) for name in self._ARRAYS}

    def to_attrs(self) -> dict[str, Any]:
        return {
            "object_id": self.object_id,
            "failure_types": json.dumps(FAILURE_TYPES),
            "params": json.dumps(self.params, default=float),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> PickResults:
        names = json.loads(attrs.get("failure_types", json.dumps(FAILURE_TYPES)))
        if list(names) != list(FAILURE_TYPES):
            raise DataError(f"picks: failure types {names} differ from {list(FAILURE_TYPES)}")
        return cls(
            object_id=str(attrs.get("object_id", "")),
            params=json.loads(attrs.get("params", "{}")),
            **{name: np.asarray(arrays[name]) for name in cls._ARRAYS},
        )


PICKS = FileKind(
    kind="picks",
    filename="picks.h5",
    stage="check",
    doc="Simulated UR5e + Robotiq 2F-85 pick checks of one object's grasps: kinematics (analytic "
    "IK, static collisions with the table and the human hand) per trial, free-floating "
    "gripper dynamics per grasp, and whether each grasp leaves the human grasp region free.",
    datasets=(
        Dataset("reachable", "b1", ("M", "T"), "elbow-up continuous IK path pre-grasp -> grasp"),
        Dataset(
            "table_free",
            "b1",
            ("M", "T"),
            "arm >= 1 cm, gripper out of the table along the approach",
        ),
        Dataset(
            "hand_contact",
            "b1",
            ("M", "T"),
            "arm or gripper touches the trial's hand on the approach",
        ),
        Dataset(
            "region_clear",
            "b1",
            ("M",),
            "no gripper point within the threshold of the human grasp region",
        ),
        Dataset(
            "region_free",
            "b1",
            ("M", "T"),
            "region_clear and the gripper off the hand at the grasp",
        ),
        Dataset("simulated", "b1", ("M", "T"), "the dynamics ran for this pick"),
        Dataset("stable", "b1", ("M", "T"), "both sides touch and the object rose >= 7.5 cm"),
        Dataset(
            "slip_mm",
            "f8",
            ("M", "T"),
            "object motion relative to the gripper, settle -> hold end, mm",
        ),
        Dataset(
            "displacement_mm", "f8", ("M", "T"), "object motion in the world before the lift, mm"
        ),
        Dataset("lift_m", "f8", ("M", "T"), "rise of the object's centre at the end, metres"),
        Dataset("failure", "i1", ("M", "T"), "index into attr failure_types"),
        Dataset(
            "joints",
            "f8",
            ("M", "T", 6),
            "UR5e joints at the grasp, radians (NaN: unreachable)",
            allow_nan=True,
        ),
        Dataset("object_yaw", "f8", ("T",), "object yaw about the world vertical, radians"),
        Dataset("object_offset", "f8", ("T", 2), "object shift on the table, metres", "world"),
        Dataset("base_distance", "f8", ("T",), "robot base to object, metres"),
        Dataset("base_azimuth", "f8", ("T",), "robot base azimuth about the object, radians"),
        Dataset("hand_index", "i8", ("T",), "row in hands.h5 of the trial's hand (-1: none)"),
        Dataset("poses", "f8", ("M", 4, 4), "the checked grasps", "object<-gripper"),
        Dataset("openings", "f8", ("M",), "their openings, metres"),
        Dataset("object_from_tool0", "f8", ("M", 4, 4),
                "each grasp as the UR5e tool0 (flange) pose, 2F-85 bolted on", "object<-tool0"),
        Dataset("world_from_robot", "f8", ("T", 4, 4), "the trial's UR5e base_link", "world<-robot"),
        Dataset("base_from_tool0", "f8", ("M", "T", 4, 4),
                "tool0 at the grasp in the UR controller's base frame (zero TCP)", "base<-tool0"),
    ),
    attrs={
        "failure_types": "JSON list: none, unreachable, table collision, hand contact, drop",
        "params": "JSON of the check's effective parameters",
    },
)
register(PICKS)


def _check_grasps(poses, openings) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(poses, np.float64)
    openings = np.asarray(openings, np.float64).reshape(-1)
    problems = []
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        problems.append(f"poses must be (m, 4, 4), got {poses.shape}")
    elif len(openings) != len(poses):
        problems.append(f"{len(poses)} poses but {len(openings)} openings")
    elif not (np.all(np.isfinite(poses)) and np.all(np.isfinite(openings))):
        problems.append("poses and openings must be finite")
    elif np.any(openings <= 0):
        problems.append("openings must be > 0")
    if problems:
        raise ConfigError("; ".join(problems))
    return poses, openings


# ---------------------------------------------------------------------------------------------
# The check
# ---------------------------------------------------------------------------------------------
def _yaw_about(world_from_object: np.ndarray, yaw: float, offset_xy: np.ndarray) -> np.ndarray:
    """The object turned by yaw about the world vertical through its origin, then shifted."""
    turn = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    turn[:2, :2] = [[c, -s], [s, c]]
    out = world_from_object.copy()
    out[:3, :3] = turn[:3, :3] @ out[:3, :3]
    out[:2, 3] += offset_xy
    return out


def check_picks(
    record: ObjectRecord,
    poses: np.ndarray,
    openings: np.ndarray,
    hands: tuple[np.ndarray, np.ndarray] | None,
    rng: np.random.Generator,
    *,
    trials: int = DEFAULT_TRIALS,
    placement: Placement | None = None,
    region_threshold_m: float = REGION_THRESHOLD_M,
    dynamics: str = "all",
    execution_noise: tuple[float, float] = DEFAULT_EXECUTION_NOISE,
    gui: bool = False,
) -> PickResults:
    """Simulated UR5e pick checks of one object's robot grasps.

    Parameters
    ----------
    record : ObjectRecord
        The object (collision hulls, mass, inertia, resting pose, human grasp region).
    poses : (m, 4, 4) float
        ``object_from_gripper`` grasps, ``R = [b, a x b, a]``, origin the gripper base, metres.
    openings : (m,) float
        Grasp openings, metres (the gripper starts ``OPEN_MARGIN_M`` wider).
    hands : (vertices (n, V, 3) object frame, faces (F, 3)) or None
        Predicted human hands; each trial draws one (without replacement while it can).
    rng : numpy.random.Generator
        Source of every trial's object yaw and offset, robot placement, hand and noise.
    trials : int
        Trials per grasp (T).
    placement : Placement
        Robot and object placement ranges (default :class:`Placement()`).
    region_threshold_m : float
        Gripper points closer than this to the human grasp region occupy it (1 cm).
    dynamics : "all" | "reachable" | "none"
        Which grasps the free-gripper dynamics simulates: every grasp; those reachable
        without table collision in some trial; none (kinematics and region only).
    execution_noise : (metres, radians)
        ± uniform grasp-pose noise per trial and axis (translation of the gripper, rotation
        vector), default ``DEFAULT_EXECUTION_NOISE``: every (grasp, trial) is then its own
        simulation; (0, 0) runs the dynamics once per grasp and the trials share it.
    gui : bool
        Show the dynamics in a PyBullet GUI window in real time (for watching one pick).

    Returns
    -------
    PickResults
        (m, T) outcomes; failure is the first of unreachable, table collision, hand contact,
        drop that applies (``dynamics="none"`` never reports a drop).
    """
    poses, openings = _check_grasps(poses, openings)
    placement = placement or Placement()
    placement.validate()
    problems = []
    if trials < 1:
        problems.append(f"trials must be >= 1, got {trials}")
    if dynamics not in ("all", "reachable", "none"):
        problems.append(f"dynamics must be all, reachable or none, got {dynamics!r}")
    if not region_threshold_m >= 0:
        problems.append(f"region_threshold_m must be >= 0, got {region_threshold_m}")
    if len(execution_noise) != 2 or min(execution_noise) < 0:
        problems.append(f"execution_noise must be two values >= 0, got {execution_noise}")
    hand_vertices = hand_faces = None
    if hands is not None:
        hand_vertices = np.asarray(hands[0], np.float64)
        hand_faces = np.asarray(hands[1], np.int64)
        if hand_vertices.ndim != 3 or hand_vertices.shape[2] != 3 or len(hand_vertices) == 0:
            problems.append(f"hand vertices must be (n >= 1, V, 3), got {hand_vertices.shape}")
        elif (
            hand_faces.ndim != 2
            or hand_faces.shape[1] != 3
            or hand_faces.max(initial=-1) >= hand_vertices.shape[1]
            or hand_faces.min(initial=0) < 0
        ):
            problems.append(f"hand faces must be (F, 3) indices < {hand_vertices.shape[1]}")
    if problems:
        raise ConfigError("check_picks: " + "; ".join(problems))

    m, n_trials = len(poses), int(trials)
    gripper = load_gripper("robotiq_2f85")
    timings: dict[str, float] = {}

    # -- trials (all draws first, in a fixed order) ---------------------------------------
    p = placement
    yaw = rng.uniform(-p.object_yaw_range_rad, p.object_yaw_range_rad, n_trials)
    offset = rng.uniform(-p.object_offset_m, p.object_offset_m, (n_trials, 2))
    distance = p.base_distance_m + rng.uniform(
        -p.base_distance_jitter_m, p.base_distance_jitter_m, n_trials
    )
    azimuth = rng.uniform(-p.base_azimuth_jitter_rad, p.base_azimuth_jitter_rad, n_trials)
    if hand_vertices is None:
        hand_index = np.full(n_trials, -1, np.int64)
    else:
        n_h = len(hand_vertices)
        hand_index = np.concatenate([rng.permutation(n_h) for _ in range(-(-n_trials // n_h))])
        hand_index = hand_index[:n_trials].astype(np.int64)
    noisy = execution_noise[0] > 0 or execution_noise[1] > 0
    noise_t = (
        rng.uniform(-execution_noise[0], execution_noise[0], (m, n_trials, 3)) if noisy else None
    )
    noise_r = (
        rng.uniform(-execution_noise[1], execution_noise[1], (m, n_trials, 3)) if noisy else None
    )

    # -- region -------------------------------------------------------------------------------
    t0 = time.perf_counter()
    clear = region_clear(record, poses, openings, region_threshold_m, gripper=gripper)
    timings["region_s"] = time.perf_counter() - t0

    # -- kinematics -----------------------------------------------------------------------------
    t0 = time.perf_counter()
    reachable = np.zeros((m, n_trials), bool)
    table_free = np.zeros((m, n_trials), bool)
    hand_contact = np.zeros((m, n_trials), bool)
    grip_hand = np.zeros((m, n_trials), bool)
    joints = np.full((m, n_trials, 6), np.nan)
    gripper_from_tool0 = np.linalg.inv(TOOL0_FROM_GRIPPER_BASE @ gripper.base_from_gripper)
    object_from_tool0 = poses @ gripper_from_tool0
    world_from_robot = np.zeros((n_trials, 4, 4))
    base_from_tool0 = np.zeros((m, n_trials, 4, 4))
    start_q = gripper.joint_from_opening(np.minimum(openings + OPEN_MARGIN_M, gripper.stroke_m))
    gripper_from_base = np.linalg.inv(gripper.base_from_gripper)
    world0 = np.asarray(record.world_from_object, np.float64)
    if m:
        with ArmScene() as scene:
            for t in range(n_trials):
                world_from_object = _yaw_about(world0, yaw[t], offset[t])
                world_from_robot[t] = robot_placement(
                    world_from_object[:2, 3], distance[t], azimuth[t]
                )
                scene.set_robot(world_from_robot[t])
                ik_from_world = np.linalg.inv(world_from_robot[t] @ ROBOT_FROM_IK)
                base_from_tool0[:, t] = ik_from_world @ world_from_object @ object_from_tool0
                if hand_index[t] >= 0:
                    v = hand_vertices[hand_index[t]]
                    scene.set_hand(
                        v @ world_from_object[:3, :3].T + world_from_object[:3, 3], hand_faces
                    )
                for i in range(m):
                    base = world_from_object @ poses[i] @ gripper_from_base
                    path = approach_path(base, base[:3, 2])
                    res = scene.check_path(path, float(start_q[i]))
                    reachable[i, t], table_free[i, t] = res.reachable, res.table_free
                    hand_contact[i, t] = res.hand_contact
                    grip_hand[i, t] = res.gripper_hand_contact_at_grasp
                    joints[i, t] = res.joints[-1]
    timings["kinematics_s"] = time.perf_counter() - t0

    # -- dynamics -----------------------------------------------------------------------------
    t0 = time.perf_counter()
    simulated = np.zeros((m, n_trials), bool)
    stable = np.zeros((m, n_trials), bool)
    slip = np.full((m, n_trials), np.nan)
    displacement = np.full((m, n_trials), np.nan)
    lift = np.full((m, n_trials), np.nan)
    if dynamics == "all":
        todo = np.ones(m, bool)
    elif dynamics == "reachable":
        todo = (reachable & table_free).any(axis=1)
    else:
        todo = np.zeros(m, bool)
    if todo.any():
        with GripperSim(SimObject.from_record(record), world0, gui=gui) as sim:
            for i in np.flatnonzero(todo):
                for t in range(n_trials if noisy else 1):
                    pose = poses[i]
                    if noisy:
                        pose = pose.copy()
                        pose[:3, :3] = (
                            Rotation.from_rotvec(noise_r[i, t]).as_matrix() @ pose[:3, :3]
                        )
                        pose[:3, 3] += noise_t[i, t]
                    out = sim.simulate(world0 @ pose, float(openings[i]))
                    cols = [t] if noisy else slice(None)
                    simulated[i, cols] = True
                    stable[i, cols] = out.stable
                    slip[i, cols] = out.slip_mm
                    displacement[i, cols] = out.displacement_mm
                    lift[i, cols] = out.lift_m
    timings["dynamics_s"] = time.perf_counter() - t0
    timings["simulated_picks"] = float(simulated.sum() if noisy else todo.sum())

    failure = np.zeros((m, n_trials), np.int8)
    failure[simulated & ~stable] = FAILURE_TYPES.index("drop")
    failure[hand_contact] = FAILURE_TYPES.index("hand contact")
    failure[~table_free] = FAILURE_TYPES.index("table collision")
    failure[~reachable] = FAILURE_TYPES.index("unreachable")
    region_free = clear[:, None] & ~grip_hand
    params = {
        "trials": n_trials,
        "placement": p.__dict__,
        "region_threshold_m": region_threshold_m,
        "dynamics": dynamics,
        "execution_noise": list(execution_noise),
        "time_step_s": TIME_STEP_S,
        "solver_iterations": SOLVER_ITERATIONS,
        "open_margin_m": OPEN_MARGIN_M,
        "lift_success_m": LIFT_SUCCESS_M,
        "gripper_id": gripper.id,
    }
    return PickResults(
        object_id=record.object_id,
        reachable=reachable,
        table_free=table_free,
        hand_contact=hand_contact,
        region_clear=clear,
        region_free=region_free,
        simulated=simulated,
        stable=stable,
        slip_mm=slip,
        displacement_mm=displacement,
        lift_m=lift,
        failure=failure,
        joints=joints,
        object_yaw=yaw,
        object_offset=offset,
        base_distance=distance,
        base_azimuth=azimuth,
        hand_index=hand_index,
        poses=poses,
        openings=openings,
        object_from_tool0=object_from_tool0,
        world_from_robot=world_from_robot,
        base_from_tool0=base_from_tool0,
        params=params,
        seconds=timings,
    )


# ---------------------------------------------------------------------------------------------
# Table 2
# ---------------------------------------------------------------------------------------------
WILSON_Z = 1.959963984540054  # 95% two-sided normal quantile


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval (low, high) of a binomial proportion; (nan, nan) for n = 0."""
    if n <= 0:
        return (math.nan, math.nan)
    phat = successes / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _rate(flags: np.ndarray) -> dict[str, Any]:
    flags = np.asarray(flags, bool).reshape(-1)
    k, n = int(flags.sum()), int(flags.size)
    low, high = wilson_interval(k, n)
    return {"successes": k, "n": n, "rate": k / n if n else math.nan, "ci95": [low, high]}


def summarise_picks(
    results_by_object: Mapping[str, PickResults], categories: Mapping[str, str]
) -> dict[str, Any]:
    """Table-2 rates per object, per category and overall, with 95% Wilson intervals.

    ``region_free`` is *leaves the human grabbing portion* and ``both`` the paper's success,
    *stable and leaves the portion free* (:attr:`PickResults.both`); each counts every pick
    (grasp x trial). ``stable`` is *stability*, over :meth:`PickResults.stable_samples`: one
    sample per simulation, i.e. per pick when the check ran with execution noise, per grasp
    without. ``success`` is the whole pick (no failure of any type).

    categories : object id -> one of ``cograsp.records.CATEGORIES``.
    Returns {"objects": {id: {...}}, "categories": {name: {...}}, "overall": {...}}, each
    entry {"region_free": rate, "stable": rate, "both": rate, "success": rate, "picks": n,
    "simulations": n, "grasps": n, "without_noise": [ids checked without execution noise]};
    a rate is {"successes", "n", "rate", "ci95": [low, high]}.
    """
    missing = sorted(set(results_by_object) - set(categories))
    unknown = sorted({c for c in categories.values() if c not in CATEGORIES})
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"no category for {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown categories {unknown} (known: {list(CATEGORIES)})")
        raise ConfigError("summarise_picks: " + "; ".join(parts))

    def entry(results: list[PickResults]) -> dict[str, Any]:
        def cat(name: str) -> np.ndarray:
            if not results:
                return np.zeros(0, bool)
            return np.concatenate([np.asarray(getattr(r, name)).reshape(-1) for r in results])

        stable = np.concatenate([r.stable_samples() for r in results]) if results else np.zeros(0, bool)
        return {
            "region_free": _rate(cat("region_free")),
            "stable": _rate(stable),
            "both": _rate(cat("both")),
            "success": _rate(cat("failure") == 0),
            "picks": int(cat("failure").size),
            "simulations": int(stable.size),
            "grasps": int(sum(r.shape[0] for r in results)),
            "without_noise": sorted(r.object_id for r in results if not r.noisy),
        }

    out: dict[str, Any] = {"objects": {}, "categories": {}, "overall": {}}
    for oid in sorted(results_by_object):
        out["objects"][oid] = {"category": categories[oid], **entry([results_by_object[oid]])}
    for c in CATEGORIES:
        members = [results_by_object[o] for o in sorted(results_by_object) if categories[o] == c]
        out["categories"][c] = entry(members)
    out["overall"] = entry([results_by_object[o] for o in sorted(results_by_object)])
    return out


BOUND_METHODS = ("random", "candidates", "oracle", "oracle-held-out")


def held_out_oracle(r: PickResults, p: int) -> PickResults:
    """The oracle without the luck of the trial it is scored on: for every trial ``t``, the P
    candidates with the highest rate of *both* over the **other** trials (ties: the earlier
    row), scored at trial ``t`` alone. Row j at trial t is the j-th such candidate, so a row
    may be a different candidate in different trials: the (P, T) outcome arrays (and joints,
    base_from_tool0) are gathered per trial; the per-grasp arrays (poses, openings,
    region_clear, object_from_tool0) are those of each row's choice at trial 0. An honest
    estimate of what the best P of these K candidates achieve, where :func:`bound_rows`'
    *oracle* (chosen on the same trials it is scored on) is optimistic. With one trial there
    is nothing to choose on: the first P rows (the random row)."""
    k, t = r.shape
    p = min(int(p), k)
    if t == 1:
        return r.subset(np.arange(p))
    both = r.both.astype(np.float64)
    others = (both.sum(axis=1, keepdims=True) - both) / (t - 1)  # (K, T): rate without trial t
    rows = np.argsort(-others, axis=0, kind="stable")[:p]  # (P, T)
    cols = np.broadcast_to(np.arange(t), rows.shape)
    per_pick = {d.path for d in PICKS.datasets if d.shape[:2] == ("M", "T")}
    gathered = {}
    for name in r._PER_GRASP:
        a = np.asarray(getattr(r, name))
        gathered[name] = a[rows, cols] if name in per_pick else a[rows[:, 0]]
    return replace(r, **gathered)


def bound_rows(
    candidates: Mapping[str, PickResults], sizes: Mapping[str, int]
) -> tuple[dict[str, dict[str, PickResults]], list[str]]:
    """The random, candidates and oracle rows of Table 2 from one run's checked candidates.

    candidates : object id -> the pick checks of K robot candidates (``picks_candidates.h5``),
        rows in the seeded random order they were drawn in
    sizes : object id -> P, how many grasps the selection keeps (objects with P = 0 are
        skipped: nothing was selected, nothing is compared)

    Per object: *random* is the first P rows (a uniform random choice of P candidates);
    *candidates* all K rows (the share of robot candidates that pass); *oracle* the P rows
    with the highest rate of :attr:`PickResults.both` over their trials (ties: the earlier
    row), chosen knowing the outcome it is scored on — an optimistic upper bound on any
    selection of P of these K candidates. Per object, oracle >= random and oracle >=
    candidates. *oracle-held-out* (:func:`held_out_oracle`) chooses for each trial on the
    other trials. Returns ({"random" | "candidates" | "oracle" | "oracle-held-out": {id:
    PickResults}}, the ids where no checked candidate passes both in any trial).
    """
    problems = [f"{o}: no candidate checks" for o in sorted(sizes) if sizes[o] > 0 and o not in candidates]
    problems += [f"{o}: P = {sizes[o]} exceeds the {candidates[o].shape[0]} checked candidates"
                 for o in sorted(sizes) if o in candidates and sizes[o] > candidates[o].shape[0]]
    if problems:
        raise ConfigError("bound_rows: " + "; ".join(problems))
    rows: dict[str, dict[str, PickResults]] = {m: {} for m in BOUND_METHODS}
    none_pass = []
    for oid in sorted(sizes):
        p = int(sizes[oid])
        if p <= 0:
            continue
        r = candidates[oid]
        best = np.argsort(-r.both.mean(axis=1), kind="stable")[:p]
        rows["random"][oid] = r.subset(np.arange(p))
        rows["candidates"][oid] = r
        rows["oracle"][oid] = r.subset(np.sort(best))
        rows["oracle-held-out"][oid] = held_out_oracle(r, p)
        if not r.both.any():
            none_pass.append(oid)
    return rows, none_pass


def region_ceiling(clear: Mapping[str, np.ndarray], sizes: Mapping[str, int]) -> dict[str, Any]:
    """The most *leaves human grabbing portion* (hence *both*) that any selection can reach.

    clear : object id -> (m,) bool, :func:`region_clear` of **all** the object's robot
        candidates (not only the K checked ones)
    sizes : object id -> P, the grasps a selection keeps (objects with P = 0 are skipped)
    A pick leaves the portion free only if its grasp is clear (at the nominal pose, as the
    checks measure it), so any P of an object's m candidates leave it free in at most
    ``min(clear, P) / P`` of their picks, whatever the trials. Overall: pooled like Table 2's
    rows, every object weighted by its P (the same trials per grasp). Returns {"overall":
    rate, "objects": {id: {"candidates": m, "clear": n, "size": P, "ceiling": rate}},
    "none_clear": [ids with candidates but none clear]}.
    """
    objects, num, den = {}, 0, 0
    for oid in sorted(sizes):
        p = int(sizes[oid])
        if p <= 0:
            continue
        if oid not in clear:
            raise ConfigError(f"region_ceiling: no candidates' region_clear for {oid}")
        c = np.asarray(clear[oid], bool)
        n = int(c.sum())
        objects[oid] = {"candidates": int(len(c)), "clear": n, "size": p, "ceiling": min(n, p) / p}
        num, den = num + min(n, p), den + p
    return {"overall": num / den if den else float("nan"), "objects": objects,
            "none_clear": [o for o, e in objects.items() if e["clear"] == 0]}


def _pct(rate: Mapping[str, Any]) -> str:
    if not rate["n"]:
        return "–"
    low, high = rate["ci95"]
    return f"{100 * rate['rate']:.1f} [{100 * low:.1f}, {100 * high:.1f}]"


METHOD_LABELS = {
    "cograsp": "CoGrasp",
    "robot-centric": "robot-centric",
    "random": "random (P of the candidates)",
    "candidates": "candidates (all K checked; bound)",
    "oracle": "oracle (best P of K, chosen knowing the outcome; upper bound)",
    "oracle-held-out": "oracle, held-out trials (best P of K by their other trials; upper bound without luck)",
}

COUNTING = (
    "A pick is one grasp in one trial (object yaw and shift, robot placement, human hand and, "
    "with execution noise, a perturbed grasp pose). *Leaves* (the human grabbing portion free) "
    "and *both* (the paper's success: the pick goes through, clear of table and hand, the grasp "
    "holds, and it leaves the portion free) count every pick. *Stable* counts simulations: with "
    "execution noise every (grasp, trial) is its own simulation and counts once; without, a "
    "grasp's trials share one simulation, which counts once. Percent with 95% Wilson score "
    "intervals in brackets. P is the number of grasps the selection keeps per object; K the "
    "robot candidates checked per object for the random, candidates and oracle rows (a seeded "
    "random subset, all when there are fewer), under the same trials as CoGrasp and the baseline."
)


def write_table2(
    summary: Mapping[str, Mapping[str, Any]],
    out_dir: Path,
    methods: Sequence[str] = ("cograsp", "robot-centric"),
    unchecked: Mapping[str, str] | None = None,
    *,
    objects: Sequence[str] | None = None,
    no_passing: Mapping[str, str] | None = None,
    notes: Sequence[str] = (),
    ceiling: Mapping[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write the paper's Table 2 as ``table2.md`` and ``table2.json`` in ``out_dir``.

    summary : method name -> :func:`summarise_picks` output
    methods : row order (each a key of ``summary``); labels from ``METHOD_LABELS``
    unchecked : object id -> why it has no picks (e.g. no grasp fits), listed
    objects : the objects the report was asked for (default: every object in ``summary``),
        listed in both files
    no_passing : object id -> description, objects where no checked candidate passes *both*
    notes : further lines for the markdown (and the json's ``notes``)
    ceiling : :func:`region_ceiling` output, stored as the json's ``ceiling`` (None: absent)
    Tables: overall (one row per method), per category and per object (one row per method
    each); columns *leaves human grabbing portion*, *stable*, *both* and the sample counts.
    Returns (markdown path, json path).
    """
    missing = [m for m in methods if m not in summary]
    if missing or not methods:
        raise ConfigError(
            f"write_table2: no summary for {missing or 'any method'}; have {sorted(summary)}"
        )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_method = {m: summary[m].get("objects", {}) for m in methods}
    checked = sorted({o for entries in by_method.values() for o in entries})
    used = list(objects) if objects is not None else sorted({*checked, *(unchecked or {})})
    columns = ("leaves human grabbing portion (%)", "stable (%)",
               "both: stable and leaves it free (%)", "picks", "simulations")

    def cells(e: Mapping[str, Any]) -> list[str]:
        return [_pct(e["region_free"]), _pct(e["stable"]), _pct(e["both"]),
                str(e["picks"]), str(e["simulations"])]

    def record(e: Mapping[str, Any]) -> dict[str, Any]:
        return {k: e[k] for k in ("region_free", "stable", "both", "picks", "simulations", "grasps")}

    label = {m: METHOD_LABELS.get(m, m) for m in methods}
    lines = ["# Table 2: pick checks", "",
             f"Objects ({len(used)}): " + ", ".join(used), "", COUNTING, ""]
    lines += [f"* {n}" for n in notes]
    if notes:
        lines.append("")
    lines += ["## Overall", "", "| method | " + " | ".join(columns) + " |",
              "|" + "---|" * (1 + len(columns))]
    table: dict[str, dict[str, Any]] = {"overall": {}}
    for m in methods:
        e = summary[m]["overall"]
        lines.append(f"| {label[m]} | " + " | ".join(cells(e)) + " |")
        table["overall"][m] = record(e)
    lines += ["", "## Per category", "", "| category | method | " + " | ".join(columns) + " |",
              "|" + "---|" * (2 + len(columns))]
    for c in CATEGORIES:
        table[c] = {}
        for m in methods:
            e = summary[m]["categories"][c]
            table[c][m] = record(e)
            if e["picks"]:
                lines.append(f"| {c} | {label[m]} | " + " | ".join(cells(e)) + " |")
    per_object: dict[str, dict[str, Any]] = {}
    if checked:
        lines += ["", "## Per object", "", "| object (category) | method | " + " | ".join(columns) + " |",
                  "|" + "---|" * (2 + len(columns))]
        for oid in checked:
            per_object[oid] = {}
            category = next(e[oid]["category"] for e in by_method.values() if oid in e)
            for m in methods:
                e = by_method[m].get(oid)
                if e is None:
                    lines.append(f"| {oid} ({category}) | {label[m]} | " + " | ".join(["–"] * len(columns)) + " |")
                    continue
                lines.append(f"| {oid} ({category}) | {label[m]} | " + " | ".join(cells(e)) + " |")
                per_object[oid][m] = record(e)
            per_object[oid]["category"] = category
    if no_passing:
        lines += ["", "No checked candidate passes both: "
                  + "; ".join(f"{o} ({why})" for o, why in sorted(no_passing.items()))]
    if unchecked:
        lines += ["", "Not checked: " + "; ".join(f"{o} ({why})" for o, why in sorted(unchecked.items()))]
    md, js = out_dir / "table2.md", out_dir / "table2.json"
    md.write_text("\n".join(lines) + "\n")
    doc = {"object_ids": used, "methods": list(methods), "labels": label, "counting": COUNTING,
           "rows": table, "objects": per_object, "unchecked": dict(unchecked or {}),
           "no_passing_candidate": dict(no_passing or {}), "notes": list(notes)}
    if ceiling is not None:
        doc["ceiling"] = dict(ceiling)
    js.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return md, js



def same_trials(a: PickResults, b: PickResults) -> bool:
    """Two checks of one object met the same trials (object and robot placements, hands)."""
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in TRIAL_ARRAYS)


def table2(
    results: Mapping[str, Mapping[str, PickResults]],
    categories: Mapping[str, str],
    out_dir: Path,
    *,
    candidates: Mapping[str, PickResults] | None = None,
    unchecked: Mapping[str, str] | None = None,
    objects: Sequence[str] | None = None,
    nets: Sequence[str] = (),
    clear: Mapping[str, np.ndarray] | None = None,
) -> tuple[Path, Path, dict[str, Any]]:
    """Table 2 from pick checks: summaries, the random and bound rows, the notes, the files.

    nets : the pruning nets CoGrasp's selections were made with, named in a note
    clear : object id -> (m,) bool, :func:`region_clear` of all the object's robot candidates:
        a note (and the json's ``ceiling``) gives :func:`region_ceiling`, the most any
        selection of P of them could leave the portion free

    results : method ("cograsp", "robot-centric") -> object id -> PickResults; every method
        has the same objects, checked under the same trials
    categories : object id -> category (the objects reported, all with grasps)
    candidates : object id -> the checks of K robot candidates (``picks_candidates.h5``);
        the random / candidates / oracle rows need one for every object (else a note says so)
    unchecked : object id -> why it has no picks; objects : every object asked for (listed)
    Returns (table2.md, table2.json, {method: :func:`summarise_picks` output}).
    """
    if not results:
        raise ConfigError("table2: no method's results")
    first = next(iter(results))
    problems = []
    for m, by_object in results.items():
        if set(by_object) != set(categories):
            problems.append(f"{m}: objects {sorted(by_object)} differ from {sorted(categories)}")
            continue
        problems += [f"{o}: {m} and {first} were checked under different trials"
                     for o in sorted(by_object) if not same_trials(by_object[o], results[first][o])]
    candidates = dict(candidates or {})
    problems += [f"{o}: the candidates and {first} were checked under different trials"
                 for o in sorted(candidates) if o in categories
                 and not same_trials(candidates[o], results[first][o])]
    if problems:
        raise ConfigError("table2: " + "; ".join(problems))
    summary = {m: summarise_picks(r, categories) for m, r in results.items()}
    methods, no_passing = list(results), {}
    sizes = {o: results[first][o].shape[0] for o in categories}  # P per object
    notes = [f"CoGrasp's selections: pruning net {', '.join(f'`{n}`' for n in nets)}."] if nets else []
    without = [o for o in sorted(categories) if o not in candidates]
    if without:
        notes.append("No random, candidates or oracle rows: no candidate checks (picks_candidates.h5) "
                     f"for {', '.join(without)}; `cograsp check` adds them.")
    else:
        rows, none_pass = bound_rows({o: candidates[o] for o in categories}, sizes)
        for m in BOUND_METHODS:
            summary[m] = summarise_picks(rows[m], categories)
        methods += list(BOUND_METHODS)
        no_passing = {o: f"{candidates[o].shape[0]} candidates x {candidates[o].shape[1]} trials"
                      for o in none_pass}
    ceiling = None
    if clear is not None:
        ceiling = region_ceiling(clear, sizes)
        e = ceiling["objects"]
        kept = sum(v["clear"] for v in e.values())
        notes.append(
            f"Ceiling: any selection of P of all the robot candidates (not only the K checked) leaves the "
            f"portion free in at most **{100 * ceiling['overall']:.1f} %** of the picks, so *both* cannot "
            f"exceed it: {kept} of the {sum(v['candidates'] for v in e.values())} candidates keep 1 cm off "
            "the region" + (f"; none does on {', '.join(ceiling['none_clear'])}" if ceiling["none_clear"] else "")
            + ".")
    noiseless = sorted({o for m in methods for o in summary[m]["overall"]["without_noise"]})
    if noiseless:
        notes.append("Checked without execution noise: " + ", ".join(noiseless) + ". Their trials "
                     "share one simulation per grasp, so intervals over their picks (leaves, both) "
                     "treat shared dynamics as independent samples and are too narrow.")
    md, js = write_table2(summary, out_dir, methods, unchecked=unchecked,
                          objects=list(objects) if objects is not None else None,
                          no_passing=no_passing, notes=notes, ceiling=ceiling)
    return md, js, summary
