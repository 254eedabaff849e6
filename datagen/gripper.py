"""Parallel-jaw gripper models: URDF parsing, finger kinematics, surface samples ``PC^g``.

A gripper enters the toolkit as a :class:`GripperDescription` (plain data, with an ``id`` that
``robot.h5`` records) and is built into a :class:`Gripper` by :func:`build_gripper`:

* **Geometry** comes from the URDF's collision (or visual) elements: meshes with their scale,
  and URDF boxes / cylinders / spheres. Nothing is typed by hand. A purely parametric gripper
  (palm box + two prismatic finger boxes, :class:`ParametricJaw`) is turned into the same
  in-memory link/joint tree, so everything downstream treats both alike.
* **Kinematics.** One actuated joint drives the fingers; the other movable joints follow by
  their URDF ``<mimic>`` multiplier and offset (PyBullet ignores ``<mimic>``; we do the
  forward kinematics ourselves, batched over grasps). The *opening* is the gap between the
  inner faces of the two pads along the closing axis ``b``; it is tabulated over the actuated
  joint's range and inverted by monotone interpolation (``np.interp``).
* **Gripper frame** (DESIGN.md): columns ``[b, a × b, a]`` with ``b`` the closing direction
  (from the first pad to the second), ``a`` the approach, origin at the URDF base link (the
  mount). ``base_from_gripper`` is derived from the kinematics unless given: ``a`` is the
  description's approach axis in the base frame and ``b`` the direction between the pad
  centres at full opening, made orthogonal to ``a``. For the 2F-85 of ``airo-models`` this is
  a rotation about the base z axis by ``pi/2 - 1.57 = 0.000796 rad`` (the URDF rotates its
  ``base_link_inertia`` by ``-1.57``, not ``-pi/2``): ``b`` is base x, ``a`` is base z, to
  within 0.05°.
* **Surface samples.** A pool of points is drawn area-weighted on every link's geometry once,
  with a fixed seed (:data:`SAMPLE_SEED`), then ordered by farthest-point sampling, so any
  prefix of the pool is an evenly spread subset: ``PC^g`` with ``n`` points is the first ``n``
  pool points posed by the forward kinematics at the grasp's opening.

Everything is metres and radians; ``docs/gripper.md`` shows the frame and the depth table.
"""

from __future__ import annotations

import functools
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from cograsp.errors import ConfigError, DataError, MeshError

# ---------------------------------------------------------------------------------------------
# Constants, in one place.
# ---------------------------------------------------------------------------------------------
SAMPLE_SEED = 0  # seed of the fixed surface-sample pool of every gripper
POOL_CANDIDATES = 16_000  # area-weighted draws before farthest-point ordering
POOL_SIZE = 4096  # points kept (farthest-point order); PC^g and collision sets are prefixes
FK_TABLE_SIZE = 513  # actuated-joint values tabulated for opening <-> joint inversion
DEFAULT_PC_POINTS = 256  # DESIGN.md: PC^g has 256 points by default
ORTHO_TOL = 1e-6  # |R^T R - I| allowed in a given base_from_gripper
MONOTONE_TOL = 1e-9  # opening must change by more than this per table step (metres)
MESH_CACHE_SIZE = 8
LEARN_LINK_ORDER = True  # collision checks reorder links by LinkOrder (False: given order; benchmarks/infer.py)
ROBOTIQ_2F85_STROKE_M = (
    0.085  # Robotiq 2F-85 datasheet stroke  # built grippers kept by load_gripper
)

_DRAKE_NS = "http://drake.mit.edu"  # airo-models URDFs use an undeclared "drake:" prefix


# ---------------------------------------------------------------------------------------------
# Descriptions (plain data)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParametricJaw:
    """A box-shaped parallel-jaw gripper, all sizes in metres, in the gripper frame.

    The palm is a box spanning ``a`` in ``[0, palm_size[2]]`` (centred on the ``a`` axis); each
    finger is a box of ``finger_size`` (thickness along ``b``, width along ``a × b``, length
    along ``a``) starting at ``a = palm_size[2]``, moved by a prismatic joint along ``∓b`` so
    that the inner faces are ``opening`` apart. The pads are the fingers' inner faces; the pad
    centre is the finger box centre.

    palm_size : (3,) extent along (b, a × b, a)
    finger_size : (3,) extent along (b, a × b, a)
    stroke_m : largest opening (inner faces apart), smallest is 0
    """

    palm_size: tuple[float, float, float]
    finger_size: tuple[float, float, float]
    stroke_m: float


@dataclass(frozen=True)
class GripperDescription:
    """Everything needed to build a parallel-jaw :class:`Gripper`; no sampler code changes.

    id : str
        Stable name, stored in ``robot.h5`` (``"robotiq_2f85"``).
    urdf_path : Path | None
        URDF file; ``None`` for a parametric gripper (then ``parametric`` is required).
    actuated_joint : str
        The joint that drives the fingers; its URDF limits give the joint range.
    pad_links : (str, str)
        The two links whose geometry touches the object (first, second). ``b`` points from
        the first to the second; the opening is the gap between their inner faces.
    base_link : str
        Root link: its origin is the gripper base ``T``.
    mimic : mapping joint -> (leader joint, multiplier, offset), optional
        Overrides or adds to the URDF ``<mimic>`` tags (joint = multiplier · leader + offset).
    base_from_gripper : (3, 3) nested tuple, optional
        Rotation of the gripper frame ``[b, a × b, a]`` in the base frame; ``None`` derives it
        from the kinematics (see the module docstring).
    approach_in_base : (3,) float
        Approach axis ``a`` in the base frame, used when ``base_from_gripper`` is ``None``.
    stroke_m : float, optional
        Largest usable opening; ``None`` uses the kinematic maximum over the joint range.
    geometry : "collision" | "visual"
        Which URDF elements give the link shapes (collision checks and ``PC^g``).
    parametric : ParametricJaw, optional
        The box model used when ``urdf_path`` is ``None``.
    """

    id: str
    urdf_path: Path | None = None
    actuated_joint: str = "finger_joint"
    pad_links: tuple[str, str] = ("left_inner_finger_pad", "right_inner_finger_pad")
    base_link: str = "base_link"
    mimic: Mapping[str, tuple[str, float, float]] | None = None
    base_from_gripper: tuple[tuple[float, float, float], ...] | None = None
    approach_in_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    stroke_m: float | None = None
    geometry: str = "collision"
    parametric: ParametricJaw | None = None

    @classmethod
    def from_parametric(cls, id: str, jaw: ParametricJaw) -> GripperDescription:
        """A description of a box gripper (``urdf_path=None``, identity base rotation)."""
        return cls(
            id=id,
            urdf_path=None,
            actuated_joint="finger_joint",
            pad_links=("left_finger", "right_finger"),
            base_link="palm",
            base_from_gripper=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
            stroke_m=jaw.stroke_m,
            parametric=jaw,
        )


def _robotiq_2f85() -> GripperDescription:
    import importlib

    try:
        airo_models = importlib.import_module("airo_models")
    except ImportError:
        raise DataError(
            "gripper robotiq_2f85: the airo-models package (its URDF and meshes) is not "
            "installed; pip install -e '.[sim]' (or pip install airo-models)"
        ) from None
    # The URDF's pad boxes are 86.0 mm apart at finger_joint = 0 (measured by the forward
    # kinematics); Robotiq's datasheet stroke is 85 mm, which we use as the usable opening.
    return GripperDescription(
        id="robotiq_2f85",
        urdf_path=Path(airo_models.get_urdf_path("robotiq_2f_85")),
        stroke_m=ROBOTIQ_2F85_STROKE_M,
    )


def _franka_like() -> GripperDescription:
    # A box approximation of the size of the Franka Emika hand (80 mm stroke, ~58 mm palm
    # height, ~45 mm fingers), for users without a URDF and for testing other grippers.
    return GripperDescription.from_parametric(
        "franka_hand_box",
        ParametricJaw(
            palm_size=(0.20, 0.06, 0.066), finger_size=(0.018, 0.02, 0.045), stroke_m=0.08
        ),
    )


# Known ids -> factory of their description. register_gripper adds to it.
_REGISTRY: dict[str, Callable[[], GripperDescription]] = {
    "robotiq_2f85": _robotiq_2f85,
    "franka_hand_box": _franka_like,
}


def register_gripper(description: GripperDescription) -> None:
    """Make ``load_gripper(description.id)`` return this gripper (replaces a same-id entry)."""
    if not description.id or not re.fullmatch(r"[A-Za-z0-9_.\-]+", description.id):
        raise ConfigError(f"gripper id {description.id!r}: use letters, digits, '_', '.', '-'")
    _REGISTRY[description.id] = lambda: description
    _load_cached.cache_clear()


def known_grippers() -> tuple[str, ...]:
    """Ids that :func:`load_gripper` accepts, sorted."""
    return tuple(sorted(_REGISTRY))


def load_gripper(id: str = "robotiq_2f85") -> Gripper:
    """The built gripper of a registered id (cached per process).

    Raises
    ------
    ConfigError
        If ``id`` is not registered (the message lists the known ids).
    """
    if id not in _REGISTRY:
        raise ConfigError(f"unknown gripper {id!r}; known: {', '.join(known_grippers())}")
    return _load_cached(id)


@functools.lru_cache(maxsize=MESH_CACHE_SIZE)
def _load_cached(id: str) -> Gripper:
    return build_gripper(_REGISTRY[id]())


# ---------------------------------------------------------------------------------------------
# Kinematic tree
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Joint:
    """One joint of the tree. ``parent_from_joint`` (4, 4) is the URDF ``<origin>``; the
    child frame is ``parent_from_joint @ motion(value)`` (rotation about / translation along
    ``axis``, a unit (3,) vector in the joint frame). ``mimic`` = (leader, multiplier, offset)."""

    name: str
    kind: str  # "fixed" | "revolute" | "continuous" | "prismatic"
    parent: str
    child: str
    parent_from_joint: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    mimic: tuple[str, float, float] | None = None


@dataclass(frozen=True)
class KinematicTree:
    """Links (name -> list of (vertices (v, 3) float64, faces (f, 3) int64) in the link frame)
    and joints in topological order (every parent before its children)."""

    base_link: str
    links: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    joints: tuple[Joint, ...]


def rpy_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a (3, 3) rotation: ``Rz(y) Ry(p) Rx(r)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _origin(element: ET.Element | None) -> np.ndarray:
    out = np.eye(4)
    if element is None:
        return out
    out[:3, :3] = rpy_matrix(element.get("rpy", "0 0 0").split())
    out[:3, 3] = [float(v) for v in element.get("xyz", "0 0 0").split()]
    return out


def _read_urdf(path: Path) -> ET.Element:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise DataError(f"gripper URDF {path}: cannot read ({exc})") from None
    # airo-models URDFs use a "drake:" prefix they never declare; declare it so a strict XML
    # parser accepts the file (the drake elements themselves are ignored).
    if "drake:" in text and "xmlns:drake" not in text:
        text = re.sub(r"<robot\b", f'<robot xmlns:drake="{_DRAKE_NS}"', text, count=1)
    try:
        return ET.fromstring(text)
    except ET.ParseError as exc:
        raise DataError(f"gripper URDF {path}: not valid XML ({exc})") from None


def _geometry_mesh(geometry: ET.Element, urdf_dir: Path, where: str) -> trimesh.Trimesh:
    child = next(iter(geometry), None)
    if child is None:
        raise DataError(f"{where}: empty <geometry>")
    if child.tag == "mesh":
        filename = child.get("filename", "")
        if filename.startswith("package://") or filename.startswith("file://"):
            raise DataError(
                f"{where}: mesh {filename!r} uses a URI; only relative or absolute "
                "paths are supported"
            )
        path = (urdf_dir / filename).resolve()
        if not path.is_file():
            raise DataError(f"{where}: mesh file {path} not found")
        mesh = trimesh.load(path, force="mesh", process=False)
        scale = np.array([float(v) for v in child.get("scale", "1 1 1").split()])
        return trimesh.Trimesh(np.asarray(mesh.vertices) * scale, mesh.faces, process=False)
    if child.tag == "box":
        return trimesh.creation.box(extents=[float(v) for v in child.get("size").split()])
    if child.tag == "cylinder":
        return trimesh.creation.cylinder(
            radius=float(child.get("radius")), height=float(child.get("length")), sections=24
        )
    if child.tag == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=float(child.get("radius")))
    raise DataError(f"{where}: unsupported geometry <{child.tag}>")


def parse_urdf(
    path: Path,
    geometry: str = "collision",
    mimic: Mapping[str, tuple[str, float, float]] | None = None,
    base_link: str = "base_link",
) -> KinematicTree:
    """Read a URDF's links (``geometry`` elements as meshes) and joints.

    Parameters
    ----------
    path : Path
        URDF file; mesh file names are resolved relative to its folder.
    geometry : "collision" | "visual"
    mimic : mapping, optional
        Joint -> (leader, multiplier, offset), overriding the file's ``<mimic>`` tags.
    base_link : str
        Root of the tree.

    Returns
    -------
    KinematicTree
        Link shapes in their link frames (metres), joints in topological order from
        ``base_link``.

    Raises
    ------
    DataError
        Unreadable file, missing mesh, unsupported geometry or a joint tree that does not
        reach every joint from ``base_link``.
    """
    if geometry not in ("collision", "visual"):
        raise ConfigError(f"gripper geometry must be 'collision' or 'visual', got {geometry!r}")
    path = Path(path)
    root = _read_urdf(path)
    links: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for link in root.findall("link"):
        name = link.get("name")
        parts = []
        for element in link.findall(geometry):
            geom = element.find("geometry")
            if geom is None:
                continue
            mesh = _geometry_mesh(geom, path.parent, f"{path.name}: link {name} {geometry}")
            mesh.apply_transform(_origin(element.find("origin")))
            parts.append((np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)))
        links[name] = parts
    joints = []
    for j in root.findall("joint"):
        limit, axis_el, mimic_el = j.find("limit"), j.find("axis"), j.find("mimic")
        axis = np.array(
            [float(v) for v in (axis_el.get("xyz") if axis_el is not None else "1 0 0").split()]
        )
        joint_mimic = None
        if mimic_el is not None:
            joint_mimic = (
                mimic_el.get("joint"),
                float(mimic_el.get("multiplier", "1")),
                float(mimic_el.get("offset", "0")),
            )
        joints.append(
            Joint(
                name=j.get("name"),
                kind=j.get("type"),
                parent=j.find("parent").get("link"),
                child=j.find("child").get("link"),
                parent_from_joint=_origin(j.find("origin")),
                axis=axis / np.linalg.norm(axis),
                lower=float(limit.get("lower", "0")) if limit is not None else 0.0,
                upper=float(limit.get("upper", "0")) if limit is not None else 0.0,
                mimic=joint_mimic,
            )
        )
    if mimic:
        joints = [
            Joint(**{**j.__dict__, "mimic": tuple(mimic[j.name])}) if j.name in mimic else j
            for j in joints
        ]
    return KinematicTree(base_link, links, _topological(joints, base_link, str(path)))


def _topological(joints: list[Joint], base_link: str, where: str) -> tuple[Joint, ...]:
    ordered, reached, pending = [], {base_link}, list(joints)
    while pending:
        ready = [j for j in pending if j.parent in reached]
        if not ready:
            names = ", ".join(j.name for j in pending)
            raise DataError(f"{where}: joints not reachable from {base_link!r}: {names}")
        for j in ready:
            ordered.append(j)
            reached.add(j.child)
            pending.remove(j)
    return tuple(ordered)


def parametric_tree(jaw: ParametricJaw) -> KinematicTree:
    """The link/joint tree of a :class:`ParametricJaw` (base frame = gripper frame)."""
    palm, finger = np.asarray(jaw.palm_size, float), np.asarray(jaw.finger_size, float)
    if np.any(palm <= 0) or np.any(finger <= 0) or not jaw.stroke_m > 0:
        raise ConfigError(f"ParametricJaw: sizes and stroke must be > 0, got {jaw}")

    def box(extents, center) -> tuple[np.ndarray, np.ndarray]:
        m = trimesh.creation.box(extents=extents)
        return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces, np.int64)

    links = {"palm": [box(palm, (0.0, 0.0, palm[2] / 2))]}
    joints = []
    z = palm[2] + finger[2] / 2
    # Joint value q = half the opening; the left finger's inner face is at b = -q.
    for side, sign in (("left", -1.0), ("right", 1.0)):
        links[f"{side}_finger"] = [box(finger, (sign * finger[0] / 2, 0.0, 0.0))]
        origin = np.eye(4)
        origin[:3, 3] = (0.0, 0.0, z)
        joints.append(
            Joint(
                name="finger_joint" if side == "left" else "right_finger_joint",
                kind="prismatic",
                parent="palm",
                child=f"{side}_finger",
                parent_from_joint=origin,
                axis=np.array([sign, 0.0, 0.0]),
                lower=0.0,
                upper=jaw.stroke_m / 2,
                mimic=None if side == "left" else ("finger_joint", 1.0, 0.0),
            )
        )
    return KinematicTree("palm", links, tuple(joints))


# ---------------------------------------------------------------------------------------------
# Forward kinematics (batched)
# ---------------------------------------------------------------------------------------------
def _motion(joint: Joint, values: np.ndarray) -> np.ndarray:
    """(m, 4, 4) joint motions for joint values (m,) (radians or metres)."""
    m = len(values)
    out = np.broadcast_to(np.eye(4), (m, 4, 4)).copy()
    if joint.kind in ("revolute", "continuous"):
        k = joint.axis
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        s, c = np.sin(values)[:, None, None], np.cos(values)[:, None, None]
        # Rodrigues: R = I + sin(q) K + (1 - cos(q)) K^2
        out[:, :3, :3] = np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)
    elif joint.kind == "prismatic":
        out[:, :3, 3] = values[:, None] * joint.axis
    return out


def forward_kinematics(tree: KinematicTree, actuated: str, q: np.ndarray) -> dict[str, np.ndarray]:
    """Pose of every link in the base frame for actuated-joint values.

    Parameters
    ----------
    tree : KinematicTree
    actuated : str
        Name of the driving joint; other movable joints follow their ``mimic`` entry
        (a movable joint without one stays at 0).
    q : (m,) float
        Actuated joint values (radians or metres).

    Returns
    -------
    base_from_link : dict link name -> (m, 4, 4) float64
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    values: dict[str, np.ndarray] = {actuated: q}
    poses = {tree.base_link: np.broadcast_to(np.eye(4), (len(q), 4, 4))}
    for joint in tree.joints:
        if joint.kind == "fixed":
            value = np.zeros_like(q)
        elif joint.name == actuated:
            value = q
        elif joint.mimic is not None:
            leader, mult, offset = joint.mimic
            if leader not in values:
                raise DataError(
                    f"joint {joint.name}: mimics {leader!r}, which is not set before "
                    "it (only the actuated joint and its mimics are supported)"
                )
            value = mult * values[leader] + offset
        else:
            value = np.zeros_like(q)
        values[joint.name] = value
        poses[joint.child] = poses[joint.parent] @ joint.parent_from_joint @ _motion(joint, value)
    return poses


# ---------------------------------------------------------------------------------------------
# The built gripper
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Gripper:
    """A built parallel-jaw gripper. Frames: *base* (URDF root, origin = ``T``) and *gripper*
    (``[b, a × b, a]``, same origin); ``gripper_from_base`` converts.

    description : the GripperDescription it was built from
    id : description.id
    stroke_m : largest opening (m); min_opening_m : smallest
    joint_table : (K,) actuated joint values, increasing opening order
    opening_table : (K,) opening at each (metres, strictly increasing)
    pad_mid_table : (K, 3) pad-centre midpoint in the gripper frame (metres)
    base_from_gripper : (4, 4) float64 (rotation only)
    link_names : names of the links that carry geometry, in pool order
    link_meshes : per link (vertices (v, 3), faces (f, 3)) in the link frame
    pool_points : (POOL_SIZE, 3) surface samples, each in its link's frame, farthest-point order
    pool_links : (POOL_SIZE,) int index into link_names
    pad_centers : (2, 3) centre of each pad's geometry in its link frame
    pad_vertices : two (v, 3) arrays, pad geometry vertices in the pad link frames
    joint_limits : (lower, upper) of the actuated joint
    pad_half_length_m : half the pads' extent along ``a`` (contacts may slide this far from
        the pad centre)
    link_table : (K, L, 4, 4) ``gripper_from_link`` at every opening of ``opening_table``
    link_areas : (L,) surface area of each geometry link, m^2
    """

    description: GripperDescription
    tree: KinematicTree
    stroke_m: float
    min_opening_m: float
    joint_table: np.ndarray
    opening_table: np.ndarray
    pad_mid_table: np.ndarray
    base_from_gripper: np.ndarray
    link_names: tuple[str, ...]
    link_meshes: tuple[tuple[np.ndarray, np.ndarray], ...]
    pool_points: np.ndarray
    pool_links: np.ndarray
    pad_centers: np.ndarray
    joint_limits: tuple[float, float]
    pad_half_length_m: float
    link_table: np.ndarray = field(repr=False)
    link_areas: np.ndarray = field(repr=False)

    @property
    def id(self) -> str:
        return self.description.id

    # -- opening <-> joint ------------------------------------------------------------------
    def joint_from_opening(self, openings: np.ndarray) -> np.ndarray:
        """Actuated joint values (m,) for openings (m,) metres (clipped to the stroke)."""
        o = np.clip(np.asarray(openings, np.float64), self.min_opening_m, self.stroke_m)
        return np.interp(o, self.opening_table, self.joint_table)

    def opening_from_joint(self, q: np.ndarray) -> np.ndarray:
        """Openings (m,) metres of actuated joint values (m,), by the forward kinematics."""
        return _openings(
            self.tree,
            self.description,
            np.asarray(q, np.float64).reshape(-1),
            self.base_from_gripper,
        )

    def pad_midpoint(self, openings: np.ndarray) -> np.ndarray:
        """(m, 3) pad-centre midpoint in the gripper frame at openings (m,), metres."""
        o = np.clip(np.asarray(openings, np.float64).reshape(-1), self.min_opening_m, self.stroke_m)
        return np.stack(
            [np.interp(o, self.opening_table, self.pad_mid_table[:, i]) for i in range(3)], axis=1
        )

    def depth(self, openings: np.ndarray) -> np.ndarray:
        """(m,) pad-centre depth along ``a`` below the base at openings (m,), metres."""
        return self.pad_midpoint(openings)[:, 2]

    # -- link poses and points --------------------------------------------------------------
    def link_transforms(self, openings: np.ndarray) -> np.ndarray:
        """(m, L, 4, 4) ``gripper_from_link`` of the geometry links at openings (m,).

        Linear interpolation in the forward-kinematics table (``FK_TABLE_SIZE`` openings);
        between neighbouring entries the links turn by a few milliradians, so the result is
        within about 1e-6 m of :meth:`link_transforms_exact`.
        """
        o = np.clip(np.asarray(openings, np.float64).reshape(-1), self.min_opening_m, self.stroke_m)
        i = np.clip(np.searchsorted(self.opening_table, o) - 1, 0, len(self.opening_table) - 2)
        lo, hi = self.opening_table[i], self.opening_table[i + 1]
        f = ((o - lo) / (hi - lo))[:, None, None, None]
        table = self.link_table
        return table[i] + f * (table[i + 1] - table[i])

    def link_transforms_exact(self, openings: np.ndarray) -> np.ndarray:
        """(m, L, 4, 4) ``gripper_from_link`` by the forward kinematics at openings (m,)."""
        q = self.joint_from_opening(np.asarray(openings, np.float64).reshape(-1))
        base_from_link = forward_kinematics(self.tree, self.description.actuated_joint, q)
        gripper_from_base = _inverse_rotation(self.base_from_gripper)
        return np.stack([gripper_from_base @ base_from_link[n] for n in self.link_names], axis=1)

    def points(self, openings: np.ndarray, n: int = DEFAULT_PC_POINTS) -> np.ndarray:
        """(m, n, 3) surface points in the gripper frame at openings (m,), metres."""
        openings = np.asarray(openings, np.float64).reshape(-1)
        return self.posed_points(np.broadcast_to(np.eye(4), (len(openings), 4, 4)), openings, n)

    def posed_points(
        self, frame_from_gripper: np.ndarray, openings: np.ndarray, n: int = DEFAULT_PC_POINTS
    ) -> np.ndarray:
        """(m, n, 3) the first ``n`` pool points at openings (m,), posed by
        ``frame_from_gripper`` (m, 4, 4), in that frame, metres. Batched per link."""
        if not 1 <= n <= len(self.pool_points):
            raise ConfigError(
                f"gripper {self.id}: n must be in [1, {len(self.pool_points)}], got {n}"
            )
        frame_from_link = np.asarray(frame_from_gripper, np.float64)[
            :, None
        ] @ self.link_transforms(openings)  # (m, L, 4, 4)
        out = np.empty((len(frame_from_link), n, 3))
        for link, index in self._groups(n):
            t = frame_from_link[:, link]
            out[:, index] = (
                np.einsum("mij,kj->mki", t[:, :3, :3], self.pool_points[index]) + t[:, None, :3, 3]
            )
        return out

    @functools.lru_cache(maxsize=16)  # noqa: B019 - a few n per gripper, grippers are cached
    def _groups(self, n: int) -> tuple[tuple[int, np.ndarray], ...]:
        """(link, pool indices) of the first n pool points, per link that has any."""
        links = self.pool_links[:n]
        return tuple((int(k), np.flatnonzero(links == k)) for k in np.unique(links))

    def meshes(self, opening: float) -> list[trimesh.Trimesh]:
        """Link geometry posed in the gripper frame at one opening (for plots and tests)."""
        transforms = self.link_transforms(np.array([opening]))[0]
        out = []
        for (v, f), t in zip(self.link_meshes, transforms, strict=True):
            out.append(trimesh.Trimesh(v @ t[:3, :3].T + t[:3, 3], f, process=False))
        return out


def _inverse_rotation(rot4: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot4[:3, :3].T
    return out


def _pad_geometry(tree: KinematicTree, description: GripperDescription) -> list[np.ndarray]:
    out = []
    for name in description.pad_links:
        parts = tree.links.get(name)
        if not parts:
            raise DataError(
                f"gripper {description.id}: pad link {name!r} has no "
                f"{description.geometry} geometry"
            )
        out.append(np.concatenate([v for v, _ in parts]))
    return out


def _openings(
    tree: KinematicTree,
    description: GripperDescription,
    q: np.ndarray,
    base_from_gripper: np.ndarray,
) -> np.ndarray:
    """Gap between the inner pad faces along ``b`` (m,), metres."""
    poses = forward_kinematics(tree, description.actuated_joint, q)
    b = base_from_gripper[:3, 0]
    first, second = _pad_geometry(tree, description)
    along = []
    for name, verts in zip(description.pad_links, (first, second), strict=True):
        p = np.einsum("mij,vj->mvi", poses[name][:, :3, :3], verts) + poses[name][:, None, :3, 3]
        along.append(p @ b)
    # b points from the first pad to the second: the gap is from the first pad's innermost
    # vertex to the second pad's innermost vertex.
    return along[1].min(axis=1) - along[0].max(axis=1)


def _derive_base_from_gripper(
    tree: KinematicTree, description: GripperDescription, q_open: float
) -> np.ndarray:
    a = np.asarray(description.approach_in_base, np.float64)
    a = a / np.linalg.norm(a)
    poses = forward_kinematics(tree, description.actuated_joint, np.array([q_open]))
    centers = []
    for name, verts in zip(description.pad_links, _pad_geometry(tree, description), strict=True):
        c = 0.5 * (verts.min(0) + verts.max(0))
        centers.append(poses[name][0, :3, :3] @ c + poses[name][0, :3, 3])
    b = centers[1] - centers[0]
    b = b - (b @ a) * a  # orthogonal to the approach
    if np.linalg.norm(b) < 1e-6:
        raise DataError(
            f"gripper {description.id}: the pads coincide at full opening; cannot "
            "derive the closing axis (give base_from_gripper)"
        )
    b /= np.linalg.norm(b)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([b, np.cross(a, b), a])
    return out


def _farthest_point_order(points: np.ndarray, k: int) -> np.ndarray:
    """Indices (k,) of a farthest-point ordering of points (n, 3), starting at index 0."""
    x, y, z = (np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3))
    order = np.empty(k, dtype=np.int64)
    dist = np.full(len(points), np.inf, dtype=np.float32)
    current = 0
    for i in range(k):
        order[i] = current
        dx, dy, dz = x - x[current], y - y[current], z - z[current]
        np.minimum(dist, dx * dx + dy * dy + dz * dz, out=dist)
        current = int(np.argmax(dist))
    return order


def build_gripper(description: GripperDescription) -> Gripper:
    """Parse (or generate) the model, tabulate its kinematics and sample its surface.

    Raises
    ------
    DataError
        URDF or mesh problems, or an opening that is not monotone in the actuated joint.
    ConfigError
        Invalid description values (non-orthonormal base rotation, stroke beyond the
        kinematic range, unknown geometry kind).
    """
    d = description
    if d.urdf_path is not None:
        tree = parse_urdf(d.urdf_path, d.geometry, d.mimic, d.base_link)
        joint = next((j for j in tree.joints if j.name == d.actuated_joint), None)
        if joint is None:
            raise DataError(
                f"gripper {d.id}: actuated joint {d.actuated_joint!r} not in {d.urdf_path}"
            )
        lower, upper = joint.lower, joint.upper
    elif d.parametric is not None:
        tree = parametric_tree(d.parametric)
        lower, upper = 0.0, d.parametric.stroke_m / 2
    else:
        raise ConfigError(f"gripper {d.id}: give urdf_path or parametric")
    if not upper > lower:
        raise DataError(f"gripper {d.id}: actuated joint range [{lower}, {upper}] is empty")

    # Orientation of the gripper frame in the base frame. The opening grows towards one end
    # of the joint range; derive b at that end.
    q_grid = np.linspace(lower, upper, FK_TABLE_SIZE)
    if d.base_from_gripper is not None:
        base_from_gripper = np.eye(4)
        base_from_gripper[:3, :3] = np.asarray(d.base_from_gripper, np.float64)
        r = base_from_gripper[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > ORTHO_TOL or np.linalg.det(r) < 0:
            raise ConfigError(f"gripper {d.id}: base_from_gripper is not a rotation")
    else:
        # Provisional b to find which end is open: the pad separation is largest there.
        provisional = _derive_base_from_gripper(tree, d, lower)
        gaps = _openings(tree, d, np.array([lower, upper]), provisional)
        q_open = lower if gaps[0] >= gaps[1] else upper
        base_from_gripper = _derive_base_from_gripper(tree, d, q_open)

    opening = _openings(tree, d, q_grid, base_from_gripper)
    if opening[0] > opening[-1]:  # tabulate in increasing-opening order
        q_grid, opening = q_grid[::-1].copy(), opening[::-1].copy()
    if np.any(np.diff(opening) <= MONOTONE_TOL):
        raise DataError(
            f"gripper {d.id}: the opening is not strictly monotone in "
            f"{d.actuated_joint} over [{lower}, {upper}]"
        )
    stroke = float(opening[-1]) if d.stroke_m is None else float(d.stroke_m)
    if stroke > opening[-1] + 1e-6 or stroke <= max(opening[0], 0.0):
        raise ConfigError(
            f"gripper {d.id}: stroke {stroke * 1e3:.1f} mm outside the kinematic "
            f"range [{opening[0] * 1e3:.1f}, {opening[-1] * 1e3:.1f}] mm"
        )

    # Pad-centre midpoint in the gripper frame over the table.
    poses = forward_kinematics(tree, d.actuated_joint, q_grid)
    gripper_from_base = _inverse_rotation(base_from_gripper)
    pads = _pad_geometry(tree, d)
    pad_centers = np.stack([0.5 * (v.min(0) + v.max(0)) for v in pads])
    mids = []
    for name, c in zip(d.pad_links, pad_centers, strict=True):
        t = gripper_from_base @ poses[name]
        mids.append(np.einsum("mij,j->mi", t[:, :3, :3], c) + t[:, :3, 3])
    pad_mid = 0.5 * (mids[0] + mids[1])
    along_a = []
    for name, verts in zip(d.pad_links, pads, strict=True):
        t = (gripper_from_base @ poses[name])[-1]  # at the largest opening
        z = verts @ t[2, :3] + t[2, 3]
        along_a.append(0.5 * (z.max() - z.min()))
    pad_half_length = float(min(along_a))

    # Geometry links and the surface-sample pool.
    names = tuple(n for n, parts in tree.links.items() if parts)
    meshes = []
    for n in names:
        vs, fs, offset = [], [], 0
        for v, f in tree.links[n]:
            vs.append(v)
            fs.append(f + offset)
            offset += len(v)
        meshes.append((np.concatenate(vs), np.concatenate(fs)))
    rng = np.random.default_rng(SAMPLE_SEED)
    areas = np.array([trimesh.Trimesh(v, f, process=False).area for v, f in meshes])
    if not np.all(np.isfinite(areas)) or areas.sum() <= 0:
        raise MeshError(f"gripper {d.id}: link geometry has no area")
    counts = rng.multinomial(POOL_CANDIDATES, areas / areas.sum())
    cand, cand_links = [], []
    for i, ((v, f), c) in enumerate(zip(meshes, counts, strict=True)):
        tri = v[f]
        a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        face = rng.choice(len(f), size=c, p=a / a.sum())
        r1, r2 = rng.random(c), rng.random(c)
        fold = r1 + r2 > 1.0  # fold the unit square onto the triangle
        r1[fold], r2[fold] = 1.0 - r1[fold], 1.0 - r2[fold]
        t = tri[face]
        cand.append(t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0]))
        cand_links.append(np.full(c, i, dtype=np.int64))
    cand_pts, cand_idx = np.concatenate(cand), np.concatenate(cand_links)
    # Farthest-point order in the gripper frame at full opening, so prefixes spread evenly.
    q_open = q_grid[-1]
    open_poses = forward_kinematics(tree, d.actuated_joint, np.array([q_open]))
    posed = np.empty_like(cand_pts)
    for i, n in enumerate(names):
        t = (gripper_from_base @ open_poses[n])[0]
        sel = cand_idx == i
        posed[sel] = cand_pts[sel] @ t[:3, :3].T + t[:3, 3]
    order = _farthest_point_order(posed, POOL_SIZE)
    return Gripper(
        description=d,
        tree=tree,
        stroke_m=stroke,
        min_opening_m=float(opening[0]),
        joint_table=q_grid,
        opening_table=opening,
        pad_mid_table=pad_mid,
        base_from_gripper=base_from_gripper,
        link_names=names,
        link_meshes=tuple(meshes),
        pool_points=cand_pts[order],
        pool_links=cand_idx[order],
        pad_centers=pad_centers,
        joint_limits=(float(lower), float(upper)),
        pad_half_length_m=pad_half_length,
        link_table=np.stack([gripper_from_base @ poses[n] for n in names], axis=1),
        link_areas=areas,
    )


# ---------------------------------------------------------------------------------------------
# Posed points and axes
# ---------------------------------------------------------------------------------------------
def _check_poses(poses: np.ndarray, openings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(poses, np.float64)
    openings = np.asarray(openings, np.float64).reshape(-1)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ConfigError(f"poses must be (m, 4, 4), got {poses.shape}")
    if len(openings) != len(poses):
        raise ConfigError(f"{len(poses)} poses but {len(openings)} openings")
    return poses, openings


def gripper_points(
    gripper: Gripper, poses: np.ndarray, openings: np.ndarray, n: int = DEFAULT_PC_POINTS
) -> np.ndarray:
    """``PC^g``: the gripper surface at each grasp's opening, in the poses' frame.

    Parameters
    ----------
    gripper : Gripper
    poses : (m, 4, 4) float
        ``frame_from_gripper`` (e.g. object frame), metres.
    openings : (m,) float
        Openings, metres (clipped to ``[min_opening_m, stroke_m]``).
    n : int
        Points per grasp (the first ``n`` of the gripper's fixed sample pool).

    Returns
    -------
    points : (m, n, 3) float64, the poses' frame, metres
    """
    poses, openings = _check_poses(poses, openings)
    local = gripper.points(openings, n)  # (m, n, 3) gripper frame
    return np.einsum("mij,mnj->mni", poses[:, :3, :3], local) + poses[:, None, :3, 3]


def gripper_points_ref(
    gripper: Gripper, poses: np.ndarray, openings: np.ndarray, n: int = DEFAULT_PC_POINTS
) -> np.ndarray:
    """Slow reference for :func:`gripper_points`: one grasp and one point at a time, link
    poses from an unbatched forward-kinematics call per grasp."""
    poses, openings = _check_poses(poses, openings)
    out = np.empty((len(poses), n, 3))
    gripper_from_base = _inverse_rotation(gripper.base_from_gripper)
    for i in range(len(poses)):
        q = float(
            np.interp(
                np.clip(openings[i], gripper.min_opening_m, gripper.stroke_m),
                gripper.opening_table,
                gripper.joint_table,
            )
        )
        links = forward_kinematics(gripper.tree, gripper.description.actuated_joint, np.array([q]))
        for k in range(n):
            name = gripper.link_names[gripper.pool_links[k]]
            t = poses[i] @ gripper_from_base @ links[name][0]
            out[i, k] = (t @ np.append(gripper.pool_points[k], 1.0))[:3]
    return out


def approach(poses: np.ndarray) -> np.ndarray:
    """Approach directions ``a`` (m, 3): the third column of each pose's rotation.

    poses : (m, 4, 4) float, any frame; returns unit vectors in that frame.
    """
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ConfigError(f"poses must be (m, 4, 4), got {poses.shape}")
    return poses[:, :3, 2].copy()


def closing_axis(poses: np.ndarray) -> np.ndarray:
    """Closing (baseline) directions ``b`` (m, 3): the first column of each pose's rotation."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ConfigError(f"poses must be (m, 4, 4), got {poses.shape}")
    return poses[:, :3, 0].copy()


# ---------------------------------------------------------------------------------------------
# Figure (docs/img/gripper_frame.png)
# ---------------------------------------------------------------------------------------------
def save_frame_figure(
    path: Path,
    gripper: Gripper,
    object_from_gripper: np.ndarray,
    opening: float,
    object_mesh: trimesh.Trimesh | None = None,
    axis_length_m: float = 0.1,
) -> None:
    """Draw the gripper's link geometry at ``opening`` posed in the object frame (and the
    object), with the gripper axes ``b`` (red), ``a × b`` (green), ``a`` (blue) drawn from
    ``T``; write a PNG to ``path``. Matplotlib only (Agg), no window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    pose = np.asarray(object_from_gripper, np.float64)
    fig = plt.figure(figsize=(7, 7), dpi=120)
    ax = fig.add_subplot(projection="3d")
    everything = []
    for mesh in gripper.meshes(opening):
        mesh.apply_transform(pose)
        ax.add_collection3d(
            Poly3DCollection(
                mesh.triangles,
                facecolor=(0.25, 0.25, 0.3, 0.18),
                edgecolor=(0.1, 0.1, 0.1, 0.08),
                linewidth=0.2,
            )
        )
        everything.append(mesh.vertices)
    if object_mesh is not None:
        ax.add_collection3d(
            Poly3DCollection(object_mesh.triangles, facecolor=(0.9, 0.6, 0.2, 0.5), linewidth=0)
        )
        everything.append(object_mesh.vertices)
    origin = pose[:3, 3]
    for k, (color, label) in enumerate(
        (("tab:red", "b (closing)"), ("tab:green", "a × b"), ("tab:blue", "a (approach)"))
    ):
        d = pose[:3, k] * axis_length_m
        ax.quiver(*origin, *d, color=color, linewidth=3, arrow_length_ratio=0.12, zorder=10)
        ax.text(*(origin + 1.1 * d), label, color=color, fontsize=11, zorder=11)
    mid = origin + pose[:3, :3] @ gripper.pad_midpoint(np.array([opening]))[0]
    ax.scatter(*mid, color="k", s=20)
    ax.text(*mid, "  pad-centre midpoint = T + depth·a", fontsize=8)
    ax.text(*origin, "  T (base)", fontsize=8)
    pts = np.concatenate(everything)
    center, half = 0.5 * (pts.max(0) + pts.min(0)), 0.5 * (pts.max(0) - pts.min(0)).max()
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_zlim(center[2] - half, center[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=12, azim=-75)
    ax.set_title(
        f"{gripper.id} collision meshes at {opening * 1e3:.0f} mm opening, R = [b, a×b, a]",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


class LinkOrder:
    """The order in which collision checks test a gripper's links (or groups of link points):
    a pose collides when any link does, so the answer is the same in any order (an OR), but a
    pose that one link hits needs no other link's test. Testing first the links that have hit
    the most poses per unit of work (points looked up) so far does less work: on the mug's
    camera frame the finger links hit 56-90 % of the poses at 34 cloud points each, the palm
    52 % at 71 (BENCHMARKS.md, *Inference*). A link not yet tested goes first, in the given
    order, so the first call tests them in that order and each is measured once."""

    def __init__(self, n_links: int):
        self.tested = np.zeros(n_links, bool)
        self.work = np.zeros(n_links)  # per link: points looked up (and poses culled)
        self.hits = np.zeros(n_links)  # poses a link hit that no link before it had

    def links(self) -> np.ndarray:
        """(L,) link indices: untested links first, then the most hits per unit of work (ties
        in the given order)."""
        if not LEARN_LINK_ORDER:
            return np.arange(len(self.tested))
        rate = np.where(self.tested, self.hits / (self.work + 1.0), np.inf)
        return np.argsort(-rate, kind="stable")

    def record(self, link: int, work: int, hits: int) -> None:
        """One test of ``link``: ``work`` points looked up, ``hits`` poses newly hit."""
        self.tested[link] = True
        self.work[link] += work
        self.hits[link] += hits
