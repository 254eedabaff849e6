"""Point-cloud operations of the pruning network: farthest-point sampling and grouping.

Every fast op here has a slow reference with the same signature (``*_ref``), held equal on
random input by ``tests/test_pointnet.py``:

* :func:`farthest_point_sample` -- batched torch FPS (the loop runs over the ``k`` samples, each
  step one vectorised update of all ``B`` clouds), or ``backend="fpsample"`` (the ``fpsample``
  package, CPU, one call per cloud); :func:`farthest_point_sample_ref` is a NumPy loop over
  clouds and samples that breaks ties by comparing coordinates explicitly.
* :func:`group_knn_radius` -- the ``k`` nearest points of every centre, those beyond the radius
  replaced by the nearest one (one batched distance matrix and a top-k);
  :func:`group_knn_radius_ref` loops over clouds and centres.
* :func:`interpolate_knn` -- feature propagation of a segmentation PointNet++: features of
  sparse points carried to dense ones by inverse-distance weights over the ``k`` nearest (one
  batched distance matrix); :func:`interpolate_knn_ref` loops over clouds and points in float64.

**Order-independent FPS.** A PointNet++ that samples from "point 0" gives a different set when
the input points are permuted. Here the start is the point farthest from the cloud's centroid,
and every tie (equal distances, exactly) goes to the lexicographically smallest ``(x, y, z)``.
The fast path gets that rule for free by first putting the points in lexicographic order (three
stable sorts) and then taking the first maximum; the centroid is summed in that order too, so
permuting the input gives bit-identical samples (duplicated points are interchangeable: their
coordinates are the same). The reference applies the tie rule by hand.
"""

from __future__ import annotations

import numpy as np
import torch

from cograsp.errors import ConfigError, DataError

FPS_BACKENDS = ("auto", "torch", "fpsample")


def _check_cloud(points: torch.Tensor, k: int, name: str = "points") -> None:
    if points.ndim != 3 or points.shape[2] != 3:
        raise DataError(f"{name}: expected shape (B, N, 3), got {tuple(points.shape)}")
    if not 1 <= k <= points.shape[1]:
        raise ConfigError(f"k={k} samples asked from clouds of {points.shape[1]} points")


def lexicographic_order(points: torch.Tensor) -> torch.Tensor:
    """(B, N) int64 permutation that sorts each cloud by ``x``, then ``y``, then ``z``.

    points : (B, N, 3) float, any frame. Three stable sorts, least significant key first.
    """
    order = torch.argsort(points[..., 2], dim=1, stable=True)
    for axis in (1, 0):
        key = torch.gather(points[..., axis], 1, order)
        order = torch.gather(order, 1, torch.argsort(key, dim=1, stable=True))
    return order


def _have_fpsample() -> bool:
    try:
        import fpsample  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(backend: str, device: torch.device) -> str:
    """The FPS backend ``backend`` means on ``device``: "auto" is "fpsample" for CPU tensors when
    the package is installed (about 4x faster there), else "torch"."""
    if backend not in FPS_BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(FPS_BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "fpsample" if device.type == "cpu" and _have_fpsample() else "torch"
    return backend


def farthest_point_sample(points: torch.Tensor, k: int, *, backend: str = "auto") -> torch.Tensor:
    """Indices of ``k`` farthest-point samples of each cloud, order-independent start.

    points : (B, N, 3) float32/float64, any frame (one unit for all coordinates)
    k : samples per cloud, ``1 <= k <= N``
    backend : "torch" (batched, any device), "fpsample" (CPU, the fpsample package's exact
        ``fps_sampling``, one call per cloud, same start and tie rule) or "auto" (see
        :func:`resolve_backend`)

    Returns (B, k) int64 indices into ``points``, in sampling order: the first is the point
    farthest from the centroid (ties: smallest ``(x, y, z)``), each next one the point whose
    distance to the chosen set is largest (same tie rule). No gradient flows through indices.
    """
    _check_cloud(points, k)
    backend = resolve_backend(backend, points.device)
    with torch.no_grad():
        order = lexicographic_order(points)  # canonical order: ties go to the first
        pts = torch.gather(points, 1, order[..., None].expand(-1, -1, 3))
        B, N, _ = pts.shape
        centroid = pts.mean(1, keepdim=True)
        start = ((pts - centroid) ** 2).sum(-1).argmax(1)  # (B,) first maximum
        if backend == "fpsample":
            out = _fps_fpsample(pts, k, start)
        else:
            out = _fps_torch(pts, k, start)
        return torch.gather(order, 1, out)


def _fps_torch(pts: torch.Tensor, k: int, start: torch.Tensor) -> torch.Tensor:
    """FPS of (B, N, 3) clouds from ``start`` (B,): ``k`` vectorised steps over the batch.

    Coordinates are kept as three (B, N) planes and every step updates the running nearest
    squared distance in place: on CPU this is ~10x faster than broadcasting (B, N, 3) tensors.
    Each distance is ``dx^2 + dy^2 + dz^2`` summed in that order, as the reference does.
    """
    B, N, _ = pts.shape
    X, Y, Z = pts.permute(2, 0, 1).contiguous()  # three (B, N) planes
    nearest = torch.full((B, N), float("inf"), dtype=pts.dtype, device=pts.device)
    d = torch.empty_like(nearest)
    tmp = torch.empty_like(nearest)
    out = torch.empty(B, k, dtype=torch.long, device=pts.device)
    cur = start[:, None]
    for s in range(k):
        out[:, s : s + 1] = cur
        torch.sub(X, X.gather(1, cur), out=d)
        d.mul_(d)
        torch.sub(Y, Y.gather(1, cur), out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(Z, Z.gather(1, cur), out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(nearest, d, out=nearest)
        cur = nearest.argmax(1, keepdim=True)  # first maximum = lexicographically smallest tie
    return out


def _fps_fpsample(pts: torch.Tensor, k: int, start: torch.Tensor) -> torch.Tensor:
    """FPS with the fpsample package, one exact ``fps_sampling`` call per cloud.

    fpsample keeps the *last* of equal maxima, so each cloud goes in reversed (lexicographic)
    order, where the last is the lexicographically smallest: the same tie rule as the torch
    path (held by the tie test).
    """
    from cograsp.extras import require

    fpsample = require("fpsample", extra="train")
    arr = pts.detach().cpu().numpy()[:, ::-1]
    n = arr.shape[1]
    st = n - 1 - start.cpu().numpy()
    idx = np.stack([
        np.asarray(fpsample.fps_sampling(np.ascontiguousarray(arr[b]), k, start_idx=int(st[b])))
        for b in range(len(arr))
    ]).astype(np.int64)  # fmt: skip
    return torch.as_tensor(n - 1 - idx, device=pts.device)


def _lex_smallest(points: np.ndarray, candidates: np.ndarray) -> int:
    """Index (into points) of the lexicographically smallest of ``candidates``."""
    best = int(candidates[0])
    for c in candidates[1:]:
        if tuple(points[c]) < tuple(points[best]):
            best = int(c)
    return best


def farthest_point_sample_ref(
    points: torch.Tensor, k: int, *, backend: str = "auto"
) -> torch.Tensor:
    """Slow reference of :func:`farthest_point_sample` (same signature; ``backend`` unused):
    a NumPy loop per cloud and sample, in the input's dtype, ties broken by comparing
    coordinates (the centroid summed in float64; on random input the farthest point is
    unique by far more than that rounding)."""
    _check_cloud(points, k)
    arr = points.detach().cpu().numpy()
    out = np.empty((arr.shape[0], k), np.int64)
    for b, p in enumerate(arr):
        order = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
        centroid = np.mean(p[order].astype(np.float64), axis=0).astype(p.dtype)
        d0 = ((p - centroid) ** 2).sum(1)
        cur = _lex_smallest(p, np.flatnonzero(d0 == d0.max()))
        nearest = np.full(len(p), np.inf, dtype=p.dtype)
        for s in range(k):
            out[b, s] = cur
            nearest = np.minimum(nearest, ((p - p[cur]) ** 2).sum(1))
            cur = _lex_smallest(p, np.flatnonzero(nearest == nearest.max()))
    return torch.as_tensor(out, device=points.device)


def _check_group(points: torch.Tensor, centres: torch.Tensor, k: int, radius: float) -> None:
    if points.ndim != 3 or points.shape[2] != 3:
        raise DataError(f"points: expected shape (B, N, 3), got {tuple(points.shape)}")
    if centres.ndim != 3 or centres.shape[2] != 3 or centres.shape[0] != points.shape[0]:
        raise DataError(
            f"centres: expected shape ({points.shape[0]}, S, 3), got {tuple(centres.shape)}"
        )
    if not 1 <= k <= points.shape[1]:
        raise ConfigError(f"k={k} neighbours asked from clouds of {points.shape[1]} points")
    if not radius > 0:
        raise ConfigError(f"radius must be > 0, got {radius}")


def group_knn_radius(
    points: torch.Tensor, centres: torch.Tensor, k: int, radius: float
) -> torch.Tensor:
    """The ``k`` nearest points of each centre, limited to a ball.

    points : (B, N, 3) float, any frame
    centres : (B, S, 3) float, same frame (usually FPS samples of ``points``)
    k : neighbours per centre, ``1 <= k <= N``
    radius : ball radius, the points' unit

    Returns (B, S, k) int64 indices into ``points``: the ``k`` nearest points in increasing
    distance; those farther than ``radius`` are replaced by the nearest one (a centre drawn
    from ``points`` is its own nearest neighbour, so a sparse ball repeats the centre, which a
    max-pool ignores). Exact ties in distance are broken by ``topk`` (unspecified); they do
    not change a max-pooled feature unless they straddle the k-th place.
    """
    _check_group(points, centres, k, radius)
    with torch.no_grad():
        # squared distances as one batched product of augmented points,
        # [c, |c|^2, 1] . [-2p, 1, |p|^2] = |c - p|^2 (rounding ~1e-7 (|c| + |p|)^2: it can
        # reorder near-equal neighbours and flip points within that of the ball's surface)
        ones_c = torch.ones_like(centres[..., :1])
        ones_p = torch.ones_like(points[..., :1])
        ca = torch.cat([centres, (centres * centres).sum(-1, keepdim=True), ones_c], -1)
        pa = torch.cat([-2.0 * points, ones_p, (points * points).sum(-1, keepdim=True)], -1)
        d2 = torch.bmm(ca, pa.transpose(1, 2))  # (B,S,N)
        d2k, idx = d2.topk(k, dim=2, largest=False, sorted=True)
        far = d2k > radius * radius
        return torch.where(far, idx[..., :1].expand_as(idx), idx)


def group_knn_radius_ref(
    points: torch.Tensor, centres: torch.Tensor, k: int, radius: float
) -> torch.Tensor:
    """Slow reference of :func:`group_knn_radius` (same signature): a loop over clouds and
    centres, float64 differences, NumPy stable argsort of each distance row (ties: lower
    index first)."""
    _check_group(points, centres, k, radius)
    P = points.detach().cpu().numpy()
    C = centres.detach().cpu().numpy()
    out = np.empty((P.shape[0], C.shape[1], k), np.int64)
    for b in range(P.shape[0]):
        for s in range(C.shape[1]):
            d2 = ((P[b].astype(np.float64) - C[b, s]) ** 2).sum(1)
            nn = np.argsort(d2, kind="stable")[:k]
            row = nn.copy()
            row[d2[nn] > radius * radius] = nn[0]
            out[b, s] = row
    return torch.as_tensor(out, device=points.device)


def _pairwise_d2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, S, N) squared distances of ``a`` (B, S, 3) to ``b`` (B, N, 3), as one batched
    product of augmented points, [a, |a|^2, 1] . [-2b, 1, |b|^2] = |a - b|^2 (rounding ~1e-7
    (|a| + |b|)^2; clamped at 0)."""
    ones_a, ones_b = torch.ones_like(a[..., :1]), torch.ones_like(b[..., :1])
    aa = torch.cat([a, (a * a).sum(-1, keepdim=True), ones_a], -1)
    bb = torch.cat([-2.0 * b, ones_b, (b * b).sum(-1, keepdim=True)], -1)
    return torch.bmm(aa, bb.transpose(1, 2)).clamp_min(0.0)


def _check_interpolate(dense: torch.Tensor, sparse: torch.Tensor, feat: torch.Tensor, k: int) -> None:
    for name, t in (("dense", dense), ("sparse", sparse)):
        if t.ndim != 3 or t.shape[2] != 3:
            raise DataError(f"{name}: expected shape (B, P, 3), got {tuple(t.shape)}")
    if feat.ndim != 3 or feat.shape[:2] != sparse.shape[:2]:
        raise DataError(f"features: expected shape ({sparse.shape[0]}, {sparse.shape[1]}, C), "
                        f"got {tuple(feat.shape)}")
    if dense.shape[0] != sparse.shape[0]:
        raise DataError(f"batch sizes differ: dense {dense.shape[0]}, sparse {sparse.shape[0]}")
    if not 1 <= k <= sparse.shape[1]:
        raise ConfigError(f"k={k} neighbours asked from {sparse.shape[1]} sparse points")


INTERPOLATE_EPS = 1e-8  # added to squared distances: a dense point on a sparse one takes its feature


def interpolate_knn(dense: torch.Tensor, sparse: torch.Tensor, feat: torch.Tensor,
                    k: int = 3) -> torch.Tensor:
    """Features of ``sparse`` points carried to ``dense`` points (PointNet++ feature
    propagation, Qi et al. 2017 eq. 2 with p = 2).

    dense : (B, N, 3) float; sparse : (B, S, 3) float, same frame; feat : (B, S, C) float.
    Returns (B, N, C): for every dense point, the weighted mean of its ``k`` nearest sparse
    points' features, weights ``1 / (d^2 + INTERPOLATE_EPS)`` normalised to sum 1.
    Differentiable in ``feat`` (not in the coordinates). Exact distance ties are broken by
    ``topk``; tied neighbours have equal weights, so only a tie at the k-th place matters.
    """
    _check_interpolate(dense, sparse, feat, k)
    with torch.no_grad():
        d2, idx = _pairwise_d2(dense, sparse).topk(k, dim=2, largest=False, sorted=True)
        w = 1.0 / (d2 + INTERPOLATE_EPS)
        w = w / w.sum(-1, keepdim=True)  # (B, N, k)
    return (gather_points(feat, idx) * w[..., None].to(feat.dtype)).sum(2)


def interpolate_knn_ref(dense: torch.Tensor, sparse: torch.Tensor, feat: torch.Tensor,
                        k: int = 3) -> torch.Tensor:
    """Slow reference of :func:`interpolate_knn` (same signature): loops over clouds and dense
    points, float64 differences, NumPy stable argsort (ties: lower index first)."""
    _check_interpolate(dense, sparse, feat, k)
    D = dense.detach().cpu().numpy().astype(np.float64)
    S = sparse.detach().cpu().numpy().astype(np.float64)
    F = feat.detach().cpu().numpy().astype(np.float64)
    out = np.empty((D.shape[0], D.shape[1], F.shape[2]))
    for b in range(D.shape[0]):
        for i in range(D.shape[1]):
            d2 = ((S[b] - D[b, i]) ** 2).sum(1)
            nn = np.argsort(d2, kind="stable")[:k]
            w = 1.0 / (d2[nn] + INTERPOLATE_EPS)
            out[b, i] = (w[:, None] * F[b, nn]).sum(0) / w.sum()
    return torch.as_tensor(out, dtype=feat.dtype, device=feat.device)


def gather_points(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows of ``values`` at ``index``, per cloud.

    values : (B, N, C) float; index : (B, ...) int64 into N. Returns (B, ..., C), differentiable
    in ``values``.
    """
    B, N, C = values.shape
    flat = index.reshape(B, -1)
    out = torch.gather(values, 1, flat[..., None].expand(-1, -1, C))
    return out.reshape(*index.shape, C)
