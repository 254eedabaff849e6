"""The human-grasp region predictor scored against the authored YCB regions.

For every YCB scan with an authored region (``cograsp.datasets.regions``) that the predictor
never trained or validated on: a surface cloud of the scan (1024 points, seeded), the predicted
per-face probability (:func:`cograsp.training.affordance.predict_region`), and against the
annotation the **area-weighted per-face AUROC** and **IoU** of the thresholded region. Objects
annotated "anywhere" have no holding part to score; their predicted share is reported.
Writes ``regions.md`` / ``regions.json`` and, optionally, ``<id>.png`` (annotated beside
predicted) into the output folder.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.errors import DataError

__all__ = ["evaluate_regions", "plot_prediction"]

N_POINTS = 1024  # cloud size given to the predictor (the completion stage's default PC^c)
TARGET_AUROC, TARGET_IOU = 0.85, 0.5  # issue 16's targets on test objects with a holding part
# The built-in family each mirror object is a kind of (docs/procedural.md cites these scans as
# the families' references); None: no family with a holding part covers it (the procedural
# bowl is "anywhere"; the potted-meat tin is a can, though not a round one). For reading the
# table only.
YCB_FAMILY = {
    "002_master_chef_can": "can", "005_tomato_soup_can": "can", "010_potted_meat_can": "can",
    "011_banana": "banana", "021_bleach_cleanser": "bottle", "025_mug": "mug", "030_fork": "fork",
    "031_spoon": "spoon", "032_knife": "knife", "035_power_drill": "drill", "037_scissors": "scissors",
    "043_phillips_screwdriver": "screwdriver", "049_small_clamp": "clamp", "050_medium_clamp": "clamp",
    "051_large_clamp": "clamp",
}


def evaluate_regions(ycb_root: Path, out_dir: Path, *, model: str | None = None,
                     ids: list[str] | None = None, pictures: bool = True,
                     seed: int = 0) -> tuple[Path, Path, dict[str, Any]]:
    """Score the predictor on the YCB scans under ``ycb_root`` (default: every scan there with
    an authored region or "anywhere" entry). Returns (markdown path, json path, result)."""
    from cograsp.datasets import regions
    from cograsp.training.affordance import load_region_model, predict_region, region_metrics

    m = load_region_model(model)
    kinds = {i: regions.region_kind(i) for i in (ids or sorted(regions.annotated_ids() + regions.anywhere_ids()))}
    unknown = sorted(i for i, k in kinds.items() if k is None)
    if unknown:
        raise DataError(f"no authored region for {', '.join(unknown)}: nothing to score against")
    seen = sorted(i for i in kinds if f"ycb/{i}" in m.train_objects + m.val_objects)
    if seen:
        raise DataError(f"{m.path}: trained or validated on {', '.join(seen)}; score it on other objects")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    for oid, kind in kinds.items():
        try:
            v, f = regions._load_scan(Path(ycb_root), oid)
        except Exception as exc:  # noqa: BLE001 -- a missing scan is reported, the rest scored
            rows[oid] = {"kind": kind, "error": f"{type(exc).__name__}: {exc}"}
            continue
        from cograsp.training.affordance import sample_surface

        rng = np.random.default_rng([seed, int(oid[:3])])
        pts, nrm, _ = sample_surface(v, f, N_POINTS, rng)
        pred = predict_region(m, pts, nrm, v, f, rng=rng)
        truth = regions.region_mask(oid, v, f)
        area = regions.face_areas(v, f)
        row: dict[str, Any] = {"kind": kind, "part": (regions.region_info(oid) or {}).get("part", ""),
                               "seconds": pred["seconds"], "predicted_share": pred["share"]}
        if kind == "region":
            row.update(region_metrics(pred["face_prob"], truth, pred["threshold"], weights=area))
        rows[oid] = row
        if pictures:
            plot_prediction(oid, v, f, truth, pred["face_prob"], pred["threshold"], out_dir / f"{oid}.png")
    trained_families = {o.split("/")[1].rsplit("-", 1)[0] for o in m.train_objects if o.startswith("builtin/")}
    for oid, row in rows.items():
        row["family"] = YCB_FAMILY.get(oid) if YCB_FAMILY.get(oid) in trained_families else None
    scored = {k: r for k, r in rows.items() if r.get("kind") == "region" and "auroc" in r}

    def mean(key: str, keep=lambda r: True) -> float:
        vals = [r[key] for r in scored.values() if keep(r)]
        return float(np.mean(vals)) if vals else float("nan")

    summary = {
        "model": str(m.path), "threshold": m.threshold, "n_region_objects": len(scored),
        "mean_auroc": mean("auroc"), "mean_iou": mean("iou"),
        "n_covered": sum(r["family"] is not None for r in scored.values()),
        "covered_auroc": mean("auroc", lambda r: r["family"] is not None),
        "covered_iou": mean("iou", lambda r: r["family"] is not None),
        "uncovered_auroc": mean("auroc", lambda r: r["family"] is None),
        "uncovered_iou": mean("iou", lambda r: r["family"] is None),
        "max_seconds": float(max((r.get("seconds", 0.0) for r in rows.values()), default=0.0)),
    }
    result = {"objects": rows, "summary": summary}
    js = out_dir / "regions.json"
    js.write_text(json.dumps(result, indent=1, default=float) + "\n")
    md = out_dir / "regions.md"
    md.write_text(_markdown(result))
    return md, js, result


def _markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [f"Human-grasp region prediction on YCB scans ({s['model']}, threshold {s['threshold']:.2f}); "
             "area-weighted per face; none of these objects was trained or validated on.", "",
             "| object | annotation | trained family of its kind | AUROC | IoU | predicted share | annotated share | ms |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for oid, r in result["objects"].items():
        if "error" in r:
            lines.append(f"| {oid} | {r['kind']} | error: {r['error']} | | | | | |")
            continue
        fam = r.get("family") or "none"
        if r["kind"] == "region":
            lines.append(f"| {oid} | {r['part']} | {fam} | {r['auroc']:.3f} | {r['iou']:.3f} | "
                         f"{r['predicted_share']:.3f} | {r['true_share']:.3f} | {1e3 * r['seconds']:.0f} |")
        else:
            lines.append(f"| {oid} | anywhere | – | – | – | {r['predicted_share']:.3f} | – | {1e3 * r['seconds']:.0f} |")
    n_cov, n = s.get("n_covered", 0), s["n_region_objects"]
    lines += ["", f"Mean over the {n} objects with a holding part: AUROC {s['mean_auroc']:.3f} (target ≥ "
              f"{TARGET_AUROC}), IoU {s['mean_iou']:.3f} (target ≥ {TARGET_IOU}). The {n_cov} whose kind a "
              f"training family covers: AUROC {s['covered_auroc']:.3f}, IoU {s['covered_iou']:.3f}; the "
              f"{n - n_cov} other{'s' if n - n_cov != 1 else ''}: AUROC {s['uncovered_auroc']:.3f}, "
              f"IoU {s['uncovered_iou']:.3f}."]
    return "\n".join(lines) + "\n"


def plot_prediction(oid: str, vertices: np.ndarray, faces: np.ndarray, truth: np.ndarray,
                    face_prob: np.ndarray, threshold: float, path: Path) -> Path:
    """PNG: the annotated region (red) beside the predicted probability (colour map, faces at
    or above the threshold outlined by colour), in the scan's intrinsic frame."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from cograsp.datasets.regions import intrinsic_frame

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    frame = intrinsic_frame(v, f)
    tri = ((v - frame[:3, 3]) @ frame[:3, :3])[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    light = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])
    shade = (0.45 + 0.55 * np.abs(normals @ light))[:, None]
    lo, hi = tri.reshape(-1, 3).min(0), tri.reshape(-1, 3).max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    truth = np.zeros(len(f), bool) if truth is None else np.asarray(truth, bool)
    panels = [("annotated (red)", np.where(truth[:, None], [[0.85, 0.1, 0.1]], [[0.72, 0.72, 0.72]])),
              (f"predicted probability (region: ≥ {threshold:.2f})",
               colormaps["viridis"](np.asarray(face_prob))[:, :3])]
    fig = Figure(figsize=(8, 3.6), dpi=60)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.88, wspace=0)
    FigureCanvasAgg(fig)
    for k, (title, base) in enumerate(panels):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(tri, facecolors=np.clip(base * shade, 0, 1), edgecolors="none"))
        for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            set_lim(c - half, c + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.5)
        ax.view_init(elev=25, azim=-60)
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)
    fig.suptitle(oid)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
