"""UR5e kinematics for pick checks: URDF forward kinematics, analytic IK, static collisions.

The arm decides *reachability* and *static collisions*; whether the grasp holds is decided by
a free-floating gripper in :mod:`cograsp.labelers.picks` (DESIGN.md, "A pick check that earned
trust": with the arm in the dynamics loop the check was 8x slower and less accurate).

Frames (all 4x4, metres):

* ``world``: the table top is ``z = 0``; the object rests on it.
* ``robot``: the UR5e URDF ``base_link`` (REP-103: x forward, z up). :func:`robot_placement`
  puts it on the table top, ``base_distance_m`` (default 0.5 m) from the object, x axis facing
  the object.
* ``ik``: the UR controller's ``base`` frame, the frame ``ur-analytic-ik`` works in. The URDF
  turns it by pi about z from ``base_link`` (joint ``base_link-base_fixed_joint``), so
  ``robot_from_ik = Rz(pi)``.
* ``tool0``: the UR tool flange frame (z out of the flange). ``ur-analytic-ik`` solves for
  ``ik_from_tool0``.
* ``gripper base``: the airo-models 2F-85 ``base_link`` (its mounting face; z = approach).
  :data:`TOOL0_FROM_GRIPPER_BASE` is the identity: the 2F-85 base link is bolted straight to the
  flange, base z along tool0 z (the Robotiq coupling's few millimetres are part of the airo base
  mesh, not a separate offset). The gripper frame ``[b, a x b, a]`` of
  :mod:`cograsp.datagen.gripper` is ``gripper_base_from_gripper = base_from_gripper``.

Solutions: every IK solution is kept if it is within the URDF joint limits and **elbow-up**
(the elbow lies above the line from the shoulder to the wrist, in the arm's vertical plane).
Along a straight-line approach (pre-grasp -> grasp, :data:`APPROACH_WAYPOINTS` poses) each
elbow-up solution at the pre-grasp is continued by the nearest solution at the next waypoint
(no joint may jump by more than :data:`MAX_JOINT_STEP_RAD`); among the continuous paths the one
that keeps every arm link :data:`ARM_TABLE_CLEARANCE_M` above the table and the arm and gripper
off the human hand wins, then the one with the least joint motion.

Static collisions use PyBullet ``getClosestPoints`` in a kinematic-only DIRECT client (no
stepping): the arm links (except the base link, which stands on the table) against the table
top, the gripper links against the table top (no penetration), and arm and gripper against
the human hand. The hand is a concave triangle mesh, which PyBullet treats as a surface; a
gripper or arm link fully *inside* the hand would not touch it, so hand vertices inside any
link's convex collision hull also count as contact.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

from cograsp.datagen.gripper import KinematicTree, load_gripper, parse_urdf
from cograsp.datagen.physics import BulletSession
from cograsp.errors import ConfigError, DataError
from cograsp.extras import require, silence_native_output

# ---------------------------------------------------------------------------------------------
# Constants, in one place.
# ---------------------------------------------------------------------------------------------
ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
PREGRASP_DISTANCE_M = 0.10  # pre-grasp: this far back along the approach a
APPROACH_WAYPOINTS = 6  # poses checked from pre-grasp to grasp (inclusive)
ARM_TABLE_CLEARANCE_M = 0.01  # every arm link (but the base) >= 1 cm above the table top
GRIPPER_TABLE_CLEARANCE_M = 0.0  # gripper links may touch the table top but not enter it
HAND_CLEARANCE_M = 0.0  # arm / gripper geometry closer than this to the hand is contact
MAX_JOINT_STEP_RAD = 0.5  # largest joint change between neighbouring approach waypoints
ELBOW_TOL_M = 1e-3  # |elbow offset| below this: the arm is stretched, both branches accepted
IK_POSITION_TOL_M = 1e-4  # an IK solution must reproduce its target this well (FK check)
TABLE_HALF_EXTENTS_M = (1.5, 1.5, 0.05)  # kinematic table box, top at z = 0
TOOL0_FROM_GRIPPER_BASE = np.eye(4)  # airo 2F-85 base_link bolted to the UR tool0 flange
ROBOT_FROM_IK = np.array(
    [[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)  # Rz(pi), see above
# Links the table check skips: the base stands on the table (its collision sphere reaches
# 5.8 cm below the mounting plate).
TABLE_EXEMPT_LINKS = ("base_link", "base_link_inertia")


def ur5e_urdf_path() -> Path:
    """Path of the airo-models UR5e URDF (raises :class:`DataError` if it is not installed)."""
    try:
        import airo_models
    except ImportError:
        raise DataError(
            "UR5e: the airo-models package (its URDF and meshes) is not installed; "
            "pip install -e '.[sim]' (or pip install airo-models)"
        ) from None
    return Path(airo_models.get_urdf_path("ur5e"))


def _ik_module():
    return require("ur_analytic_ik", extra="sim").ur5e


# ---------------------------------------------------------------------------------------------
# Forward kinematics from the URDF chain
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def ur5e_tree() -> KinematicTree:
    """The UR5e URDF's links (collision geometry, link frames) and joints, root ``base_link``."""
    return parse_urdf(ur5e_urdf_path(), geometry="collision", base_link="base_link")


@functools.lru_cache(maxsize=1)
def joint_limits() -> np.ndarray:
    """(6, 2) lower/upper limits of :data:`ARM_JOINTS` from the URDF, radians."""
    by_name = {j.name: j for j in ur5e_tree().joints}
    return np.array([[by_name[n].lower, by_name[n].upper] for n in ARM_JOINTS])


def _rotations_z(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(k, 4, 4) rotations by q (k,) about a unit axis (Rodrigues)."""
    kx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    out = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    out[:, :3, :3] = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    return out


def link_poses(q: np.ndarray) -> dict[str, np.ndarray]:
    """``robot_from_link`` of every UR5e URDF link for joint vectors q.

    q : (k, 6) or (6,) float, radians, in :data:`ARM_JOINTS` order.
    Returns link name -> (k, 4, 4) float64 in the robot (``base_link``) frame, metres.
    """
    q = np.atleast_2d(np.asarray(q, np.float64))
    if q.shape[1] != 6:
        raise ConfigError(f"UR5e joint vectors must be (k, 6), got {q.shape}")
    tree = ur5e_tree()
    index = {n: i for i, n in enumerate(ARM_JOINTS)}
    poses = {tree.base_link: np.broadcast_to(np.eye(4), (len(q), 4, 4))}
    for joint in tree.joints:
        pose = poses[joint.parent] @ joint.parent_from_joint
        if joint.name in index:
            pose = pose @ _rotations_z(joint.axis, q[:, index[joint.name]])
        poses[joint.child] = pose
    return poses


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """``robot_from_tool0`` (k, 4, 4) for joint vectors q (k, 6), from the URDF chain."""
    return link_poses(q)["tool0"]


# ---------------------------------------------------------------------------------------------
# Inverse kinematics
# ---------------------------------------------------------------------------------------------
def ik_solutions(robot_from_tool0: np.ndarray) -> np.ndarray:
    """All analytic IK solutions (s, 6) of one tool0 pose, radians, within the joint limits.

    robot_from_tool0 : (4, 4) float, tool0 in the UR5e ``base_link`` frame, metres.
    Returns (s, 6), s in 0..8; (0, 6) when the pose is out of reach. Each solution is wrapped
    to (-pi, pi] and verified by the URDF forward kinematics (position within
    :data:`IK_POSITION_TOL_M`).
    """
    target = np.asarray(robot_from_tool0, np.float64)
    if target.shape != (4, 4) or not np.all(np.isfinite(target)):
        raise ConfigError(f"IK target must be a finite (4, 4) pose, got shape {target.shape}")
    ik_from_tool0 = np.ascontiguousarray(np.linalg.inv(ROBOT_FROM_IK) @ target)
    sols = [np.asarray(s, np.float64) for s in _ik_module().inverse_kinematics(ik_from_tool0)]
    sols = [s for s in sols if np.all(np.isfinite(s))]
    if not sols:
        return np.zeros((0, 6))
    q = np.angle(np.exp(1j * np.stack(sols)))  # wrap to (-pi, pi]
    lim = joint_limits()
    q = q[np.all((q >= lim[:, 0]) & (q <= lim[:, 1]), axis=1)]
    if len(q):
        err = np.linalg.norm(forward_kinematics(q)[:, :3, 3] - target[:3, 3], axis=1)
        q = q[err < IK_POSITION_TOL_M]  # reject numerically broken branches
    return q


def elbow_up(q: np.ndarray) -> np.ndarray:
    """(k,) bool: the elbow lies above the shoulder-wrist line (robot frame, z up).

    q : (k, 6) radians. Shoulder, elbow and wrist are the origins of ``upper_arm_link``,
    ``forearm_link`` and ``wrist_1_link``; the wrist is projected along the (horizontal)
    shoulder-lift axis into the arm's plane, and the elbow's offset from the shoulder-wrist
    line is taken along the line's normal in that plane that points up. A stretched arm
    (offset within :data:`ELBOW_TOL_M`) or a vertical shoulder-wrist line counts as elbow-up.
    """
    poses = link_poses(q)
    s = poses["upper_arm_link"][:, :3, 3]
    k = poses["upper_arm_link"][:, :3, 2]  # shoulder-lift axis (the arm plane's normal)
    e = poses["forearm_link"][:, :3, 3]
    w = poses["wrist_1_link"][:, :3, 3]
    w = w - np.einsum("ki,ki->k", w - s, k)[:, None] * k  # into the arm plane
    u = w - s
    n = np.cross(k, u)
    n *= np.where(n[:, 2:3] < 0, -1.0, 1.0)  # the normal that points up
    norm = np.linalg.norm(n, axis=1)
    offset = np.einsum("ki,ki->k", e - s, n) / np.maximum(norm, 1e-12)
    vertical = np.abs(n[:, 2]) < 1e-6 * np.maximum(norm, 1e-12)
    return (offset > -ELBOW_TOL_M) | vertical


# ---------------------------------------------------------------------------------------------
# Placement of the robot
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Placement:
    """Where the robot stands relative to the object, and how trials vary it (metres, rad).

    The robot base (``base_link``) stands on the table top (``z = 0``), ``base_distance_m``
    from the object's origin, at azimuth ``pi + azimuth`` about it (behind the object along
    world -x when ``azimuth = 0``), x axis facing the object. Per trial the object turns by a
    yaw uniform in ``±object_yaw_range_rad`` about the world vertical through its origin and
    shifts by up to ``±object_offset_m`` in x and y; the base distance varies by
    ``±base_distance_jitter_m`` and its azimuth by ``±base_azimuth_jitter_rad``.
    """

    base_distance_m: float = 0.5  # robot base to object, horizontal
    base_distance_jitter_m: float = 0.05  # ± uniform per trial
    base_azimuth_jitter_rad: float = math.pi / 6  # ± uniform per trial
    object_yaw_range_rad: float = math.pi  # object yaw ± uniform per trial (pi: any yaw)
    object_offset_m: float = 0.02  # object x, y shift ± uniform per trial

    def validate(self) -> None:
        problems = []
        if not 0.2 <= self.base_distance_m <= 1.0:
            problems.append(f"base_distance_m={self.base_distance_m} (use 0.2-1.0 m)")
        for name in (
            "base_distance_jitter_m",
            "base_azimuth_jitter_rad",
            "object_yaw_range_rad",
            "object_offset_m",
        ):
            if getattr(self, name) < 0:
                problems.append(f"{name}={getattr(self, name)} (must be >= 0)")
        if self.base_distance_jitter_m >= self.base_distance_m:
            problems.append("base_distance_jitter_m must be below base_distance_m")
        if problems:
            raise ConfigError("Placement: " + "; ".join(problems))


def robot_placement(object_xy: np.ndarray, distance_m: float, azimuth_rad: float) -> np.ndarray:
    """``world_from_robot`` (4, 4): base on the table top, ``distance_m`` from ``object_xy``
    (2,) at azimuth ``pi + azimuth_rad`` about it, base x axis towards the object."""
    heading = float(azimuth_rad)  # direction from the robot to the object
    out = np.eye(4)
    c, s = math.cos(heading), math.sin(heading)
    out[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    out[:2, 3] = np.asarray(object_xy, np.float64) - distance_m * np.array([c, s])
    return out


# ---------------------------------------------------------------------------------------------
# Kinematic scene (PyBullet, no stepping)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkHull:
    """A link's convex collision hull in its frame: ``equations`` (h, 4) with ``n . x + d <= 0``
    inside, and a bounding sphere (``centre`` (3,), ``radius``), metres."""

    equations: np.ndarray
    centre: np.ndarray
    radius: float


@dataclass(frozen=True)
class PathCheck:
    """Result of checking one approach (pre-grasp -> grasp).

    reachable : every waypoint has an elbow-up IK solution, continuous along the path
    table_free : the chosen path keeps the arm >= ARM_TABLE_CLEARANCE_M and the gripper out
        of the table top
    hand_contact : arm or gripper touches the human hand at some waypoint (False without a hand)
    gripper_hand_contact_at_grasp : the gripper touches the hand at the grasp (last waypoint)
    joints : (W, 6) radians of the chosen path (NaN when unreachable)
    """

    reachable: bool
    table_free: bool
    hand_contact: bool
    gripper_hand_contact_at_grasp: bool
    joints: np.ndarray


def approach_path(
    world_from_grasp_base: np.ndarray,
    approach_world: np.ndarray,
    pregrasp_m: float = PREGRASP_DISTANCE_M,
    n: int = APPROACH_WAYPOINTS,
) -> np.ndarray:
    """(n, 4, 4) gripper-base poses from the pre-grasp (``pregrasp_m`` back along the unit
    approach (3,), world frame) to the grasp, evenly spaced, same orientation."""
    s = np.linspace(1.0, 0.0, n)
    out = np.broadcast_to(np.asarray(world_from_grasp_base, np.float64), (n, 4, 4)).copy()
    out[:, :3, 3] -= s[:, None] * pregrasp_m * np.asarray(approach_world, np.float64)
    return out


class ArmScene(BulletSession):
    """A kinematic-only PyBullet DIRECT client with the UR5e, the airo 2F-85, the table top
    and (optionally) a human hand; :meth:`check_path` answers reachability and collisions.

    Use as a context manager (or call :meth:`close`). One scene serves many picks: the robot
    is moved by :meth:`set_robot`, the hand by :meth:`set_hand`.
    """

    def __init__(self) -> None:
        pybullet = require("pybullet", extra="sim")
        from pybullet_utils.bullet_client import BulletClient

        self._p = pybullet
        with silence_native_output():
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
            self.robot = self.client.loadURDF(str(ur5e_urdf_path()), useFixedBase=True)
            gripper = load_gripper("robotiq_2f85")
            self.gripper_model = gripper
            self.gripper = self.client.loadURDF(
                str(gripper.description.urdf_path), useFixedBase=True
            )
        c = self.client
        box = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS_M)
        self.table = c.createMultiBody(0.0, box, basePosition=[0.0, 0.0, -TABLE_HALF_EXTENTS_M[2]])
        names = {
            c.getJointInfo(self.robot, i)[1].decode(): i for i in range(c.getNumJoints(self.robot))
        }
        self._arm_joints = [names[n] for n in ARM_JOINTS]
        links = {
            c.getJointInfo(self.robot, i)[12].decode(): i for i in range(c.getNumJoints(self.robot))
        }
        self._table_exempt = {-1} | {links[n] for n in TABLE_EXEMPT_LINKS if n in links}
        g_joints = {
            c.getJointInfo(self.gripper, i)[1].decode(): i
            for i in range(c.getNumJoints(self.gripper))
        }
        self._finger = [
            (g_joints[j.name], j)
            for j in gripper.tree.joints
            if j.kind != "fixed" and j.name in g_joints
        ]
        self.hand = None
        self._hand_vertices = np.zeros((0, 3))
        self.world_from_robot = np.eye(4)
        self._hulls = self._link_hulls()

    # -- bookkeeping ----------------------------------------------------------------------
    def _link_hulls(self) -> dict[tuple[str, str], LinkHull]:
        """Every arm and gripper link's convex collision hull in the link frame: half-space
        equations and a bounding sphere (for the hand-vertices-inside test)."""
        out = {}
        for owner, tree in (("arm", ur5e_tree()), ("gripper", self.gripper_model.tree)):
            for name, parts in tree.links.items():
                if not parts or (owner == "arm" and name in TABLE_EXEMPT_LINKS):
                    continue
                v = np.concatenate([p for p, _ in parts])
                hull = ConvexHull(v)
                corners = v[hull.vertices]
                centre = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
                radius = float(np.linalg.norm(corners - centre, axis=1).max())
                out[(owner, name)] = LinkHull(hull.equations, centre, radius)
        return out

    # -- placement --------------------------------------------------------------------------
    def set_robot(self, world_from_robot: np.ndarray) -> None:
        """Place the robot base (4, 4) in the world."""
        self.world_from_robot = np.asarray(world_from_robot, np.float64)
        pos, quat = pose_to_pybullet(self.world_from_robot)
        self.client.resetBasePositionAndOrientation(self.robot, pos, quat)

    def set_hand(self, vertices_world: np.ndarray | None, faces: np.ndarray | None) -> None:
        """Replace the hand by a static concave mesh (vertices (V, 3) world, faces (F, 3));
        ``None`` removes it."""
        if self.hand is not None:
            self.client.removeBody(self.hand)
            self.hand = None
            self._hand_vertices = np.zeros((0, 3))
        if vertices_world is None:
            return
        v = np.asarray(vertices_world, np.float64)
        f = np.asarray(faces, np.int64)
        shape = self.client.createCollisionShape(
            self._p.GEOM_MESH,
            vertices=v.tolist(),
            indices=f.reshape(-1).tolist(),
            flags=self._p.GEOM_FORCE_CONCAVE_TRIMESH,
        )
        self.hand = self.client.createMultiBody(0.0, shape)
        self._hand_vertices = v
        self._hand_box = (v.min(axis=0), v.max(axis=0))

    def set_arm(self, q: np.ndarray) -> None:
        for j, v in zip(self._arm_joints, q, strict=True):
            self.client.resetJointState(self.robot, j, float(v))

    def set_gripper(self, world_from_grasp_base: np.ndarray, finger_q: float) -> None:
        pos, quat = pose_to_pybullet(world_from_grasp_base)
        self.client.resetBasePositionAndOrientation(self.gripper, pos, quat)
        for index, joint in self._finger:
            mult, offset = (1.0, 0.0) if joint.mimic is None else joint.mimic[1:]
            self.client.resetJointState(self.gripper, index, mult * finger_q + offset)

    # -- checks -------------------------------------------------------------------------------
    def arm_table_free(self) -> bool:
        pts = self.client.getClosestPoints(self.robot, self.table, ARM_TABLE_CLEARANCE_M)
        return not any(p[3] not in self._table_exempt and p[8] < ARM_TABLE_CLEARANCE_M for p in pts)

    def gripper_table_free(self) -> bool:
        pts = self.client.getClosestPoints(self.gripper, self.table, GRIPPER_TABLE_CLEARANCE_M)
        return not any(p[8] < GRIPPER_TABLE_CLEARANCE_M for p in pts)

    def hand_contacts(
        self, q: np.ndarray, world_from_grasp_base: np.ndarray, finger_q: float
    ) -> tuple[bool, bool]:
        """(arm touches the hand, gripper touches the hand) at the current configuration."""
        if self.hand is None:
            return False, False
        c = self.client
        arm = any(
            p[8] < HAND_CLEARANCE_M
            for p in c.getClosestPoints(self.robot, self.hand, HAND_CLEARANCE_M)
        )
        grip = any(
            p[8] < HAND_CLEARANCE_M
            for p in c.getClosestPoints(self.gripper, self.hand, HAND_CLEARANCE_M)
        )
        if not (arm and grip):
            inside_arm, inside_grip = self._vertices_inside(q, world_from_grasp_base, finger_q)
            arm, grip = arm or inside_arm, grip or inside_grip
        return arm, grip

    def _link_poses_world(self, q, world_from_grasp_base, finger_q):
        """(owner, link) -> world_from_link of every link with a hull."""
        arm_links = link_poses(np.asarray(q, np.float64)[None])
        base_from_link = _gripper_links_at_joint(self.gripper_model, finger_q)
        out = {}
        for owner, name in self._hulls:
            if owner == "arm":
                out[(owner, name)] = self.world_from_robot @ arm_links[name][0]
            else:
                out[(owner, name)] = world_from_grasp_base @ base_from_link[name]
        return out

    def _vertices_inside(self, q, world_from_grasp_base, finger_q) -> tuple[bool, bool]:
        """Hand vertices inside an arm link's or a gripper link's convex hull.

        Only the vertices within a link's bounding sphere are tested against its half-spaces
        (a link whose sphere misses the hand's box is skipped): exactly the answer of
        :meth:`_vertices_inside_ref`, which tests every vertex against every hull (tested)."""
        v = self._hand_vertices
        found = {"arm": False, "gripper": False}
        if len(v) == 0:
            return False, False
        lo, hi = self._hand_box
        for key, world_from_link in self._link_poses_world(q, world_from_grasp_base, finger_q).items():
            owner = key[0]
            if found[owner]:
                continue
            hull = self._hulls[key]
            rot, t = world_from_link[:3, :3], world_from_link[:3, 3]
            c = rot @ hull.centre + t
            if np.linalg.norm(np.clip(c, lo, hi) - c) > hull.radius:
                continue  # the sphere misses the hand's bounding box
            near = v[np.einsum("ij,ij->i", v - c, v - c) <= hull.radius**2]
            if len(near) == 0:
                continue
            local = (near - t) @ rot  # link frame (rigid inverse)
            eq = hull.equations
            if np.any(np.all(local @ eq[:, :3].T + eq[:, 3] <= 0.0, axis=1)):
                found[owner] = True
        return found["arm"], found["gripper"]

    def _vertices_inside_ref(self, q, world_from_grasp_base, finger_q) -> tuple[bool, bool]:
        """Reference of :meth:`_vertices_inside`: every hand vertex against every hull."""
        v = np.c_[self._hand_vertices, np.ones(len(self._hand_vertices))]
        found = {"arm": False, "gripper": False}
        for key, world_from_link in self._link_poses_world(q, world_from_grasp_base, finger_q).items():
            eq = self._hulls[key].equations
            local = (v @ np.linalg.inv(world_from_link).T)[:, :3]
            if np.any(np.all(local @ eq[:, :3].T + eq[:, 3] <= 0.0, axis=1)):
                found[key[0]] = True
        return found["arm"], found["gripper"]

    def check_path(self, world_from_bases: np.ndarray, finger_q: float) -> PathCheck:
        """Reachability and static collisions along gripper-base poses (W, 4, 4), world frame,
        with the fingers at actuated-joint value ``finger_q`` (radians)."""
        poses = np.asarray(world_from_bases, np.float64)
        tool0 = poses @ np.linalg.inv(TOOL0_FROM_GRIPPER_BASE)
        robot_from_tool0 = np.linalg.inv(self.world_from_robot) @ tool0
        per_wp = []
        for t in robot_from_tool0:
            q = ik_solutions(t)
            per_wp.append(q[elbow_up(q)] if len(q) else q)
        nan = np.full((len(poses), 6), np.nan)
        if any(len(q) == 0 for q in per_wp):
            return PathCheck(False, False, False, False, nan)
        paths = []
        for start in per_wp[0]:
            path = [start]
            for q in per_wp[1:]:
                step = np.abs(np.angle(np.exp(1j * (q - path[-1])))).max(axis=1)
                k = int(np.argmin(step))
                if step[k] > MAX_JOINT_STEP_RAD:
                    break
                path.append(q[k])
            if len(path) == len(per_wp):
                paths.append(np.stack(path))
        if not paths:
            return PathCheck(False, False, False, False, nan)
        best = None
        for path in paths:
            table_free, hand, grip_at_grasp = True, False, False
            for w, q in enumerate(path):
                self.set_arm(q)
                self.set_gripper(poses[w], finger_q)
                table_free = table_free and self.arm_table_free() and self.gripper_table_free()
                arm_h, grip_h = self.hand_contacts(q, poses[w], finger_q)
                hand = hand or arm_h or grip_h
                if w == len(path) - 1:
                    grip_at_grasp = grip_h
            motion = float(np.abs(np.diff(path, axis=0)).sum())
            key = (not table_free, hand, motion)
            if best is None or key < best[0]:
                best = (key, PathCheck(True, table_free, hand, grip_at_grasp, path))
        return best[1]


@functools.lru_cache(maxsize=64)
def _gripper_links_cached(gripper_id: str, finger_q: float) -> dict[str, np.ndarray]:
    from cograsp.datagen.gripper import forward_kinematics as gripper_fk

    g = load_gripper(gripper_id)
    poses = gripper_fk(g.tree, g.description.actuated_joint, np.array([finger_q]))
    return {k: v[0] for k, v in poses.items()}


def _gripper_links_at_joint(gripper, finger_q: float) -> dict[str, np.ndarray]:
    """``gripper_base_from_link`` (4, 4) of every gripper link at actuated value finger_q."""
    return _gripper_links_cached(gripper.id, round(float(finger_q), 6))


def pose_to_pybullet(pose: np.ndarray) -> tuple[list[float], list[float]]:
    """A (4, 4) pose as PyBullet's (position [x, y, z], quaternion [x, y, z, w])."""
    from scipy.spatial.transform import Rotation

    pose = np.asarray(pose, np.float64)
    return pose[:3, 3].tolist(), Rotation.from_matrix(pose[:3, :3]).as_quat().tolist()


def pose_from_pybullet(position, quaternion) -> np.ndarray:
    """PyBullet's (position, quaternion [x, y, z, w]) as a (4, 4) pose."""
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(quaternion).as_matrix()
    out[:3, 3] = position
    return out
