"""Antipodal, collision-checked robot grasp candidates ``g_r = (R, T)`` for one object.

Algorithm (:func:`sample_robot_grasps`, details and defaults in ``docs/gripper.md``):

1. **Contacts.** Draw surface points with outward normals (area-weighted on the repaired
   volume, or from a given point cloud with normals). For each, find the exit point of the ray
   along the inward normal: on a mesh, by marching the voxel SDF in half-pitch steps to the
   first outside sample, refining the crossing linearly and snapping it to the closest
   surface point (its face normal is the exit normal); on a cloud, the nearest cloud point
   along the ray (within a tube of about the cloud spacing) whose normal faces along the ray.
2. **Antipodal test.** The grasp axis ``b`` runs from contact 1 to contact 2; both inward
   normals must lie within the friction cone about the axis: ``angle(-n1, b) <= atan(mu)`` and
   ``angle(-n2, -b) <= atan(mu)``. The width must leave the opening margin within the stroke.
3. **Poses.** ``n_approach`` approach directions ``a`` around ``b`` (evenly spaced, random
   phase per pair); ``R = [b, a x b, a]``; ``T`` puts the pad-centre midpoint of the gripper at
   the opening ``width + margin`` on the contact midpoint, moved back along ``a`` by a contact
   offset ``s`` (contacts towards the fingertips, which is how a flat object on a table is
   pinched): uniform over the part of ``[0, max_contact_offset_m]`` that keeps the gripper
   above the table (moving back along ``a`` lifts every point by ``-s a_z``); ``s = 0`` for
   every grasp with ``max_contact_offset_m=0``. The contact midpoint is
   ``T + (depth(opening) + s) a``. Every other pair's ring of approach directions includes
   the one closest to straight down (a gravity prior; the rest have random phase).
4. **Collision check**, vectorised over candidates: every gripper collision-surface sample
   (the gripper's fixed pool) must be at least ``table_clearance_m`` above the table (world
   ``z = 0``, object in its resting pose) and at least ``collision_margin_m`` outside the
   object (voxel SDF). Links whose bounding sphere is clear of the object are skipped.
   With ``obstacles`` (other objects' observed points, clutter), every checked gripper point
   must also be at least ``obstacle_margin_m`` from every obstacle point (KD-tree).

**Collision target.** With a mesh (``volume_vertices``/``volume_faces``) the SDF is the repaired
volume's (``collision = "mesh"``). Without one (cloud-only mode, what a robot with a depth camera
has) the cloud is checked against the gripper: no cloud point within the margin (less
``cloud_tolerance_m``) of any link's convex hull (:mod:`cograsp.datagen.cloud_collision`,
``collision = "cloud"``); the epsilon torques are about the cloud centroid and scaled by the
largest distance of a cloud point from it. A field estimated from the cloud's normals, the first
version, called the space beside walls thinner than the point spacing "inside" and rejected
every grasp of a mug (``docs/gripper.md``); one can still be passed as ``sdf=``
(``collision = "cloud-sdf"``).
5. **Diversity.** Survivors are kept in sampling order unless a kept grasp is closer than
   ``dedup_translation_m`` *and* ``dedup_rotation_rad`` (a half-turn about ``a`` is the same
   parallel-jaw grasp), until ``num`` are kept or the budget is spent (with cloud contacts,
   also once ``CLOUD_EXHAUST_DRAWS`` draws per cloud point found no pair within the stroke).
6. **Quality** (robot-only): the antipodal angle and the Ferrari–Canny epsilon of two soft-finger
   contacts (:func:`ferrari_canny_epsilon`); ``quality`` is epsilon.

Every draw comes from the ``rng`` passed in: the same generator state gives equal arrays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError, cKDTree

from cograsp.datagen.cloud_collision import CloudCollision
from cograsp.datagen.gripper import Gripper, LinkOrder
from cograsp.datagen.sdf import DEFAULT_PITCH_M, VoxelSDF
from cograsp.errors import ConfigError, MeshError

# ---------------------------------------------------------------------------------------------
# Defaults and tolerances, in one place.
# ---------------------------------------------------------------------------------------------
# Friction between rubber-like gripper pads and household objects (cardboard, plastic,
# painted metal) is typically mu = 0.5-1.0; 0.5 is the conservative end and the value GPD and
# Dex-Net use for antipodal sampling. The friction-cone half-angle is atan(mu) = 26.6 deg.
DEFAULT_FRICTION = 0.5
DEFAULT_N_APPROACH = 8  # approach directions tried around every antipodal axis
DEFAULT_MAX_CANDIDATES = 200_000  # candidate poses built before giving up
DEFAULT_MAX_SURFACE_POINTS = 40_000  # first contacts drawn before giving up
DEFAULT_DEDUP_TRANSLATION_M = 0.005  # kept grasps differ by >= 5 mm in T ...
DEFAULT_DEDUP_ROTATION_RAD = math.radians(10.0)  # ... or by >= 10 deg in R
DEFAULT_TABLE_CLEARANCE_M = 0.002  # every gripper point >= 2 mm above the table top
DEFAULT_COLLISION_MARGIN_M = 0.001  # every gripper point >= 1 mm outside the object
# Obstacle points are samples of a surface, not the surface: between two neighbouring points
# of a 2-3 mm-spaced camera cloud a gripper point can lie ~1.5 mm from the surface yet farther
# from both points, so the margin to obstacle points is wider than to the object's field.
DEFAULT_OBSTACLE_MARGIN_M = 0.005  # every gripper point >= 5 mm from every obstacle point
DEFAULT_WIDTH_MARGIN_M = 0.01  # opening = width + 10 mm (5 mm free on each side)
# Pairs narrower than this are rims, seams or scan noise rather than the object's body (the
# 2-3 mm lid seam of 002_master_chef_can would otherwise be "graspable"), and below ~2.5 SDF
# pitches the ray march is unreliable. It also rules out walls thinner than 5 mm (the rim of
# 024_bowl): lower it for such objects.
DEFAULT_MIN_WIDTH_M = 0.005
DEFAULT_COLLISION_POINTS = 2048  # gripper surface samples per collision check
DEFAULT_BATCH = 512  # first contacts per sampling round
DEFAULT_CONTACT_OFFSET_FRACTION = 0.8  # contacts slide up to 0.8 x the pad half-length tip-wards
DEFAULT_CONE_EDGES = 4  # friction-cone edges (Qhull in 6-D: 4 edges 1.5 ms, 8 edges 10 ms)
# Soft-finger torsion: uniform pressure on a circular patch of radius rho gives a largest
# torsional moment of (2/3) mu rho f_n; rho = 5 mm for a rubber pad on a rigid object.
DEFAULT_PATCH_RADIUS_M = 0.005
SNAP_TOLERANCE_PITCHES = 1.5  # a snapped exit point may move at most this far (pitches)
CULL_SLACK_PITCHES = 2.0  # link-sphere culling allows this much SDF error (pitches)
CHUNK = 256  # candidates per collision-check chunk (memory: CHUNK x points x 3)
# Cloud contacts: a point's exit (its partner) is fixed by the cloud, so once this many draws
# per cloud point found no pair within the stroke (each point missed with probability e^-8)
# the search stops rather than spend the whole surface-point budget (a partial view: seconds).
CLOUD_EXHAUST_DRAWS = 8
OUTCOMES = ("ok", "shortfall", "no_grasp_fits")


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RobotGrasps:
    """Robot grasps of one object; every array in the object frame, metres / radians.

    poses : (m, 4, 4) float64      object_from_gripper, R = [b, a x b, a], T = gripper base
    openings : (m,) float64        gripper opening (gap between the pads) at the grasp
    widths : (m,) float64          object width between the two contacts
    contact_offsets : (m,) float64 contact midpoint beyond the pad centre along a:
                                   contact midpoint = T + (depth(opening) + offset) a
    contacts : (m, 2, 3) float64   contact points (first pad, second pad)
    contact_normals : (m, 2, 3)    outward unit surface normals at the contacts
    antipodal_angle : (m,) float64 largest angle between an inward normal and the axis
    epsilon : (m,) float64         Ferrari-Canny epsilon (soft fingers; torques / length_m)
    quality : (m,) float64         robot-only ranking score (= epsilon)
    gripper_id : str               GripperDescription.id
    source : "mesh" | "cloud"      where the contacts came from
                                   (params["collision"]: what the collision check was against)
    n_candidates : int             candidate poses built
    n_checked : int                candidates that reached the full collision check
    outcome : "ok" | "shortfall" | "no_grasp_fits"
    message : str                  one human sentence about the outcome
    params : dict                  effective parameters (JSON-serialisable)
    stats : dict                   timings (s) and counters of this run (n_pairs, n_fit:
                                   antipodal pairs found, within the stroke); not deterministic
    """

    poses: np.ndarray
    openings: np.ndarray
    widths: np.ndarray
    contact_offsets: np.ndarray
    contacts: np.ndarray
    contact_normals: np.ndarray
    antipodal_angle: np.ndarray
    epsilon: np.ndarray
    quality: np.ndarray
    gripper_id: str
    source: str
    n_candidates: int
    n_checked: int
    outcome: str
    message: str
    params: dict[str, Any]
    stats: dict[str, float]

    def __len__(self) -> int:
        return len(self.poses)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Datasets for ``robot.h5`` (names without a group)."""
        return {
            name: np.asarray(getattr(self, name), np.float64)
            for name in (
                "poses",
                "openings",
                "widths",
                "contact_offsets",
                "contacts",
                "contact_normals",
                "antipodal_angle",
                "epsilon",
                "quality",
            )
        }

    def to_attrs(self) -> dict[str, Any]:
        """Scalar attributes for ``robot.h5``."""
        return {
            "gripper_id": self.gripper_id,
            "source": self.source,
            "n_candidates": int(self.n_candidates),
            "n_checked": int(self.n_checked),
            "outcome": self.outcome,
            "message": self.message,
        }


# ---------------------------------------------------------------------------------------------
# Sampler
# ---------------------------------------------------------------------------------------------
def sample_robot_grasps(
    volume_vertices: np.ndarray | None,
    volume_faces: np.ndarray | None,
    world_from_object: np.ndarray,
    gripper: Gripper,
    num: int,
    rng: np.random.Generator,
    *,
    points: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    friction: float = DEFAULT_FRICTION,
    n_approach: int = DEFAULT_N_APPROACH,
    max_candidates: int = DEFAULT_MAX_CANDIDATES,
    max_surface_points: int = DEFAULT_MAX_SURFACE_POINTS,
    dedup_translation_m: float = DEFAULT_DEDUP_TRANSLATION_M,
    dedup_rotation_rad: float = DEFAULT_DEDUP_ROTATION_RAD,
    table_clearance_m: float = DEFAULT_TABLE_CLEARANCE_M,
    collision_margin_m: float = DEFAULT_COLLISION_MARGIN_M,
    cloud_tolerance_m: float = 0.0,
    width_margin_m: float = DEFAULT_WIDTH_MARGIN_M,
    max_contact_offset_m: float | None = None,
    min_width_m: float = DEFAULT_MIN_WIDTH_M,
    collision_points: int = DEFAULT_COLLISION_POINTS,
    patch_radius_m: float = DEFAULT_PATCH_RADIUS_M,
    cone_edges: int = DEFAULT_CONE_EDGES,
    batch: int = DEFAULT_BATCH,
    sdf: VoxelSDF | None = None,
    obstacles: np.ndarray | None = None,
    obstacle_margin_m: float = DEFAULT_OBSTACLE_MARGIN_M,
) -> RobotGrasps:
    """Sample ``num`` diverse, antipodal, collision-free grasps of one object.

    Parameters
    ----------
    volume_vertices : (V, 3) float or None; volume_faces : (F, 3) int or None
        The repaired watertight volume, object frame, metres: the collision check, the centre
        of mass and the torque length use it (``params["collision"] = "mesh"``). Both None
        (cloud-only mode, needs ``points``/``normals``): the cloud is checked against the
        gripper's link hulls, the centre is its centroid, the torque length the largest
        distance of a cloud point from it (``params["collision"] = "cloud"``).
    world_from_object : (4, 4) float
        Resting pose on the table whose top is world ``z = 0``.
    gripper : Gripper
        From :func:`cograsp.datagen.gripper.load_gripper` or ``build_gripper``.
    num : int
        Grasps wanted (``m``).
    rng : numpy.random.Generator
        Source of every random draw.
    points, normals : (N, 3) float, optional
        A point cloud with outward unit normals in the object frame (e.g. a completed cloud
        ``PC^c``): contacts come from it instead of the mesh (``source = "cloud"``).
    friction : float
        Coulomb coefficient ``mu``; cone half-angle ``atan(mu)``. Default 0.5 (see
        :data:`DEFAULT_FRICTION`).
    n_approach : int
        Approach directions per antipodal pair.
    max_candidates, max_surface_points : int
        Budget: stop after this many candidate poses or first contacts.
    dedup_translation_m, dedup_rotation_rad : float
        Two grasps are duplicates when both their base translations and rotations differ
        by less than these.
    table_clearance_m : float
        Lowest allowed world z of any gripper point, metres.
    collision_margin_m : float
        Smallest allowed SDF value of any gripper point, metres; use at least half the SDF
        pitch so sheets thinner than the grid are still seen.
    width_margin_m : float
        The opening is ``width + width_margin_m``; it must be within the stroke.
    min_width_m : float
        Narrowest accepted contact pair, metres (see :data:`DEFAULT_MIN_WIDTH_M`).
    max_contact_offset_m : float, optional
        Largest shift of the contact midpoint from the pad centre towards the fingertips,
        metres; default 0.8 x the gripper's pad half-length (15 mm for the 2F-85); 0 puts
        every contact at the pad centre.
    collision_points : int
        Gripper surface samples checked per candidate (prefix of the gripper's pool).
    patch_radius_m, cone_edges : float, int
        Soft-finger contact patch and friction-cone linearisation of the epsilon metric.
    batch : int
        First contacts drawn per round.
    sdf : VoxelSDF, optional
        A prebuilt field of the same volume (mesh mode) or cloud (cloud-only mode), built
        here when omitted.
    cloud_tolerance_m : float
        Cloud-only mode: an object cloud point collides only when it lies deeper than this
        inside a gripper link's hull (less the margin): a completed cloud is noisy (the learned
        completion's Chamfer-L1 is about 3 mm), and at 0 its stray points reject most grasps.
    obstacles : (K, 3) float, optional
        Points of other objects seen around this one (clutter), object frame, metres; not the
        object's own points and not the table (``table_clearance_m`` handles it). A candidate
        with a checked gripper point closer than ``obstacle_margin_m`` to one collides.
    obstacle_margin_m : float
        Smallest allowed distance of a gripper point to an obstacle point, metres (see
        :data:`DEFAULT_OBSTACLE_MARGIN_M`).

    Returns
    -------
    RobotGrasps
        ``outcome="no_grasp_fits"`` (with zero grasps and a message saying why) when no
        antipodal pair fits the stroke or every candidate collides; ``"shortfall"`` when fewer
        than ``num`` survive the budget. These are recorded results, not errors.

    Raises
    ------
    ConfigError
        Invalid parameters, a missing volume without a cloud, or obstacles that are not
        finite (K, 3) points (reported together).
    MeshError
        An empty or non-watertight volume (from the SDF build).
    """
    has_volume = volume_vertices is not None and volume_faces is not None
    cloud_check = None
    none = np.zeros((0, 3))  # cloud-only mode (a lone None is reported by _validate)
    vertices = np.asarray(none if volume_vertices is None else volume_vertices, np.float64)
    faces = np.asarray(none if volume_faces is None else volume_faces, np.int64)
    world_from_object = np.asarray(world_from_object, np.float64)
    _validate(locals())
    if has_volume and len(faces) == 0:
        raise MeshError("sample_robot_grasps: the volume has no faces")
    source = "mesh" if points is None else "cloud"
    if source == "cloud":
        cloud_points, cloud_normals = _check_cloud(points, normals)
    obstacle_points = _check_obstacles(obstacles)
    start_time = time.perf_counter()
    if has_volume:
        sdf = VoxelSDF.from_mesh(vertices, faces) if sdf is None else sdf
        sdf_build_s = time.perf_counter() - start_time
        volume = trimesh.Trimesh(vertices, faces, process=False)
        center = np.asarray(volume.center_mass, np.float64)
        length = float(np.linalg.norm(vertices - center, axis=1).max())
    else:
        # No mesh: unless a field is given, the object check is the cloud against the gripper
        # links' hulls (datagen/cloud_collision.py); a field estimated from the cloud's normals
        # fails on walls thinner than the point spacing (the mug: every grasp rejected).
        if sdf is None:
            cloud_check = CloudCollision(gripper, cloud_points, collision_margin_m - cloud_tolerance_m)
        sdf_build_s = time.perf_counter() - start_time
        # No mesh: the centroid of the (evenly sampled) cloud stands in for the centre of mass.
        center = cloud_points.mean(axis=0)
        length = float(np.linalg.norm(cloud_points - center, axis=1).max())
    torsion = 2.0 / 3.0 * friction * patch_radius_m
    cos_cone = math.cos(math.atan(friction))
    max_width = gripper.stroke_m - width_margin_m
    if max_contact_offset_m is None:
        max_contact_offset_m = DEFAULT_CONTACT_OFFSET_FRACTION * gripper.pad_half_length_m
    pitch = DEFAULT_PITCH_M if sdf is None else sdf.pitch  # resolution of the contact search
    min_width = max(min_width_m, gripper.min_opening_m - width_margin_m, pitch)
    params = {
        "friction": friction,
        "n_approach": n_approach,
        "max_candidates": max_candidates,
        "max_surface_points": max_surface_points,
        "dedup_translation_m": dedup_translation_m,
        "dedup_rotation_rad": dedup_rotation_rad,
        "table_clearance_m": table_clearance_m,
        "collision_margin_m": collision_margin_m,
        "width_margin_m": width_margin_m,
        "collision_points": collision_points,
        "min_width_m": min_width,
        "patch_radius_m": patch_radius_m,
        "cone_edges": cone_edges,
        "max_contact_offset_m": max_contact_offset_m,
        "torque_length_m": length,
        "sdf_pitch_m": pitch,
        "collision": "mesh" if has_volume else "cloud" if cloud_check is not None else "cloud-sdf",
    }
    if cloud_check is not None:
        params["cloud_tolerance_m"] = cloud_tolerance_m
    if obstacle_points is not None:
        params["obstacle_margin_m"] = obstacle_margin_m
        params["n_obstacle_points"] = len(obstacle_points)
    if source == "cloud":
        cloud = _Cloud.of(cloud_points, cloud_normals)
    checker = CollisionChecker(
        gripper,
        sdf,
        world_from_object,
        table_clearance_m,
        collision_margin_m,
        collision_points,
        obstacles=obstacle_points,
        obstacle_margin=obstacle_margin_m,
        cloud=cloud_check,
    )

    kept: dict[str, list[np.ndarray]] = {
        k: [] for k in ("poses", "openings", "widths", "offsets", "c1", "c2", "n1", "n2", "angle")
    }
    n_kept = n_candidates = n_checked = n_drawn = n_pairs = n_fit = n_no_exit = 0
    min_antipodal_width = math.inf
    while n_kept < num and n_candidates < max_candidates and n_drawn < max_surface_points:
        if source == "cloud" and n_fit == 0 and n_drawn >= CLOUD_EXHAUST_DRAWS * len(cloud.points):
            break  # no point of the cloud has a partner within the stroke
        k = min(batch, max_surface_points - n_drawn)
        n_drawn += k
        if source == "mesh":
            p1, n1 = _sample_surface(vertices, faces, k, rng)
            p2, n2, found = _exit_points_sdf(sdf, p1, n1, gripper.stroke_m + pitch)
        else:
            idx = rng.integers(0, len(cloud.points), size=k)
            p1, n1 = cloud.points[idx], cloud.normals[idx]
            p2, n2, found = cloud.exit_points(idx, gripper.stroke_m + pitch)
        n_no_exit += int((~found).sum())
        p1, n1, p2, n2 = p1[found], n1[found], p2[found], n2[found]
        axis = p2 - p1
        width = np.linalg.norm(axis, axis=1)
        b = axis / np.maximum(width, 1e-12)[:, None]
        cos1 = np.einsum("ij,ij->i", -n1, b)  # inward normal at contact 1 vs +b
        cos2 = np.einsum("ij,ij->i", n2, b)  # inward normal at contact 2 vs -b
        antipodal = (cos1 >= cos_cone) & (cos2 >= cos_cone) & (width >= min_width)
        n_pairs += int(antipodal.sum())
        if antipodal.any():
            min_antipodal_width = min(min_antipodal_width, float(width[antipodal].min()))
        ok = antipodal & (width <= max_width)
        n_fit += int(ok.sum())
        if not ok.any():
            continue
        p1, n1, p2, n2, b, width = p1[ok], n1[ok], p2[ok], n2[ok], b[ok], width[ok]
        angle = np.arccos(
            np.clip(
                np.minimum(np.einsum("ij,ij->i", -n1, b), np.einsum("ij,ij->i", n2, b)), -1.0, 1.0
            )
        )
        # Candidate poses: n_approach approach directions around each axis.
        room = max_candidates - n_candidates
        n_use = min(len(b), max(1, room // n_approach))
        sel = slice(0, n_use)
        # Approach rings: every other pair has one direction as close to straight down (in
        # the world) as the axis allows, the others a random phase.
        phase = rng.uniform(0.0, 2.0 * math.pi / n_approach, size=n_use)
        down = _downward_angle(b[sel], world_from_object)
        phase[::2] = down[::2]
        theta = phase[:, None] + 2.0 * math.pi * np.arange(n_approach) / n_approach
        opening = width[sel] + width_margin_m
        poses = poses_from_contacts(gripper, p1[sel], p2[sel], theta, opening)
        pair = np.repeat(np.arange(n_use), n_approach)
        # Contact offsets: uniform in the range that keeps the gripper above the table.
        low, high = checker.offset_range(poses, opening[pair], max_contact_offset_m)
        fits = low <= high
        offset = np.where(fits, low + rng.uniform(0.0, 1.0, size=len(poses)) * (high - low), 0.0)
        poses[:, :3, 3] -= offset[:, None] * poses[:, :3, 2]
        n_candidates += len(poses)
        free = np.zeros(len(poses), bool)
        free[fits] = checker.free(poses[fits], opening[pair[fits]])
        n_checked += int(fits.sum())
        for j in np.flatnonzero(free):
            if n_kept >= num:
                break
            if _is_duplicate(poses[j], kept["poses"], dedup_translation_m, dedup_rotation_rad):
                continue
            i = pair[j]
            for name, value in (
                ("poses", poses[j]),
                ("openings", opening[i]),
                ("widths", width[i]),
                ("offsets", offset[j]),
                ("c1", p1[i]),
                ("c2", p2[i]),
                ("n1", n1[i]),
                ("n2", n2[i]),
                ("angle", angle[i]),
            ):
                kept[name].append(value)
            n_kept += 1

    if n_kept:
        contacts = np.stack([np.stack(kept["c1"]), np.stack(kept["c2"])], axis=1)
        contact_normals = np.stack([np.stack(kept["n1"]), np.stack(kept["n2"])], axis=1)
        poses_out = np.stack(kept["poses"])
        tic = time.perf_counter()
        epsilon = ferrari_canny_epsilon(
            contacts, contact_normals, center, friction, torsion, length, cone_edges
        )
        epsilon_s = time.perf_counter() - tic
    else:
        contacts = contact_normals = np.zeros((0, 2, 3))
        poses_out = np.zeros((0, 4, 4))
        epsilon = np.zeros(0)
        epsilon_s = 0.0
    outcome, message = _outcome(
        num,
        n_kept,
        n_drawn,
        n_pairs,
        n_fit,
        n_candidates,
        n_checked,
        min_antipodal_width,
        gripper,
        width_margin_m,
        n_no_exit,
    )
    return RobotGrasps(
        poses=poses_out,
        openings=np.asarray(kept["openings"], np.float64).reshape(-1),
        widths=np.asarray(kept["widths"], np.float64).reshape(-1),
        contact_offsets=np.asarray(kept["offsets"], np.float64).reshape(-1),
        contacts=contacts,
        contact_normals=contact_normals,
        antipodal_angle=np.asarray(kept["angle"], np.float64).reshape(-1),
        epsilon=epsilon,
        quality=epsilon.copy(),
        gripper_id=gripper.id,
        source=source,
        n_candidates=n_candidates,
        n_checked=n_checked,
        outcome=outcome,
        message=message,
        params=params,
        stats={
            "total_s": time.perf_counter() - start_time,
            "sdf_build_s": sdf_build_s,
            "collision_s": checker.seconds,
            "sdf_query_s": checker.sdf_seconds,
            "sdf_points": float(checker.n_sdf_points),
            "epsilon_s": epsilon_s,
            "obstacle_s": checker.obstacle_seconds,
            "n_pairs": float(n_pairs),  # antipodal contact pairs found
            "n_fit": float(n_fit),  # ... of which within the stroke
        },
    )


def _validate(args: dict[str, Any]) -> None:
    problems = []
    if args["world_from_object"].shape != (4, 4):
        problems.append(f"world_from_object must be (4, 4), got {args['world_from_object'].shape}")
    if (args["volume_vertices"] is None) != (args["volume_faces"] is None):
        problems.append("give both volume_vertices and volume_faces, or neither")
    elif args["volume_vertices"] is None and args["points"] is None:
        problems.append(
            "without a volume (volume_vertices=None) give the cloud: points and normals"
        )
    if args["vertices"].ndim != 2 or args["vertices"].shape[-1] != 3:
        problems.append(f"volume_vertices must be (V, 3), got {args['vertices'].shape}")
    if int(args["num"]) != args["num"] or args["num"] < 0:
        problems.append(f"num must be a non-negative integer, got {args['num']!r}")
    if not isinstance(args["rng"], np.random.Generator):
        problems.append("rng must be a numpy.random.Generator")
    if not args["friction"] > 0:
        problems.append(f"friction must be > 0, got {args['friction']}")
    for name in (
        "n_approach",
        "max_candidates",
        "max_surface_points",
        "batch",
        "collision_points",
        "cone_edges",
    ):
        if int(args[name]) != args[name] or args[name] < 1:
            problems.append(f"{name} must be a positive integer, got {args[name]!r}")
    if args["cone_edges"] < 3:
        problems.append(f"cone_edges must be >= 3, got {args['cone_edges']}")
    for name in (
        "dedup_translation_m",
        "dedup_rotation_rad",
        "width_margin_m",
        "min_width_m",
        "collision_margin_m",
        "patch_radius_m",
        "obstacle_margin_m",
        "cloud_tolerance_m",
    ):
        if not args[name] >= 0:
            problems.append(f"{name} must be >= 0, got {args[name]}")
    if not args["width_margin_m"] < args["gripper"].stroke_m:
        problems.append(
            f"width_margin_m {args['width_margin_m']} leaves no room in the "
            f"{args['gripper'].stroke_m * 1e3:.1f} mm stroke"
        )
    if (args["points"] is None) != (args["normals"] is None):
        problems.append("give both points and normals, or neither")
    if problems:
        raise ConfigError("sample_robot_grasps: " + "; ".join(problems))


def _outcome(
    num,
    n_kept,
    n_drawn,
    n_pairs,
    n_fit,
    n_candidates,
    n_checked,
    min_width,
    gripper,
    width_margin_m,
    n_no_exit,
) -> tuple[str, str]:
    stroke = gripper.stroke_m * 1e3
    if n_kept == num:
        return "ok", (
            f"{n_kept} grasps kept from {n_checked} collision-checked candidates "
            f"({n_drawn} surface points, {n_fit} antipodal pairs within the stroke)."
        )
    if n_kept > 0:
        return "shortfall", (
            f"only {n_kept} of {num} grasps: the budget ({n_drawn} surface "
            f"points, {n_candidates} candidates) ran out after "
            f"{n_checked} collision checks."
        )
    if n_pairs == 0:
        return "no_grasp_fits", (
            f"no grasp fits: none of {n_drawn} surface points has an antipodal partner within "
            f"the {stroke:.0f} mm stroke of {gripper.id} ({n_no_exit} are more than "
            f"{stroke:.0f} mm from the opposite side along their normal)."
        )
    if n_fit == 0:
        return "no_grasp_fits", (
            f"no grasp fits: the narrowest of {n_pairs} antipodal contact pairs is "
            f"{min_width * 1e3:.1f} mm wide, more than the {stroke:.0f} mm stroke of "
            f"{gripper.id} allows with a {width_margin_m * 1e3:.0f} mm margin."
        )
    return "no_grasp_fits", (
        f"no grasp fits: all {n_candidates} candidate poses on the {n_fit} antipodal pairs "
        f"within the {stroke:.0f} mm stroke collide with the object or the table "
        f"({n_checked} reached the full check; narrowest pair {min_width * 1e3:.1f} mm)."
    )


def _check_cloud(points, normals) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != n.shape or len(p) < 2:
        raise ConfigError(
            f"points and normals must both be (N, 3) with N >= 2, got {p.shape} and {n.shape}"
        )
    norm = np.linalg.norm(n, axis=1)
    if not np.all(np.isfinite(p)) or not np.all(norm > 0):
        raise ConfigError("points must be finite and normals non-zero")
    return p, n / norm[:, None]


def _check_obstacles(obstacles) -> np.ndarray | None:
    """Obstacle points as (K, 3) float64 (None when none are given)."""
    if obstacles is None:
        return None
    p = np.asarray(obstacles, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ConfigError(f"sample_robot_grasps: obstacles must be (K, 3) points, got {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise ConfigError(
            f"sample_robot_grasps: {int(bad.sum())} of {len(p)} obstacle points are not finite "
            f"(first: row {int(np.flatnonzero(bad)[0])})"
        )
    return p


# ---------------------------------------------------------------------------------------------
# Contacts
# ---------------------------------------------------------------------------------------------
def _sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted points (count, 3) with outward unit face normals (count, 3)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    fold = r1 + r2 > 1.0  # fold the unit square onto the triangle
    r1[fold], r2[fold] = 1.0 - r1[fold], 1.0 - r2[fold]
    t = tri[face]
    p = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    return p, cross[face] / np.maximum(area[face], 1e-300)[:, None]


def _exit_points_sdf(
    sdf: VoxelSDF, p: np.ndarray, n: np.ndarray, max_length: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where rays from surface points p (k, 3) along -n leave the volume.

    March in half-pitch steps to the first sample with a non-negative SDF, place the crossing
    by linear interpolation between the last two samples, then snap it to the closest surface
    point. Returns exit points (k, 3), outward normals there (k, 3) and found (k,) bool (False
    when no exit within ``max_length`` or the snap moved too far).
    """
    step = 0.5 * sdf.pitch
    t = step * np.arange(1, int(math.ceil(max_length / step)) + 1)
    samples = p[:, None, :] - t[None, :, None] * n[:, None, :]  # (k, s, 3)
    value = sdf.query(samples)  # (k, s)
    outside = value >= 0.0
    # The first sample is within half a pitch of the start: the field is not resolved there.
    outside[:, 0] = False
    found = outside.any(axis=1)
    first = np.argmax(outside, axis=1)
    rows = np.arange(len(p))
    v_out = value[rows, first]
    v_in = value[rows, np.maximum(first - 1, 0)]
    frac = np.where(v_out - v_in > 0, -v_in / np.maximum(v_out - v_in, 1e-12), 0.5)
    length = t[np.maximum(first - 1, 0)] + frac * step
    guess = p - length[:, None] * n
    exit_points = np.zeros_like(p)
    exit_normals = np.zeros_like(p)
    if found.any():
        closest, dist, normal = sdf.surface.closest(guess[found])
        exit_points[found], exit_normals[found] = closest, normal
        moved = np.zeros(len(p), bool)
        moved[found] = dist > SNAP_TOLERANCE_PITCHES * sdf.pitch
        found &= ~moved
    return exit_points, exit_normals, found


@dataclass(frozen=True)
class _Cloud:
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    tube: float  # radius around a ray within which a cloud point counts as on it
    _exit_tables: dict = field(default_factory=dict)  # max_length -> every point's partner

    @classmethod
    def of(cls, points: np.ndarray, normals: np.ndarray) -> _Cloud:
        tree = cKDTree(points)
        d, _ = tree.query(points, k=2)
        return cls(points, normals, tree, 1.5 * float(np.median(d[:, 1])))

    def exit_points(self, idx: np.ndarray, max_length: float):
        """For cloud points idx (k,): the nearest cloud point along the inward ray whose
        normal faces along the ray. Returns points (k, 3), normals (k, 3), found (k,).

        The partner depends on the point alone, so every point's is found once (on the first
        call for a ``max_length``, :meth:`exit_points_ref` over the whole cloud) and looked up."""
        table = self._exit_tables.get(max_length)
        if table is None:
            parts = [self.exit_points_ref(np.arange(s, min(s + CHUNK, len(self.points))), max_length)
                     for s in range(0, len(self.points), CHUNK)]
            table = self._exit_tables[max_length] = tuple(np.concatenate(a) for a in zip(*parts, strict=True))
        points, normals, found = table
        return points[idx], normals[idx], found[idx]

    def exit_points_ref(self, idx: np.ndarray, max_length: float):
        """:meth:`exit_points` computed for idx directly (the reference; it fills the table)."""
        p, n = self.points[idx], self.normals[idx]
        lists = self.tree.query_ball_point(p, max_length)
        counts = np.array([len(x) for x in lists])
        src = np.repeat(np.arange(len(idx)), counts)
        dst = (
            np.concatenate([np.asarray(x, np.int64) for x in lists])
            if len(src)
            else np.zeros(0, np.int64)
        )
        rel = self.points[dst] - p[src]
        along = -np.einsum("ij,ij->i", rel, n[src])  # distance along the inward ray
        lateral = np.linalg.norm(rel + along[:, None] * n[src], axis=1)
        facing = np.einsum("ij,ij->i", self.normals[dst], -n[src]) > 0
        # a partner at least half a spacing deep: walls thinner than the spacing (a mug's rim,
        # 4-6 mm, at 6 mm spacing) still pair up; same-side neighbours fail ``facing``
        good = (along > self.tube / 3.0) & (lateral <= self.tube) & facing
        best = np.full(len(idx), np.inf)
        np.minimum.at(best, src[good], along[good])
        found = np.isfinite(best)
        choice = np.zeros(len(idx), np.int64)
        hit = good & (along == best[src])
        choice[src[hit]] = dst[hit]
        return self.points[choice], self.normals[choice], found


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------
def poses_from_contacts(
    gripper: Gripper,
    c1: np.ndarray,
    c2: np.ndarray,
    theta: np.ndarray,
    openings: np.ndarray,
    offsets: np.ndarray | None = None,
) -> np.ndarray:
    """Grasp poses for contact pairs and approach angles.

    Parameters
    ----------
    c1, c2 : (k, 3) float
        Contacts of the first and second pad, object frame, metres (``b`` = c1 -> c2).
    theta : (k, j) float
        Approach angles around ``b`` (radians, from a fixed reference direction ⊥ ``b``).
    openings : (k,) float
        Gripper opening of each pair, metres.
    offsets : (k, j) float, optional
        Contact midpoint beyond the pad centre along ``a``, metres (default 0).

    Returns
    -------
    poses : (k * j, 4, 4) float64
        ``object_from_gripper``, pair-major; ``R = [b, a x b, a]``, ``T`` so that the
        contact midpoint is ``T + R @ pad_mid(opening) + offset * a``.
    """
    b = c2 - c1
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    # Reference direction u ⊥ b: cross with the world axis least aligned with b.
    helper = np.eye(3)[np.argmin(np.abs(b), axis=1)]
    u = np.cross(b, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(b, u)
    k, j = theta.shape
    a = np.cos(theta)[..., None] * u[:, None] + np.sin(theta)[..., None] * v[:, None]
    a = a.reshape(-1, 3)
    bb = np.repeat(b, j, axis=0)
    poses = np.zeros((k * j, 4, 4))
    poses[:, :3, 0] = bb
    poses[:, :3, 1] = np.cross(a, bb)
    poses[:, :3, 2] = a
    poses[:, 3, 3] = 1.0
    mid = np.repeat(0.5 * (c1 + c2), j, axis=0)
    pad_mid = np.repeat(gripper.pad_midpoint(openings), j, axis=0)  # gripper frame
    shift = np.zeros(k * j) if offsets is None else np.asarray(offsets, np.float64).reshape(-1)
    poses[:, :3, 3] = mid - np.einsum("mij,mj->mi", poses[:, :3, :3], pad_mid) - shift[:, None] * a
    return poses


def _downward_angle(b: np.ndarray, world_from_object: np.ndarray) -> np.ndarray:
    """Angle (k,) in the approach ring of :func:`poses_from_contacts` (same ``u, v`` basis)
    of the direction ⊥ ``b`` closest to world ``-z``; radians."""
    down = world_from_object[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # object frame
    helper = np.eye(3)[np.argmin(np.abs(b), axis=1)]
    u = np.cross(b, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(b, u)
    return np.arctan2(v @ down, u @ down)


def _rotation_angle(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Angles (k,) between a rotation (3, 3) and rotations (k, 3, 3), radians."""
    cos = (np.einsum("ij,kij->k", r1, r2) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


_HALF_TURN_ABOUT_A = np.diag([-1.0, -1.0, 1.0])


def _is_duplicate(pose: np.ndarray, kept: list[np.ndarray], dt: float, dr: float) -> bool:
    if not kept:
        return False
    poses = np.asarray(kept)
    near = np.linalg.norm(poses[:, :3, 3] - pose[:3, 3], axis=1) < dt
    if not near.any():
        return False
    r = poses[near, :3, :3]
    angle = np.minimum(
        _rotation_angle(pose[:3, :3], r), _rotation_angle(pose[:3, :3] @ _HALF_TURN_ABOUT_A, r)
    )
    return bool((angle < dr).any())


# ---------------------------------------------------------------------------------------------
# Collision check
# ---------------------------------------------------------------------------------------------
class CollisionChecker:
    """Gripper-vs-object (voxel SDF), gripper-vs-table and, optionally, gripper-vs-obstacle
    points checks, vectorised over candidates.

    A candidate is free when every one of the gripper's first ``n_points`` pool samples is at
    world ``z >= clearance`` (object in ``world_from_object``), has SDF ``>= margin`` and lies
    at least ``obstacle_margin`` from every point of ``obstacles`` ((K, 3), object frame). A
    link whose bounding sphere's centre has SDF above ``radius + margin + 2 pitch`` is clear
    of the object without testing its points; one whose sphere is farther than
    ``obstacle_margin`` from every obstacle point is clear of the obstacles.
    """

    def __init__(
        self,
        gripper: Gripper,
        sdf: VoxelSDF,
        world_from_object: np.ndarray,
        clearance: float,
        margin: float,
        n_points: int,
        *,
        obstacles: np.ndarray | None = None,
        obstacle_margin: float = DEFAULT_OBSTACLE_MARGIN_M,
        cloud: CloudCollision | None = None,
    ):
        if sdf is None and cloud is None:
            raise ConfigError("CollisionChecker: give the object's field (sdf) or its cloud check")
        self.gripper, self.sdf, self.cloud = gripper, sdf, cloud
        self.obstacle_margin = float(obstacle_margin)
        has_obstacles = obstacles is not None and len(obstacles) > 0
        self.obstacle_tree = cKDTree(np.asarray(obstacles, np.float64)) if has_obstacles else None
        self.world_from_object = np.asarray(world_from_object, np.float64)
        self.clearance, self.margin = float(clearance), float(margin)
        self.groups = gripper._groups(int(n_points))
        # Each link's points as a contiguous (3, k) float32 block: BLAS-friendly matmuls.
        self.points_t = [
            np.ascontiguousarray(gripper.pool_points[idx].T, dtype=np.float32)
            for _, idx in self.groups
        ]
        # Bounding sphere of each link's geometry in its link frame.
        centers, radii = [], []
        for v, _ in gripper.link_meshes:
            c = 0.5 * (v.min(0) + v.max(0))
            centers.append(c)
            radii.append(float(np.linalg.norm(v - c, axis=1).max()))
        self.centers, self.radii = np.array(centers), np.array(radii)
        # the order the point groups are tested in (the same answers in any order, less work)
        self.object_order = LinkOrder(len(self.groups))
        self.obstacle_order = LinkOrder(len(self.groups))
        self.n_sdf_points = 0  # statistics for benchmarks: points tested against the SDF,
        self.seconds = 0.0  # time in free() (table + object checks),
        self.sdf_seconds = 0.0  # time in SDF queries alone
        self.obstacle_seconds = 0.0  # time in obstacle KD-tree queries

    def lowest_z(self, object_from_gripper: np.ndarray, openings: np.ndarray) -> np.ndarray:
        """(m,) lowest world z of the gripper's points for poses (m, 4, 4) at openings (m,)."""
        out = np.empty(len(object_from_gripper))
        for start in range(0, len(out), CHUNK):
            sl = slice(start, start + CHUNK)
            object_from_link = object_from_gripper[sl][:, None] @ self.gripper.link_transforms(
                openings[sl]
            )
            out[sl] = self._lowest(object_from_link)
        return out

    def _lowest(self, object_from_link: np.ndarray) -> np.ndarray:
        # One row of world_from_link per candidate and link gives the world z of its points.
        world_z = np.einsum("j,mljk->lmk", self.world_from_object[2], object_from_link)
        low = np.full(len(object_from_link), np.inf)
        for (link, _), pts in zip(self.groups, self.points_t, strict=True):
            row = np.ascontiguousarray(world_z[link, :, :3], dtype=np.float32)
            z = (row @ pts).min(axis=1) + world_z[link, :, 3]
            np.minimum(low, z, out=low)
        return low

    def offset_range(
        self, object_from_gripper: np.ndarray, openings: np.ndarray, max_offset: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Contact offsets ``s`` in ``[0, max_offset]`` (metres) that keep every gripper point
        above the table when the pose moves back by ``s a``: (low, high), each (m,); low >
        high where none does. Moving by ``-s a`` lifts every point by ``-s a_z`` (world)."""
        low_z = self.lowest_z(object_from_gripper, openings)
        lift = -(self.world_from_object[2, :3] @ object_from_gripper[:, :3, 2].T)  # per unit s
        need = self.clearance - low_z  # lift required
        low = np.zeros(len(low_z))
        high = np.full(len(low_z), float(max_offset))
        up = lift > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = need / lift
        # lift > 0: s >= need / lift; lift < 0: s <= need / lift; lift = 0: need <= 0.
        low = np.where(up, np.maximum(low, bound), low)
        high = np.where(lift < -1e-9, np.minimum(high, bound), high)
        flat = ~up & ~(lift < -1e-9)
        high = np.where(flat & (need > 0), -1.0, high)
        return low, high

    def free(self, object_from_gripper: np.ndarray, openings: np.ndarray) -> np.ndarray:
        """(m,) bool for poses (m, 4, 4) (object frame) at openings (m,) metres."""
        tic = time.perf_counter()
        out = np.zeros(len(object_from_gripper), bool)
        for start in range(0, len(out), CHUNK):
            sl = slice(start, start + CHUNK)
            out[sl] = self._free_chunk(object_from_gripper[sl], openings[sl])
        self.seconds += time.perf_counter() - tic
        return out

    def _free_chunk(self, object_from_gripper: np.ndarray, openings: np.ndarray) -> np.ndarray:
        object_from_link = object_from_gripper[:, None] @ self.gripper.link_transforms(openings)
        ok = self._lowest(object_from_link) >= self.clearance
        if self.cloud is not None:  # cloud-only mode: cloud points against the link hulls
            tic = time.perf_counter()
            rows = np.flatnonzero(ok)
            ok[rows] = self.cloud.free(object_from_gripper[rows], openings[rows])
            self.sdf_seconds += time.perf_counter() - tic
            self.n_sdf_points = self.cloud.n_queries
        else:
            self._object_free(object_from_link, ok)
        if self.obstacle_tree is not None:
            tic = time.perf_counter()
            ok &= self._obstacle_free(object_from_link, ok)
            self.obstacle_seconds += time.perf_counter() - tic
        return ok

    def _object_free(self, object_from_link: np.ndarray, ok: np.ndarray) -> None:
        """Clear ``ok`` (m,) bool where a checked gripper point has SDF below the margin."""
        # Object: per link, candidates whose link sphere may touch the object.
        slack = CULL_SLACK_PITCHES * self.sdf.pitch
        for group in self.object_order.links():
            (link, _), pts = self.groups[group], self.points_t[group]
            rows = np.flatnonzero(ok)
            if len(rows) == 0:
                break
            t = object_from_link[rows, link]
            center = np.einsum("mij,j->mi", t[:, :3, :3], self.centers[link]) + t[:, :3, 3]
            tic = time.perf_counter()
            near = self.sdf.query(center) <= self.radii[link] + self.margin + slack
            self.sdf_seconds += time.perf_counter() - tic
            work = len(rows)
            rows, t = rows[near], t[near]
            if len(rows) == 0:
                self.object_order.record(group, work, 0)
                continue
            rot = np.ascontiguousarray(t[:, :3, :3], dtype=np.float32)
            posed = rot @ pts + t[:, :3, 3, None].astype(np.float32)  # (r, 3, k)
            self.n_sdf_points += posed.shape[0] * posed.shape[2]
            tic = time.perf_counter()
            hit = self.sdf.any_below_xyz(posed[:, 0], posed[:, 1], posed[:, 2], self.margin)
            self.sdf_seconds += time.perf_counter() - tic
            ok[rows[hit]] = False
            self.object_order.record(group, work + posed.shape[0] * posed.shape[2], int(hit.sum()))

    def _obstacle_free(self, object_from_link: np.ndarray, todo: np.ndarray) -> np.ndarray:
        """(m,) bool: no checked gripper point of the candidates ``todo`` (m,) bool within
        ``obstacle_margin`` of an obstacle point (True where not tested)."""
        tree, margin = self.obstacle_tree, self.obstacle_margin
        ok = np.ones(len(object_from_link), bool)
        for group in self.obstacle_order.links():
            (link, _), pts = self.groups[group], self.points_t[group]
            rows = np.flatnonzero(todo & ok)
            if len(rows) == 0:
                break
            t = object_from_link[rows, link]
            # Cull: a link whose bounding sphere is farther than the margin from every obstacle
            # point cannot come within it (1 um slack for the float32 posing below).
            center = np.einsum("mij,j->mi", t[:, :3, :3], self.centers[link]) + t[:, :3, 3]
            reach = self.radii[link] + margin + 1e-6
            d, _ = tree.query(center, distance_upper_bound=reach)
            near = d < reach
            work = len(rows)
            rows, t = rows[near], t[near]
            if len(rows) == 0:
                self.obstacle_order.record(group, work, 0)
                continue
            rot = np.ascontiguousarray(t[:, :3, :3], dtype=np.float32)
            posed = rot @ pts + t[:, :3, 3, None].astype(np.float32)  # (r, 3, k)
            flat = posed.transpose(0, 2, 1).reshape(-1, 3).astype(np.float64)
            d, _ = tree.query(flat, distance_upper_bound=margin)  # inf beyond the margin
            hit = (d < margin).reshape(len(rows), -1).any(axis=1)
            ok[rows[hit]] = False
            self.obstacle_order.record(group, work + len(flat), int(hit.sum()))
        return ok


def collision_free_ref(
    gripper: Gripper,
    sdf: VoxelSDF,
    world_from_object: np.ndarray,
    object_from_gripper: np.ndarray,
    openings: np.ndarray,
    clearance: float,
    margin: float,
    n_points: int,
    *,
    obstacles: np.ndarray | None = None,
    obstacle_margin: float = DEFAULT_OBSTACLE_MARGIN_M,
) -> np.ndarray:
    """Slow reference for :meth:`CollisionChecker.free`: one candidate at a time, every point
    posed by :meth:`Gripper.posed_points` and interpolated (no culling); obstacles by
    :func:`obstacle_free_ref`."""
    out = np.zeros(len(object_from_gripper), bool)
    for i in range(len(out)):
        pts = gripper.posed_points(object_from_gripper[i : i + 1], openings[i : i + 1], n_points)[0]
        z = pts @ world_from_object[2, :3] + world_from_object[2, 3]
        out[i] = bool(z.min() >= clearance and sdf.query(pts).min() >= margin)
    if obstacles is not None and len(obstacles):
        out &= obstacle_free_ref(
            gripper, obstacles, object_from_gripper, openings, obstacle_margin, n_points
        )
    return out


def obstacle_free_ref(
    gripper: Gripper,
    obstacles: np.ndarray,
    object_from_gripper: np.ndarray,
    openings: np.ndarray,
    margin: float,
    n_points: int,
) -> np.ndarray:
    """Slow reference for the obstacle part of :meth:`CollisionChecker.free`: (m,) bool, True
    where every one of the gripper's first ``n_points`` points lies at least ``margin`` from
    every obstacle point (K, 3), by brute-force distances, one candidate at a time."""
    obstacles = np.asarray(obstacles, np.float64)
    out = np.ones(len(object_from_gripper), bool)
    for i in range(len(out)):
        pts = gripper.posed_points(object_from_gripper[i : i + 1], openings[i : i + 1], n_points)[0]
        d = np.linalg.norm(pts[:, None, :] - obstacles[None, :, :], axis=2)  # (n_points, K)
        out[i] = bool(d.min() >= margin)
    return out


# ---------------------------------------------------------------------------------------------
# Quality
# ---------------------------------------------------------------------------------------------
def antipodal_angles(contacts: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Largest angle (m,) between an inward contact normal and the grasp axis, radians.

    contacts : (m, 2, 3); normals : (m, 2, 3) outward unit normals. The axis ``b`` runs from
    contact 0 to contact 1; the finger at contact 0 pushes along ``+b``, at contact 1 along
    ``-b``.
    """
    b = contacts[:, 1] - contacts[:, 0]
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    c0 = np.einsum("ij,ij->i", -normals[:, 0], b)
    c1 = np.einsum("ij,ij->i", normals[:, 1], b)
    return np.arccos(np.clip(np.minimum(c0, c1), -1.0, 1.0))


def contact_wrenches(
    contacts: np.ndarray,
    normals: np.ndarray,
    center: np.ndarray,
    friction: float,
    torsion_m: float,
    length_m: float,
    n_edges: int,
) -> np.ndarray:
    """Soft-finger primitive wrenches (m, 2 * 2 * n_edges, 6) of two-contact grasps.

    Contact ``i`` with inward normal ``n`` (``-normals``) and tangents ``t1, t2``: for each
    friction-cone edge ``f = n + mu (cos phi_j t1 + sin phi_j t2)``, ``phi_j = 2 pi j / n_edges``,
    and each torsion sign, the wrench ``[f, (r x f + s * torsion_m * n) / length_m]``, ``r``
    the contact relative to ``center``. Every generator has unit normal force (the
    sum-of-normal-forces, L1, form of Ferrari–Canny). Tangents: ``t1 = n x e``, ``t2 = n x t1``
    with ``e`` the coordinate axis least aligned with ``n``.
    """
    m = len(contacts)
    inward = -normals / np.linalg.norm(normals, axis=2, keepdims=True)  # (m, 2, 3)
    helper = np.eye(3)[np.argmin(np.abs(inward), axis=2)]
    t1 = np.cross(inward, helper)
    t1 /= np.linalg.norm(t1, axis=2, keepdims=True)
    t2 = np.cross(inward, t1)
    phi = 2.0 * math.pi * np.arange(n_edges) / n_edges
    force = inward[:, :, None] + friction * (
        np.cos(phi)[None, None, :, None] * t1[:, :, None]
        + np.sin(phi)[None, None, :, None] * t2[:, :, None]
    )
    r = contacts - center  # (m, 2, 3)
    torque = np.cross(r[:, :, None], force)  # (m, 2, e, 3)
    out = []
    for sign in (1.0, -1.0):
        tau = (torque + sign * torsion_m * inward[:, :, None]) / length_m
        out.append(np.concatenate([force, tau], axis=-1))  # (m, 2, e, 6)
    return np.stack(out, axis=2).reshape(m, 2 * 2 * n_edges, 6)


def ferrari_canny_epsilon(
    contacts: np.ndarray,
    normals: np.ndarray,
    center: np.ndarray,
    friction: float,
    torsion_m: float,
    length_m: float,
    n_edges: int = DEFAULT_CONE_EDGES,
) -> np.ndarray:
    """Ferrari–Canny epsilon (m,) of two soft-finger contacts: the radius of the largest
    origin-centred ball inside the convex hull of the primitive wrenches
    (:func:`contact_wrenches`; forces in N per unit normal force, torques divided by
    ``length_m``). 0 when the origin is not strictly inside (no force closure) or the
    wrenches do not span 6-D.

    contacts, normals : (m, 2, 3) object frame, metres / outward unit normals
    center : (3,) torque reference (centre of mass), metres
    friction : mu; torsion_m : soft-finger torsion coefficient (metres); length_m : torque scale
    """
    wrenches = contact_wrenches(
        np.asarray(contacts, np.float64),
        np.asarray(normals, np.float64),
        np.asarray(center, np.float64),
        friction,
        torsion_m,
        length_m,
        n_edges,
    )
    out = np.zeros(len(wrenches))
    for i, w in enumerate(wrenches):
        try:
            hull = ConvexHull(w)
        except QhullError:  # the wrenches span less than 6-D: no force closure
            continue
        # equations: unit normal . x + offset <= 0 inside; -offset = distance of the origin.
        out[i] = max(0.0, float(-hull.equations[:, -1].max()))
    return out


def ferrari_canny_epsilon_ref(
    contacts: np.ndarray,
    normals: np.ndarray,
    center: np.ndarray,
    friction: float,
    torsion_m: float,
    length_m: float,
    n_edges: int = DEFAULT_CONE_EDGES,
) -> np.ndarray:
    """Slow reference for :func:`ferrari_canny_epsilon` without Qhull: every 6-subset of the
    wrenches that spans a hyperplane with all wrenches on one side is a facet; epsilon is the
    smallest origin-to-facet distance (0 if the origin lies outside one). Only for few edges
    (``C(4 n_edges, 6)`` subsets)."""
    wrenches = contact_wrenches(
        np.asarray(contacts, np.float64),
        np.asarray(normals, np.float64),
        np.asarray(center, np.float64),
        friction,
        torsion_m,
        length_m,
        n_edges,
    )
    out = np.zeros(len(wrenches))
    for i, w in enumerate(wrenches):
        subsets = np.array(list(combinations(range(len(w)), 6)))
        best = math.inf
        for start in range(0, len(subsets), 20_000):
            s = subsets[start : start + 20_000]
            # Hyperplane h . x = c through 6 points: null vector of [x, -1] (6 x 7).
            a = np.concatenate([w[s], -np.ones((len(s), 6, 1))], axis=2)
            _, sv, vt = np.linalg.svd(a)
            full = sv[:, -1] > 1e-9  # 6 affinely independent points
            h, c = vt[full, -1, :6], vt[full, -1, 6]
            norm = np.linalg.norm(h, axis=1)
            h, c = h / norm[:, None], c / norm
            side = w @ h.T - c  # (points, planes)
            flip = side.max(axis=0) > 1e-9
            h[flip], c[flip], side[:, flip] = -h[flip], -c[flip], -side[:, flip]
            support = side.max(axis=0) <= 1e-9  # every wrench on the side h . x <= c
            if support.any():
                best = min(best, float(c[support].min()))
        out[i] = max(0.0, best) if math.isfinite(best) else 0.0
    return out
