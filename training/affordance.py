"""Where people hold an object: a per-point human-grasp region predictor over the object cloud.

CoGrasp is human-aware only as far as it knows where a person will hold the object; the paper
predicts human grasps from the object cloud alone. This module predicts, for every point of an
object's surface cloud (a completed cloud PC^c or points sampled on a mesh), the probability
that it lies in the human grasp region, with no annotation of that object.

**Input.** ``points`` (N, 3) and outward ``normals`` (N, 3), object frame, metres, evenly
spread on the surface (``n_points`` = 1024 by default).

**Canonical frame** (:func:`canonical_frame`). The object's principal axes (eigenvectors of the
points' covariance, decreasing variance) with each axis sign set so that the third moment along
it is positive (the long tail of the object points along +x), z = x × y. Points are centred on
their centroid and divided by their largest distance from it (the object radius ``scale``), so
the object fits in the unit ball. The radius itself (in decimetres) is a per-point input feature:
a 2 cm handle and a 2 cm-thick body look alike once normalised. The canonical frame is
translation-, rotation- and scale-invariant except where two axes have nearly equal variance
or a third moment is near zero; training therefore augments with the four proper sign flips of
the axes and small rotations, and prediction averages the four flips (test-time augmentation),
so a flipped sign does not change the answer. Training also stretches each axis by up to
±22 % and jitters the points by 1 mm, so proportions unlike the procedural families' still
look familiar.

**Net** (:class:`RegionNet`): a segmentation PointNet++ (single-scale grouping, Qi et al. 2017):
SA1 256 centres / 16 neighbours / r 0.2 / MLP 32-32-64, SA2 64 / 32 / r 0.45 / 64-64-128, a
global set abstraction 128-256, then feature propagation back to the points by inverse-distance
interpolation over 3 neighbours (:func:`cograsp.training.ops.interpolate_knn`) with skip
features (MLPs 256-128, 128-64, 64-64) and a per-point logit. Per-point features in: the normal
in the canonical frame and the radius. No normalisation layers or dropout, as in the pruning
net (:mod:`.pointnet`): a cloud's output never depends on its batch.

**Training data** (:func:`procedural_samples`): instances of the built-in procedural families
whose part labels mark a human grasp region (mug handle, tool and cutlery handles, scissor rings,
bottle body, banana body, drill handle), generated from seeds that the embedded default set
(seed 0) never uses, and optionally annotated YCB scans; a point's label is its face's region
bit. Families without a region (bowl, can, box: "anywhere") are not used: "anywhere" is not
"nowhere". Checkpoints record the objects they trained and validated on, and the decision
threshold chosen on the validation objects.

**Region on the mesh** (:func:`face_probabilities`): each face of the object mesh takes the
probability of the cloud point nearest its centroid; the predicted region is the faces at or
above the threshold (none when that is under :data:`MIN_REGION_SHARE` of the area).

Train the shipped predictor with ``cograsp regions train`` (docs/human_grasp_prediction.md).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cograsp.errors import ConfigError, DataError
from cograsp.training.ops import interpolate_knn
from cograsp.training.pointnet import SetAbstraction, _mlp

__all__ = [
    "region_families",
    "RegionModel",
    "RegionNet",
    "RegionNetSettings",
    "RegionSample",
    "RegionTrainSettings",
    "camera_train_val",
    "canonical_frame",
    "completed_samples",
    "face_probabilities",
    "load_region_model",
    "mesh_sample",
    "predict_points",
    "predict_region",
    "procedural_samples",
    "procedural_train_val",
    "region_metrics",
    "sample_surface",
    "shipped_model_path",
    "shipped_name",
    "train_region_net",
]

# Tolerances and fixed choices, in one place.
MIN_SCALE = 1e-6  # m; floor of the object radius
SCALE_UNIT = 0.1  # m; the radius feature is in decimetres
MIN_REGION_SHARE = 0.02  # a predicted region under this share of the area is "no region"
TRAIN_SEED_START = 1000  # procedural training seeds start here (the default set is seed 0)
VAL_SEED_START = 50_000  # validation seeds: disjoint from training seeds by construction
# completion-fed clouds (:func:`completed_samples`) come from instances no completion net of
# ``cograsp train-completion`` trains, validates or tests on (its seeds start at 1000, 4000, 7000)
COMPLETED_SEED_START = 20_000
COMPLETED_VAL_SEED_START = 60_000
LABEL_SURFACE_SAMPLES = 20_000  # a completed point takes the label of the nearest of these mesh samples
CAMERA_VIEWS = 4  # completion-fed data: views of each object alone on the table ...
CAMERA_SCENE_VIEWS = 3  # ... and views of each cluttered scene
AUG_MAX_ANGLE = math.radians(10.0)  # training augmentation: random rotation up to this angle
AUG_LOG_STRETCH = 0.2  # ... a stretch of each axis by a factor in [e^-0.2, e^0.2] (0.82-1.22)
AUG_JITTER_M = 0.001  # ... and Gaussian jitter of the points, metres
# The four proper sign flips of the canonical axes (det +1): prediction averages over them.
FLIPS = np.array([[1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1]], np.float32)


SHIPPED = "region_net.pt"  # the shipped predictor: mesh clouds of procedural instances
# completion methods whose camera frames `cograsp infer` reads with a shipped predictor of their
# own, trained on clouds that method makes as well as on mesh clouds: a learned completion of a
# camera's view is not a mesh sample. (A run's human-region stage loads SHIPPED for every
# method: the perception-fed run tables of docs/perception.md were measured so.)
SHIPPED_FOR = {"learned": "region_net_camera.pt"}


def shipped_name(completion: str = "oracle") -> str:
    """The file name in ``cograsp/training/data`` of the shipped predictor for a camera frame
    completed by ``completion``: :data:`SHIPPED_FOR`, else :data:`SHIPPED`."""
    return SHIPPED_FOR.get(completion, SHIPPED)


def shipped_model_path(completion: str = "oracle") -> Path:
    """The predictor checkpoint shipped in the package for clouds completed by ``completion``
    (:func:`shipped_name`; the default, :data:`SHIPPED`)."""
    return Path(str(resources.files("cograsp.training").joinpath("data", shipped_name(completion))))


# -- geometry ----------------------------------------------------------------------------------


def _check_cloud(points: np.ndarray, normals: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise DataError(f"{where}: points must have shape (N, 3) with N >= 4, got {p.shape}")
    if n.shape != p.shape:
        raise DataError(f"{where}: normals have shape {n.shape}, points {p.shape}")
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise DataError(f"{where}: points or normals contain NaN or inf")
    return p, n


def canonical_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """``(object_from_canonical (4, 4), scale)`` of a surface cloud (module docstring).

    points : (N, 3) float, metres. ``scale`` is the largest distance of a point from the
    centroid, metres (at least :data:`MIN_SCALE`). det of the rotation is +1.
    """
    p = np.asarray(points, np.float64)
    centre = p.mean(0)
    d = p - centre
    eigval, eigvec = np.linalg.eigh(d.T @ d / len(p))
    axes = eigvec[:, np.argsort(eigval)[::-1]]
    for k in (0, 1):  # the long tail along +axis
        if ((d @ axes[:, k]) ** 3).mean() < 0:
            axes[:, k] = -axes[:, k]
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    object_from_canonical = np.eye(4)
    object_from_canonical[:3, :3] = axes
    object_from_canonical[:3, 3] = centre
    scale = max(float(np.linalg.norm(d, axis=1).max()), MIN_SCALE)
    return object_from_canonical, scale


def _net_input(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 7) float32: canonical unit-ball coordinates, canonical normal, radius in dm."""
    object_from_canonical, scale = canonical_frame(points)
    rot, centre = object_from_canonical[:3, :3], object_from_canonical[:3, 3]
    xyz = (points - centre) @ rot / scale
    nrm = normals @ rot
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    radius = np.full((len(points), 1), scale / SCALE_UNIT)
    return np.concatenate([xyz, nrm, radius], 1).astype(np.float32)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points uniformly by area on a mesh: (points (n, 3), outward face normals (n, 3),
    face index (n,) int64). vertices (V, 3) float, metres; faces (F, 3) int."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise DataError("mesh has no surface area to sample")
    face = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    fold = r1 + r2 > 1.0
    r1[fold], r2[fold] = 1.0 - r1[fold], 1.0 - r2[fold]
    t = tri[face]
    pts = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    nrm = cross[face] / np.maximum(np.linalg.norm(cross[face], axis=1, keepdims=True), 1e-30)
    return pts, nrm, face


# -- the net -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegionNetSettings:
    """Sizes of :class:`RegionNet` (radii in object radii, after normalisation)."""

    sa1_centres: int = 256
    sa1_k: int = 16
    sa1_radius: float = 0.2
    sa1_mlp: tuple[int, ...] = (32, 32, 64)
    sa2_centres: int = 64
    sa2_k: int = 32
    sa2_radius: float = 0.45
    sa2_mlp: tuple[int, ...] = (64, 64, 128)
    global_mlp: tuple[int, ...] = (128, 256)
    fp2_mlp: tuple[int, ...] = (256, 128)
    fp1_mlp: tuple[int, ...] = (128, 64)
    fp0_mlp: tuple[int, ...] = (64, 64)

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> RegionNetSettings:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


N_FEATURES = 4  # per-point input features besides xyz: canonical normal (3), radius (1)


class RegionNet(nn.Module):
    """Segmentation PointNet++: ``forward(x (B, N, 7))`` → per-point logits (B, N).

    ``x`` is :func:`_net_input`'s layout: xyz in the canonical unit ball, normal, radius (dm).
    Needs ``N >= max(sa1_centres, sa1_k)``.
    """

    def __init__(self, settings: RegionNetSettings | None = None, *,
                 generator: torch.Generator | None = None):
        super().__init__()
        s = settings or RegionNetSettings()
        self.settings = s
        self.sa1 = SetAbstraction(s.sa1_centres, s.sa1_k, s.sa1_radius, N_FEATURES, s.sa1_mlp)
        self.sa2 = SetAbstraction(s.sa2_centres, s.sa2_k, s.sa2_radius, s.sa1_mlp[-1], s.sa2_mlp)
        self.global_mlp = _mlp(s.global_mlp, s.sa2_mlp[-1] + 3)
        self.fp2 = _mlp(s.fp2_mlp, s.global_mlp[-1] + s.sa2_mlp[-1])
        self.fp1 = _mlp(s.fp1_mlp, s.fp2_mlp[-1] + s.sa1_mlp[-1])
        self.fp0 = _mlp(s.fp0_mlp, s.fp1_mlp[-1] + N_FEATURES + 3)
        self.out = nn.Linear(s.fp0_mlp[-1], 1)
        for m in self.modules():  # torch's default init, drawn from ``generator``
            if isinstance(m, nn.Linear):
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
                bound = 1.0 / math.sqrt(m.in_features)
                nn.init.uniform_(m.bias, -bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[2] != 3 + N_FEATURES:
            raise DataError(f"RegionNet input: expected (B, N, {3 + N_FEATURES}), got {tuple(x.shape)}")
        xyz, feat = x[..., :3].contiguous(), x[..., 3:]
        c1, f1 = self.sa1(xyz, feat)  # (B, S1, 3), (B, S1, C1)
        c2, f2 = self.sa2(c1, f1)
        g = self.global_mlp(torch.cat([c2, f2], -1)).amax(1, keepdim=True)  # (B, 1, Cg)
        h2 = self.fp2(torch.cat([g.expand(-1, c2.shape[1], -1), f2], -1))  # global → SA2 centres
        h1 = self.fp1(torch.cat([interpolate_knn(c1, c2, h2), f1], -1))  # SA2 → SA1 centres
        h0 = self.fp0(torch.cat([interpolate_knn(xyz, c1, h1), x], -1))  # SA1 → points
        return self.out(h0)[..., 0]

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


# -- data --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegionSample:
    """One object's labelled surface cloud: points (N, 3), normals (N, 3) float, metres,
    object frame; labels (N,) bool (in the human grasp region). ``source``: "mesh" (sampled
    on the mesh), or "view" / "scene" (a learned completion of a view of the object alone /
    in clutter, :func:`completed_samples`)."""

    object_id: str
    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    source: str = "mesh"


def region_families() -> tuple[str, ...]:
    """The built-in families whose parts mark a human grasp region."""
    from cograsp.datasets.procedural import FAMILIES

    return tuple(name for name, spec in FAMILIES.items() if spec.region_parts)


def procedural_samples(seeds: Sequence[int], n_points: int, rng: np.random.Generator,
                       families: Sequence[str] | None = None,
                       progress: Callable[[int, int], None] | None = None) -> list[RegionSample]:
    """Labelled clouds of built-in instances ``builtin/<family>-<seed>`` for every family in
    ``families`` (default :func:`REGION_FAMILIES`) and seed."""
    from cograsp.datasets.procedural import builtin_id, generate

    families = tuple(families or region_families())
    out, total = [], len(families) * len(seeds)
    for family in families:
        for seed in seeds:
            pm = generate(family, int(seed))
            pts, nrm, face = sample_surface(pm.vertices, pm.faces, n_points, rng)
            out.append(RegionSample(builtin_id(family, int(seed)), pts, nrm, pm.region_mask[face]))
            if progress is not None:
                progress(len(out), total)
    return out


def procedural_train_val(per_family: int, val_per_family: int, rng: np.random.Generator, n_points: int = 2048,
                         progress: Callable[[int, int], None] | None = None,
                         ) -> tuple[list[RegionSample], list[RegionSample]]:
    """The predictor's procedural training and validation clouds: ``per_family`` instances of
    every region family from seed ``TRAIN_SEED_START``, ``val_per_family`` from
    ``VAL_SEED_START`` (disjoint by construction; the embedded default set, seed 0, in neither)."""
    train = procedural_samples(range(TRAIN_SEED_START, TRAIN_SEED_START + per_family), n_points, rng,
                               progress=progress)
    val = procedural_samples(range(VAL_SEED_START, VAL_SEED_START + val_per_family), n_points, rng)
    return train, val


def mesh_sample(object_id: str, vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray,
                n_points: int, rng: np.random.Generator) -> RegionSample:
    """A labelled cloud of any mesh with a per-face region mask (e.g. an annotated YCB scan)."""
    pts, nrm, face = sample_surface(vertices, faces, n_points, rng)
    return RegionSample(object_id, pts, nrm, np.asarray(face_mask, bool)[face])


def label_cloud(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray,
                rng: np.random.Generator, n_surface: int = LABEL_SURFACE_SAMPLES) -> np.ndarray:
    """(N,) bool: each point's label is the region bit of the nearest of ``n_surface`` points
    sampled on the mesh (same frame). For clouds that only approximate the surface (a learned
    completion): a point off the surface takes the label of the part it stands for."""
    from scipy.spatial import cKDTree

    surf, _, face = sample_surface(vertices, faces, n_surface, rng)
    _, nearest = cKDTree(surf).query(np.asarray(points, np.float64))
    return np.asarray(face_mask, bool)[face[nearest]]


def completed_samples(run_dir: Path, ids: Sequence[str], n_points: int, rng: np.random.Generator, *,
                      completion_model: str | Path | None = None, merge_view: bool = True,
                      progress: Callable[[int, int], None] | None = None) -> list[RegionSample]:
    """Labelled **learned completions** of every rendered view of ``ids`` in the run folder
    ``run_dir`` (single-object views and cluttered scenes, as
    :func:`cograsp.training.completion.render_data` writes them): each view is completed as
    ``cograsp infer`` completes a camera frame (the completion net, ``merge_view`` as
    ``complete.merge_view``), in the object's frame, and labelled by :func:`label_cloud`
    against the object's mesh. The predictor then learns the cloud it will see from a camera,
    not only clean mesh samples. Sample ids are the object ids (a view never splits an object
    across training and validation)."""
    from cograsp.datagen.completion import complete_partial, load_completion_net
    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.store import read_file
    from cograsp.training.completion import collect_samples

    run = RunFolder(Path(run_dir))
    net = load_completion_net(completion_model or None)
    views = collect_samples(run.root, ids)
    records: dict[str, ObjectRecord] = {}
    out = []
    for i, v in enumerate(views):
        if v.object_id not in records:
            records[v.object_id] = ObjectRecord.from_arrays(*read_file(run.path(v.object_id, "object"), "object"))
        rec = records[v.object_id]
        pts, nrm = complete_partial("learned", v.points_in_object, v.world_from_object, v.world_from_camera,
                                    n_points, rng, object_id=v.object_id, net=net, merge_view=merge_view)
        labels = label_cloud(pts, rec.vertices, rec.faces, rec.region_mask, rng)
        out.append(RegionSample(v.object_id, pts.astype(np.float64), nrm.astype(np.float64), labels, v.source))
        if progress is not None:
            progress(i + 1, len(views))
    return out


def camera_train_val(work: Path, per_family: int, val_per_family: int, rng: np.random.Generator, *,
                     completion_model: str | Path | None = None, n_points: int = 2048, workers: int = 2,
                     reporter: Any = None, progress: Callable[[int, int], None] | None = None,
                     ) -> tuple[list[RegionSample], list[RegionSample]]:
    """Completion-fed training and validation clouds (:func:`completed_samples`) of
    ``per_family`` / ``val_per_family`` instances of every region family from
    :data:`COMPLETED_SEED_START` / :data:`COMPLETED_VAL_SEED_START`, rendered into ``work``
    with the render stage: :data:`CAMERA_VIEWS` views of each object alone, and half as many
    cluttered scenes of four as objects, :data:`CAMERA_SCENE_VIEWS` views each (the render
    stage's camera, noise and image size). Finished renders are kept: a rerun renders only
    what is missing."""
    from cograsp.datasets.procedural import builtin_id
    from cograsp.training.completion import DataSettings, render_data

    families = region_families()
    train_ids = [builtin_id(f, s) for f in families
                 for s in range(COMPLETED_SEED_START, COMPLETED_SEED_START + per_family)]
    val_ids = [builtin_id(f, s) for f in families
               for s in range(COMPLETED_VAL_SEED_START, COMPLETED_VAL_SEED_START + val_per_family)]
    ids = train_ids + val_ids
    data = DataSettings(n_views=CAMERA_VIEWS, scenes=max(1, len(ids) // 2), objects_per_scene=4,
                        scene_views=CAMERA_SCENE_VIEWS)
    render_data(Path(work) / "run", ids, data, catalog=Path(work) / "catalog", workers=workers, reporter=reporter)
    train = completed_samples(Path(work) / "run", train_ids, n_points, rng, completion_model=completion_model,
                              progress=progress)
    val = completed_samples(Path(work) / "run", val_ids, n_points, rng, completion_model=completion_model)
    return train, val


def _augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random proper sign flip of the canonical axes and a rotation up to AUG_MAX_ANGLE."""
    flip = FLIPS[rng.integers(len(FLIPS))]
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, AUG_MAX_ANGLE)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = (np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k) * flip[None, :]
    y = x.copy()
    y[:, :3] = x[:, :3] @ rot.T
    y[:, 3:6] = x[:, 3:6] @ rot.T
    return y.astype(np.float32)


# -- metrics -----------------------------------------------------------------------------------


def region_metrics(prob: np.ndarray, labels: np.ndarray, threshold: float,
                   weights: np.ndarray | None = None) -> dict[str, float]:
    """Per-point AUROC and IoU (predicted ``prob >= threshold`` vs ``labels``), optionally
    weighted (e.g. by face area). AUROC is NaN when the labels are all one class."""
    from cograsp.training.train import auroc

    prob, labels = np.asarray(prob, float), np.asarray(labels, bool)
    w = np.ones(len(prob)) if weights is None else np.asarray(weights, float)
    pred = prob >= threshold
    union = float(w[pred | labels].sum())
    iou = float(w[pred & labels].sum() / union) if union > 0 else float("nan")
    au = auroc(prob, labels) if 0 < labels.sum() < len(labels) else float("nan")
    if weights is not None and 0 < labels.sum() < len(labels):
        au = _weighted_auroc(prob, labels, w)
    return {"auroc": float(au), "iou": iou, "predicted_share": float(w[pred].sum() / w.sum()),
            "true_share": float(w[labels].sum() / w.sum())}


def _weighted_auroc(score: np.ndarray, labels: np.ndarray, w: np.ndarray) -> float:
    """AUROC with per-item weights: P(score_pos > score_neg) over weighted pairs, ties 1/2."""
    order = np.argsort(score, kind="stable")
    s, y, w = score[order], labels[order], w[order]
    # group equal scores; within a group a positive beats half the group's negatives
    _, start = np.unique(s, return_index=True)
    end = np.append(start[1:], len(s))
    neg_below = 0.0
    total = 0.0
    for a, b in zip(start, end, strict=True):
        wp, wn = w[a:b][y[a:b]].sum(), w[a:b][~y[a:b]].sum()
        total += wp * (neg_below + 0.5 * wn)
        neg_below += wn
    return float(min(1.0, total / (w[y].sum() * w[~y].sum())))  # rounding can pass 1 by 1e-16


# -- training ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegionTrainSettings:
    """How the predictor is trained (recorded in the checkpoint)."""

    epochs: int = 30
    batch: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    n_points: int = 1024  # points per cloud seen by the net
    seed: int = 0
    net: RegionNetSettings = field(default_factory=RegionNetSettings)


def _batches(samples: Sequence[RegionSample], n_points: int, batch: int, rng: np.random.Generator,
             augment: bool):
    order = rng.permutation(len(samples)) if augment else np.arange(len(samples))
    for start in range(0, len(order), batch):
        xs, ys = [], []
        for i in order[start:start + batch]:
            s = samples[i]
            pick = (rng.choice(len(s.points), n_points, replace=len(s.points) < n_points)
                    if augment or len(s.points) != n_points else np.arange(n_points))
            pts, nrm = s.points[pick], s.normals[pick]
            if augment:  # anisotropic stretch (normals by the inverse) and 1 mm jitter
                stretch = np.exp(rng.uniform(-AUG_LOG_STRETCH, AUG_LOG_STRETCH, 3))
                pts = pts * stretch + rng.normal(0, AUG_JITTER_M, pts.shape)
                nrm = nrm / stretch
            x = _net_input(pts, nrm)
            xs.append(_augment(x, rng) if augment else x)
            ys.append(s.labels[pick])
        yield torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys).astype(np.float32))


def _val_probs(model: RegionNet, samples: Sequence[RegionSample], n_points: int) -> list[np.ndarray]:
    return [predict_points(model, s.points, s.normals, n_points=n_points) for s in samples]


def _best_threshold(probs: list[np.ndarray], samples: Sequence[RegionSample]) -> float:
    """The threshold (0.05 steps) with the highest mean IoU over validation objects."""
    grid = np.round(np.arange(0.1, 0.91, 0.05), 2)
    scores = [np.nanmean([region_metrics(p, s.labels, t)["iou"] for p, s in zip(probs, samples, strict=True)])
              for t in grid]
    return float(grid[int(np.nanargmax(scores))])


def _mean_metrics(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """The mean of each metric over clouds (NaN-aware: a one-class cloud has no AUROC)."""
    with np.errstate(all="ignore"):
        return {k: float(np.nanmean([r[k] for r in rows])) if rows else float("nan") for k in
                ("auroc", "iou", "predicted_share", "true_share")}


def train_region_net(train: Sequence[RegionSample], val: Sequence[RegionSample], out: Path,
                     settings: RegionTrainSettings | None = None, *,
                     progress: Callable[[dict], None] | None = None,
                     data: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train :class:`RegionNet` on ``train`` and keep the epoch with the best mean validation
    AUROC; write ``out`` (a checkpoint) and ``out.with_suffix('.json')`` (recipe, objects,
    history, threshold, validation metrics, and ``data``: how the clouds were made). Returns
    that JSON document. Several clouds of one object (its views) share its ``object_id``.

    The validation objects choose the epoch and the threshold; they are never trained on.
    """
    s = settings or RegionTrainSettings()
    if not train or not val:
        raise DataError(f"region training needs training and validation objects, got {len(train)} and {len(val)}")
    overlap = {t.object_id for t in train} & {v.object_id for v in val}
    if overlap:
        raise DataError(f"objects both trained on and validated on: {', '.join(sorted(overlap))}")
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    model = RegionNet(s.net, generator=torch.Generator().manual_seed(s.seed))
    opt = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    steps = s.epochs * math.ceil(len(train) / s.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=s.lr, total_steps=steps)
    pos = float(np.mean([t.labels.mean() for t in train]))
    pos_weight = torch.tensor((1 - pos) / max(pos, 1e-6))  # balance the two classes
    history, best, best_state = [], -1.0, None
    t0 = time.perf_counter()
    for epoch in range(1, s.epochs + 1):
        model.train()
        losses = []
        for x, y in _batches(train, s.n_points, s.batch, rng, augment=True):
            loss = nn.functional.binary_cross_entropy_with_logits(model(x), y, pos_weight=pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        model.eval()
        probs = _val_probs(model, val, s.n_points)
        au = float(np.nanmean([region_metrics(p, v.labels, 0.5)["auroc"] for p, v in zip(probs, val, strict=True)]))
        row = {"epoch": epoch, "loss": float(np.mean(losses)), "val_auroc": au,
               "seconds": time.perf_counter() - t0}
        history.append(row)
        if au > best:
            best, best_state = au, {k: v.clone() for k, v in model.state_dict().items()}
        if progress is not None:
            progress(row)
    model.load_state_dict(best_state)
    model.eval()
    probs = _val_probs(model, val, s.n_points)
    threshold = _best_threshold(probs, val)
    scored = [(v, region_metrics(p, v.labels, threshold)) for p, v in zip(probs, val, strict=True)]
    per_val = {oid: _mean_metrics([m for v, m in scored if v.object_id == oid])
               for oid in sorted({v.object_id for v in val})}
    by_source = {src: _mean_metrics([m for v, m in scored if v.source == src])
                 for src in sorted({v.source for v in val})}
    doc = {
        "recipe": {**{k: v for k, v in asdict(s).items() if k != "net"}, "net": s.net.as_dict()},
        "data": data or {},
        "train_objects": sorted({t.object_id for t in train}),
        "val_objects": sorted(per_val),
        "threshold": threshold,
        "best_epoch": int(np.argmax([h["val_auroc"] for h in history]) + 1),
        "history": history,
        "val": per_val,
        "val_mean": {k: float(np.nanmean([m[k] for m in per_val.values()])) for k in ("auroc", "iou")},
        "val_by_source": by_source,
        "n_parameters": model.n_parameters(),
        "train_seconds": time.perf_counter() - t0,
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    torch.save({"format": "cograsp-region-net/1", "settings": s.net.as_dict(), "threshold": threshold,
                "n_points": s.n_points, "state_dict": model.state_dict(),
                "train_objects": doc["train_objects"], "val_objects": doc["val_objects"]}, tmp)
    tmp.replace(out)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return doc


# -- prediction --------------------------------------------------------------------------------


@dataclass
class RegionModel:
    """A loaded predictor: the net, its threshold, cloud size and the checkpoint's objects."""

    net: RegionNet
    threshold: float
    n_points: int
    path: Path
    train_objects: tuple[str, ...]
    val_objects: tuple[str, ...]


_LOADED: dict[tuple[str, float], RegionModel] = {}


def load_region_model(path: Path | str | None = None, *, completion: str = "oracle") -> RegionModel:
    """Load a predictor checkpoint, cached per process. None or "": the shipped one for clouds
    completed by ``completion`` (``complete.method``; :func:`shipped_name`)."""
    p = Path(path) if path else shipped_model_path(completion)
    if not p.is_file():
        raise DataError(f"{p}: no human-grasp region predictor here; train one with "
                        "`cograsp regions train` or set region.model")
    key = (str(p.resolve()), p.stat().st_mtime)
    if key not in _LOADED:
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for a corrupt or foreign file
            raise DataError(f"{p}: not a readable region predictor checkpoint: {exc}") from None
        if not isinstance(ck, dict) or ck.get("format") != "cograsp-region-net/1":
            raise DataError(f"{p}: not a cograsp region predictor checkpoint "
                            f"(format {ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
        net = RegionNet(RegionNetSettings.from_dict(ck["settings"]))
        net.load_state_dict(ck["state_dict"])
        net.eval()
        _LOADED[key] = RegionModel(net, float(ck["threshold"]), int(ck["n_points"]), p,
                                   tuple(ck["train_objects"]), tuple(ck["val_objects"]))
    return _LOADED[key]


def predict_points(net: RegionNet, points: np.ndarray, normals: np.ndarray, *,
                   n_points: int = 1024, rng: np.random.Generator | None = None) -> np.ndarray:
    """(N,) float probability per input point that a person holds the object there.

    points, normals : (N, 3) float, metres, any frame (module docstring). The net sees
    ``n_points`` of them (a seeded subset, or all repeated when fewer); every input point takes
    the prediction of the nearest one it saw. Averaged over the four axis flips.
    """
    from scipy.spatial import cKDTree

    p, n = _check_cloud(points, normals, "region prediction")
    rng = rng or np.random.default_rng(0)
    pick = (np.arange(len(p)) if len(p) == n_points
            else rng.choice(len(p), n_points, replace=len(p) < n_points))
    x = _net_input(p[pick], n[pick])
    batch = np.stack([np.concatenate([x[:, :3] * f, x[:, 3:6] * f, x[:, 6:]], 1) for f in FLIPS])
    with torch.no_grad():
        prob = torch.sigmoid(net(torch.from_numpy(batch))).mean(0).numpy()
    if len(p) == n_points:
        return prob.astype(np.float64)
    _, nearest = cKDTree(p[pick]).query(p)
    return prob[nearest].astype(np.float64)


def face_probabilities(points: np.ndarray, prob: np.ndarray, vertices: np.ndarray,
                       faces: np.ndarray) -> np.ndarray:
    """(F,) float: each face takes the probability of the cloud point nearest its centroid.

    points (N, 3), prob (N,), vertices (V, 3) in the same frame, metres; faces (F, 3) int."""
    from scipy.spatial import cKDTree

    centroids = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)].mean(1)
    _, nearest = cKDTree(np.asarray(points, np.float64)).query(centroids)
    return np.asarray(prob, np.float64)[nearest]


def predict_region(model: RegionModel, points: np.ndarray, normals: np.ndarray, vertices: np.ndarray,
                   faces: np.ndarray, *, threshold: float | None = None,
                   rng: np.random.Generator | None = None) -> dict[str, Any]:
    """The predicted human grasp region of one object.

    points, normals (N, 3): its surface cloud; vertices (V, 3), faces (F, 3): its mesh, same
    frame. Returns ``point_prob`` (N,), ``face_prob`` (F,), ``mask`` (F,) bool (empty when
    under :data:`MIN_REGION_SHARE` of the area), ``threshold``, ``share`` (area share of the
    thresholded faces, before that rule) and ``seconds``.
    """
    t0 = time.perf_counter()
    thr = model.threshold if threshold is None or threshold <= 0 else float(threshold)
    if not 0 < thr < 1:
        raise ConfigError(f"region threshold must be in (0, 1), got {thr}")
    point_prob = predict_points(model.net, points, normals, n_points=model.n_points, rng=rng)
    face_prob = face_probabilities(points, point_prob, vertices, faces)
    from cograsp.datasets.regions import face_areas

    area = face_areas(vertices, faces)
    mask = face_prob >= thr
    share = float(area[mask].sum() / max(area.sum(), 1e-30))
    if share < MIN_REGION_SHARE:
        mask = np.zeros(len(mask), bool)
    return {"point_prob": point_prob, "face_prob": face_prob, "mask": mask, "threshold": thr,
            "share": share, "seconds": time.perf_counter() - t0}
