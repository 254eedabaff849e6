"""Shape completion: the completed cloud PC^c of an object from one partial view.

Four methods, all returning ``n`` points with outward unit normals in the object frame (the
layout of ``completion.h5``, so every downstream stage reads them unchanged):

* ``oracle`` -- sampled on the object's mesh (:func:`cograsp.datagen.views.oracle_completion`);
  an upper bound, not a perception method.
* ``partial`` -- the view's own points, as the camera saw them (resampled to ``n``).
* ``symmetry`` -- the view plus its mirror image across a vertical plane
  (:func:`mirror_completion`), a classic heuristic baseline.
* ``learned`` -- :class:`CompletionNet`, a small PCN-style network (PointNet encoder, coarse
  fully-connected decoder, folding refinement) trained on rendered partial views
  (:mod:`cograsp.training.completion`).

**The view frame.** A method sees only what a robot would know: the partial points and the
camera pose over the table. Points are expressed in the *view frame*: origin at the world
origin, ``z`` world up (gravity, known from the table), ``x`` the horizontal part of the
camera's optical axis (away from the camera), ``y = z x x``. The net therefore never sees the
object's own (canonical) frame; its output is mapped back to the object frame with the
object's pose only to write the file.

**Normalisation** (as PoinTr/PCN do it): centre = mean of the partial points, constant scale
:data:`SCALE_M` (metres per unit), ``p_norm = (p - centre) / SCALE_M``. The scale is fixed, not
fitted per cloud, so the net sees true sizes.

**Normals** of ``partial``/``symmetry``/``learned`` clouds are estimated
(:func:`estimate_normals`): the smallest principal axis of each point's ``k`` nearest
neighbours, flipped to point towards the camera (``partial``: every point was seen, so its
outward side faces the camera) or away from the cloud's centroid (completed clouds), and those
of points the camera saw to face it (:func:`face_camera`). With ``seen_normals`` the points on
the seen surface take the view's own normals instead (:func:`view_normals`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cograsp.errors import ConfigError, DataError

METHODS = ("oracle", "partial", "symmetry", "learned")
SEEN_NORMAL_METHODS = ("symmetry", "learned")  # completed clouds: their seen points' normals are fixed
SCALE_M = 0.1  # constant normalisation scale: metres per normalised unit
NORMAL_K = 16  # neighbours of a PCA normal
SEEN_DISTANCE_M = 0.003  # a completed point this close to a view point lies on the seen surface
F_THRESHOLD_M = 0.01  # F-score distance threshold (1 cm)


# -- frames and normalisation ----------------------------------------------------------------

def world_from_view(world_from_camera: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the view frame (module docstring) of a camera ``world_from_camera``.

    The horizontal part of the optical axis (camera z) gives view x; a camera looking straight
    down falls back to its image-up direction (-camera y) projected on the table.
    """
    r = np.asarray(world_from_camera, np.float64)[:3, :3]
    up = np.array([0.0, 0.0, 1.0])
    for d in (r[:, 2], -r[:, 1]):
        x = d - up * (d @ up)
        if np.linalg.norm(x) > 1e-6:
            break
    x = x / np.linalg.norm(x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2] = x, np.cross(up, x), up
    return out


def normalise(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(points - centre) / SCALE_M`` and the centre (mean of ``points``).

    points : (n, 3) float, metres, any frame. Returns (n, 3) float32 and (3,) float64.
    """
    centre = np.asarray(points, np.float64).mean(axis=0)
    return ((points - centre) / SCALE_M).astype(np.float32), centre


def denormalise(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalise`: (n, 3) normalised units -> metres in the original frame."""
    return np.asarray(points, np.float64) * SCALE_M + centre


def transform(a_from_b: np.ndarray, points_in_b: np.ndarray) -> np.ndarray:
    """Points (n, 3) in frame b -> frame a, float64."""
    p = np.asarray(points_in_b, np.float64)
    return p @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def check_partial(points: np.ndarray, object_id: str, what: str = "partial cloud") -> np.ndarray:
    """The partial cloud as (n, 3) float64, or a :class:`DataError` naming the object."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise DataError(f"{object_id}: {what} has shape {p.shape}, expected (n, 3)")
    if len(p) == 0:
        raise DataError(f"{object_id}: {what} is empty (the object is not visible in that view); "
                        "complete from another view (complete.view) or use --method oracle")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise DataError(f"{object_id}: {what} has {int(bad.sum())} of {len(p)} points with NaN or "
                        "infinite coordinates")
    return p


def thin(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` evenly spread rows of ``points`` (p, 3): farthest-point sampling over a random
    subset of at most ``4 n`` of them (FPS costs O(p n); a 640 x 480 view of a box has ~20k
    points), or :func:`resample` when there are fewer than ``n``. FPS runs in the ``fpsample``
    package (bucket FPS, the train extra) when it is installed -- 2 ms against 0.3 s for the
    NumPy loop on 4096 -> 1024 points -- else in that loop; both start from a point drawn from
    ``rng``."""
    from cograsp.datagen.views import _farthest_point_indices

    if len(points) < n:
        return resample(points, n, rng)
    p = np.asarray(points)
    if len(p) > 4 * n:
        p = p[rng.choice(len(p), size=4 * n, replace=False)]
    try:
        import fpsample
    except ImportError:
        return p[_farthest_point_indices(p, n, rng)]
    start = int(rng.integers(len(p)))
    idx = fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(p, np.float64), n, h=5, start_idx=start)
    return p[np.asarray(idx, np.int64)]


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points`` (n_in, 3): a random subset, or with repetition when fewer."""
    idx = rng.choice(len(points), size=n, replace=len(points) < n)
    return np.asarray(points)[idx]


# -- heuristics ------------------------------------------------------------------------------

def mirror_completion(points_in_view: np.ndarray) -> np.ndarray:
    """The partial cloud plus its reflection across a vertical plane (the symmetry baseline).

    points_in_view : (n, 3) metres, view frame. The plane is vertical (objects stand on the
    table), faces the camera (normal = view x, the horizontal viewing direction) and passes
    through the centroid of the partial points; reflecting the seen front onto the hidden back
    is the standard mirror heuristic for a single view. Returns (2n, 3) float64.
    """
    p = np.asarray(points_in_view, np.float64)
    mirrored = p.copy()
    mirrored[:, 0] = 2.0 * p[:, 0].mean() - p[:, 0]
    return np.concatenate([p, mirrored])


def estimate_normals(points: np.ndarray, k: int = NORMAL_K, *, toward: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (n, 3) float64 of a cloud (n, 3) by PCA over the ``k`` nearest neighbours.

    Orientation: towards the point ``toward`` (e.g. the camera centre) when given, else away
    from the cloud's centroid (outward for a closed, roughly star-shaped surface).
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    k = max(1, min(k, len(p)))
    _, nn_idx = cKDTree(p).query(p, k=k)
    nbrs = p[np.asarray(nn_idx).reshape(len(p), k)]
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    # eigh sorts eigenvalues ascending: column 0 is the smallest principal axis
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    ref = (np.asarray(toward, np.float64) - p) if toward is not None else (p - p.mean(axis=0))
    flip = np.einsum("ni,ni->n", normals, ref) < 0
    normals[flip] *= -1
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def face_camera(points: np.ndarray, normals: np.ndarray, seen: np.ndarray, camera: np.ndarray,
                within: float = SEEN_DISTANCE_M) -> np.ndarray:
    """``normals`` (n, 3) with those of the ``points`` (n, 3) lying within ``within`` metres of
    a ``seen`` point (the view's own, (p, 3)) flipped to face ``camera`` (3,): a surface the
    camera saw has its outward side towards the camera. This fixes the orientation where the
    centroid rule fails, e.g. the inside of a mug seen from above (its normals point into the
    cavity, towards the centroid)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    out = np.array(normals, np.float64)
    d, _ = cKDTree(np.asarray(seen, np.float64)).query(p)
    flip = (d <= within) & (np.einsum("ni,ni->n", out, np.asarray(camera, np.float64) - p) < 0)
    out[flip] *= -1
    return out


def normals_kind(method: str, seen_normals: bool) -> str:
    """The ``normals`` attribute of a PC^c by ``method`` (docs/schema.md): mesh | pca | pca+view."""
    if method == "oracle":
        return "mesh"
    return "pca+view" if seen_normals and method in SEEN_NORMAL_METHODS else "pca"


def view_normals(points: np.ndarray, normals: np.ndarray, seen: np.ndarray, camera: np.ndarray,
                 within: float = SEEN_DISTANCE_M, k: int = NORMAL_K) -> np.ndarray:
    """``normals`` (n, 3) with those of the ``points`` (n, 3) lying within ``within`` metres of
    a ``seen`` point (the view's own, (p, 3)) replaced by the view's normal at the nearest seen
    point: PCA over the view's points alone, facing ``camera`` (3,). A completed cloud mixes the
    camera's points with the net's, a few millimetres off the surface, so a normal fitted to the
    mix is blurred where the camera measured the surface best."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    s = np.asarray(seen, np.float64)
    out = np.array(normals, np.float64)
    d, j = cKDTree(s).query(p)
    on = d <= within
    if on.any():
        out[on] = estimate_normals(s, k, toward=camera)[j[on]]
    return out


# -- metrics ---------------------------------------------------------------------------------

def chamfer_l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chamfer-L1 per cloud pair: ``(mean_a min_b |a-b| + mean_b min_a |a-b|) / 2``.

    a : (B, N, 3), b : (B, M, 3) float, same units; returns (B,) in those units. Euclidean
    (not squared) distances, as PCN/PoinTr's CD-L1. The nearest neighbours are found without
    gradients by KD-trees (no N x M matrix: on 2 CPU cores a batched distance matrix and its
    argmin cost several times more); the distances are then recomputed from the gathered
    pairs, so the backward pass costs O(N + M). The gradient is the same as through the full
    matrix (the min is piecewise the chosen pair's distance).
    """
    ia, ib = _nearest_indices(a.detach(), b.detach())
    nb = torch.gather(b, 1, ia.unsqueeze(-1).expand(-1, -1, 3))
    na = torch.gather(a, 1, ib.unsqueeze(-1).expand(-1, -1, 3))
    return 0.5 * ((a - nb).norm(dim=2).mean(dim=1) + (b - na).norm(dim=2).mean(dim=1))


def _nearest_indices(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) index of the nearest b of every a, and (B, M) of the nearest a of every b."""
    from scipy.spatial import cKDTree

    an, bn = a.double().numpy(), b.double().numpy()
    ia = np.stack([cKDTree(y).query(x)[1] for x, y in zip(an, bn, strict=True)])
    ib = np.stack([cKDTree(x).query(y)[1] for x, y in zip(an, bn, strict=True)])
    return torch.from_numpy(ia.astype(np.int64)), torch.from_numpy(ib.astype(np.int64))


def chamfer_l1_ref(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Slow reference of :func:`chamfer_l1`: loops over clouds and points in float64."""
    out = []
    for x, y in zip(a.double().numpy(), b.double().numpy(), strict=True):
        ab = [min(np.sqrt(((p - q) ** 2).sum()) for q in y) for p in x]
        ba = [min(np.sqrt(((q - p) ** 2).sum()) for p in x) for q in y]
        out.append(0.5 * (np.mean(ab) + np.mean(ba)))
    return torch.tensor(out, dtype=a.dtype)


@dataclass(frozen=True)
class CompletionScore:
    chamfer_l1_mm: float  # (precision side + recall side) / 2, millimetres
    f_score: float  # at threshold
    precision: float  # share of predicted points within threshold of the surface
    recall: float  # share of surface samples within threshold of a predicted point


def completion_metrics(pred: np.ndarray, truth: np.ndarray,
                       threshold: float = F_THRESHOLD_M) -> CompletionScore:
    """Chamfer-L1 (mm) and F-score@threshold of a cloud ``pred`` (n, 3) against a dense sample
    ``truth`` (m, 3) of the true surface, both metres, same frame (KD-trees)."""
    from scipy.spatial import cKDTree

    d_pt = cKDTree(truth).query(pred)[0]  # each predicted point to the surface
    d_tp = cKDTree(pred).query(truth)[0]  # each surface sample to the prediction
    return _score(d_pt, d_tp, threshold)


def completion_metrics_ref(pred: np.ndarray, truth: np.ndarray,
                           threshold: float = F_THRESHOLD_M) -> CompletionScore:
    """Slow reference of :func:`completion_metrics`: the full distance matrix."""
    d = np.linalg.norm(np.asarray(pred, np.float64)[:, None] - np.asarray(truth, np.float64)[None], axis=2)
    return _score(d.min(axis=1), d.min(axis=0), threshold)


def _score(d_pt: np.ndarray, d_tp: np.ndarray, threshold: float) -> CompletionScore:
    precision = float((d_pt < threshold).mean())
    recall = float((d_tp < threshold).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return CompletionScore(500.0 * (float(d_pt.mean()) + float(d_tp.mean())), f, precision, recall)


# -- the network -----------------------------------------------------------------------------

def _mlp1d(sizes: tuple[int, ...], last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Conv1d(a, b, 1))
        if last_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class CompletionNet(nn.Module):
    """PCN-style completion: (B, N, 3) normalised partial -> coarse (B, C, 3), fine (B, C*F, 3).

    Encoder: a shared MLP, max-pool, the pooled feature appended to every point, a second
    shared MLP and max-pool (PCN's two-stage PointNet) -> a global feature. Coarse decoder: an
    MLP from the global feature to ``n_coarse`` points. Fine decoder: each coarse point is
    folded into ``fold`` points by an MLP over (global feature, coarse point, 2-D grid offset),
    predicting offsets from the coarse point. Sized for 2 CPU cores: ~0.3 M parameters.
    """

    def __init__(self, n_coarse: int = 128, fold: int = 8, enc1: tuple[int, ...] = (32, 64),
                 enc2: tuple[int, ...] = (128, 256), coarse_hidden: tuple[int, ...] = (256, 256),
                 fold_hidden: tuple[int, ...] = (128, 64), grid_size: float = 0.05):
        super().__init__()
        self.kwargs: dict[str, Any] = {"n_coarse": n_coarse, "fold": fold, "enc1": list(enc1),
                                       "enc2": list(enc2), "coarse_hidden": list(coarse_hidden),
                                       "fold_hidden": list(fold_hidden), "grid_size": grid_size}
        self.n_coarse, self.fold = n_coarse, fold
        self.enc1 = _mlp1d((3, *enc1), last_relu=False)
        self.enc2 = _mlp1d((2 * enc1[-1], *enc2), last_relu=False)
        g = enc2[-1]
        sizes = (g, *coarse_hidden, 3 * n_coarse)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(nn.ReLU())
        self.coarse = nn.Sequential(*layers)
        # the folding MLP over (global feature, coarse point, grid offset); its first layer is a
        # sum of three projections, computed once per sample / coarse point / offset and
        # broadcast (the same function as one layer over the concatenation, F-fold cheaper)
        h = fold_hidden[0]
        self.fold_g = nn.Linear(g, h)
        self.fold_c = nn.Linear(3, h, bias=False)
        self.fold_grid = nn.Linear(2, h, bias=False)
        sizes = (h, *fold_hidden[1:], 3)
        layers = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.ReLU(), nn.Linear(a, b)]
        self.folding = nn.Sequential(*layers)
        # a near-square 2-D grid of `fold` offsets in [-grid_size, grid_size]^2
        rows = int(np.floor(np.sqrt(fold)))
        while fold % rows:
            rows -= 1
        u = torch.linspace(-grid_size, grid_size, rows)
        v = torch.linspace(-grid_size, grid_size, fold // rows)
        self.register_buffer("grid", torch.stack(torch.meshgrid(u, v, indexing="ij"), -1).reshape(-1, 2),
                             persistent=False)

    @property
    def n_output(self) -> int:
        return self.n_coarse * self.fold

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = points.shape[0]
        f = self.enc1(points.transpose(1, 2))  # (B, C1, N)
        g1 = f.max(dim=2, keepdim=True).values
        f = self.enc2(torch.cat([f, g1.expand_as(f)], dim=1))
        g = f.max(dim=2).values  # (B, G)
        coarse = self.coarse(g).view(b, self.n_coarse, 3)
        # every coarse point folded into `fold` points, each with its own grid offset
        hidden = (self.fold_g(g)[:, None, None, :] + self.fold_c(coarse)[:, :, None, :]
                  + self.fold_grid(self.grid)[None, None, :, :])  # (B, C, F, H)
        fine = coarse[:, :, None, :] + self.folding(hidden)
        fine = fine.reshape(b, self.n_coarse * self.fold, 3)
        return coarse, fine


def default_model_path() -> Path:
    """The completion checkpoint shipped in the package (cograsp.training/data)."""
    return Path(str(resources.files("cograsp.training").joinpath("data", "completion_net.pt")))


@dataclass(frozen=True)
class LoadedNet:
    net: CompletionNet
    n_input: int  # partial points fed to the net
    path: str
    sha256: str


def load_completion_net(path: str | Path | None = None) -> LoadedNet:
    """The checkpoint at ``path`` (empty/None: the shipped one), cached per process."""
    p = Path(path) if path else default_model_path()
    if not p.is_file():
        hint = ("; train one with `cograsp train-completion --out FILE` and pass it as complete.model"
                if path else "; the package was installed without its completion checkpoint")
        raise ConfigError(f"completion checkpoint {p} not found{hint}")
    return _load(str(p.resolve()), p.stat().st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _load(path: str, _mtime: int) -> LoadedNet:
    import hashlib

    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or "state_dict" not in blob or "net" not in blob:
        raise DataError(f"{path}: not a cograsp completion checkpoint (no state_dict/net)")
    net = CompletionNet(**blob["net"])
    net.load_state_dict(blob["state_dict"])
    net.eval()
    with open(path, "rb") as fh:
        sha = hashlib.sha256(fh.read()).hexdigest()
    return LoadedNet(net, int(blob["n_input"]), path, sha)


def learned_completion(net: LoadedNet, points_in_view: np.ndarray, n: int,
                       rng: np.random.Generator) -> np.ndarray:
    """``n`` completed points (n, 3) float64, view frame, metres, from a partial (p, 3).

    The partial is resampled to the net's input size and normalised; when ``n`` exceeds the
    net's output, the net runs on further resamplings of the partial and the union is thinned
    to ``n`` by farthest-point sampling (as it is when ``n`` is smaller).
    """
    rounds = int(np.ceil(n / net.net.n_output))
    batch, centres = [], []
    for _ in range(rounds):
        x, c = normalise(resample(points_in_view, net.n_input, rng))
        batch.append(x)
        centres.append(c)
    with torch.no_grad():
        fine = net.net(torch.from_numpy(np.stack(batch)))[1].numpy()
    out = np.concatenate([denormalise(f, c) for f, c in zip(fine, centres, strict=True)])
    return out if len(out) == n else thin(out, n, rng)


# -- one view to PC^c ------------------------------------------------------------------------

def complete_partial(method: str, points_in_object: np.ndarray, world_from_object: np.ndarray,
                     world_from_camera: np.ndarray, n: int, rng: np.random.Generator, *,
                     object_id: str, net: LoadedNet | None = None,
                     merge_view: bool = False,
                     seen_normals: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """PC^c of one partial view by ``method`` (partial | symmetry | learned).

    points_in_object : (p, 3) the view's points, object frame, metres; world_from_object,
    world_from_camera : (4, 4) the object's and the camera's poses. ``merge_view`` (learned):
    the net's points and the view's own (``n`` each) are pooled and thinned back to ``n`` by
    farthest-point sampling, so seen parts keep the camera's measurements (as PoinTr adds its
    input to its prediction). ``seen_normals`` (learned, symmetry): points on the seen surface
    take the view's own normals (:func:`view_normals`). Returns points and outward
    unit normals, (n, 3) float32 each, object frame.
    """
    p_obj = check_partial(points_in_object, object_id)
    view_from_world = np.linalg.inv(world_from_view(world_from_camera))
    view_from_object = view_from_world @ np.asarray(world_from_object, np.float64)
    p_view = transform(view_from_object, p_obj)
    camera_in_view = transform(view_from_world, np.asarray(world_from_camera)[:3, 3][None])[0]
    if method == "partial":
        pts = thin(p_view, n, rng)
        normals = estimate_normals(pts, toward=camera_in_view)
    elif method == "symmetry":
        pts = thin(mirror_completion(p_view), n, rng)
    elif method == "learned":
        if net is None:
            raise ConfigError("the learned completion needs a checkpoint (net=...)")
        pts = learned_completion(net, p_view, n, rng)
        if merge_view:
            pts = thin(np.concatenate([pts, thin(p_view, n, rng)]), n, rng)
    else:
        raise ConfigError(f"unknown completion method {method!r} (known: {', '.join(METHODS)})")
    if method in SEEN_NORMAL_METHODS:  # the seen surface's normals face the camera, or are the view's
        seen_fix = view_normals if seen_normals else face_camera
        normals = seen_fix(pts, estimate_normals(pts), p_view, camera_in_view)
    object_from_view = np.linalg.inv(view_from_object)
    pts_obj = transform(object_from_view, pts)
    normals_obj = normals @ object_from_view[:3, :3].T
    return pts_obj.astype(np.float32), normals_obj.astype(np.float32)
