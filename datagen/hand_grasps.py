"""Human-preference hand grasps ``g_h`` of one object in free space (a handover).

Algorithm (:func:`synthesize_hand_grasps`; weights, thresholds and measurements in
``docs/hand_grasps.md``):

1. **Distance field.** A :class:`~cograsp.datagen.sdf.VoxelSDF` of the repaired volume, or,
   in cloud mode (``points``/``normals`` instead of a mesh), one estimated from the cloud
   (:func:`cloud_sdf`: distance to the nearest cloud point, signed by a vote of the nearest
   points' normals, point-to-plane near the surface). Torch looks it up by trilinear
   interpolation (:func:`trilinear_torch`, equal to ``VoxelSDF.query``). With a human grasp
   region, a second grid holds the unsigned distance to it: to the region faces of a render
   mesh (``region_mask``), or to region points (``region_points``, :class:`PointRegionIndex`:
   a robot that sees only a cloud has its region predictor's points, no mesh).
2. **Initialisation** (seeded, batched): a surface point (on the region when the
   human-preference prior is on: a region face sample, or a region point), the palm facing it (``a_h = -n``), a stand-off along the
   normal, a roll about the normal (half of them with the fingers across the local principal
   axis of the surface, half uniform), and a grasp-type prototype pose (``GRASP_TYPES``).
3. **Optimisation** (Adam, torch, the whole batch at once) over the finger joints (local
   anatomical angles through a sigmoid onto the joint-limit box: limits hold exactly), the
   rotation (6-D representation) and the translation, of the energy

       E = w_c E_contact + w_p E_pen + w_h E_object + w_q E_pose + w_o E_outside

   ``E_contact``: per digit group (thumb, index, middle, ring, little, palm) a soft-min over
   the group's palmar vertices of their distance to the surface (prior on: plus their
   distance to the region surface); ``E_pen``: sum over every hand vertex of the depth
   inside the object; ``E_object``: object surface samples inside capsules inscribed in the
   hand's bones (:func:`hand_capsules`); ``E_pose``: soft-min squared distance of the local
   joint angles to the grasp-type prototypes; ``E_outside`` (prior on only): palmar
   vertices touching the object away from the region.
4. **Acceptance**, measured exactly against the repaired mesh, not by the SDF
   (:func:`measure_hands`): deepest inside vertex ``<= max_penetration_mm`` (containment by
   ray parity voted over three axes, depth by exact closest point), at most
   ``MAX_INSIDE_FRACTION`` of the vertices inside, ``>= min_contacts`` vertices within
   ``CONTACT_DISTANCE_M`` of the surface including the thumb and another finger, and the palm
   facing the object (``a_h`` towards the surface point nearest the palm centre); and no
   object surface sample deeper than ``max_object_in_hand_mm`` inside the closed hand
   (:func:`object_in_hand`: a thin part can pass between hand vertices unseen by the first
   test). The hand's shape ``betas`` is drawn per hand (:func:`sample_betas`).
5. More rounds while short; the ``num`` accepted hands of lowest energy are kept, in energy
   order (ties: sampling order). A shortfall is reported, never raised.

Every draw comes from the ``rng`` passed in; torch generators are seeded from it. Results are
deterministic for a given generator state and torch thread count.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import threading
import time
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from cograsp.datagen import hand_asset as asset
from cograsp.datagen.sdf import SurfaceIndex, VoxelSDF
from cograsp.errors import ConfigError, MeshError
from cograsp.extras import require

torch = require("torch", extra="train")

# ---------------------------------------------------------------------------------------------
# Thresholds, weights and defaults, in one place (documented in docs/hand_grasps.md).
# ---------------------------------------------------------------------------------------------
CONTACT_DISTANCE_M = 0.005  # a hand vertex within this of the surface is "in contact"
REGION_DISTANCE_M = 0.005  # a hand vertex within this of a region face "touches the region"
REGION_TRANSFER_M = 0.005  # region_points_from_faces: a cloud point within this of a region face
MAX_INSIDE_FRACTION = 0.05  # acceptance: at most this fraction of hand vertices inside
MIN_FACING = 0.0  # acceptance: a_h . unit(nearest surface point - palm centre) at least this
CAPSULE_SHRINK = 0.85  # hand_capsules: radius = this x the nearest skinned vertex (betas)
CAPSULE_SAMPLES = 48  # object samples per hand in the object-in-hand term (deepest first)
CAPSULE_REFRESH = 10  # ... chosen again every this many steps
CAPSULE_POOL = 1024  # ... out of this many nearest to the hand at the batch's start
CAPSULE_STRIDE = 3  # ... taken from every this-th object sample
BETA_CLIP = 2.0  # sampled betas: N(0, I) clipped to +-this (sample_betas)
PARITY_CELL_FRACTION = 0.5  # object_in_hand's ray buckets: this fraction of a hand triangle
SAMPLE_SPACING_M = 0.002  # object-in-hand test: one object surface sample per this squared
DENSE_TOL_M = 0.00025  # the certified object-in-hand check (object_in_hand_check = "dense"):
# object triangles are split down to this radius; a hand is rejected up to this conservatively
OBJECT_IN_HAND_CHECKS = ("samples", "dense")
MAX_OBJECT_SAMPLES = 40_000  # ... and at most this many per object
INTERIOR_MARGIN = 1.5  # hand_interior_radii: the flat mean hand's bounds times this (betas,
# pose); an object sample farther than that from its nearest hand vertex is outside the hand
PREFILTER_PITCHES = 1.5  # exact tests only where the voxel SDF is below this many pitches
# (+ the contact distance): the field is within about a pitch of the truth near the surface

WEIGHTS = {
    "contact": 1.0,  # per mm of soft-min distance, summed over digit groups (GROUP_WEIGHTS)
    "penetration": 0.5,  # per (mm + mm^2) of depth, summed over the optimised vertices
    "pose": 10.0,  # per rad^2 of soft-min squared distance to the grasp-type prototypes
    "outside": 0.02,  # per palmar vertex touching the object outside the region (prior on)
    "object_in_hand": 1.0,  # per (mm + mm^2) of object-sample depth inside the hand capsules
}
GROUP_NAMES = ("thumb", "index", "middle", "ring", "pinky", "palm")
GROUP_WEIGHTS = (1.0, 1.0, 0.6, 0.3, 0.2, 0.3)
CONTACT_TARGET_MM = 1.0  # contact vertices are pulled to this field value (just outside)
SOFTMIN_TAU_MM = 1.5  # temperature of the soft-min over a group's vertices
POSE_TAU_RAD2 = 0.05  # temperature of the soft-min over prototypes
OUTSIDE_SLACK_MM = 10.0  # contacts up to this far from the region are not "outside"
# the off-region term (prior on, a region to steer to): "near" penalises the palmar contact
# candidates touching the surface more than OUTSIDE_SLACK_MM from the region (WEIGHTS
# "outside"); "strict" every optimised hand vertex touching it outside the region, as far as
# region_contact_share counts (REGION_DISTANCE_M), with the weight and touching scale below
OFF_REGION_MODES = ("near", "strict")
STRICT_OFF_REGION_WEIGHT = 0.3  # per vertex-touching-mm outside the region (chosen on seed-1
STRICT_TOUCH_MM = 3.0  # built-ins, docs/hand_grasps.md); touching = exp(-|sdf| / this)
# the force-closure term (hands.force_closure > 0; off by default): DexGraspNet's E_fc
# (Wang et al., ICRA 2023) on the six digit groups' contact points: with unit forces along the
# inward surface normals at the groups' soft-min contact points x_g, weighted by
# GROUP_WEIGHTS, the net force and the net torque (about the object's surface centroid, divided
# by FC_LENGTH_M) should vanish, so that squeezing the contacts balances instead of pushing
# the object out of the hand (docs/hand_grasps.md, "Force closure")
FC_LENGTH_M = 0.05  # torque scale: a moment arm of this counts like a unit force
PALMAR_COS = 0.2  # contact candidates: template normal within ~78 deg of the palm normal
TIP_COS = 0.5  # ... or distal-segment vertices whose normal points distally

STANDOFF_M = (0.004, 0.02)  # palm centre starts this far out along the surface normal
AXIS_ROLL_FRACTION = 0.5  # of initialisations with the fingers across the local surface axis
AXIS_RADIUS_M = 0.03  # neighbourhood for the local principal axis
LR = {"pose": 0.08, "rot": 0.02, "transl": 0.0015}  # Adam step sizes (logits, 6-D, metres)
LR_FINAL = 0.1  # cosine decay of every step size to this fraction
LIMIT_MARGIN = 0.03  # prototype angles are pulled this fraction of the range inside the box

CLOUD_PADDING_M = 0.02  # cloud SDF grid margin around the cloud's bounds
CLOUD_MAX_POINTS = 600_000  # the cloud grid pitch grows until the grid fits
CLOUD_NEIGHBOURS = 8  # nearest cloud points whose normals vote the sign
CLOUD_QUERY_WORKERS = -1  # threads of the cloud field (-1: all cores; the result does not
# depend on it): each takes chunks of CLOUD_CHUNK queries, their neighbour search and arithmetic
CLOUD_CHUNK = 32_768  # queries per chunk (a chunk's (n, k, 3) arrays stay in cache)
REGION_PITCH_M = 0.003  # region distance grid spacing (at least the SDF's pitch)
TORCH_THREADS = 1  # torch threads inside synthesize_hand_grasps (restored on return): the
# loop is many small ops, which extra threads slow down (0.015 s vs 0.55 s per batch step on
# a loaded 2-core machine), and one thread keeps results independent of the worker count


@dataclass(frozen=True)
class HandGrasps:
    """Hand grasps of one object; every array in the object frame, metres / radians.

    pose : (n, 45) float32             MANO finger pose, axis-angle per joint (15 x 3)
    betas : (n, 10) float32            MANO shape, drawn per hand (:func:`sample_betas`)
    global_orient : (n, 3) float32     root rotation, axis-angle, object_from_hand
    transl : (n, 3) float32            root translation (MANO's ``transl``), metres
    vertices : (n, V, 3) float32       posed hand surface, object frame
    keypoints : (n, 21, 3) float32     16 joints + 5 fingertips, object frame
    approach : (n, 3) float32          a_h (``HandModel.approach``), out of the palm
    penetration_mm : (n,) float32      deepest hand vertex inside the object (exact), mm
    object_in_hand_mm : (n,) float32   deepest object surface sample inside the closed hand
                                       (exact per sample, :func:`object_in_hand`), mm
    contact_vertices : (n,) int64      hand vertices within CONTACT_DISTANCE_M (5 mm) of the
                                       surface (inside vertices count)
    region_vertices : (n,) int64       hand vertices within REGION_DISTANCE_M (5 mm) of the
                                       region faces (0 when no region)
    energy : (n,) float32              final optimisation energy (ascending)
    n_requested, n_accepted : int      hands asked for / delivered
    outcome : "ok" | "shortfall"
    message : str                      one sentence about the outcome, with numbers
    region_used : bool                 a human grasp region steered the hands
    prior : bool                       the human-preference prior was asked for
    params : dict                      effective parameters (JSON-serialisable)
    stats : dict                       timings (s) and counters; not deterministic
    """

    pose: np.ndarray
    betas: np.ndarray
    global_orient: np.ndarray
    transl: np.ndarray
    vertices: np.ndarray
    keypoints: np.ndarray
    approach: np.ndarray
    penetration_mm: np.ndarray
    object_in_hand_mm: np.ndarray
    contact_vertices: np.ndarray
    region_vertices: np.ndarray
    energy: np.ndarray
    n_requested: int
    n_accepted: int
    outcome: str
    message: str
    region_used: bool
    prior: bool
    params: dict[str, Any]
    stats: dict[str, Any]


# ---------------------------------------------------------------------------------------------
# The hand: point subset, contact groups, prototypes
# ---------------------------------------------------------------------------------------------
def hand_point_ids(model, n: int = 256) -> np.ndarray:
    """(n,) int64 vertex ids forming PC^h: farthest-point sampling on the flat template,
    starting from the vertex nearest the template's centroid (deterministic); all vertices
    (in order) if the model has at most ``n``."""
    if n < 1:
        raise ConfigError(f"hand_point_ids: n must be >= 1, got {n}")
    v = model.v_template.detach().cpu().double().numpy()
    if len(v) <= n:
        return np.arange(len(v), dtype=np.int64)
    ids = np.empty(n, dtype=np.int64)
    ids[0] = int(np.argmin(np.linalg.norm(v - v.mean(axis=0), axis=1)))
    dist = np.linalg.norm(v - v[ids[0]], axis=1)
    for k in range(1, n):
        ids[k] = int(np.argmax(dist))
        np.minimum(dist, np.linalg.norm(v - v[ids[k]], axis=1), out=dist)
    return ids


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


def vertex_groups(model) -> np.ndarray:
    """(V,) int64 digit group of every hand vertex by its largest skinning weight:
    index into GROUP_NAMES (thumb 0, index 1, middle 2, ring 3, pinky 4, palm 5)."""
    joint = model.weights.detach().cpu().numpy().argmax(axis=1)
    group = np.full(len(joint), GROUP_NAMES.index("palm"), dtype=np.int64)
    for digit, joints in asset.DIGIT_JOINTS.items():
        group[np.isin(joint, joints)] = GROUP_NAMES.index(digit)
    return group


def contact_candidates(model) -> tuple[np.ndarray, np.ndarray]:
    """Palmar-side vertices that may make contact, padded per group.

    Returns ``ids`` (G, L) int64 vertex ids and ``valid`` (G, L) bool, one row per
    GROUP_NAMES entry: vertices whose flat-template normal is within acos(PALMAR_COS) of the
    palm normal, plus distal-segment vertices whose normal points distally (fingertips).
    """
    v = model.v_template.detach().cpu().double().numpy()
    faces = model.faces.cpu().numpy()
    vn = _vertex_normals(v, faces)
    with torch.no_grad():
        palm_n = model.approach(model.v_template[None].double().to(model.dtype))[0]
    palm_n = palm_n.cpu().double().numpy()
    joint = model.weights.detach().cpu().numpy().argmax(axis=1)
    rest = model.rest_joints()[0].detach().cpu().double().numpy()
    group = vertex_groups(model)
    distal_dir = np.zeros_like(v)
    for joints in asset.DIGIT_JOINTS.values():
        last = joints[-1]
        d = rest[last] - rest[asset.PARENTS[last]]
        distal_dir[joint == last] = d / np.linalg.norm(d)
    palmar = vn @ palm_n > PALMAR_COS
    tip = (np.einsum("vc,vc->v", vn, distal_dir) > TIP_COS) & np.isin(
        joint, [j[-1] for j in asset.DIGIT_JOINTS.values()]
    )
    chosen = palmar | tip
    rows = [np.flatnonzero(chosen & (group == g)) for g in range(len(GROUP_NAMES))]
    width = max(len(r) for r in rows)
    ids = np.zeros((len(rows), width), dtype=np.int64)
    valid = np.zeros((len(rows), width), dtype=bool)
    for g, r in enumerate(rows):
        ids[g, : len(r)] = r
        valid[g, : len(r)] = True
    return ids, valid


def _prototype_locals(model) -> tuple[list[str], np.ndarray]:
    """Names and (K, 15, 3) local joint angles of the grasp-type prototypes, pulled inside
    the joint-limit box by LIMIT_MARGIN of each range (the sigmoid never reaches a bound)."""
    lim = model.joint_limits
    names = list(asset.GRASP_TYPES_LOCAL)
    local = np.stack([lim.to_local(model.grasp_pose(k)) for k in names])
    span = lim.upper - lim.lower
    local = np.clip(local, lim.lower + LIMIT_MARGIN * span, lim.upper - LIMIT_MARGIN * span)
    return names, local


# ---------------------------------------------------------------------------------------------
# Distance fields
# ---------------------------------------------------------------------------------------------
def trilinear_torch(
    grid: torch.Tensor, origin: torch.Tensor, pitch: float, points: torch.Tensor
) -> torch.Tensor:
    """Differentiable trilinear lookup with :func:`cograsp.datagen.sdf.trilinear`'s
    convention: grid point (i, j, k) at ``origin + pitch * (i, j, k)``; outside the grid the
    value at the clamped point plus the distance to it. Its slow reference is
    ``VoxelSDF.query`` (values) and ``VoxelSDF.gradient`` (gradients), tested equal.

    grid : (nx, ny, nz) float tensor; origin : (3,) tensor, metres; pitch : metres;
    points : (..., 3) tensor, metres, the grid's frame. Returns (...) in the grid's units.
    The gradient with respect to ``points`` is computed in the forward pass (no graph is
    kept); ``grid`` gets none.
    """
    return _Trilinear.apply(points, grid, origin.to(points.dtype), float(pitch))


def _trilinear_value_grad(grid, origin, pitch, points):
    """(values (...), gradients (..., 3)) of the lookup at points (..., 3); no autograd."""
    shape = grid.shape
    lead = points.shape[:-1]
    p = points.reshape(-1, 3)
    n = torch.tensor(shape, device=p.device, dtype=p.dtype)
    u = (p - origin) / pitch  # grid units
    c = torch.minimum(torch.clamp(u, min=0.0), n - 1)
    off = u - c
    dist = off.norm(dim=-1)
    i = torch.minimum(c.floor(), n - 2).long()
    t = c - i.to(c.dtype)
    sx, sy = shape[1] * shape[2], shape[2]
    base = i[:, 0] * sx + i[:, 1] * sy + i[:, 2]
    corner = torch.tensor([0, 1, sy, sy + 1, sx, sx + 1, sx + sy, sx + sy + 1], device=p.device)
    v = grid.reshape(-1)[base[:, None] + corner].to(p.dtype).reshape(-1, 2, 2, 2)  # x, y, z
    tx, ty, tz = (t[:, k, None, None] for k in range(3))
    vx = v[:, 0] + (v[:, 1] - v[:, 0]) * tx  # (N, 2, 2) over y, z
    vxy = vx[:, 0] + (vx[:, 1] - vx[:, 0]) * ty[..., 0]  # (N, 2) over z
    value = vxy[:, 0] + (vxy[:, 1] - vxy[:, 0]) * tz[:, 0, 0]
    # derivatives of the interpolant along x, y, z (grid units)
    dx = v[:, 1] - v[:, 0]
    dx = dx[:, 0] + (dx[:, 1] - dx[:, 0]) * ty[..., 0]
    dx = dx[:, 0] + (dx[:, 1] - dx[:, 0]) * tz[:, 0, 0]
    dy = vx[:, 1] - vx[:, 0]
    dy = dy[:, 0] + (dy[:, 1] - dy[:, 0]) * tz[:, 0, 0]
    dz = vxy[:, 1] - vxy[:, 0]
    grad = torch.stack([dx, dy, dz], dim=-1) / pitch
    # outside the grid: along the clamped axes the distance to the clamped point decides
    outside = off != 0
    radial = off / dist.clamp_min(1e-30)[:, None]
    grad = torch.where(outside, radial, grad)
    value = value + dist * pitch
    return value.reshape(lead), grad.reshape(*lead, 3)


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, grid, origin, pitch):
        value, grad = _trilinear_value_grad(grid, origin, pitch, points.detach())
        ctx.save_for_backward(grad)
        return value

    @staticmethod
    def backward(ctx, grad_out):
        (grad,) = ctx.saved_tensors
        return grad_out[..., None] * grad, None, None, None


def trilinear_torch_ref(
    grid: torch.Tensor, origin: torch.Tensor, pitch: float, points: torch.Tensor
) -> torch.Tensor:
    """Slow reference for :func:`trilinear_torch`'s gradient: the same lookup written with
    plain autograd ops (8 gathers, explicit weights)."""
    shape = grid.shape
    lead = points.shape[:-1]
    p = points.reshape(-1, 3)
    n = torch.tensor(shape, device=p.device, dtype=p.dtype)
    u = (p - origin.to(p.dtype)) / pitch
    c = torch.minimum(torch.clamp(u, min=0.0), n - 1)
    off = u - c
    out2 = (off * off).sum(-1)
    outside = torch.where(out2 > 0, torch.sqrt(out2.clamp_min(1e-30)), torch.zeros_like(out2))
    i = torch.minimum(c.detach().floor(), n - 2).long()
    t = c - i.to(c.dtype)
    flat = grid.reshape(-1).to(p.dtype)
    value = torch.zeros(len(p), dtype=p.dtype, device=p.device)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (t[:, 0] if dx else 1 - t[:, 0])
                    * (t[:, 1] if dy else 1 - t[:, 1])
                    * (t[:, 2] if dz else 1 - t[:, 2])
                )
                k = ((i[:, 0] + dx) * shape[1] + i[:, 1] + dy) * shape[2] + i[:, 2] + dz
                value = value + w * flat[k]
    return (value + outside * pitch).reshape(lead)


class FastHand:
    """Linear blend skinning of a fixed vertex subset, for the optimisation loop.

    Equal to ``model.forward(pose=pose, betas=betas).vertices[:, ids]`` (zero global
    orientation and translation) — its slow reference, tested equal — but it skins only
    ``ids`` and walks the kinematic tree level by level (MANO's tree is wrist + five chains
    of three), so a step costs a few batched matmuls instead of a full forward pass.

    model : HandModel; ids : (S,) int64 vertex ids.
    """

    def __init__(self, model, ids: np.ndarray) -> None:
        self.ids = torch.as_tensor(np.asarray(ids, np.int64), device=model.v_template.device)
        v = model.v_template[self.ids]  # (S, 3), zero betas
        self.v = v
        self.joints = model.rest_joints()[0]  # (16, 3)
        self.shapedirs = model.shapedirs[self.ids]  # (S, 3, K)
        # rest joints are linear in betas: J(b) = J(0) + (J_regressor @ shapedirs) . b
        self.joint_shapedirs = torch.einsum("jv,vck->jck", model.J_regressor, model.shapedirs)
        self.weights = model.weights[self.ids]  # (S, 16)
        pd = model.posedirs.reshape(135, -1, 3)[:, self.ids].reshape(135, -1)
        self.posedirs = pd if bool(pd.abs().max() > 0) else None
        self.parents = model.parents
        self.levels = [
            torch.tensor([j for j in range(1, 16) if _depth(j) == d], device=v.device)
            for d in (1, 2, 3)
        ]
        self.flat_hand_mean = model.flat_hand_mean
        self.hands_mean = model.hands_mean

    def shaped(self, betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest subset vertices (B, S, 3) and rest joints (B, 16, 3) for betas (B, k)."""
        k = betas.shape[1]
        v = self.v + torch.einsum("sck,bk->bsc", self.shapedirs[..., :k], betas)
        j = self.joints + torch.einsum("jck,bk->bjc", self.joint_shapedirs[..., :k], betas)
        return v, j

    def vertices(self, pose: torch.Tensor, betas: torch.Tensor | None = None) -> torch.Tensor:
        """(B, S, 3) hand-frame vertices for MANO axis-angle ``pose`` (B, 45) and ``betas``
        (B, k) (zeros when None), metres."""
        b = pose.shape[0]
        if betas is None:
            shaped = (self.v.expand(b, -1, -1), self.joints.expand(b, -1, -1))
        else:
            shaped = self.shaped(betas)
        return self.pose(pose, shaped)[0]

    def pose(self, pose: torch.Tensor, shaped: tuple[torch.Tensor, torch.Tensor]):
        """Posed subset vertices (B, S, 3), accumulated joint rotations (B, 16, 3, 3) and
        posed joints (B, 16, 3), hand frame, for ``pose`` (B, 45) and ``shaped`` =
        :meth:`shaped` (computed once per batch: betas are fixed while optimising)."""
        b = pose.shape[0]
        rot, rots, trans = self._joints(pose, shaped[1])
        v, j = shaped
        if self.posedirs is not None:
            eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
            v = v + ((rot - eye).reshape(b, 135) @ self.posedirs).reshape(b, -1, 3)
        # skinning transforms [R | t - R J_rest], blended by the weights
        skin_t = trans - torch.einsum("nkij,nkj->nki", rots, j)
        a = torch.cat([rots.reshape(b, 16, 9), skin_t], dim=2)  # (B, 16, 12)
        blend = torch.matmul(self.weights, a)  # (B, S, 12)
        r = blend[..., :9].reshape(b, -1, 3, 3)
        return (r @ v[..., None])[..., 0] + blend[..., 9:], rots, trans

    def posed_joints(self, pose: torch.Tensor, shaped: tuple[torch.Tensor, torch.Tensor]):
        """:meth:`pose`'s joint rotations and posed joints alone (the same numbers), without
        skinning the vertices."""
        return self._joints(pose, shaped[1])[1:]

    def _joints(self, pose: torch.Tensor, j: torch.Tensor):
        """Local joint rotations (B, 15, 3, 3), accumulated rotations (B, 16, 3, 3) and posed
        joints (B, 16, 3) for ``pose`` (B, 45) and rest joints ``j`` (B, 16, 3)."""
        from cograsp.datagen.hand_model import axis_angle_to_matrix

        b = pose.shape[0]
        full = pose if self.flat_hand_mean else pose + self.hands_mean
        rot = axis_angle_to_matrix(full.reshape(b, 15, 3))  # (B, 15, 3, 3) joints 1..15
        # accumulated joint rotations and posed joint positions, root = [I | J_0]
        rots = torch.empty(b, 16, 3, 3, dtype=rot.dtype, device=rot.device)
        trans = torch.empty(b, 16, 3, dtype=rot.dtype, device=rot.device)
        rots[:, 0] = torch.eye(3, dtype=rot.dtype, device=rot.device)
        trans[:, 0] = j[:, 0]
        for level in self.levels:
            par = self.parents[level]
            pr, pt = rots[:, par], trans[:, par]  # (B, 5, 3, 3), (B, 5, 3)
            rel = j[:, level] - j[:, par]  # (B, 5, 3)
            rots[:, level] = pr @ rot[:, level - 1]
            trans[:, level] = torch.einsum("nkij,nkj->nki", pr, rel) + pt
        return rot, rots, trans


def hand_capsules(model) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Capsules inside the flat mean hand, one per bone, for the optimisation's
    object-in-hand term (the exact test is :func:`object_in_hand`).

    Returns ``joint`` (C,) int64 (the joint each capsule moves with), ``a``, ``b`` (C, 3)
    end points in the rest frame, metres, and ``radius`` (C,) metres. Bones: each finger
    joint to the next joint of its chain, the last joint to its fingertip vertex (pulled
    back by the radius), and the wrist to the four finger MCPs and the thumb CMC (from a
    quarter of the way, moving with the wrist). Radius: CAPSULE_SHRINK times the smallest
    distance to the bone of the vertices skinned mostly to its joint that project onto its
    middle 80 % (for the wrist bones: the wrist vertices nearest that bone).
    """
    v = model.v_template.detach().cpu().double().numpy()
    rest = model.rest_joints()[0].detach().cpu().double().numpy()
    tips = model.fingertip_ids.cpu().numpy()
    owner = model.weights.detach().cpu().numpy().argmax(axis=1)
    bones = []
    for name, joints in asset.DIGIT_JOINTS.items():
        chain = list(joints)
        tip = v[tips[asset.TIP_ORDER.index(name)]]
        for k, j in enumerate(chain):
            end = rest[chain[k + 1]] if k + 1 < len(chain) else tip
            bones.append((j, rest[j], end, k + 1 == len(chain)))
    for j in (1, 4, 7, 10, 13):
        bones.append((0, rest[0] + 0.25 * (rest[j] - rest[0]), rest[j], False))
    palm_bones = [k for k, bone in enumerate(bones) if bone[0] == 0]

    def seg_dist(p, a, b):
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=1), ((p - a) @ ab) / (ab @ ab)

    wrist_v = v[owner == 0]
    wrist_near = np.argmin(
        np.stack([seg_dist(wrist_v, bones[k][1], bones[k][2])[0] for k in palm_bones]), axis=0
    )
    out_j, out_a, out_b, out_r = [], [], [], []
    for k, (j, a, b, is_tip) in enumerate(bones):
        pts = v[owner == j] if j != 0 else wrist_v[wrist_near == palm_bones.index(k)]
        d, t = seg_dist(pts, a, b)
        mid = (t > 0.1) & (t < 0.9)
        if not mid.any():
            continue
        r = CAPSULE_SHRINK * float(d[mid].min())
        if is_tip:  # the round end must stay inside the fingertip
            b = b - r * (b - a) / np.linalg.norm(b - a)
        out_j.append(j)
        out_a.append(a)
        out_b.append(b)
        out_r.append(r)
    return np.array(out_j, np.int64), np.array(out_a), np.array(out_b), np.array(out_r)


def _depth(joint: int) -> int:
    """Depth of a MANO joint in the kinematic tree (wrist 0)."""
    d = 0
    while joint != 0:
        joint = int(asset.PARENTS[joint])
        d += 1
    return d


def optimisation_ids(model, n_points: int = 256, per_group: int = 48):
    """Vertex subset S of the optimisation loop and the contact candidates within it.

    Returns ``ids`` (S,) int64 (sorted), and ``cand`` (G, L) int64 positions into ``ids``
    with ``valid`` (G, L) bool: the :func:`hand_point_ids` subset (penetration), plus up to
    ``per_group`` contact candidates per digit group (farthest-point within the group).
    """
    cand_ids, cand_valid = contact_candidates(model)
    v = model.v_template.detach().cpu().double().numpy()
    rows = []
    for g in range(len(cand_ids)):
        r = cand_ids[g][cand_valid[g]]
        if len(r) > per_group:
            pick = [0]
            dist = np.linalg.norm(v[r] - v[r[0]], axis=1)
            for _ in range(per_group - 1):
                pick.append(int(np.argmax(dist)))
                np.minimum(dist, np.linalg.norm(v[r] - v[r[pick[-1]]], axis=1), out=dist)
            r = np.sort(r[pick])
        rows.append(r)
    ids = np.unique(np.concatenate([hand_point_ids(model, n_points)] + rows))
    width = max(len(r) for r in rows)
    cand = np.zeros((len(rows), width), np.int64)
    valid = np.zeros((len(rows), width), bool)
    for g, r in enumerate(rows):
        cand[g, : len(r)] = np.searchsorted(ids, r)
        valid[g, : len(r)] = True
    return ids, cand, valid


def cloud_signed_distance(
    points: np.ndarray, normals: np.ndarray, query: np.ndarray, tree: cKDTree | None = None,
    workers: int | None = None,
) -> np.ndarray:
    """Signed distance (n,) float64 (negative inside, metres) of ``query`` (n, 3) to the
    surface sampled by ``points`` (P, 3) with outward unit ``normals`` (P, 3).

    The sign is a vote of the CLOUD_NEIGHBOURS nearest points' normals (``(q - p) . n``);
    the magnitude is the point-to-plane distance of the nearest point where the query is
    within two cloud spacings of it, and the distance to the nearest point farther out.
    This per-point estimator is the reference that :func:`cloud_sdf` grids.

    The queries are split into chunks of CLOUD_CHUNK, spread over ``workers`` threads
    (default CLOUD_QUERY_WORKERS; -1: all cores): every query's arithmetic is its own, so the
    result is bit for bit the same for any chunking and worker count (tested).
    """
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    query = np.asarray(query, np.float64).reshape(-1, 3)
    tree = tree if tree is not None else cKDTree(points)
    k = min(CLOUD_NEIGHBOURS, len(points))
    spacing = _cloud_spacing(points, tree)
    workers = CLOUD_QUERY_WORKERS if workers is None else int(workers)
    if workers < 1:
        workers = os.cpu_count() or 1
    out = np.empty(len(query))

    def chunk(start: int, tree_workers: int = 1) -> None:
        q = query[start : start + CLOUD_CHUNK]
        dist, near = tree.query(q, k=k, workers=tree_workers)
        dist, near = dist.reshape(len(q), k), near.reshape(len(q), k)
        offset = q[:, None, :] - points[near]  # (n, k, 3)
        along = np.einsum("nkc,nkc->nk", offset, normals[near])
        weight = 1.0 / np.maximum(dist, 1e-6)
        sign = np.where((along * weight).sum(axis=1) < 0, -1.0, 1.0)
        plane = np.abs(along[:, 0])
        out[start : start + len(q)] = sign * np.where(dist[:, 0] < 2.0 * spacing, plane, dist[:, 0])

    starts = range(0, len(query), CLOUD_CHUNK)
    if workers == 1 or len(starts) == 1:  # one chunk: the tree's search on the workers
        for start in starts:
            chunk(start, workers)
    else:  # numpy and the tree's search release the GIL: the chunks run side by side
        with ThreadPoolExecutor(min(workers, len(starts))) as pool:
            list(pool.map(chunk, starts))  # list(): re-raises a chunk's exception
    return out


def _cloud_spacing(points: np.ndarray, tree: cKDTree) -> float:
    """Median distance from a cloud point to its nearest neighbour, metres."""
    d, _ = tree.query(points, k=2)
    return float(np.median(d[:, 1]))


def cloud_sdf(points: np.ndarray, normals: np.ndarray, pitch: float | None = None) -> VoxelSDF:
    """A :class:`VoxelSDF` (no ``surface``) estimated from a cloud with outward normals:
    :func:`cloud_signed_distance` at every grid point. points, normals : (P, 3) float, metres;
    pitch : grid spacing (default: the voxel SDF's rule, grown until the grid has at most
    CLOUD_MAX_POINTS points). Raises MeshError for an empty, non-finite or mismatched cloud."""
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise MeshError(f"cloud SDF: need (P >= 4, 3) points, got {points.shape}")
    if normals.shape != points.shape:
        raise MeshError(f"cloud SDF: normals {normals.shape} do not match points {points.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
        raise MeshError("cloud SDF: points or normals are not finite")
    lo = points.min(axis=0) - CLOUD_PADDING_M
    hi = points.max(axis=0) + CLOUD_PADDING_M
    if pitch is None:
        pitch = max(min(0.002, float(np.linalg.norm(hi - lo)) / 64), 2e-4)
        while np.prod(np.floor((hi - lo) / pitch) + 2) > CLOUD_MAX_POINTS:
            pitch *= 1.1
    elif not (np.isfinite(pitch) and pitch > 0):
        raise ConfigError(f"cloud SDF: pitch must be > 0, got {pitch}")
    shape = tuple(int(s) for s in np.floor((hi - lo) / pitch) + 2)
    idx = np.indices(shape).reshape(3, -1).T
    grid = cloud_signed_distance(points, normals, lo + idx * pitch).reshape(shape)
    return VoxelSDF(grid=grid.astype(np.float32), origin=lo, pitch=float(pitch), surface=None)


class PointRegionIndex:
    """The human grasp region given as points (e.g. the cloud points a region predictor put in
    it), with the part of :class:`~cograsp.datagen.sdf.SurfaceIndex`'s interface the hand
    synthesis uses (:meth:`distance`, :meth:`closest`), backed by a ``cKDTree``.

    The region is modelled as the union of balls of ``radius`` about the points: the distance
    of a query is ``max(0, |q - nearest point| - radius)``. A cloud of spacing ``s`` samples
    the surface between its points, so the bare nearest-point distance over-reports contact
    with the region by up to about ``s / 2`` (a vertex on the region surface midway between
    points reads ``s / 2`` away; at 1024 points on a mug ``s`` is about 5 mm, as large as
    REGION_DISTANCE_M). The default radius is half the median nearest-neighbour spacing of the
    points (:func:`region_point_radius`), which brings the region surface to distance ~0 and
    extends the region past its outermost points by the same half spacing; REGION_DISTANCE_M
    is kept as it is.

    points : (R, 3) float, metres, object frame; radius : metres (default: half the spacing)
    """

    def __init__(self, points: np.ndarray, radius: float | None = None) -> None:
        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(self.points) == 0:
            raise MeshError("region points: need at least one point")
        self.tree = cKDTree(self.points)
        self.radius = (
            region_point_radius(self.points, self.tree) if radius is None else float(radius)
        )

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest region points (n, 3), distances (n,) as in :meth:`distance`, and unit
        directions (n, 3) from the nearest region point to the query (zero where they meet):
        ``SurfaceIndex.closest``'s shapes, with directions in place of face normals."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        d, near = self.tree.query(points)
        offset = points - self.points[near]
        unit = offset / np.maximum(d, 1e-12)[:, None]
        return self.points[near], np.maximum(d - self.radius, 0.0), unit

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distances (n,) from points (n, 3) to the region, metres: ``max(0, d - radius)``
        with ``d`` the distance to the nearest region point."""
        d, _ = self.tree.query(np.asarray(points, np.float64).reshape(-1, 3))
        return np.maximum(d - self.radius, 0.0)


def point_region_distance_ref(
    region_points: np.ndarray, radius: float, points: np.ndarray
) -> np.ndarray:
    """Slow reference of :meth:`PointRegionIndex.distance`: brute force over every pair."""
    d = np.linalg.norm(
        np.asarray(points, np.float64)[:, None] - np.asarray(region_points, np.float64)[None],
        axis=2,
    )
    return np.maximum(d.min(axis=1) - radius, 0.0)


def region_point_radius(points: np.ndarray, tree: cKDTree | None = None) -> float:
    """Half the median nearest-neighbour spacing of region points (R, 3), metres (0 for a
    single point): the radius :class:`PointRegionIndex` gives each point."""
    if len(points) < 2:
        return 0.0
    return 0.5 * _cloud_spacing(points, tree if tree is not None else cKDTree(points))


def mesh_region_index(
    render_vertices: np.ndarray, render_faces: np.ndarray, region_mask: np.ndarray, pitch: float
) -> SurfaceIndex:
    """The closest-point index of the region faces (``region_mask`` (Fr,) bool over
    ``render_faces``) of the render mesh."""
    faces = np.asarray(render_faces, np.int64)[np.asarray(region_mask, bool)]
    return SurfaceIndex.of(np.asarray(render_vertices, np.float64), faces, pitch)


def region_distance_grid(index, bounds: np.ndarray, pitch: float) -> VoxelSDF:
    """Unsigned distance (metres) to the region on a grid over ``bounds`` (2, 3), stored as a
    :class:`VoxelSDF` (all values >= 0). ``index``: anything with ``distance(points (n, 3))
    -> (n,)``: the region faces' :class:`SurfaceIndex` (:func:`mesh_region_index`) or
    region points' :class:`PointRegionIndex`."""
    lo, hi = bounds
    shape = tuple(int(s) for s in np.floor((hi - lo) / pitch) + 2)
    idx = np.indices(shape).reshape(3, -1).T
    grid = index.distance(lo + idx * pitch).reshape(shape)
    return VoxelSDF(
        grid=grid.astype(np.float32),
        origin=np.asarray(lo, np.float64),
        pitch=float(pitch),
        surface=None,
    )


def region_points_from_faces(
    vertices: np.ndarray,
    faces: np.ndarray,
    region_mask: np.ndarray,
    points: np.ndarray,
    within_m: float = REGION_TRANSFER_M,
) -> np.ndarray:
    """(P,) bool: the cloud ``points`` (P, 3) whose nearest face of the mesh (vertices (V, 3),
    faces (F, 3), same frame) is a region face (``region_mask`` (F,) bool) no farther than
    ``within_m``: a face region carried over to a cloud (trimesh's exact closest points)."""
    region_mask = np.asarray(region_mask, bool)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not region_mask.any() or len(points) == 0:
        return np.zeros(len(points), bool)
    mesh = trimesh.Trimesh(
        np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False
    )
    # in chunks: trimesh caps the candidate faces of one query (thin objects hit it)
    dist, tri = [], []
    for i in range(0, len(points), 500):
        _, d, t = trimesh.proximity.closest_point(mesh, points[i : i + 500])
        dist.append(d)
        tri.append(t)
    dist, tri = np.concatenate(dist), np.concatenate(tri)
    return region_mask[tri] & (dist <= within_m)


# ---------------------------------------------------------------------------------------------
# Exact containment (ray parity) and the acceptance measurements
# ---------------------------------------------------------------------------------------------
class RayParity:
    """Inside/outside of points against a closed triangle mesh by ray parity, voted over the
    three axes (inside when at least two say so): along axis ``a`` a point is inside when an
    odd number of triangles cross the ray from it towards +a. Triangles are bucketed by their
    bounding boxes on a 2-D grid per axis. Exact up to rays grazing an edge or a vertex
    (measure zero; the vote absorbs a single such axis)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float | None = None) -> None:
        self._setup(np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)], cell, None)

    @classmethod
    def of_triangles(cls, tri: np.ndarray, cell: float, lo: np.ndarray) -> RayParity:
        """Over triangles ``tri`` (F, 3, 3) with the bucket grid of another RayParity (its
        ``cell`` and origin ``lo``): a point tested here meets exactly the triangles of ``tri``
        that it meets there, so its crossings along an axis are the same as with all of the
        other's triangles whenever the ones left out share no bucket with it."""
        self = cls.__new__(cls)
        self._setup(np.asarray(tri, np.float64), cell, np.asarray(lo, np.float64))
        return self

    def _setup(self, tri: np.ndarray, cell: float | None, lo: np.ndarray | None) -> None:
        self.tri = tri  # (F, 3, 3)
        self.tri_lo, self.tri_hi = tri.min(axis=1), tri.max(axis=1)  # (F, 3) bounding boxes
        if lo is None:
            lo = tri.reshape(-1, 3).min(axis=0)
        if cell is None:  # bucket size: a typical triangle, at most 256 buckets across
            hi = tri.reshape(-1, 3).max(axis=0)
            ext = self.tri_hi - self.tri_lo
            cell = max(np.median(ext.max(axis=1)), float(np.max(hi - lo)) / 256, 1e-5)
        self.cell = float(cell)
        self.lo = lo
        self._buckets: dict[int, tuple] = {}  # per axis, built on first use

    def _bucket(self, axis: int):
        if axis not in self._buckets:
            self._buckets[axis] = self._make_bucket(axis)
        return self._buckets[axis]

    def _make_bucket(self, axis: int):
        u, v = [a for a in range(3) if a != axis]
        if len(self.tri) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), 1
        c0 = np.floor((self.tri_lo[:, [u, v]] - self.lo[[u, v]]) / self.cell).astype(np.int64)
        c1 = np.floor((self.tri_hi[:, [u, v]] - self.lo[[u, v]]) / self.cell).astype(np.int64)
        ncol = int(c1[:, 1].max()) + 2
        counts = (c1[:, 0] - c0[:, 0] + 1) * (c1[:, 1] - c0[:, 1] + 1)
        owner = np.repeat(np.arange(len(self.tri)), counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        k = np.arange(len(owner)) - start
        w = c1[owner, 1] - c0[owner, 1] + 1
        cu, cv = c0[owner, 0] + k // w, c0[owner, 1] + k % w
        key = cu * ncol + cv
        order = np.argsort(key, kind="stable")
        return key[order], owner[order], ncol

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool for points (n, 3), metres, the mesh's frame."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        votes = np.zeros(len(points), np.int64)
        for axis in range(3):
            votes += self._parity(points, axis)
        return votes >= 2

    def _parity(self, points: np.ndarray, axis: int) -> np.ndarray:
        u, v = [a for a in range(3) if a != axis]
        keys, owner, ncol = self._bucket(axis)
        cu = np.floor((points[:, u] - self.lo[u]) / self.cell).astype(np.int64)
        cv = np.floor((points[:, v] - self.lo[v]) / self.cell).astype(np.int64)
        key = cu * ncol + cv
        first = np.searchsorted(keys, key, side="left")
        last = np.searchsorted(keys, key, side="right")
        counts = np.where((cu >= 0) & (cv >= 0) & (cv < ncol), last - first, 0)
        pid = np.repeat(np.arange(len(points)), counts)
        off = np.arange(len(pid)) - np.repeat(np.cumsum(counts) - counts, counts)
        tid = owner[np.repeat(first, counts) + off]
        tri = self.tri[tid]
        p = points[pid]
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]

        # 2-D edge functions in the (u, v) plane; the point is inside when all share a sign
        def cross2(p0, p1, q):
            return (p1[:, u] - p0[:, u]) * (q[:, v] - p0[:, v]) - (p1[:, v] - p0[:, v]) * (
                q[:, u] - p0[:, u]
            )

        e0, e1, e2 = cross2(b, c, p), cross2(c, a, p), cross2(a, b, p)
        area = e0 + e1 + e2
        hit = ((e0 >= 0) & (e1 >= 0) & (e2 > 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 < 0))
        hit &= np.abs(area) > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            depth = (e0 * a[:, axis] + e1 * b[:, axis] + e2 * c[:, axis]) / area
        hit &= depth > p[:, axis]
        crossings = np.bincount(pid[hit], minlength=len(points))
        return crossings % 2


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (n,) of the closed mesh (vertices (V, 3), faces (F, 3)) at
    points (n, 3) (Van Oosterom & Strackee solid angles): 1 inside, 0 outside. The slow,
    exact reference for containment (one point at a time)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    out = np.empty(len(points))
    for k, p in enumerate(np.asarray(points, np.float64)):
        a, b, c = (tri - p).transpose(1, 0, 2)
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        out[k] = 2 * np.arctan2(num, den).sum() / (4 * np.pi)
    return out


_RADII: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def hand_interior_radii(model) -> np.ndarray:
    """Per-vertex bounds (V',) metres (V' = the closed surface's vertices,
    ``HandModel.closed_vertices``): a point inside the hand whose nearest hand vertex is ``i``
    lies within ``radii[i]`` of it. Exact for the flat closed template, times INTERIOR_MARGIN
    for shape and pose: within the Voronoi cell of vertex ``i`` the distance to ``i`` peaks,
    over the solid, at a Voronoi vertex inside it (the circumcentre of a Delaunay tetrahedron
    of the vertices, equidistant from its four corners) or on the surface (there within
    ``L / sqrt(3)`` of a corner of its triangle, ``L`` the longest edge). Object samples
    outside these balls are outside the hand."""
    if model not in _RADII:
        _RADII[model] = _hand_interior_radii(model)
    return _RADII[model]


def _hand_interior_radii(model) -> np.ndarray:
    from scipy.spatial import Delaunay

    v = model.closed_vertices(model.v_template.detach().cpu().double().numpy())
    faces = model.closed_faces.cpu().numpy()
    simplices = Delaunay(v).simplices
    tet = v[simplices]  # (T, 4, 3)
    # circumcentre c of each tetrahedron: 2 (p_i - p_0) . c = |p_i|^2 - |p_0|^2, i = 1..3
    a = 2 * (tet[:, 1:] - tet[:, :1])
    rhs = (tet[:, 1:] ** 2).sum(-1) - (tet[:, :1] ** 2).sum(-1)
    ok = np.abs(np.linalg.det(a)) > 1e-18
    centre = np.linalg.solve(a[ok], rhs[ok][..., None])[..., 0]
    radius = np.linalg.norm(centre - tet[ok][:, 0], axis=1)
    inside = RayParity(v, faces).contains(centre)
    surface = float(_longest_edges(v[faces]).max()) / math.sqrt(3)
    radii = np.full(len(v), surface)
    np.maximum.at(radii, simplices[ok][inside].reshape(-1), np.repeat(radius[inside], 4))
    return radii * INTERIOR_MARGIN


def object_samples(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                   spacing: float = SAMPLE_SPACING_M, max_samples: int = MAX_OBJECT_SAMPLES
                   ) -> np.ndarray:
    """(S, 3) points of the object surface for the object-in-hand test: area-weighted
    uniform samples from ``rng``, one per ``spacing`` squared of surface (at most
    ``max_samples``). The depth they measure can fall short of the surface's deepest point
    by the distance from it to the nearest sample (about a spacing)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    count = int(min(max_samples, max(256, math.ceil(area / spacing**2))))
    return _seed_points(vertices, faces, None, rng, count)[0]


class Threads:
    """``n`` threads to map a function over (``n`` == 1: on the caller's thread, no pool).
    For numpy and scipy work that releases the GIL; results come back in order."""

    def __init__(self, n: int = 1) -> None:
        self.n = max(1, int(n))
        self.pool = ThreadPoolExecutor(self.n) if self.n > 1 else None

    def map(self, fn, items) -> list:
        return list(self.pool.map(fn, items)) if self.pool is not None else [fn(i) for i in items]

    def per_point(self, fn, points: np.ndarray) -> np.ndarray:
        """``fn(points)`` for a function whose answer for a point does not depend on the
        others (a distance, a parity): the points in ``n`` parts side by side, concatenated."""
        if self.pool is None or len(points) < 2 * self.n:
            return fn(points)
        return np.concatenate(self.map(fn, np.array_split(points, self.n)))

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)


def _longest_edges(tri: np.ndarray) -> np.ndarray:
    """(F,) the longest edge of each triangle of ``tri`` (F, 3, 3), metres."""
    return np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)


def _mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   upper: np.ndarray) -> np.ndarray:
    """Exact distances (k,) from points (k, 3) to the triangle mesh (vertices (V, 3), faces
    (F, 3)), given upper bounds ``upper`` (k,) (e.g. the nearest-vertex distance).

    A triangle T can hold the closest point only if ``max_i |p - v_i| - L_T <= upper``
    (``L_T`` its longest edge, the triangle's diameter: every point of T lies within ``L_T``
    of each of its corners); only those pairs go to trimesh's exact point-triangle test."""
    tri = vertices[faces]  # (F, 3, 3)
    longest = _longest_edges(tri)
    out = np.empty(len(points))
    for s in range(0, len(points), 256):  # (chunk, F) bounds at a time
        p, up = points[s : s + 256], upper[s : s + 256]
        corner = np.linalg.norm(p[:, None] - vertices[None], axis=2)  # (k, V)
        bound = corner[:, faces].max(axis=2) - longest[None]  # (k, F)
        pi, ti = np.nonzero(bound <= up[:, None] + 1e-12)
        closest = trimesh.triangles.closest_point(tri[ti], p[pi])
        d = np.linalg.norm(closest - p[pi], axis=1)
        best = np.full(len(p), np.inf)
        np.minimum.at(best, pi, d)
        out[s : s + 256] = np.minimum(best, up)
    return out


def _parity_near(parity: RayParity, faces_per_hand: int, points: np.ndarray,
                 hand: np.ndarray, axis: int) -> np.ndarray:
    """``parity._parity(points, axis)`` for points of many hands (``parity`` over their
    triangles, ``faces_per_hand`` consecutive ones per hand, each hand moved apart so that no
    axis ray meets another), asking only the triangles that can share a bucket with a point:
    those of the point's own hand whose bounding box comes within two buckets of that hand's
    points' box across the ray, and does not end two buckets before the box begins along it.
    The crossings, so the answers, are exactly the full mesh's (same grid, same pairs met)."""
    n_hands = len(parity.tri) // faces_per_hand
    lo = np.full((n_hands, 3), np.inf)
    hi = np.full((n_hands, 3), -np.inf)
    np.minimum.at(lo, hand, points)
    np.maximum.at(hi, hand, points)
    pad = 2 * parity.cell
    lo, hi = np.repeat(lo - pad, faces_per_hand, axis=0), np.repeat(hi + pad, faces_per_hand, axis=0)
    u, v = [a for a in range(3) if a != axis]
    t_lo, t_hi = parity.tri_lo, parity.tri_hi
    keep = (
        (t_hi[:, u] >= lo[:, u]) & (t_lo[:, u] <= hi[:, u])
        & (t_hi[:, v] >= lo[:, v]) & (t_lo[:, v] <= hi[:, v])
        & (t_hi[:, axis] >= lo[:, axis])
    )
    near = RayParity.of_triangles(parity.tri[keep], parity.cell, parity.lo)
    return near._parity(points, axis)


def object_in_hand(
    hand_vertices: np.ndarray,
    hand_faces: np.ndarray,
    samples: np.ndarray,
    samples_tree: cKDTree,
    radii: np.ndarray,
    exact_below: float = np.inf,
    threads: Threads | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """How deep the object reaches into each hand: exact for the given object samples.

    hand_vertices : (n, V, 3) closed hand surfaces (``HandModel.closed_vertices``), metres;
    hand_faces : (F, 3) their faces (``HandModel.closed_faces``); samples : (S, 3) object
    surface points with ``samples_tree`` their KD-tree; radii : (V,) :func:`hand_interior_radii`.
    Returns ``depth`` (n,) metres, the largest distance from an object sample inside the
    hand to the hand surface (0 when none is inside), and ``inside`` (n,) int64 samples
    inside. Samples farther from their nearest hand vertex ``i`` than ``radii[i]`` are
    outside; the rest are tested by ray parity against the hand (all hands in one
    :class:`RayParity`, each hand moved by its own offset along the diagonal so that no axis
    ray meets another hand; each ray asks only the triangles of its own hand near that
    hand's points, :func:`_parity_near`, the same crossings; the other two axes are asked
    only where the x-ray says inside, which differs from the full vote only for rays that
    graze an edge),
    and depths are exact distances (:func:`_mesh_distance`) of the inside samples that can
    be deepest (nearest-vertex distance within the longest edge of the largest). A hand
    whose lower bound (largest nearest-vertex distance minus the longest edge) exceeds
    ``exact_below`` metres gets that lower bound instead (it is deeper than that for sure).
    ``threads`` (:class:`Threads`): the hands' samples, rays and depths in parts side by side,
    the same arithmetic per hand and per ray, so the same answers as on one thread.
    Its slow reference is :func:`object_in_hand_ref`, tested equal.
    """
    threads = threads or Threads(1)
    n, nv, _ = hand_vertices.shape
    if n == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    hand_vertices = np.asarray(hand_vertices, np.float64)
    faces = np.asarray(hand_faces, np.int64)
    radius = float(radii.max())
    spread = float(np.ptp(hand_vertices.reshape(-1, 3), axis=0).max()) + 4 * radius + 1.0

    def candidates(h: int):  # hand h's samples near enough to be inside, their vertex distance
        v = hand_vertices[h]
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        reach = float(np.linalg.norm(v - centre, axis=1).max()) + radius
        near = np.asarray(samples_tree.query_ball_point(centre, reach), np.int64)
        if len(near) == 0:
            return samples[:0], np.zeros(0, np.int64), np.zeros(0)
        d, nearest = cKDTree(v).query(samples[near], distance_upper_bound=radius)
        keep = np.isfinite(d)
        keep[keep] = d[keep] <= radii[nearest[keep]]
        return samples[near[keep]], np.full(int(keep.sum()), h), d[keep]

    depth = np.zeros(n)
    inside_count = np.zeros(n, np.int64)
    pts, owner, vdist = (np.concatenate(c)
                         for c in zip(*threads.map(candidates, range(n)), strict=True))
    if len(pts) == 0:
        return depth, inside_count
    offset = np.arange(n)[:, None] * spread * np.ones(3)  # (n, 3) along the diagonal
    all_v = (hand_vertices + offset[:, None]).reshape(-1, 3)
    all_f = (faces[None] + nv * np.arange(n)[:, None, None]).reshape(-1, 3)
    tri = hand_vertices[0][faces]
    cell = PARITY_CELL_FRACTION * float(np.median(np.ptp(tri, axis=1).max(axis=1)))
    parity = RayParity(all_v, all_f, cell=cell)
    moved = pts + offset[owner]

    def parity_of(rows: np.ndarray, axis: int) -> np.ndarray:
        """_parity_near of the points ``rows`` (ascending), in threads.n parts of whole hands."""
        if len(rows) == 0:
            return np.zeros(0, np.int64)
        own = owner[rows]  # ascending
        at = own[np.linspace(0, len(rows), threads.n + 1).astype(np.int64)[1:-1]]
        parts = [r for r in np.split(rows, np.unique(np.searchsorted(own, at))) if len(r)]
        return np.concatenate(threads.map(
            lambda r: _parity_near(parity, len(faces), moved[r], owner[r], axis), parts))

    inside = parity_of(np.arange(len(moved)), 0).astype(bool)
    sel = np.flatnonzero(inside)  # the x-ray says inside: ask the y and z rays (2 of 3 votes)
    votes = 1 + sum(parity_of(sel, a) for a in (1, 2))
    inside[sel] = votes >= 2
    inside_count = np.bincount(owner[inside], minlength=n).astype(np.int64)

    def deepest(h: int) -> float:
        sel = inside & (owner == h)
        p, up = pts[sel], vdist[sel]
        v = hand_vertices[h]
        longest = float(_longest_edges(v[faces]).max())
        if up.max() - longest > exact_below:
            return up.max() - longest
        # branch and bound: exact distances in descending order of the upper bound, until
        # no remaining sample's upper bound can beat the deepest exact one
        order = np.argsort(-up, kind="stable")
        best = 0.0
        for s in range(0, len(order), 32):
            chunk = order[s : s + 32]
            if up[chunk[0]] <= best:
                break
            best = max(best, float(_mesh_distance(p[chunk], v, faces, up[chunk]).max()))
        return best

    held = np.flatnonzero(inside_count)
    depth[held] = threads.map(deepest, held)
    return depth, inside_count


def object_in_hand_certified(
    hand_vertices: np.ndarray,
    hand_faces: np.ndarray,
    object_vertices: np.ndarray,
    object_faces: np.ndarray,
    radii: np.ndarray,
    limit: float,
    tol: float = DENSE_TOL_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Whether every point of the object's surface lies at most ``limit`` metres inside each
    closed hand, certified from the mesh itself (no samples to slip between).

    Branch and bound over the object's triangles: the depth inside a hand, ``phi`` (distance to
    the hand surface inside, minus it outside), is 1-Lipschitz, so no point of a triangle whose
    vertices lie within ``rho`` of its centroid ``c`` is deeper than ``phi(c) + rho``. A
    triangle is cleared when that bound is within ``limit``, or when its ball cannot reach the
    hand's interior (a point inside lies within ``radii[i]`` of its nearest hand vertex ``i``);
    otherwise it is split in four at its edge midpoints, down to ``rho <= tol``, where a bound
    still above ``limit`` rejects the hand (conservatively: by at most ``tol``). ``phi(c)`` is
    exact: containment by ray parity, distance by :func:`_mesh_distance`.

    hand_vertices : (n, V, 3) closed hands (``HandModel.closed_vertices``); hand_faces, radii :
    as for :func:`object_in_hand`; object_vertices, object_faces : the object's mesh, metres.
    Returns ``ok`` (n,) bool, certified within ``limit``, and ``deepest`` (n,) metres, the
    deepest exact depth met (a lower bound of the true one; on a rejection, its witness when it
    exceeds ``limit``)."""
    hand_vertices = np.asarray(hand_vertices, np.float64)
    faces = np.asarray(hand_faces, np.int64)
    all_tri = np.asarray(object_vertices, np.float64)[np.asarray(object_faces, np.int64)]
    rmax = float(np.max(radii))
    n = len(hand_vertices)
    ok, deepest = np.ones(n, bool), np.zeros(n)
    for h in range(n):
        v = hand_vertices[h]
        vtree = cKDTree(v)
        parity = None
        longest = float(_longest_edges(v[faces]).max())
        tri = all_tri
        while len(tri) and ok[h]:
            c = tri.mean(axis=1)
            rho = np.linalg.norm(tri - c[:, None], axis=2).max(axis=1)
            d_nv, _ = vtree.query(c, distance_upper_bound=rmax + float(rho.max()) + 1e-9)
            reach = d_nv <= rmax + rho  # (inf where no vertex is that near)
            tri, c, rho, d_nv = tri[reach], c[reach], rho[reach], d_nv[reach]
            if not len(tri):
                break
            if parity is None:
                parity = RayParity(v, faces)
            inside = parity.contains(c)
            # outside: phi(c) + rho <= rho - dist(c) <= limit whenever rho <= limit, and
            # dist(c) >= d_nv - longest; only the rest needs an exact distance
            todo = inside | ((rho > limit) & (d_nv - longest < rho - limit))
            phi = np.full(len(c), -np.inf)
            if todo.any():
                dist = _mesh_distance(c[todo], v, faces, d_nv[todo])
                phi[todo] = np.where(inside[todo], dist, -dist)
            if inside.any():
                deepest[h] = max(deepest[h], float(phi[inside].max()))
            open_ = (phi + rho > limit) & todo
            if deepest[h] > limit or (open_ & (rho <= tol)).any():
                ok[h] = False
                break
            tri = tri[open_]
            m01, m12, m20 = (0.5 * (tri[:, i] + tri[:, (i + 1) % 3]) for i in range(3))
            tri = np.concatenate([np.stack(t, axis=1) for t in (
                (tri[:, 0], m01, m20), (m01, tri[:, 1], m12), (m20, m12, tri[:, 2]), (m01, m12, m20))])
    return ok, deepest


def object_in_hand_ref(
    hand_vertices: np.ndarray, hand_faces: np.ndarray, samples: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slow reference of :func:`object_in_hand`: every sample, containment by the winding
    number, depth by trimesh's closest point on the hand."""
    n = len(hand_vertices)
    depth, count = np.zeros(n), np.zeros(n, np.int64)
    for h in range(n):
        v = np.asarray(hand_vertices[h], np.float64)
        inside = winding_number(v, hand_faces, samples) > 0.5
        count[h] = int(inside.sum())
        if count[h]:
            mesh = trimesh.Trimesh(v, hand_faces, process=False)
            depth[h] = trimesh.proximity.closest_point(mesh, samples[inside])[1].max()
    return depth, count


@dataclass(frozen=True)
class HandMeasures:
    """Exact per-hand measurements (n hands) used for acceptance.

    penetration_mm : (n,) float64   deepest inside vertex, mm (0 when none is inside)
    inside : (n,) int64             vertices inside the object
    contacts : (n,) int64           vertices within CONTACT_DISTANCE_M of the surface
    group_contacts : (n, 6) int64   the same per GROUP_NAMES group
    region : (n,) int64             vertices within REGION_DISTANCE_M of the region faces
    facing : (n,) float64           a_h . unit(nearest surface point - palm centre)
    object_in_hand_mm : (n,) float64  deepest object surface sample inside the closed hand,
                                    mm (:func:`object_in_hand`); NaN where not measured
    object_inside : (n,) int64      object samples inside the hand (-1 where not measured)
    """

    penetration_mm: np.ndarray
    inside: np.ndarray
    contacts: np.ndarray
    group_contacts: np.ndarray
    region: np.ndarray
    facing: np.ndarray
    object_in_hand_mm: np.ndarray | None = None
    object_inside: np.ndarray | None = None


def with_object_in_hand(
    m: HandMeasures,
    closed_vertices: np.ndarray,
    hand_faces: np.ndarray,
    radii: np.ndarray,
    surface: _Surface,
    which: np.ndarray | None = None,
    exact_below: float = np.inf,
    threads: Threads | None = None,
) -> HandMeasures:
    """``m`` with ``object_in_hand_mm`` / ``object_inside`` measured (:func:`object_in_hand`)
    for the hands selected by ``which`` (n,) bool (all when None); NaN / -1 for the others.
    closed_vertices : (n, V', 3) closed hand surfaces; hand_faces, radii : of the closed hand;
    exact_below, threads : see :func:`object_in_hand`."""
    n = len(closed_vertices)
    which = np.ones(n, bool) if which is None else np.asarray(which, bool)
    depth = np.full(n, np.nan)
    count = np.full(n, -1, np.int64)
    if which.any():
        d, c = object_in_hand(
            closed_vertices[which], hand_faces, surface.samples, surface.samples_tree, radii,
            exact_below, threads,
        )
        depth[which], count[which] = d * 1e3, c
    return dataclasses.replace(m, object_in_hand_mm=depth, object_inside=count)


class _Surface:
    """What the exact measurements need of the object: a mesh (containment by ray parity,
    exact closest points) or, in cloud mode, the cloud with normals."""

    def __init__(
        self,
        vertices=None,
        faces=None,
        points=None,
        normals=None,
        pitch=0.002,
        index: SurfaceIndex | None = None,
        samples: np.ndarray | None = None,
    ):
        self.pitch = float(pitch)
        # object surface points for the object-in-hand test (object_samples, or the cloud)
        self.samples = np.asarray(points if samples is None else samples, np.float64)
        self.samples_tree = cKDTree(self.samples)
        if vertices is not None:
            import trimesh

            self.mesh = trimesh.Trimesh(
                np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False
            )
            self.parity = RayParity(vertices, faces)
            self.index = index or SurfaceIndex.of(self.mesh.vertices, self.mesh.faces, self.pitch)
            self.cloud = None
        else:
            self.mesh = None
            self.cloud = (np.asarray(points, np.float64), np.asarray(normals, np.float64))
            self.tree = cKDTree(self.cloud[0])

    def signed(self, pts: np.ndarray, threads: Threads | None = None) -> np.ndarray:
        """Signed distance (negative inside) of pts (n, 3), metres: containment by ray
        parity, magnitude from the closest-point index (exact up to its documented bound;
        :meth:`depth` refines the depths that decide acceptance). ``threads``: a mesh's
        points in parts side by side (a cloud's field already uses every core)."""
        if self.mesh is None:
            return cloud_signed_distance(*self.cloud, pts, tree=self.tree)

        def signed(p: np.ndarray) -> np.ndarray:
            inside = self.parity.contains(p)
            dist = self.index.distance(p)
            return np.where(inside, -dist, dist)

        return (threads or Threads(1)).per_point(signed, pts)

    def nearest(self, pts: np.ndarray) -> np.ndarray:
        """(n, 3) nearest surface (or cloud) points to pts (n, 3)."""
        if self.mesh is None:
            return self.cloud[0][self.tree.query(pts)[1]]
        return self.index.closest(pts)[0]

    def depth(self, pts: np.ndarray) -> np.ndarray:
        """Exact distance (n,) of inside points (n, 3) to the surface (trimesh's closest
        point), metres; the cloud estimate in cloud mode."""
        if self.mesh is None:
            return np.abs(cloud_signed_distance(*self.cloud, pts, tree=self.tree))
        import trimesh

        return trimesh.proximity.closest_point(self.mesh, pts)[1]


def measure_hands(
    vertices: np.ndarray,
    sdf_values: np.ndarray,
    surface: _Surface,
    groups: np.ndarray,
    region_index: SurfaceIndex | PointRegionIndex | None,
    max_inside: float = np.inf,
    palm_centres: np.ndarray | None = None,
    approach: np.ndarray | None = None,
    threads: Threads | None = None,
) -> HandMeasures:
    """Exact acceptance measurements of hands ``vertices`` (n, V, 3), object frame.

    ``sdf_values`` (n, V) (the voxel field at the vertices) only preselects: vertices whose
    field value is at least PREFILTER_PITCHES pitches plus the contact distance (region: plus
    the region distance) are far outside and are skipped; the rest are measured exactly.
    Depths of hands with more than ``max_inside`` inside vertices (rejected anyway) stay the
    closest-point index's upper bound; all others are trimesh's exact closest points.
    ``palm_centres`` (n, 3) and ``approach`` (n, 3) give ``facing`` (ones when omitted).
    ``threads`` (:class:`Threads`): the per-point tests in parts side by side (the same values).
    """
    threads = threads or Threads(1)
    n, nv, _ = vertices.shape
    flat = vertices.reshape(-1, 3).astype(np.float64)
    sdf_flat = sdf_values.reshape(-1)
    band = PREFILTER_PITCHES * surface.pitch
    near = np.flatnonzero(sdf_flat < band + CONTACT_DISTANCE_M)
    signed = np.full(len(flat), np.inf)
    signed[near] = surface.signed(flat[near], threads)
    signed = signed.reshape(n, nv)
    refine = (signed < 0) & ((signed < 0).sum(axis=1) <= max_inside)[:, None]
    if refine.any():
        signed[refine] = -surface.depth(vertices[refine].astype(np.float64))
    depth = np.clip(-signed, 0.0, None)
    contact = np.abs(signed) <= CONTACT_DISTANCE_M
    group_contacts = np.stack(
        [(contact & (groups == g)[None]).sum(axis=1) for g in range(len(GROUP_NAMES))], axis=1
    )
    region = np.zeros(n, np.int64)
    if region_index is not None:
        cand = np.flatnonzero(sdf_flat < band + REGION_DISTANCE_M + 2 * surface.pitch)
        close = np.zeros(len(flat), bool)
        if len(cand):
            close[cand] = threads.per_point(region_index.distance, flat[cand]) <= REGION_DISTANCE_M
        region = close.reshape(n, nv).sum(axis=1)
    facing = np.ones(n)
    if palm_centres is not None and approach is not None:
        to_object = surface.nearest(palm_centres) - palm_centres
        to_object /= np.maximum(np.linalg.norm(to_object, axis=1, keepdims=True), 1e-12)
        facing = np.einsum("nc,nc->n", approach, to_object)
    return HandMeasures(
        facing=facing,
        penetration_mm=depth.max(axis=1) * 1e3,
        inside=(signed < 0).sum(axis=1),
        contacts=contact.sum(axis=1),
        group_contacts=group_contacts.astype(np.int64),
        region=region.astype(np.int64),
    )


def region_contact_share(
    vertices: np.ndarray, faces: np.ndarray, region_mask: np.ndarray, hand_vertices: np.ndarray,
    within_m: float = 0.005,
) -> float:
    """Of the hand vertices (n, V, 3) within ``within_m`` of the object's surface (vertices,
    faces, render frame), the share within ``within_m`` of its region faces; NaN without
    contact. Exact point-to-triangle distances (trimesh), never the optimiser's fields: a
    measure of *where* hands touch that stays informative when the region is most of the
    surface (there nearly every hand touches it, prior or not)."""
    import trimesh

    pts = np.asarray(hand_vertices, np.float64).reshape(-1, 3)
    region_mask = np.asarray(region_mask, bool)
    if len(pts) == 0 or not region_mask.any():
        return float("nan")

    def distances(mesh, p: np.ndarray) -> np.ndarray:
        # in chunks: trimesh caps the candidate faces of one query (thin objects hit it)
        return np.concatenate([trimesh.proximity.closest_point(mesh, p[i:i + 500])[1]
                               for i in range(0, len(p), 500)])

    whole = trimesh.Trimesh(vertices, faces, process=False)
    near = pts[distances(whole, pts) <= within_m]
    if len(near) == 0:
        return float("nan")
    region = trimesh.Trimesh(vertices, np.asarray(faces)[region_mask], process=False)
    return float(np.mean(distances(region, near) <= within_m))


def accepted_mask(
    m: HandMeasures,
    n_vertices: int,
    max_penetration_mm: float,
    min_contacts: int,
    max_object_in_hand_mm: float = np.inf,
) -> np.ndarray:
    """(n,) bool: penetration (hand in object) <= max_penetration_mm, object in hand <=
    max_object_in_hand_mm (not tested when infinite; a hand not measured fails a finite
    bound), inside vertices <= MAX_INSIDE_FRACTION of the vertices, contacts >=
    min_contacts, the thumb and another finger in contact, and the palm facing the object
    (a_h . direction to the nearest surface point >= MIN_FACING)."""
    thumb = m.group_contacts[:, GROUP_NAMES.index("thumb")] > 0
    other = (m.group_contacts[:, 1:5] > 0).any(axis=1)
    if np.isfinite(max_object_in_hand_mm):
        if m.object_in_hand_mm is None:
            raise ConfigError("accepted_mask: a finite max_object_in_hand_mm needs measures "
                              "with object_in_hand_mm (with_object_in_hand)")
        two_way = m.object_in_hand_mm <= max_object_in_hand_mm
    else:
        two_way = np.ones(len(m.penetration_mm), bool)
    return (
        two_way
        & (m.penetration_mm <= max_penetration_mm)
        & (m.inside <= MAX_INSIDE_FRACTION * n_vertices)
        & (m.contacts >= min_contacts)
        & thumb
        & other
        & (m.facing >= MIN_FACING)
    )


# ---------------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------------
def rotation_6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """(..., 6) first two columns of a rotation -> (..., 3, 3) by Gram-Schmidt (Zhou et al.,
    CVPR 2019); columns of the result are b1, b2, b1 x b2."""
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 3, 3) smallest rotations taking unit a (3,) onto unit b (n, 3)."""
    v = np.cross(a[None], b)
    c = b @ a
    s = np.linalg.norm(v, axis=1)
    out = np.empty((len(b), 3, 3))
    for k in range(len(b)):  # n is a batch size: a loop over tens of items
        if s[k] < 1e-9:
            if c[k] > 0:
                out[k] = np.eye(3)
            else:  # half-turn about any axis perpendicular to a
                perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
                perp /= np.linalg.norm(perp)
                out[k] = 2 * np.outer(perp, perp) - np.eye(3)
            continue
        kx = np.array([[0, -v[k, 2], v[k, 1]], [v[k, 2], 0, -v[k, 0]], [-v[k, 1], v[k, 0], 0]])
        out[k] = np.eye(3) + kx + kx @ kx * ((1 - c[k]) / s[k] ** 2)
    return out


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ``angle`` (n,) radians about unit ``axis`` (n, 3)."""
    x, y, z = axis.T
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3)[None] + s * k + (1 - c) * (k @ k)


def _matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations -> (n, 3) axis-angle, radians."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


# ---------------------------------------------------------------------------------------------
# The optimiser
# ---------------------------------------------------------------------------------------------
class _Problem:
    """Everything fixed for one object: fields on the device, samplers, the exact surface."""

    def __init__(
        self,
        model,
        sdf: VoxelSDF,
        region: VoxelSDF | None,
        device: str,
        seeds: tuple[np.ndarray, np.ndarray],
        surface_samples: np.ndarray,
        object_samples: np.ndarray | None = None,
        off_region: str = "near",
        force_closure: float = 0.0,
    ):
        self.model = model
        self.off_region = off_region
        self.fc_weight = float(force_closure)
        self.sdf = sdf
        self.device = device
        dt = model.dtype
        self.grid = torch.as_tensor(sdf.grid, device=device).to(dt)
        self.origin = torch.as_tensor(sdf.origin, device=device).to(dt)
        self.region = region
        if region is not None:
            self.rgrid = torch.as_tensor(region.grid, device=device).to(dt)
            self.rorigin = torch.as_tensor(region.origin, device=device).to(dt)
        self.seed_points, self.seed_normals = seeds
        self.samples_tree = cKDTree(surface_samples)
        self.surface_samples = surface_samples
        ids, cand, valid = optimisation_ids(model)
        self.fast = FastHand(model, ids)
        # the object-in-hand term: object samples against capsules inside the hand
        self.obj_samples = object_samples
        if object_samples is not None:
            self.pool_points = object_samples[::CAPSULE_STRIDE]
            self.pool_tree = cKDTree(self.pool_points)
        cap_j, cap_a, cap_b, cap_r = hand_capsules(model)
        rest = model.rest_joints()[0].detach().cpu().double().numpy()
        self.cap_joint = torch.as_tensor(cap_j, device=device)
        self.cap_a = torch.as_tensor(cap_a - rest[cap_j], device=device).to(dt)
        self.cap_b = torch.as_tensor(cap_b - rest[cap_j], device=device).to(dt)
        self.cap_r = torch.as_tensor(cap_r, device=device).to(dt)
        self.cap_r_np = cap_r
        self.cand_ids = torch.as_tensor(cand, device=device)
        self.cand_valid = torch.as_tensor(valid, device=device)
        self.group_w = torch.tensor(GROUP_WEIGHTS, device=device, dtype=dt)
        self.names, protos = _prototype_locals(model)
        self.protos_local = protos
        self.protos = torch.as_tensor(protos, device=device).to(dt)
        lim = model.joint_limits
        self.lo = torch.as_tensor(lim.lower, device=device).to(dt)
        self.hi = torch.as_tensor(lim.upper, device=device).to(dt)
        self.frames = torch.as_tensor(lim.frames, device=device).to(dt)
        self.sdf_time = 0.0
        self.sdf_points = 0
        self._counting = threading.Lock()  # rounds may run on threads side by side
        self.cand_full = torch.as_tensor(ids[cand], device=device)  # (G, L) model vertex ids
        self.centre = torch.as_tensor(surface_samples.mean(axis=0), device=device).to(dt)

    def normals(self, pts: torch.Tensor) -> torch.Tensor:
        """(..., 3) unit outward normals of the field at pts (..., 3) (:func:`field_normals`)."""
        return field_normals(self.grid, self.origin, self.sdf.pitch, pts)

    def query(self, pts: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        out = trilinear_torch(self.grid, self.origin, self.sdf.pitch, pts)
        with self._counting:
            self.sdf_time += time.perf_counter() - t0
            self.sdf_points += pts.numel() // 3
        return out

    def local_axis(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) unit principal axis of the surface samples within AXIS_RADIUS_M."""
        out = np.zeros((len(points), 3))
        for k, nb in enumerate(self.samples_tree.query_ball_point(points, AXIS_RADIUS_M)):
            q = self.surface_samples[nb] if len(nb) >= 3 else self.surface_samples
            w, vec = np.linalg.eigh(np.cov((q - q.mean(axis=0)).T))
            out[k] = vec[:, -1]
        return out


def sample_betas(rng: np.random.Generator, n: int, n_betas: int, scale: float) -> np.ndarray:
    """(n, n_betas) float64 hand shapes: ``scale * clip(N(0, I), -BETA_CLIP, BETA_CLIP)``.
    MANO's betas are PCA coefficients in units of one SD of its scanned shape space; the open
    asset's are built so that one unit is about one population SD (docs/hand.md), so the same
    draw suits both. ``scale = 0`` gives the mean hand (the draw is still taken)."""
    return scale * np.clip(rng.standard_normal((n, n_betas)), -BETA_CLIP, BETA_CLIP)


def _initialise(problem: _Problem, rng: np.random.Generator, b: int, betas_scale: float = 0.0):
    """Initial (local angles (b, 15, 3), rotation (b, 3, 3), translation (b, 3), prototype
    index (b,), betas (b, n_betas)), all numpy float64, object frame."""
    model = problem.model
    k = rng.integers(0, len(problem.seed_points), size=b)
    p, n = problem.seed_points[k], problem.seed_normals[k]
    proto = rng.integers(0, len(problem.names), size=b)
    standoff = rng.uniform(*STANDOFF_M, size=b)
    roll = rng.uniform(0.0, 2 * math.pi, size=b)
    across = rng.random(b) < AXIS_ROLL_FRACTION
    flip = rng.random(b) < 0.5
    betas = sample_betas(rng, b, model.n_betas, betas_scale)
    local = problem.protos_local[proto]
    # hand-frame palm centre, approach and distal direction of each prototype
    with torch.no_grad():
        pose = torch.as_tensor(_local_to_pose(local, model.joint_limits.frames))
        out = model.forward(
            pose=pose.reshape(b, 45).to(model.v_template),
            betas=torch.as_tensor(betas).to(model.v_template),
        )
        a_h = model.approach(out.vertices).cpu().double().numpy()
        palm_v = out.vertices[:, model.faces[model.palm_faces].reshape(-1)]
        centre = palm_v.mean(dim=1).cpu().double().numpy()
        distal = (out.joints[:, 4] - out.joints[:, 0]).cpu().double().numpy()
    rot = _rotation_between_batch(a_h, -n)  # palm faces the surface
    # roll about the normal: uniform, or fingers across the local principal axis
    fingers = np.einsum("nij,nj->ni", rot, distal)
    fingers -= np.einsum("ni,ni->n", fingers, n)[:, None] * n
    axis = problem.local_axis(p)
    want = np.cross(n, axis)  # perpendicular to both the normal and the axis
    want = np.where(flip[:, None], -want, want)
    good = np.linalg.norm(want, axis=1) > 1e-6
    f_hat = fingers / np.maximum(np.linalg.norm(fingers, axis=1, keepdims=True), 1e-12)
    w_hat = want / np.maximum(np.linalg.norm(want, axis=1, keepdims=True), 1e-12)
    aligned = np.arctan2(
        np.einsum("ni,ni->n", np.cross(f_hat, w_hat), n), np.einsum("ni,ni->n", f_hat, w_hat)
    )
    angle = np.where(across & good, aligned + rng.normal(0.0, 0.15, size=b), roll)
    rot = _axis_rotation(n, angle) @ rot
    transl = p + n * standoff[:, None] - np.einsum("nij,nj->ni", rot, centre)
    return local, rot, transl, proto, betas


def _rotation_between_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 3, 3) smallest rotations taking unit a (n, 3) onto unit b (n, 3)."""
    out = np.empty((len(a), 3, 3))
    for k in range(len(a)):
        out[k] = _rotation_between(a[k] / np.linalg.norm(a[k]), b[k : k + 1])[0]
    return out


def _local_to_pose(local: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(..., 15, 3) local anatomical angles -> (..., 45) MANO axis-angle pose."""
    return asset.local_to_axis_angle(local, frames).reshape(*local.shape[:-2], 45)


def _softmin(x: torch.Tensor, tau: float, mask: torch.Tensor | None = None, dim: int = -1):
    if mask is not None:
        x = torch.where(mask, x, torch.full_like(x, 1e6))
    return -tau * torch.logsumexp(-x / tau, dim=dim)


def _capsules_posed(problem: _Problem, rots, trans, rot, transl):
    """Capsule end points (B, C, 3) x 2, object frame, from FastHand's joint rotations
    (B, 16, 3, 3) and posed joints (B, 16, 3), and object_from_hand rot (B, 3, 3), transl."""
    j = problem.cap_joint
    ends = []
    for rel in (problem.cap_a, problem.cap_b):
        hand = torch.einsum("ncij,cj->nci", rots[:, j], rel) + trans[:, j]
        ends.append(torch.einsum("nij,ncj->nci", rot, hand) + transl[:, None])
    return ends


def _capsule_depth(points, a, b, radius):
    """Depth (B, K) metres of points (B, K, 3) inside the deepest of the capsules (a, b
    (B, C, 3), radius (C,)); negative outside all of them."""
    ab = b - a  # (B, C, 3)
    ap = points[:, :, None] - a[:, None]  # (B, K, C, 3)
    t = ((ap * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None].clamp_min(1e-12)).clamp(0, 1)
    d = (ap - t[..., None] * ab[:, None]).norm(dim=-1)
    return (radius - d).max(dim=-1).values


def _capsule_pool(problem: _Problem, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, P, 3) the CAPSULE_POOL object samples (every CAPSULE_STRIDE-th) nearest to each
    hand's capsule centre of mass (capsules a, b (B, C, 3)): the candidates of one batch."""
    centre = (0.5 * (a + b)).mean(dim=1).detach().cpu().double().numpy()
    k = min(CAPSULE_POOL, len(problem.pool_points))
    _, idx = problem.pool_tree.query(centre, k=k)
    idx = np.asarray(idx).reshape(len(centre), k)
    return torch.as_tensor(problem.pool_points[idx], dtype=a.dtype, device=a.device)


def _capsule_samples(problem: _Problem, pool, a, b):
    """For each hand, the CAPSULE_SAMPLES pool points (B, P, 3) deepest in (or nearest to)
    its capsules (a, b (B, C, 3)): (B, K, 3)."""
    with torch.no_grad():
        depth = _capsule_depth(pool, a, b, problem.cap_r)
        top = depth.topk(min(CAPSULE_SAMPLES, pool.shape[1]), dim=1).indices
    return torch.gather(pool, 1, top[..., None].expand(-1, -1, 3))


_CORNERS = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])  # cell corners


def field_normals(grid: torch.Tensor, origin: torch.Tensor, pitch: float, pts: torch.Tensor
                  ) -> torch.Tensor:
    """(..., 3) unit outward normals of the SDF ``grid`` (nx, ny, nz; node (i, j, k) at
    ``origin + pitch * (i, j, k)``) at ``pts`` (..., 3): at the 8 grid nodes around each point
    the gradient by central differences (one-sided on the grid's faces, as ``np.gradient``),
    normalised, then trilinearly interpolated and normalised again; differentiable in pts
    through the interpolation weights, points clamped into the grid. Computed at the points
    only: gradient grids would cost 0.2 s and 70 MB on a 140^3 grid. Its reference is
    interpolating the normalised ``np.gradient`` grids (tested equal)."""
    n_ax = torch.tensor(grid.shape, device=pts.device)
    u = torch.minimum(torch.clamp((pts - origin) / pitch, min=0.0), (n_ax - 1).to(pts.dtype))
    i = torch.minimum(u.detach().floor().long(), n_ax - 2)
    t = u - i.to(u.dtype)  # (..., 3) in [0, 1]
    node = i[..., None, :] + _CORNERS.to(i.device)  # (..., 8, 3)
    flat = grid.reshape(-1)
    strides = torch.tensor((grid.shape[1] * grid.shape[2], grid.shape[2], 1), device=pts.device)
    grads = []
    for a in range(3):
        lo, hi = node.clone(), node.clone()
        lo[..., a] = (node[..., a] - 1).clamp(min=0)
        hi[..., a] = (node[..., a] + 1).clamp(max=int(grid.shape[a]) - 1)
        step = (hi[..., a] - lo[..., a]).to(grid.dtype) * pitch
        grads.append((flat[(hi * strides).sum(-1)] - flat[(lo * strides).sum(-1)]) / step)
    g = torch.stack(grads, dim=-1).to(pts.dtype)  # (..., 8, 3)
    g = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    c = _CORNERS.to(pts.device, pts.dtype)
    w = torch.where(c.bool(), t[..., None, :], 1 - t[..., None, :]).prod(dim=-1)  # (..., 8)
    n = (w[..., None] * g).sum(dim=-2)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def force_closure_energy(problem: _Problem, cand_points: torch.Tensor, cand_dist_mm: torch.Tensor
                         ) -> torch.Tensor:
    """(B,) DexGraspNet's force-closure energy of the digit groups' contacts: |F|^2 + |T|^2
    with F = sum_g w_g n_g and T = sum_g w_g (x_g - c) x n_g / FC_LENGTH_M, where x_g is group
    g's soft-min contact point (its candidates ``cand_points`` (B, G, L, 3) weighted by
    softmax(-distance / SOFTMIN_TAU_MM) of ``cand_dist_mm`` (B, G, L)), n_g the field's unit
    normal there, w_g = GROUP_WEIGHTS normalised to sum 1, c the object's surface centroid.
    Zero when unit pushes at the contacts balance in force and torque."""
    d = torch.where(problem.cand_valid[None], cand_dist_mm, torch.full_like(cand_dist_mm, 1e6))
    w = torch.softmax(-d / SOFTMIN_TAU_MM, dim=-1)
    x = (w[..., None] * cand_points).sum(dim=2)  # (B, G, 3)
    n = problem.normals(x)
    gw = (problem.group_w / problem.group_w.sum())[None, :, None]
    force = (gw * n).sum(dim=1)
    torque = (gw * torch.cross(x - problem.centre, n, dim=-1)).sum(dim=1) / FC_LENGTH_M
    return (force * force).sum(dim=-1) + (torque * torque).sum(dim=-1)


def _pose_of(problem: _Problem, logits, r6):
    """Local joint angles (B, 15, 3), MANO pose (B, 45) and rotation (B, 3, 3) object_from_hand
    of the optimised parameters (``logits`` in the joint-limit box, 6-D rotation ``r6``)."""
    local = problem.lo + (problem.hi - problem.lo) * torch.sigmoid(logits)  # (B, 15, 3)
    pose = torch.einsum("jab,njb->nja", problem.frames, local).reshape(-1, 45)
    return local, pose, rotation_6d_to_matrix(r6)


def _energy(problem: _Problem, logits, r6, transl, use_region: bool, shaped=None, held=None):
    """Total energy (B,), MANO pose (B, 45) and rotation (B, 3, 3) object_from_hand, with the
    optimisation subset's vertices posed by :class:`FastHand` for ``shaped``
    (``FastHand.shaped(betas)``; the mean hand when None). ``held``: object samples
    (B, K, 3) for the object-in-hand term (none when None)."""
    local, pose, rot = _pose_of(problem, logits, r6)
    if shaped is None:
        b = pose.shape[0]
        shaped = (problem.fast.v.expand(b, -1, -1), problem.fast.joints.expand(b, -1, -1))
    hand_v, rots, trans = problem.fast.pose(pose, shaped)
    verts = torch.einsum("nij,nvj->nvi", rot, hand_v) + transl[:, None]
    sdf = problem.query(verts)  # (B, S) metres
    sdf_mm = sdf * 1e3
    depth = torch.relu(-sdf_mm)
    pen = (depth + depth * depth).sum(dim=1)
    cand = sdf_mm[:, problem.cand_ids]  # (B, G, L)
    dist = (cand - CONTACT_TARGET_MM).abs()
    strict = use_region and problem.off_region == "strict"
    if strict:  # every optimised vertex's distance to the region, mm
        reg_all = trilinear_torch(problem.rgrid, problem.rorigin, problem.region.pitch, verts) * 1e3
        dist = dist + reg_all[:, problem.cand_ids]
    elif use_region:
        reg = (
            trilinear_torch(
                problem.rgrid,
                problem.rorigin,
                problem.region.pitch,
                verts[:, problem.cand_ids.reshape(-1)],
            ).reshape(cand.shape)
            * 1e3
        )
        dist = dist + reg
    contact = (_softmin(dist, SOFTMIN_TAU_MM, problem.cand_valid[None]) * problem.group_w).sum(1)
    d2 = ((local[:, None] - problem.protos[None]) ** 2).sum(dim=(2, 3))  # (B, K)
    prior = _softmin(d2, POSE_TAU_RAD2)
    total = WEIGHTS["contact"] * contact + WEIGHTS["penetration"] * pen + WEIGHTS["pose"] * prior
    if problem.fc_weight > 0:
        fc = force_closure_energy(problem, verts[:, problem.cand_ids], (cand - CONTACT_TARGET_MM).abs())
        total = total + problem.fc_weight * fc
    if held is not None:  # object samples inside the hand's capsules
        a, b = _capsules_posed(problem, rots, trans, rot, transl)
        inner = torch.relu(_capsule_depth(held, a, b, problem.cap_r) * 1e3)
        total = total + WEIGHTS["object_in_hand"] * (inner + inner * inner).sum(dim=1)
    if strict:  # any hand vertex touching the surface outside the region
        touching = torch.exp(-sdf_mm.abs() / STRICT_TOUCH_MM)
        off = (touching * torch.relu(reg_all - 1e3 * REGION_DISTANCE_M)).sum(dim=1)
        total = total + STRICT_OFF_REGION_WEIGHT * off
    elif use_region:
        touching = torch.exp(-cand.abs() / SOFTMIN_TAU_MM) * problem.cand_valid[None]
        outside = (touching * torch.relu(reg - OUTSIDE_SLACK_MM)).sum(dim=(1, 2))
        total = total + WEIGHTS["outside"] * outside
    return total, pose, rot, rots, trans


class _Adam:
    """Adam (Kingma & Ba, 2015; beta1 0.9, beta2 0.999, eps 1e-8) over a few tensors, with a
    step size per tensor. Written out because ``torch.optim`` imports torch._dynamo on first
    use (about 4 s here) and adds per-step overhead this small loop does not need."""

    def __init__(
        self, params: list[torch.Tensor], b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8
    ) -> None:
        self.params = params
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.b1, self.b2, self.eps, self.t = b1, b2, eps, 0

    @torch.no_grad()
    def step(self, grads, rates: list[float]) -> None:
        self.t += 1
        c1, c2 = 1 - self.b1**self.t, 1 - self.b2**self.t
        for p, g, m, v, lr in zip(self.params, grads, self.m, self.v, rates, strict=True):
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            p.sub_(lr * (m / c1) / ((v / c2).sqrt() + self.eps))


class _Rounds:
    """The optimisation batches of one synthesis, taken in order (:meth:`take`), ``parallel``
    of them optimised at a time on threads (1: each when taken, on the caller's thread).

    Batch i's initial state is drawn from ``rng`` right after batch i-1's, as one after the
    other (nothing else draws between them), so a batch started ahead gives the hands it would
    have given in its turn; :meth:`close` cancels the batches started ahead and not taken and
    puts ``rng`` back where the last one taken left it, so every later draw of the caller is
    that of a run one batch at a time. Torch ops release the GIL: two batches side by side
    take about 0.6x the time of one after the other on 2 cores (docs/hand_grasps.md).
    ``threads`` > 1 optimises each batch in that many parts side by side (its hands split in
    order, each part from its rows of the batch's draw): the whole batch's arithmetic, up to
    rounding (:func:`synthesize_hand_grasps`, ``threads``)."""

    def __init__(self, problem: _Problem, rng: np.random.Generator, batch: int, steps: int,
                 use_region: bool, betas_scale: float, rounds: int, parallel: int,
                 threads: int = 1) -> None:
        self.args = (problem, batch, steps, use_region, betas_scale)
        self.rng, self.rounds = rng, rounds
        self.parallel = max(1, min(int(parallel), rounds))
        # each batch optimised in this many parts side by side: the hands are independent
        # (per-hand energies, Adam per element), so the parts compute the whole batch's
        # numbers, up to rounding: torch's kernels may sum in another order for another size
        self.parts = [p for p in np.array_split(np.arange(batch), max(1, int(threads))) if len(p)]
        workers = self.parallel * len(self.parts)
        self.pool = (ThreadPoolExecutor(workers, initializer=torch.set_num_threads,
                                        initargs=(TORCH_THREADS,)) if workers > 1 else None)
        self.cancel = threading.Event()
        self.ahead: list[tuple[Any, dict]] = []  # (future, rng state after its draws), in order
        self.drawn = 0
        self.state: dict | None = None  # rng state after the last batch taken

    def take(self) -> dict:
        problem, batch, steps, use_region, betas_scale = self.args
        if self.pool is None:
            return _optimise(problem, self.rng, batch, steps, use_region, betas_scale)
        while self.drawn < self.rounds and len(self.ahead) < self.parallel:
            init = _initialise(problem, self.rng, batch, betas_scale)
            futures = [self.pool.submit(_optimise, problem, None, len(rows), steps, use_region,
                                        init=tuple(x[rows] for x in init), cancel=self.cancel)
                       for rows in self.parts]
            self.ahead.append((futures, self.rng.bit_generator.state))
            self.drawn += 1
        futures, self.state = self.ahead.pop(0)
        parts = [f.result() for f in futures]
        if any(p is None for p in parts):
            return None
        if len(parts) == 1:
            return parts[0]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def close(self) -> None:
        if self.pool is None:
            return
        self.cancel.set()  # batches still running return at their next step
        self.pool.shutdown(wait=True)
        if self.ahead and self.state is not None:
            self.rng.bit_generator.state = self.state
        self.ahead = []


def _optimise(
    problem: _Problem,
    rng: np.random.Generator | None,
    b: int,
    steps: int,
    use_region: bool,
    betas_scale: float = 0.0,
    *,
    init: tuple | None = None,
    cancel: threading.Event | None = None,
):
    """One batch: initialise (from ``rng``, or ``init``, :func:`_initialise`'s result drawn
    beforehand), run Adam, return numpy results of the final state (None once ``cancel`` is
    set: a round started ahead that is no longer needed)."""
    if init is None:
        init = _initialise(problem, rng, b, betas_scale)
    local0, rot0, transl0, proto, betas0 = init
    dt, dev = problem.model.dtype, problem.device
    span = (problem.hi - problem.lo).cpu().double().numpy()
    frac = np.clip((local0 - problem.model.joint_limits.lower) / span, 1e-4, 1 - 1e-4)
    logits = torch.tensor(np.log(frac / (1 - frac)), dtype=dt, device=dev, requires_grad=True)
    r6 = torch.tensor(
        np.concatenate([rot0[:, :, 0], rot0[:, :, 1]], axis=1),
        dtype=dt,
        device=dev,
        requires_grad=True,
    )
    transl = torch.tensor(transl0, dtype=dt, device=dev, requires_grad=True)
    params = [logits, r6, transl]
    rates = [LR["pose"], LR["rot"], LR["transl"]]
    adam = _Adam(params)
    betas = torch.tensor(betas0, dtype=dt, device=dev)
    shaped = problem.fast.shaped(betas)
    held = pool = None

    def refresh_held(rots, trans, rot):
        nonlocal pool
        with torch.no_grad():
            a, b_ = _capsules_posed(problem, rots, trans, rot, transl)
        if pool is None:
            pool = _capsule_pool(problem, a, b_)
        return _capsule_samples(problem, pool, a, b_)

    for step in range(steps):
        if cancel is not None and cancel.is_set():
            return None
        scale = LR_FINAL + (1 - LR_FINAL) * 0.5 * (1 + math.cos(math.pi * step / max(steps, 1)))
        if problem.obj_samples is not None and step % CAPSULE_REFRESH == 0:
            with torch.no_grad():  # the joints alone: the energy is computed with the new samples
                _, pose, rot = _pose_of(problem, logits, r6)
                held = refresh_held(*problem.fast.posed_joints(pose, shaped), rot)
        energy = _energy(problem, logits, r6, transl, use_region, shaped, held)[0]
        grads = torch.autograd.grad(energy.sum(), params)
        adam.step(grads, [r * scale for r in rates])
    with torch.no_grad():
        energy, pose, rot, _, _ = _energy(problem, logits, r6, transl, use_region, shaped, held)
        out = problem.model.forward(pose=pose, betas=betas)  # every vertex, for acceptance
        verts = torch.einsum("nij,nvj->nvi", rot, out.vertices) + transl[:, None]
        keypoints = torch.einsum("nij,nkj->nki", rot, out.keypoints) + transl[:, None]
        approach = problem.model.approach(verts)
        sdf = problem.query(verts)
        fc = force_closure_energy(problem, verts[:, problem.cand_full],
                                  (sdf[:, problem.cand_full] * 1e3 - CONTACT_TARGET_MM).abs())
    as_np = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
    return {
        "energy": as_np(energy),
        "vertices": as_np(verts),
        "pose": as_np(pose),
        "rot": as_np(rot),
        "transl_free": as_np(transl),
        "betas": as_np(betas),
        "j0": as_np(shaped[1][:, 0]),
        "keypoints": as_np(keypoints),
        "approach": as_np(approach),
        "sdf": as_np(sdf),
        "force_closure": as_np(fc),
        "proto": proto,
    }


def _surface_normals(pts, sdf: VoxelSDF, points=None, normals=None) -> np.ndarray:
    """(n, 3) outward unit normals at surface points pts (n, 3): the normal of the nearest
    cloud point in cloud mode, else of the nearest volume face (``sdf.surface``)."""
    if points is not None:
        return normals[cKDTree(points).query(pts)[1]]
    return sdf.surface.closest(pts)[2]


def _seed_points(vertices, faces, region_mask, rng, count=4096):
    """Area-weighted surface samples (count, 3) with outward face normals, from the faces
    selected by ``region_mask`` (all when None)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    if region_mask is not None:
        tri = tri[np.asarray(region_mask, bool)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    keep = area > 0
    tri, cross, area = tri[keep], cross[keep], area[keep]
    f = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkc->nc", bary, tri[f])
    return pts, cross[f] / area[f, None]


# ---------------------------------------------------------------------------------------------
# The stage function
# ---------------------------------------------------------------------------------------------
def synthesize_hand_grasps(
    model,
    volume_vertices: np.ndarray | None,
    volume_faces: np.ndarray | None,
    num: int,
    rng: np.random.Generator,
    *,
    render_vertices: np.ndarray | None = None,
    render_faces: np.ndarray | None = None,
    region_mask: np.ndarray | None = None,
    region_points: np.ndarray | None = None,
    prior: bool = True,
    points: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    max_penetration_mm: float = 5.0,
    max_object_in_hand_mm: float = 5.0,
    object_in_hand_check: str = "samples",
    min_contacts: int = 3,
    betas_scale: float = 1.0,
    off_region: str = "near",
    force_closure: float = 0.0,
    steps: int = 150,
    batch: int = 64,
    rounds: int = 4,
    device: str = "cpu",
    parallel_rounds: int = 1,
    threads: int = 1,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> HandGrasps:
    """``num`` hand grasps of one object in free space, where people hold it.

    Parameters
    ----------
    model : :class:`~cograsp.datagen.hand_model.HandModel` (not modified)
    volume_vertices : (Vo, 3) float, metres; volume_faces : (Fo, 3) int
        The repaired watertight volume (object frame). ``None`` for both in cloud mode.
    num : hands to deliver; rng : the only source of randomness
    render_vertices, render_faces : (Vr, 3), (Fr, 3)
        The render mesh that ``region_mask`` (Fr,) bool indexes (the human grasp region).
    region_points : (R, 3) float, object frame, metres
        The human grasp region as points instead of faces (e.g. the cloud points a region
        predictor put in it; no mesh needed): distances to it by :class:`PointRegionIndex`
        (balls of half the points' spacing), hands seeded on these points with the normal of
        the nearest cloud point (cloud mode) or volume face. Exclusive with ``region_mask``.
    prior : the human-preference prior (hands on the region when there is one)
    points, normals : (P, 3) float
        Cloud mode: a surface cloud with outward unit normals (e.g. a completed cloud). The
        field is estimated from it; acceptance is measured against the volume if one is
        also given, else against the cloud (:func:`cloud_signed_distance`).
    max_penetration_mm, max_object_in_hand_mm, min_contacts : acceptance thresholds (see
        :func:`accepted_mask`): hand vertices inside the object, object surface inside the
        (closed) hand, mm; contact vertices
    object_in_hand_check : how the object-in-hand depth is bounded: "samples" (the depth of
        the object's surface samples, ``SAMPLE_SPACING_M`` apart: a thin part between two
        samples can reach up to about a spacing deeper) or "dense" (hands that pass the
        samples are accepted only when :func:`object_in_hand_certified` proves from the mesh
        that no object point lies deeper than the limit; mesh only, a cloud has no faces)
    betas_scale : hand shapes, ``betas = betas_scale * clip(N(0, I), +-2)`` per hand
        (:func:`sample_betas`; 0: every hand the model's mean shape)
    off_region : with the prior and a region, what the energy penalises off it: "near" (the
        palmar contact candidates touching the surface more than 10 mm from the region) or
        "strict" (every optimised vertex touching it more than ``REGION_DISTANCE_M`` from the
        region: contacts on the region, at a lower accept rate; docs/hand_grasps.md)
    force_closure : weight of DexGraspNet's force-closure energy on the digit groups' contacts
        (:func:`force_closure_energy`; 0, the default, leaves it out): hands whose contact
        normals balance, so that a squeeze holds instead of pushing the object out
    steps, batch, rounds : Adam steps per batch, hands per batch, batches at most
    device : torch device
    parallel_rounds : batches optimised side by side on threads (1: one after the other). The
        hands, and what is left drawn from ``rng``, are the same either way (:class:`_Rounds`);
        for a caller that would leave cores idle (``cograsp infer``), not for workers in a pool
    threads : each batch optimised and measured in this many parts side by side on threads
        (1: all on the caller's thread); for one synthesis on an otherwise idle machine, not
        for workers that already fill the cores. Each hand's arithmetic does not depend on the
        others', so the measurement's parts give the same answers bit for bit; the
        optimisation's parts are smaller batches, which torch's vectorised kernels can round
        differently (a batch of 64 in two parts of 32 gave the same hands bit for bit; 48 in
        two of 24 did not, the poses about 1e-7 apart after 150 steps): the hands then differ
        from one thread's in their last bits, and on rare hands at a threshold, in acceptance.
        The draws from ``rng`` are the same either way
    keep : a further test of accepted hands, for a test too costly to run on every hand (the
        hold test: ``hands.keep_held``): called with the float32 vertices (k, V, 3) of a round's
        accepted hands, lowest energy first, at most as many as are still missing, and
        returning (k,) bool; only hands that pass are delivered, and rounds go on until ``num``
        have passed (or ``rounds`` are spent: a shortfall). ``stats["keep"]`` counts the hands
        tested and passed; None (the default): every accepted hand counts

    Raises ConfigError for invalid parameters, MeshError for unusable geometry; a shortfall
    is reported in the result (``outcome="shortfall"``), never raised.
    """
    t_start = time.perf_counter()
    problems = []
    if num < 1:
        problems.append(f"num must be >= 1, got {num}")
    for name, value in (("steps", steps), ("batch", batch), ("rounds", rounds),
                        ("parallel_rounds", parallel_rounds), ("threads", threads)):
        if value < 1:
            problems.append(f"{name} must be >= 1, got {value}")
    if not max_penetration_mm >= 0:
        problems.append(f"max_penetration_mm must be >= 0, got {max_penetration_mm}")
    if not max_object_in_hand_mm >= 0:
        problems.append(f"max_object_in_hand_mm must be >= 0, got {max_object_in_hand_mm}")
    if min_contacts < 0:
        problems.append(f"min_contacts must be >= 0, got {min_contacts}")
    if object_in_hand_check not in OBJECT_IN_HAND_CHECKS:
        problems.append(f"object_in_hand_check must be one of {', '.join(OBJECT_IN_HAND_CHECKS)}, "
                        f"got {object_in_hand_check!r}")
    if off_region not in OFF_REGION_MODES:
        problems.append(f"off_region must be one of {', '.join(OFF_REGION_MODES)}, got {off_region!r}")
    if not (np.isfinite(force_closure) and force_closure >= 0):
        problems.append(f"force_closure must be a finite number >= 0, got {force_closure}")
    if not (np.isfinite(betas_scale) and betas_scale >= 0):
        problems.append(f"betas_scale must be a finite number >= 0, got {betas_scale}")
    cloud = points is not None or normals is not None
    if cloud and (points is None or normals is None):
        problems.append("cloud mode needs both points and normals")
    if (volume_vertices is None) != (volume_faces is None):
        problems.append("give both volume_vertices and volume_faces, or neither")
    if not cloud and volume_vertices is None:
        problems.append("need a volume mesh or a cloud (points and normals)")
    if region_mask is not None and region_points is not None:
        problems.append("give region_mask (faces) or region_points, not both")
    elif region_points is not None:
        rp = np.asarray(region_points, np.float64)
        if rp.ndim != 2 or rp.shape[1] != 3:
            problems.append(f"region_points must be (R, 3), got {rp.shape}")
        elif not np.all(np.isfinite(rp)):
            problems.append("region_points are not finite")
    elif region_mask is not None:
        if render_vertices is None or render_faces is None:
            problems.append("region_mask needs render_vertices and render_faces")
        elif len(region_mask) != len(render_faces):
            problems.append(
                f"region_mask has {len(region_mask)} entries for {len(render_faces)} render faces"
            )
    if problems:
        raise ConfigError("synthesize_hand_grasps: " + "; ".join(problems))

    if device != "cpu":
        model = copy.copy(model).to(device)
    stats: dict[str, Any] = {}
    t0 = time.perf_counter()
    if cloud:
        points = np.asarray(points, np.float64)
        normals = np.asarray(normals, np.float64)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        sdf = cloud_sdf(points, normals)
    else:
        sdf = VoxelSDF.from_mesh(volume_vertices, volume_faces)
    # the human grasp region: faces of the render mesh, or points; one index, one grid
    region_index = None
    if region_points is not None and len(region_points):
        region_points = np.asarray(region_points, np.float64)
        region_index = PointRegionIndex(region_points)
    elif region_mask is not None and bool(np.asarray(region_mask, bool).any()):
        region_index = mesh_region_index(
            render_vertices, render_faces, region_mask, max(REGION_PITCH_M, sdf.pitch)
        )
    has_region = region_index is not None
    region_grid = None
    if has_region:
        region_grid = region_distance_grid(region_index, sdf.bounds, max(REGION_PITCH_M, sdf.pitch))
    stats["field_s"] = time.perf_counter() - t0
    use_region = bool(prior and has_region)

    # seeds: where hands start (the region with the prior on, else the whole surface)
    if use_region and region_points is not None:
        seeds = (region_points, _surface_normals(region_points, sdf, points, normals))
    elif use_region:
        seeds = _seed_points(render_vertices, render_faces, region_mask, rng)
    elif cloud:
        seeds = (points, normals)
    else:
        seeds = _seed_points(volume_vertices, volume_faces, None, rng)
    samples = points if cloud else _seed_points(volume_vertices, volume_faces, None, rng)[0]
    t0 = time.perf_counter()
    if volume_vertices is not None:
        surface = _Surface(
            volume_vertices, volume_faces, pitch=sdf.pitch, index=sdf.surface,
            samples=object_samples(volume_vertices, volume_faces, rng),
        )
    else:
        surface = _Surface(points=points, normals=normals, pitch=sdf.pitch)
    radii = hand_interior_radii(model)
    closed_faces = model.closed_faces.cpu().numpy()
    dense = object_in_hand_check == "dense" and surface.mesh is not None
    stats["field_s"] += time.perf_counter() - t0
    problem = _Problem(
        model, sdf, region_grid if use_region else None, device, seeds, samples, surface.samples,
        off_region, force_closure,
    )
    groups = vertex_groups(model)
    palm_ids = model.faces[model.palm_faces].reshape(-1).cpu().numpy()

    kept: list[dict[str, np.ndarray]] = []
    n_accepted = n_tried = 0
    n_passed = 0  # accepted hands that also passed keep (all accepted hands without it)
    reasons = {
        "penetration": 0,
        "inside": 0,
        "contacts": 0,
        "thumb_finger": 0,
        "facing": 0,
        "object_in_hand": 0,
    }
    kept_tested = 0
    keep_s = 0.0
    opt_s = meas_s = 0.0
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(TORCH_THREADS)
    batches = _Rounds(problem, rng, batch, steps, use_region, betas_scale, rounds, parallel_rounds,
                      threads)
    measure_threads = Threads(threads)
    try:  # nothing below draws from torch: every draw is from rng
        for _ in range(rounds):
            t1 = time.perf_counter()
            res = batches.take()
            t2 = time.perf_counter()
            m = measure_hands(
                res["vertices"],
                res["sdf"],
                surface,
                groups,
                region_index,
                MAX_INSIDE_FRACTION * model.n_vertices,
                res["vertices"][:, palm_ids].mean(axis=1),
                res["approach"],
                measure_threads,
            )
            opt_s += t2 - t1
            ok = accepted_mask(m, model.n_vertices, max_penetration_mm, min_contacts)
            # the object inside the hand: measured only for hands that pass everything else
            closed = model.closed_vertices(res["vertices"])
            m = with_object_in_hand(
                m, closed, closed_faces, radii, surface,
                which=ok, exact_below=1e-3 * max_object_in_hand_mm, threads=measure_threads,
            )
            both = accepted_mask(
                m, model.n_vertices, max_penetration_mm, min_contacts, max_object_in_hand_mm
            )
            if dense and both.any():  # certify from the mesh what the samples passed
                rows = np.flatnonzero(both)
                certified, depth = object_in_hand_certified(
                    closed[rows], closed_faces,
                    surface.mesh.vertices, surface.mesh.faces, radii, 1e-3 * max_object_in_hand_mm,
                )
                m.object_in_hand_mm[rows] = np.maximum(m.object_in_hand_mm[rows], 1e3 * depth)
                both[rows] = certified
            reasons["object_in_hand"] += int((ok & ~both).sum())
            ok = both
            meas_s += time.perf_counter() - t2
            reasons["penetration"] += int((m.penetration_mm > max_penetration_mm).sum())
            reasons["inside"] += int((m.inside > MAX_INSIDE_FRACTION * model.n_vertices).sum())
            reasons["contacts"] += int((m.contacts < min_contacts).sum())
            reasons["thumb_finger"] += int(
                ((m.group_contacts[:, 0] == 0) | ~(m.group_contacts[:, 1:5] > 0).any(1)).sum()
            )
            reasons["facing"] += int((m.facing < MIN_FACING).sum())
            n_accepted += int(ok.sum())
            if keep is not None and ok.any():  # the costly test, on as few hands as it takes
                t3 = time.perf_counter()
                cand = np.flatnonzero(ok)
                cand = cand[np.lexsort((cand, res["energy"][cand]))]
                passed = np.zeros(len(ok), bool)
                start = 0
                while start < len(cand) and passed.sum() < num - n_passed:
                    rows = cand[start : start + num - n_passed - int(passed.sum())]
                    verdict = np.asarray(keep(res["vertices"][rows].astype(np.float32)), bool)
                    if verdict.shape != (len(rows),):
                        raise ConfigError(f"synthesize_hand_grasps: keep returned shape {verdict.shape} "
                                          f"for {len(rows)} hands")
                    passed[rows] = verdict
                    start += len(rows)
                kept_tested += start
                ok = passed
                keep_s += time.perf_counter() - t3
            idx = np.flatnonzero(ok)
            kept.append(
                {
                    **{k: v[idx] for k, v in res.items()},
                    "penetration_mm": m.penetration_mm[idx],
                    "object_in_hand_mm": m.object_in_hand_mm[idx],
                    "contacts": m.contacts[idx],
                    "region": m.region[idx],
                    "order": n_tried + idx,
                }
            )
            n_tried += batch
            n_passed += len(idx)
            if n_passed >= num:
                break
    finally:
        batches.close()
        measure_threads.close()
        torch.set_num_threads(torch_threads)

    merged = {k: np.concatenate([d[k] for d in kept]) for k in kept[0]}
    order = np.lexsort((merged["order"], merged["energy"]))[:num]
    sel = {k: v[order] for k, v in merged.items()}
    n_out = len(order)
    # MANO parameters: object_from_hand rotation about the wrist joint; transl compensates
    global_orient = _matrix_to_axis_angle(sel["rot"]) if n_out else np.zeros((0, 3))
    transl = (
        sel["transl_free"] + np.einsum("nij,nj->ni", sel["rot"], sel["j0"]) - sel["j0"]
        if n_out
        else (np.zeros((0, 3)))
    )
    outcome = "ok" if n_out >= num else "shortfall"
    rate = n_accepted / max(n_tried, 1)
    kept_text = (f"; {n_passed} of the {kept_tested} accepted hands tested passed the keep test"
                 if keep is not None else "")
    if outcome == "ok":
        message = (
            f"{n_out} hand grasps delivered ({n_accepted} of {n_tried} optimised hands "
            f"accepted, {100 * rate:.0f}%{kept_text})"
        )
    else:
        message = (
            f"only {n_out} of {num} hand grasps {'passed' if keep is not None else 'accepted'} after "
            f"{n_tried} optimised hands in {len(kept)} round(s) of {batch} (rejections: penetration "
            f"{reasons['penetration']}, inside count {reasons['inside']}, contacts "
            f"{reasons['contacts']}, thumb/finger {reasons['thumb_finger']}, facing "
            f"{reasons['facing']}, object in hand {reasons['object_in_hand']} of the rest"
            f"{kept_text})"
        )
    stats.update(
        {
            "optimise_s": opt_s,
            "measure_s": meas_s,
            "sdf_query_s": problem.sdf_time,
            "sdf_points": problem.sdf_points,
            "n_tried": n_tried,
            "n_accepted_total": n_accepted,
            "rejections": reasons,
            **({"keep": {"tested": kept_tested, "passed": n_passed, "seconds": keep_s}}
               if keep is not None else {}),
            # the force-closure energy of the delivered hands (force_closure_energy; measured
            # whether the term is on or not), median
            "force_closure_median": float(np.median(sel["force_closure"])) if n_out else None,
            "total_s": time.perf_counter() - t_start,
            "sdf_pitch_m": sdf.pitch,
        }
    )
    params = {
        "num": num,
        "prior": bool(prior),
        "max_penetration_mm": float(max_penetration_mm),
        "max_object_in_hand_mm": float(max_object_in_hand_mm),
        "object_in_hand_check": object_in_hand_check if dense else "samples",
        "object_samples": int(len(surface.samples)),
        "min_contacts": int(min_contacts),
        "betas_scale": float(betas_scale),
        "betas_clip": BETA_CLIP,
        "off_region": off_region,
        "steps": steps,
        "batch": batch,
        "rounds": rounds,
        "source": "cloud" if cloud else "mesh",
        "contact_distance_m": CONTACT_DISTANCE_M,
        "region_distance_m": REGION_DISTANCE_M,
        "max_inside_fraction": MAX_INSIDE_FRACTION,
        "weights": dict(WEIGHTS),
        "group_weights": dict(zip(GROUP_NAMES, GROUP_WEIGHTS, strict=True)),
        "standoff_m": list(STANDOFF_M),
        "sdf_pitch_m": sdf.pitch,
        "hand_model": str("mano" if getattr(model, "is_official", False) else "cograsp_open_hand"),
    }
    if force_closure > 0:  # (only then: results without the term stay as they were)
        params["force_closure"] = {"weight": float(force_closure), "length_m": FC_LENGTH_M}
    if off_region == "strict":
        params["strict_off_region"] = {"weight": STRICT_OFF_REGION_WEIGHT,
                                       "touch_mm": STRICT_TOUCH_MM,
                                       "region_distance_mm": 1e3 * REGION_DISTANCE_M}
    if region_points is not None:  # (only then: mesh-region results stay as they were)
        params["region_points"] = int(len(region_points))
        params["region_radius_m"] = float(getattr(region_index, "radius", 0.0))
    f32 = np.float32
    nv = model.n_vertices
    return HandGrasps(
        pose=sel["pose"].astype(f32).reshape(n_out, 45),
        betas=sel["betas"].astype(f32).reshape(n_out, model.n_betas),
        global_orient=np.asarray(global_orient, f32).reshape(n_out, 3),
        transl=np.asarray(transl, f32).reshape(n_out, 3),
        vertices=sel["vertices"].astype(f32).reshape(n_out, nv, 3),
        keypoints=sel["keypoints"].astype(f32).reshape(n_out, 21, 3),
        approach=sel["approach"].astype(f32).reshape(n_out, 3),
        penetration_mm=sel["penetration_mm"].astype(f32),
        object_in_hand_mm=sel["object_in_hand_mm"].astype(f32),
        contact_vertices=sel["contacts"].astype(np.int64),
        region_vertices=sel["region"].astype(np.int64),
        energy=sel["energy"].astype(f32),
        n_requested=int(num),
        n_accepted=int(n_out),
        outcome=outcome,
        message=message,
        region_used=use_region,
        prior=bool(prior),
        params=params,
        stats=stats,
    )


def save_hand_grasps_figure(
    path,
    model,
    objects: list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None, HandGrasps]],
    per_object: int = 3,
):
    """Write a PNG (matplotlib, Agg): one row per object, ``per_object`` accepted hands each.

    objects : (title, render vertices (V, 3), render faces (F, 3), region_mask (F,) bool or
    None, HandGrasps) tuples. The object is grey with its region orange, the hand skin-toned
    with its palm faces blue and an arrow for a_h. Returns the path.
    """
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    path = Path(path)
    hand_faces = model.faces.cpu().numpy()
    palm = np.zeros(len(hand_faces), bool)
    palm[model.palm_faces.cpu().numpy()] = True
    light = np.array([0.35, -0.45, 0.82])
    light /= np.linalg.norm(light)

    def shaded(tri, base):
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        return (0.35 + 0.65 * np.abs(n @ light))[:, None] * base

    fig = plt.figure(figsize=(4.0 * per_object, 4.0 * len(objects)))
    for row, (title, ov, of, mask, hands) in enumerate(objects):
        otri = np.asarray(ov)[np.asarray(of)]
        ocol = np.tile(np.array([0.62, 0.62, 0.62]), (len(otri), 1))
        if mask is not None:
            ocol[np.asarray(mask, bool)] = [0.95, 0.55, 0.15]
        ocol = shaded(otri, ocol)
        for col in range(per_object):
            ax = fig.add_subplot(
                len(objects), per_object, row * per_object + col + 1, projection="3d"
            )
            ax.add_collection3d(Poly3DCollection(otri, facecolors=ocol, linewidths=0.0))
            pts = otri.reshape(-1, 3)
            if col < hands.n_accepted:
                v = hands.vertices[col].astype(np.float64)
                htri = v[hand_faces]
                hcol = np.tile(np.array([0.93, 0.76, 0.64]), (len(htri), 1))
                hcol[palm] = [0.55, 0.70, 0.95]
                ax.add_collection3d(
                    Poly3DCollection(htri, facecolors=shaded(htri, hcol), linewidths=0.0, alpha=0.9)
                )
                c = htri[palm].mean(axis=(0, 1))
                ax.quiver(*c, *(0.05 * hands.approach[col]), color="navy", linewidth=1.5)
                pts = np.concatenate([pts, v])
                ax.set_title(
                    f"{title} #{col}, {hands.region_vertices[col]} on region\n"
                    f"hand in object {hands.penetration_mm[col]:.1f} mm, "
                    f"object in hand {hands.object_in_hand_mm[col]:.1f} mm",
                    fontsize=7,
                )
            centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
            half = 0.5 * float((pts.max(axis=0) - pts.min(axis=0)).max())
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_zlim(centre[2] - half, centre[2] + half)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(25, -60 + 40 * col)
            ax.set_axis_off()
    fig.suptitle(
        "cograsp hand grasps (object grey, human grasp region orange, palm blue, a_h arrow)"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
