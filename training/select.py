"""Selection of the final robot grasps ``g_f`` with the pruning network, and refinement.

:func:`select_grasps` scores every (robot candidate, hand) pair of one object with the network
alone (no labels, no geometry scores), aggregates each candidate's scores over the hands --
``"mean"`` (the expected compatibility with a human hold) or ``"min"`` (the worst case over the
hands) -- and keeps the ``top`` best. :func:`refine` then nudges kept grasps uphill on the
network's ĉ by gradient steps on a 6-D pose offset (the paper's "differentiable last layer"),
differentiating through a torch rigid transform of the gripper points, and keeps a refined
pose only where ĉ rose and a caller-provided collision check passes. The select stage passes
the object's voxel-SDF collision check (gripper points against the repaired volume and the
table); a pose that fails it keeps its original, already collision-free, value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from cograsp.errors import ConfigError, DataError

AGGREGATES = ("mean", "min")
DEFAULT_BATCH = 128  # pairs per forward pass


@dataclass(frozen=True)
class Selection:
    """The kept grasps of one object.

    indices : (P,) int64, candidate rows, best first (ties: lower row first)
    scores : (M,) float32, each candidate's aggregated ĉ over the hands, in [0, 1] (NaN for a
        candidate that was not scored: ``select_grasps(..., score_all=False)``)
    pair_scores : (M, N) float32, ĉ of every (candidate, hand) pair, in [0, 1] (NaN likewise)
    aggregate : "mean" | "min"
    """

    indices: np.ndarray
    scores: np.ndarray
    pair_scores: np.ndarray
    aggregate: str


def _as_tensor(x, name: str, ndim: int, device: torch.device) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if t.ndim != ndim or t.shape[-1] != 3:
        raise DataError(f"{name}: expected {ndim} dimensions ending in 3, got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise DataError(f"{name}: non-finite values")
    return t.to(device=device, dtype=torch.float32)


def _model_device(model: torch.nn.Module) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def score_pairs(
    model: torch.nn.Module,
    object_points,
    robot_gripper_points,
    hand_points,
    *,
    batch: int = DEFAULT_BATCH,
) -> np.ndarray:
    """ĉ of every (robot candidate, hand) pair, (M, N) float32 in [0, 1].

    object_points : (Pc, 3) float, object frame, metres (``PC^c``)
    robot_gripper_points : (M, Pg, 3) float, object frame, metres (``PC^g`` of each candidate)
    hand_points : (N, Ph, 3) float, object frame, metres (``PC^h`` of each hand)
    batch : pairs per forward pass; pairs go row-major (candidate, then hand). The object cloud
        is broadcast (``expand``, no copy) and the gripper/hand clouds indexed per batch.
    """
    if not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"batch must be an integer >= 1, got {batch!r}")
    dev = _model_device(model)
    C = _as_tensor(object_points, "object_points", 2, dev)
    G = _as_tensor(robot_gripper_points, "robot_gripper_points", 3, dev)
    H = _as_tensor(hand_points, "hand_points", 3, dev)
    M, N = G.shape[0], H.shape[0]
    if M == 0 or N == 0:
        raise DataError(f"need at least one candidate and one hand, got {M} and {N}")
    out = torch.empty(M * N, dtype=torch.float32)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for s in range(0, M * N, batch):
                e = min(M * N, s + batch)
                rows = torch.arange(s, e, device=dev)
                z = model(G[rows // N], H[rows % N], C[None].expand(e - s, -1, -1))
                out[s:e] = torch.sigmoid(z).float().cpu()
    finally:
        model.train(was_training)
    return out.view(M, N).numpy()


def aggregate_scores(pair_scores: np.ndarray, aggregate: str = "mean") -> np.ndarray:
    """(M,) per-candidate score of (M, N) pair scores: the mean or the minimum over hands."""
    if aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}")
    ps = np.asarray(pair_scores, np.float32)
    return ps.mean(1) if aggregate == "mean" else ps.min(1)


def top_indices(scores: np.ndarray, top: int) -> np.ndarray:
    """(min(top, M),) int64 rows of the highest scores, best first, ties to the lower row."""
    if not isinstance(top, int | np.integer) or top < 1:
        raise ConfigError(f"top must be an integer >= 1, got {top!r}")
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    return order[: int(top)].astype(np.int64)


def quality_gate(quality: np.ndarray, share: float) -> np.ndarray:
    """(M,) bool: the ``ceil(share * M)`` candidates of best robot-only ``quality`` (at least
    one; ties to the lower row). The paper prunes the stable grasps of a grasp detector; with
    ``share < 1`` the net ranks only the better-quality candidates instead of all of them."""
    if not 0.0 < share <= 1.0:
        raise ConfigError(f"quality share must be in (0, 1], got {share}")
    q = np.asarray(quality, np.float64)
    keep = np.zeros(len(q), bool)
    keep[np.argsort(-q, kind="stable")[: max(1, math.ceil(share * len(q)))]] = True
    return keep


def gated_top(scores: np.ndarray, top: int, eligible: np.ndarray | None) -> np.ndarray:
    """:func:`top_indices` among the ``eligible`` rows only (None: all)."""
    if eligible is None:
        return top_indices(scores, top)
    rows = np.flatnonzero(eligible)
    return rows[top_indices(np.asarray(scores)[rows], top)].astype(np.int64)


def select_grasps(
    model: torch.nn.Module,
    object_points,
    robot_gripper_points,
    hand_points,
    *,
    top: int = 1,
    aggregate: str = "mean",
    batch: int = DEFAULT_BATCH,
    eligible: np.ndarray | None = None,
    score_all: bool = True,
) -> Selection:
    """Keep the ``top`` robot candidates the network finds most compatible with the hands.

    object_points (Pc, 3), robot_gripper_points (M, Pg, 3), hand_points (N, Ph, 3): float,
    object frame, metres; ``hand_points`` are the predicted human grasps of the object.
    top : grasps to keep (``P = min(top, #eligible)``); aggregate : "mean" or "min" over hands;
    batch : pairs per forward pass; eligible : (M,) bool, the candidates the net may keep
    (e.g. :func:`quality_gate`; None: all). ``scores`` covers every candidate unless
    ``score_all`` is False: then only the eligible ones are scored (the rest NaN), the same
    kept grasps at ``share`` of the cost (what a robot waiting on ``cograsp infer`` wants;
    datasets keep every score, for the tables that rank all candidates).
    """
    if aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}")
    if score_all or eligible is None:
        ps = score_pairs(model, object_points, robot_gripper_points, hand_points, batch=batch)
    else:
        rows = np.flatnonzero(eligible)
        ps = np.full((len(eligible), len(hand_points)), np.nan, np.float32)
        ps[rows] = score_pairs(model, object_points, np.asarray(robot_gripper_points)[rows], hand_points,
                               batch=batch)
    scores = aggregate_scores(ps, aggregate)
    return Selection(gated_top(scores, top, eligible), scores, ps, aggregate)


# ---------------------------------------------------------------------------------------------
# Refinement
# ---------------------------------------------------------------------------------------------
def axis_angle_matrix(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors ``w`` (..., 3) radians (Rodrigues),
    differentiable at 0 (second-order series below 1e-4 rad)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]  # (...,1,1)
    theta = theta2.clamp_min(1e-16).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-16))
    zero = torch.zeros_like(w[..., 0])
    K = torch.stack([
        torch.stack([zero, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], zero, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], zero], -1),
    ], -2)  # fmt: skip
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def posed_points_torch(poses: torch.Tensor, local_points: torch.Tensor) -> torch.Tensor:
    """(P, n, 3) points in the poses' frame: ``R @ x + T`` of gripper-frame ``local_points``
    (P, n, 3) by ``poses`` (P, 4, 4) ``frame_from_gripper``; differentiable in both."""
    return torch.einsum("pij,pnj->pni", poses[:, :3, :3], local_points) + poses[:, None, :3, 3]


@dataclass(frozen=True)
class Refinement:
    """Refined grasps (P rows, in the order given).

    poses : (P, 4, 4) float64 object_from_gripper, refined where ``accepted`` else the input
    scores_before, scores_after : (P,) float32 aggregated ĉ at the input / returned pose
    accepted : (P,) bool, the refined pose raised ĉ and passed the collision check
    """

    poses: np.ndarray
    scores_before: np.ndarray
    scores_after: np.ndarray
    accepted: np.ndarray


CollisionCheck = Callable[[np.ndarray, np.ndarray], np.ndarray]


def refine(
    model: torch.nn.Module,
    object_points,
    hand_points,
    poses,
    openings,
    gripper,
    *,
    steps: int = 20,
    lr: float = 2e-3,
    aggregate: str = "mean",
    n_gripper_points: int = 256,
    max_translation: float = 0.02,
    max_rotation: float = 0.2,
    collision_free: CollisionCheck | None = None,
) -> Refinement:
    """Gradient ascent of the aggregated ĉ on each grasp's pose.

    object_points (Pc, 3), hand_points (N, Ph, 3): float, object frame, metres
    poses : (P, 4, 4) float object_from_gripper (rotation columns ``b, a x b, a``)
    openings : (P,) float, metres
    gripper : a :class:`cograsp.datagen.gripper.Gripper` (its ``points(openings, n)`` gives
        the gripper-frame ``PC^g``, held fixed while the pose moves)
    steps, lr : Adam steps on the offset ``(t, w)`` (metres, radians), ``pose @ [exp(w), t]``
        in the gripper frame; ``t`` is clamped to ``max_translation`` (m) and ``w`` to
        ``max_rotation`` (rad) in norm after every step
    aggregate : "mean" or "min" over the hands (``min`` ascends the worst hand's score)
    collision_free : ``fn(poses (P, 4, 4), openings (P,)) -> (P,) bool``; the select stage
        passes its voxel-SDF gripper/object/table check. None accepts every pose.

    A refined pose is kept where its score is higher than the input's and the check passes.
    """
    if aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}")
    if steps < 0:
        raise ConfigError(f"steps must be >= 0, got {steps}")
    dev = _model_device(model)
    poses64 = np.asarray(poses, np.float64)
    openings = np.asarray(openings, np.float64).reshape(-1)
    if poses64.ndim != 3 or poses64.shape[1:] != (4, 4) or len(openings) != len(poses64):
        raise DataError(f"poses (P, 4, 4) and openings (P,) expected, got {poses64.shape} and "
                        f"{openings.shape}")  # fmt: skip
    C = _as_tensor(object_points, "object_points", 2, dev)
    H = _as_tensor(hand_points, "hand_points", 3, dev)
    P, N = len(poses64), H.shape[0]
    local = torch.as_tensor(gripper.points(openings, n_gripper_points), dtype=torch.float32,
                            device=dev)  # fmt: skip
    base = torch.as_tensor(poses64, dtype=torch.float32, device=dev)
    t = torch.zeros(P, 3, device=dev, requires_grad=True)
    w = torch.zeros(P, 3, device=dev, requires_grad=True)
    opt = torch.optim.Adam([t, w], lr=lr)
    was_training = model.training
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)

    def score(tt: torch.Tensor, ww: torch.Tensor) -> torch.Tensor:
        delta = torch.zeros(P, 4, 4, device=dev)
        delta[:, :3, :3] = axis_angle_matrix(ww)
        delta[:, :3, 3] = tt
        delta[:, 3, 3] = 1.0
        g = posed_points_torch(base @ delta, local)  # (P, Pg, 3)
        z = model(g.repeat_interleave(N, 0), H.repeat(P, 1, 1), C[None].expand(P * N, -1, -1))
        s = torch.sigmoid(z).view(P, N)
        return s.mean(1) if aggregate == "mean" else s.amin(1)

    try:
        with torch.no_grad():
            before = score(t, w)
        for _ in range(steps):
            opt.zero_grad()
            (-score(t, w).sum()).backward()
            opt.step()
            with torch.no_grad():
                t.mul_((max_translation / t.norm(dim=1, keepdim=True).clamp_min(1e-12))
                       .clamp(max=1.0))  # fmt: skip
                w.mul_((max_rotation / w.norm(dim=1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0))
        with torch.no_grad():
            after = score(t, w)
            delta = np.tile(np.eye(4), (P, 1, 1))
            delta[:, :3, :3] = axis_angle_matrix(w.double()).cpu().numpy()
            delta[:, :3, 3] = t.double().cpu().numpy()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
        model.train(was_training)
    new_poses = poses64 @ delta
    better = (after > before).cpu().numpy()
    ok = (
        np.ones(P, bool)
        if collision_free is None
        else np.asarray(collision_free(new_poses, openings), bool).reshape(P)
    )
    accepted = better & ok
    out = np.where(accepted[:, None, None], new_poses, poses64)
    s_after = np.where(accepted, after.cpu().numpy(), before.cpu().numpy()).astype(np.float32)
    return Refinement(out, before.cpu().numpy().astype(np.float32), s_after, accepted)
