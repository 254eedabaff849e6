"""One ``log_<record>`` per record type, over one fixed entity tree (STYLE.md habit 11).

The tree (DESIGN.md "Data"), every path declared once below::

    world                          right-handed, z up (static ViewCoordinates)
    world/object                   world_from_object; the render mesh coloured by part label,
                                   the annotated human grasp region highlighted orange
    world/region                   world_from_object; the predicted human grasp region
                                   (region.h5): the render mesh, each face coloured by its
                                   face_prob on the viridis map over the fixed range [0, 1]
                                   (dark purple 0 -> yellow 1); shown only in its own 3-D view,
                                   since it lies exactly on world/object
    world/region/predicted         line segments, white: the border of the predicted faces
                                   (face_prob >= threshold; none when the region is empty)
    world/region/annotated         line segments, orange: the border of the annotated region,
                                   to compare with (none for anywhere / unannotated objects)
    world/views/<i>                world_from_camera of partial view i
    world/views/<i>/image          pinhole (OpenCV camera frame) with the depth image beneath
    world/views/<i>/image/depth    z-depth, metres
    world/views/<i>/cloud          the view's partial cloud, camera frame
    world/grasps                   world_from_object (grasps are stored in the object frame)
    world/grasps/robot/<j>         object_from_gripper of robot grasp j; PC^g in the gripper frame
    world/grasps/hand/<k>          hand mesh k (object frame), /approach: the a_h arrow
    world/pair                     world_from_object; the geometry of the *current* pair:
    world/pair/robot               object_from_gripper of the pair's grasp
    world/pair/robot/<link>        gripper_from_link by forward kinematics at the grasp's opening,
                                   with the link's collision mesh (same airo-models files the
                                   simulator uses, parsed by cograsp.datagen.gripper)
    world/pair/hand                the pair's hand mesh, /approach its a_h arrow
    world/picks                    world_from_object; the grasps the pick checks tried:
    world/picks/<method>/<j>       object_from_gripper of checked grasp j (``cograsp`` or
                                   ``robot-centric``), PC^g coloured by its success over trials
    pairs/object                   text: the object's name, parts and counts
    pairs/region                   text: the predicted region's threshold, area share, AUROC
                                   and IoU against the annotation, and whether the predictor
                                   trained on this object
    pairs/hands                    text: how many hands, and which region steered them
                                   (hands.h5 region_source)
    pairs/current                  text: the current pair's S_d, S_a, S_n, label, net score,
                                   annotator verdicts
    pairs/scores/<name>            scalars along the pair timeline (S_d, S_a, S_n, label, net)
    pairs/hist/S_d, pairs/hist/S_a histograms (bar charts) of the object's scores
    pairs/balance                  bar chart [negatives, positives] of the object's labels
    picks/<method>                 text: per checked grasp, success, stability, region free and
                                   the failure types over the trials
    picks/rates/<method>/<name>    scalars on the ``object`` timeline: the object's success,
                                   stable and region_free rates
    metrics/<path>                 training curves (``log_scalar``) on the ``step`` timeline

Timelines: ``pair`` (one step per robot/hand pair shown, across objects), ``object`` (one
step per object a stage streamed) and ``step`` (training curves).

Every function takes the recording first and plain arrays as the files store them (the dicts
:func:`cograsp.store.read_file` returns), so a stage can log what it just wrote. Data that
belongs to one object is temporal, logged at the time the caller has set; starting a new object
(:func:`log_object_start`) clears the previous object's entities.
"""

from __future__ import annotations

import json
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from cograsp.errors import DataError
from cograsp.extras import require

if TYPE_CHECKING:
    import rerun as rr

    from cograsp.datagen.gripper import Gripper
    from cograsp.records import ObjectRecord

# ---------------------------------------------------------------------------------------------
# The entity tree and timelines, declared once.
# ---------------------------------------------------------------------------------------------
WORLD = "world"
OBJECT = "world/object"
REGION = "world/region"
REGION_PREDICTED = "world/region/predicted"
REGION_ANNOTATED = "world/region/annotated"
VIEWS = "world/views"
GRASPS = "world/grasps"
ROBOT = "world/grasps/robot"
HAND = "world/grasps/hand"
PAIR = "world/pair"
PAIR_ROBOT = "world/pair/robot"
PAIR_HAND = "world/pair/hand"
PICKS = "world/picks"
PICK_TEXT = "picks"
PICK_RATES = "picks/rates"
PAIRS = "pairs"
OBJECT_TEXT = "pairs/object"
REGION_TEXT = "pairs/region"
HANDS_TEXT = "pairs/hands"
PAIR_TEXT = "pairs/current"
SCORES = "pairs/scores"
HIST = "pairs/hist"
BALANCE = "pairs/balance"
METRICS = "metrics"

TIMELINE_PAIR = "pair"
TIMELINE_OBJECT = "object"
TIMELINE_STEP = "step"

# Entities that hold one object's data; cleared when the next object starts.
PICK_METHODS = ("cograsp", "robot-centric")
PER_OBJECT = (OBJECT, REGION, VIEWS, GRASPS, PAIR, PICKS, OBJECT_TEXT, REGION_TEXT, HANDS_TEXT,
              PAIR_TEXT, HIST, BALANCE, *(f"{PICK_TEXT}/{m}" for m in PICK_METHODS))


# Temporal entities logged under PER_OBJECT, per recording, until the next object clears them.
_per_object_logged: weakref.WeakKeyDictionary[Any, set[str]] = weakref.WeakKeyDictionary()


def _log(rec: rr.RecordingStream, path: str, *archetypes: Any, static: bool = False) -> None:
    """``rec.log`` that remembers the per-object entities, so that the next object can clear
    exactly those."""
    rec.log(path, *archetypes, static=static)
    if not static and any(path == p or path.startswith(p + "/") for p in PER_OBJECT):
        _per_object_logged.setdefault(rec, set()).add(path)


# ---------------------------------------------------------------------------------------------
# Display constants, in one place.
# ---------------------------------------------------------------------------------------------
PART_COLORS = np.array(
    [  # RGB per part label (cycled)
        [120, 144, 156],
        [66, 135, 245],
        [171, 71, 188],
        [38, 166, 154],
        [255, 202, 40],
        [141, 110, 99],
        [236, 64, 122],
        [124, 179, 66],
    ],
    np.uint8,
)
REGION_COLOR = np.array([255, 112, 0], np.uint8)  # human grasp region
REGION_MIX = 0.65  # share of REGION_COLOR in a region face's colour
REGION_COLORMAP = "viridis"  # perceptual map of face_prob (matplotlib), over [0, 1]
PREDICTED_BORDER_COLOR = (255, 255, 255, 255)
ANNOTATED_BORDER_COLOR = (255, 112, 0, 255)  # REGION_COLOR
BORDER_RADIUS_M = 0.0006
WELD_TOLERANCE_M = 1e-6  # vertices closer than this are one vertex when tracing a border
# hands.h5 region_source -> what steered the hands, as the text panels say it
HAND_REGION_TEXT = {
    "annotation": "the annotated region",
    "predicted": "the predicted region (region.h5)",
    "anywhere": "no region: the object is annotated as held anywhere",
    "none": "no region (unsteered)",
}
HAND_COLOR = (236, 188, 160, 255)
HAND_ALL_COLOR = (236, 188, 160, 90)  # hands in "all grasps": translucent, the arrow is coloured
PAIR_GRIPPER_COLOR = (60, 60, 70, 255)
APPROACH_LENGTH_M = 0.05  # drawn length of an a_h arrow
APPROACH_RADIUS_M = 0.002
GRIPPER_POINT_RADIUS_M = 0.0015
CLOUD_POINT_RADIUS_M = 0.001
DEFAULT_GRIPPER_POINTS = 96  # PC^g points drawn per robot grasp (the first of the FPS pool)
HIST_BINS = 20


def _rr() -> Any:
    return require("rerun", extra="viz")


# ---------------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------------
def transform(rr_mod: Any, a_from_b: np.ndarray) -> Any:
    """A ``Transform3D`` that maps points of the child entity (frame b) to its parent (frame a).

    a_from_b : (4, 4) float, rigid, metres
    """
    a_from_b = np.asarray(a_from_b, np.float64)
    if a_from_b.shape != (4, 4):
        raise DataError(f"transform must be (4, 4), got {a_from_b.shape}")
    # Rerun's default relation is "parent from child", the same direction as a_from_b.
    return rr_mod.Transform3D(translation=a_from_b[:3, 3], mat3x3=a_from_b[:3, :3])


def ramp_colors(values: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 red -> yellow -> green for values (n,) in [0, 1] (NaN -> grey)."""
    v = np.asarray(values, np.float64)
    t = np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0)
    red = np.where(t < 0.5, 1.0, 2.0 - 2.0 * t)
    green = np.where(t < 0.5, 2.0 * t, 1.0)
    out = np.stack([red, 0.85 * green, 0.15 * np.ones_like(t)], axis=1)
    out = (255 * out).astype(np.uint8)
    out[np.isnan(v)] = (150, 150, 150)
    return out


def share_positive(labels: Mapping[str, np.ndarray], count: int, by: str) -> np.ndarray:
    """(count,) share of positive pairs of each robot grasp (``by="robot_index"``) or hand
    (``by="hand_index"``); NaN where an index has no pair."""
    index = np.asarray(labels[by], np.int64)
    lab = np.asarray(labels["label"], bool)
    total = np.bincount(index, minlength=count)[:count].astype(np.float64)
    pos = np.bincount(index, weights=lab.astype(np.float64), minlength=count)[:count]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, pos / np.maximum(total, 1), np.nan)


def _normalised(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return v
    lo, hi = np.nanmin(v), np.nanmax(v)
    return np.full_like(v, 0.5) if hi - lo < 1e-12 else (v - lo) / (hi - lo)


def _attr_json(attrs: Mapping[str, Any], name: str, default: Any) -> Any:
    value = attrs.get(name)
    if value is None:
        return default
    try:
        return json.loads(value) if isinstance(value, str) else value
    except ValueError:
        return default


def face_colored_mesh(
    vertices: np.ndarray, faces: np.ndarray, face_rgb: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unshare vertices so each face carries its own colour (Rerun colours vertices).

    vertices : (V, 3); faces : (F, 3) int; face_rgb : (F, 3) uint8
    Returns (3F, 3) positions, (F, 3) triangle indices, (3F, 3) colours.
    """
    faces = np.asarray(faces, np.int64)
    positions = np.asarray(vertices, np.float64)[faces].reshape(-1, 3)
    tri = np.arange(3 * len(faces), dtype=np.uint32).reshape(-1, 3)
    colors = np.repeat(np.asarray(face_rgb, np.uint8), 3, axis=0)
    return positions, tri, colors


def part_face_colors(face_parts: np.ndarray, region_mask: np.ndarray) -> np.ndarray:
    """(F, 3) uint8: the part palette, mixed towards REGION_COLOR on human-region faces."""
    parts = np.asarray(face_parts, np.int64)
    rgb = PART_COLORS[np.mod(parts, len(PART_COLORS))].astype(np.float64)
    mask = np.asarray(region_mask, bool)
    rgb[mask] = (1 - REGION_MIX) * rgb[mask] + REGION_MIX * REGION_COLOR
    return rgb.astype(np.uint8)


def prob_colors(values: np.ndarray) -> np.ndarray:
    """(n, 3) uint8: values (n,) in [0, 1] on :data:`REGION_COLORMAP` over the fixed range
    [0, 1] (not rescaled per object, so the same colour is the same probability everywhere;
    NaN -> grey). matplotlib is a core dependency, imported only here."""
    from matplotlib import colormaps

    v = np.asarray(values, np.float64)
    rgba = colormaps[REGION_COLORMAP](np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0))
    out = np.round(255 * np.asarray(rgba)[:, :3]).astype(np.uint8)
    out[np.isnan(v)] = (150, 150, 150)
    return out


def region_border(vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(E, 2, 3) the border of a face region as line segments: the edges that exactly one
    region face has (so also the region's share of an open mesh border).

    vertices : (V, 3); faces : (F, 3) int; mask : (F,) bool. Vertices within
    :data:`WELD_TOLERANCE_M` are welded first, so texture seams of a scan are no border.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    mask = np.asarray(mask, bool)
    if len(mask) != len(faces):
        raise DataError(f"region mask of {len(mask)} faces for a mesh of {len(faces)}")
    if not mask.any():
        return np.zeros((0, 2, 3))
    # weld: one id per distinct position (rounded to the tolerance)
    _, weld = np.unique(np.round(vertices / WELD_TOLERANCE_M), axis=0, return_inverse=True)
    tri = weld.reshape(-1)[faces[mask]]  # (R, 3) welded ids of the region faces
    first = faces[mask]  # (R, 3) original ids, for the positions
    edges = np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], axis=1).reshape(-1, 2)
    ends = np.stack([first[:, [0, 1]], first[:, [1, 2]], first[:, [2, 0]]], axis=1).reshape(-1, 2)
    # an edge is a border edge when it occurs once among the region's faces
    _, inverse, counts = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
    once = counts[inverse.reshape(-1)] == 1
    return vertices[ends[once]]


def region_markdown(obj: ObjectRecord) -> str:
    """The object text's line on its *annotated* human grasp region."""
    n_region = int(np.asarray(obj.region_mask, bool).sum())
    if obj.region_source == "anywhere":
        return ("human grasp region: annotated as held anywhere (no particular holding part; "
                "no faces kept free)")
    if n_region == 0:
        return f"human grasp region: not annotated ({obj.region_source}; no faces kept free)"
    return (f"human grasp region: {n_region} of {len(obj.faces)} faces ({obj.region_source}), "
            "drawn orange")


def hand_region_text(attrs: Mapping[str, Any] | None) -> str:
    """What steered an object's hands, from hands.h5's ``region_source``."""
    source = None if attrs is None else attrs.get("region_source")
    if source is None:
        return "not recorded (hands.h5 written before cograsp/1.2)"
    return HAND_REGION_TEXT.get(str(source), str(source))


def _finite(attrs: Mapping[str, Any], name: str) -> float | None:
    try:
        value = float(attrs.get(name, "nan"))
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) else None


def predicted_region_markdown(obj: ObjectRecord, region: Mapping[str, np.ndarray],
                              attrs: Mapping[str, Any]) -> str:
    """The text panel of the predicted region (region.h5 of ``obj``)."""
    from pathlib import PurePath

    predicted = np.asarray(region["predicted"], bool)
    threshold = _finite(attrs, "threshold")
    share = _finite(attrs, "share")
    thr = "?" if threshold is None else f"{threshold:.2f}"
    model = PurePath(str(attrs.get("model", "?"))).name
    sha = str(attrs.get("model_sha256", ""))[:12]
    lines = [f"### {obj.object_id}: predicted human grasp region", "",
             f"model `{model}`" + (f" (sha256 {sha})" if sha else "") + f", threshold {thr}", ""]
    if predicted.any():
        area = "" if share is None else f", {share:.1%} of the surface area"
        lines.append(f"**{int(predicted.sum())} of {len(predicted)} faces** predicted{area} "
                     "(white border)")
    elif share:
        lines.append(f"**no region predicted**: the faces at or above the threshold cover only "
                     f"{share:.1%} of the area, under the predictor's minimum")
    else:
        lines.append("**no region predicted**: no face reaches the threshold")
    auroc, iou = _finite(attrs, "auroc"), _finite(attrs, "iou")
    annotation = str(attrs.get("annotation", obj.region_source))
    lines.append("")
    if auroc is not None or iou is not None:
        scores = ", ".join(f"{name} {v:.3f}" for name, v in (("AUROC", auroc), ("IoU", iou))
                           if v is not None)
        lines.append(f"vs the annotation ({annotation}, orange border): {scores}")
    elif annotation == "anywhere":
        lines.append("not compared: the object is annotated as held anywhere")
    else:
        lines.append(f"not compared: the object has no annotated region ({annotation})")
    if bool(attrs.get("trained_on_object", False)):
        lines += ["", "**trained on this object**: the predictor saw it in training or "
                  "validation, so these scores flatter it"]
    lines += ["", f"colours: face_prob on {REGION_COLORMAP}, 0 (dark purple) to 1 (yellow)"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The log functions, one per record type
# ---------------------------------------------------------------------------------------------
def log_world(rec: rr.RecordingStream) -> None:
    """Static: the world frame is right-handed with z up (the table top is z = 0)."""
    rr_mod = _rr()
    _log(rec, WORLD, rr_mod.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    _log(rec, f"{SCORES}/S_d", rr_mod.SeriesLines(names="S_d (m)"), static=True)
    _log(rec, f"{SCORES}/S_a", rr_mod.SeriesLines(names="S_a"), static=True)
    _log(rec, f"{SCORES}/S_n", rr_mod.SeriesLines(names="S_n (m)"), static=True)
    _log(rec, f"{SCORES}/label", rr_mod.SeriesPoints(names="label c", marker_sizes=2.0), static=True)
    _log(rec, f"{SCORES}/net", rr_mod.SeriesLines(names="net score"), static=True)
    _log(
        rec,
        f"{SCORES}/reviewed",
        rr_mod.SeriesPoints(names="reviewed label", marker_sizes=3.0),
        static=True,
    )


def log_object_start(rec: rr.RecordingStream) -> None:
    """Clear the entities of the previous object at the current time: a flat clear on each
    entity logged under :data:`PER_OBJECT` since the last start (rerun deprecates recursive
    clears)."""
    rr_mod = _rr()
    logged = _per_object_logged.pop(rec, set())
    for path in sorted(logged):
        rec.log(path, rr_mod.Clear(recursive=False))


def log_object(rec: rr.RecordingStream, obj: ObjectRecord) -> None:
    """The object: its resting pose, the mesh coloured by part, the human region highlighted.

    Also sets ``world/grasps`` and ``world/pair`` to ``world_from_object`` (grasps are stored
    in the object frame).
    """
    rr_mod = _rr()
    world_from_object = np.asarray(obj.world_from_object, np.float64)
    for path in (OBJECT, GRASPS, PAIR, PICKS):
        _log(rec, path, transform(rr_mod, world_from_object))
    positions, tri, colors = face_colored_mesh(
        obj.vertices, obj.faces, part_face_colors(obj.face_parts, obj.region_mask)
    )
    _log(
        rec,
        OBJECT,
        rr_mod.Mesh3D(vertex_positions=positions, triangle_indices=tri, vertex_colors=colors),
    )
    parts = ", ".join(f"{i}: {n}" for i, n in enumerate(obj.part_names))
    _log(
        rec,
        OBJECT_TEXT,
        rr_mod.TextDocument(
            f"### {obj.object_id}\n\n{obj.name} ({obj.category}, {obj.source}), "
            f"{obj.mass_kg * 1e3:.0f} g\n\nparts: {parts}\n\n{region_markdown(obj)}",
            media_type="text/markdown",
        ),
    )


def log_region(
    rec: rr.RecordingStream,
    obj: ObjectRecord,
    region: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any],
) -> int:
    """The predicted human grasp region of ``obj``: its render mesh under ``world/region``
    (``world_from_object``), each face coloured by ``face_prob`` (:func:`prob_colors`), the
    border of the predicted faces (white) and of the annotated region (orange), and the text
    panel ``pairs/region``.

    region : the datasets of ``region.h5`` (``face_prob`` (F,) float in [0, 1], ``predicted``
        (F,) bool, over the render faces of ``obj``); attrs : its attributes
    Returns the number of predicted faces.
    """
    rr_mod = _rr()
    face_prob = np.asarray(region["face_prob"], np.float64)
    predicted = np.asarray(region["predicted"], bool)
    n_faces = len(obj.faces)
    if face_prob.shape != (n_faces,) or predicted.shape != (n_faces,):
        raise DataError(
            f"{obj.object_id}: region.h5 has face_prob {face_prob.shape} and predicted "
            f"{predicted.shape} for a render mesh of {n_faces} faces (stale region.h5?)"
        )
    _log(rec, REGION, transform(rr_mod, np.asarray(obj.world_from_object, np.float64)))
    positions, tri, colors = face_colored_mesh(obj.vertices, obj.faces, prob_colors(face_prob))
    _log(
        rec,
        REGION,
        rr_mod.Mesh3D(vertex_positions=positions, triangle_indices=tri, vertex_colors=colors),
    )
    for path, mask, color in (
        (REGION_PREDICTED, predicted, PREDICTED_BORDER_COLOR),
        (REGION_ANNOTATED, np.asarray(obj.region_mask, bool), ANNOTATED_BORDER_COLOR),
    ):
        segments = region_border(obj.vertices, obj.faces, mask)
        # an empty region logs no strips, which also hides the previous object's border
        _log(rec, path, rr_mod.LineStrips3D(segments, radii=BORDER_RADIUS_M, colors=color))
    _log(
        rec,
        REGION_TEXT,
        rr_mod.TextDocument(
            predicted_region_markdown(obj, region, attrs), media_type="text/markdown"
        ),
    )
    return int(predicted.sum())


def log_views(
    rec: rr.RecordingStream, views: Mapping[str, np.ndarray], attrs: Mapping[str, Any] | None = None
) -> int:
    """Partial views: camera poses, pinholes, depth images and per-view clouds.

    views : the datasets of ``views.h5`` (``cameras/world_from_camera`` (K, 4, 4),
        ``cameras/intrinsics`` (3, 3), ``depth`` (K, H, W) metres, ``cloud/points_in_camera``
        (P, 3), ``cloud/offsets`` (K+1,))
    Returns the number of views K.
    """
    rr_mod = _rr()
    world_from_camera = np.asarray(views["cameras/world_from_camera"], np.float64)
    k_matrix = np.asarray(views["cameras/intrinsics"], np.float64)
    depth = np.asarray(views["depth"], np.float32)
    points = np.asarray(views["cloud/points_in_camera"], np.float32)
    offsets = np.asarray(views["cloud/offsets"], np.int64)
    if len(world_from_camera) != len(depth) or len(offsets) != len(depth) + 1:
        raise DataError(
            f"views: {len(world_from_camera)} cameras, {len(depth)} depth images "
            f"and {len(offsets)} cloud offsets do not match"
        )
    height, width = depth.shape[1:]
    for i in range(len(depth)):
        base = f"{VIEWS}/{i}"
        _log(rec, base, transform(rr_mod, world_from_camera[i]))
        # views.h5 stores OpenCV cameras (x right, y down, z forward); Rerun calls that frame
        # RDF, so the pinhole's camera_xyz converts the convention and no axis is flipped here.
        _log(
            rec,
            f"{base}/image",
            rr_mod.Pinhole(
                image_from_camera=k_matrix,
                resolution=[width, height],
                camera_xyz=rr_mod.ViewCoordinates.RDF,
                image_plane_distance=0.05,
            ),
        )
        _log(rec, f"{base}/image/depth", rr_mod.DepthImage(depth[i], meter=1.0))
        cloud = points[offsets[i] : offsets[i + 1]]
        _log(
            rec,
            f"{base}/cloud",
            rr_mod.Points3D(cloud, radii=CLOUD_POINT_RADIUS_M, colors=(30, 136, 229)),
        )
    return len(depth)


def log_robot_grasps(
    rec: rr.RecordingStream,
    robot: Mapping[str, np.ndarray],
    gripper: Gripper,
    *,
    share: np.ndarray | None = None,
    n_points: int = DEFAULT_GRIPPER_POINTS,
) -> int:
    """Every robot grasp as ``PC^g`` (the gripper surface at the grasp's opening, by forward
    kinematics), coloured by its share of positive pairs (``share`` (m,) in [0, 1]) or, without
    labels, by its robot-only quality (normalised over the object).

    robot : the datasets of ``robot.h5`` (``poses`` (m, 4, 4) object_from_gripper, ``openings``
        (m,) metres, ``quality`` (m,))
    Returns m.
    """
    rr_mod = _rr()
    poses = np.asarray(robot["poses"], np.float64)
    openings = np.asarray(robot["openings"], np.float64)
    m = len(poses)
    if m == 0:
        return 0
    values = share if share is not None else _normalised(robot["quality"])
    colors = ramp_colors(values)
    points_in_gripper = gripper.points(openings, n_points)  # (m, n, 3)
    for j in range(m):
        path = f"{ROBOT}/{j}"
        _log(rec, path, transform(rr_mod, poses[j]))  # object_from_gripper
        _log(
            rec,
            path,
            rr_mod.Points3D(points_in_gripper[j], radii=GRIPPER_POINT_RADIUS_M, colors=colors[j]),
        )
    return m


def _palm_origin(vertices: np.ndarray) -> np.ndarray:
    # The arrow starts at the hand's centroid: a_h is an average direction, not a point.
    return np.asarray(vertices, np.float64).mean(axis=0)


def log_hands(
    rec: rr.RecordingStream,
    hands: Mapping[str, np.ndarray],
    *,
    share: np.ndarray | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> int:
    """Every hand grasp as its stored mesh (object frame, translucent skin) with its approach
    ``a_h`` arrow, the arrow coloured by the hand's share of positive pairs when ``share`` (n,)
    is given; with hands.h5's ``attrs``, the text panel ``pairs/hands``: how many hands and
    which region steered them (``region_source``).

    hands : the datasets of ``hands.h5`` (``vertices`` (n, V, 3), ``faces`` (F, 3),
        ``approach`` (n, 3) unit, object frame)
    Returns n.
    """
    rr_mod = _rr()
    if attrs is not None:
        n_req = attrs.get("n_requested")
        of = "" if n_req is None else f" of {int(n_req)} requested"
        message = str(attrs.get("message", "")).strip()
        _log(
            rec,
            HANDS_TEXT,
            rr_mod.TextDocument(
                f"### hands: {len(hands['vertices'])}{of}\n\nsteered by: "
                f"**{hand_region_text(attrs)}**" + (f"\n\n{message}" if message else ""),
                media_type="text/markdown",
            ),
        )
    vertices = np.asarray(hands["vertices"], np.float32)
    faces = np.asarray(hands["faces"], np.uint32)
    approach = np.asarray(hands["approach"], np.float64)
    colors = ramp_colors(share) if share is not None else None
    for k in range(len(vertices)):
        path = f"{HAND}/{k}"
        _log(
            rec,
            path,
            rr_mod.Mesh3D(
                vertex_positions=vertices[k], triangle_indices=faces, albedo_factor=HAND_ALL_COLOR
            ),
        )
        arrow = (230, 81, 0) if colors is None else tuple(colors[k])
        _log(
            rec,
            f"{path}/approach",
            rr_mod.Arrows3D(
                origins=[_palm_origin(vertices[k])],
                vectors=[APPROACH_LENGTH_M * approach[k]],
                radii=APPROACH_RADIUS_M,
                colors=[arrow],
            ),
        )
    return len(vertices)


def histogram(values: np.ndarray, bins: int = HIST_BINS) -> tuple[np.ndarray, np.ndarray, float]:
    """(counts (bins,), bin centres (bins,), bin width) of the finite values; empty input
    gives zero counts over [0, bins)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return np.zeros(bins), np.arange(bins, dtype=np.float64) + 0.5, 1.0
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    return counts.astype(np.float64), 0.5 * (edges[:-1] + edges[1:]), float(edges[1] - edges[0])


def log_labels(
    rec: rr.RecordingStream,
    labels: Mapping[str, np.ndarray],
    *,
    rows: np.ndarray | None = None,
    first_step: int | None = None,
    net_scores: np.ndarray | None = None,
    reviewed: np.ndarray | None = None,
) -> int:
    """One object's pairs table: histograms of S_d and S_a, the label balance and, when
    ``first_step`` is given, the scores of the pairs at ``rows`` as scalars on the ``pair``
    timeline at steps ``first_step, first_step + 1, ...``.

    labels : the datasets of ``labels.h5`` (``S_d``, ``S_a``, ``S_n`` (P,) float, ``label``
        (P,) bool)
    rows : (R,) int rows of the table, in timeline order (default: all)
    net_scores, reviewed : optional (P,) float per row of the table (NaN where absent)
    Returns the number of rows put on the timeline (0 without ``first_step``).
    """
    rr_mod = _rr()
    label = np.asarray(labels["label"], bool)
    for name in ("S_d", "S_a"):
        counts, centres, width = histogram(labels[name])
        _log(
            rec,
            f"{HIST}/{name}",
            rr_mod.BarChart(counts, abscissa=centres, widths=np.full(len(counts), width)),
        )
    _log(
        rec,
        BALANCE,
        rr_mod.BarChart(
            [float((~label).sum()), float(label.sum())], abscissa=[0.0, 1.0], widths=[0.8, 0.8]
        ),
    )
    if first_step is None:
        return 0
    rows = np.arange(len(label)) if rows is None else np.asarray(rows, np.int64)
    if rows.size == 0:
        return 0
    steps = first_step + np.arange(len(rows))
    series = {
        "S_d": labels["S_d"],
        "S_a": labels["S_a"],
        "S_n": labels["S_n"],
        "label": label.astype(np.float64),
    }
    if net_scores is not None:
        series["net"] = net_scores
    if reviewed is not None:
        series["reviewed"] = reviewed
    for name, values in series.items():
        v = np.asarray(values, np.float64)[rows]
        keep = np.isfinite(v)
        if not keep.any():
            continue
        rec.send_columns(
            f"{SCORES}/{name}",
            indexes=[rr_mod.TimeColumn(TIMELINE_PAIR, sequence=steps[keep])],
            columns=rr_mod.Scalars.columns(scalars=v[keep]),
        )
    return len(rows)


def log_pair_geometry(
    rec: rr.RecordingStream, gripper: Gripper | None, hand_faces: np.ndarray | None
) -> None:
    """Once per object, before :func:`log_pair`: the gripper's link meshes (in their link
    frames) under ``world/pair/robot/<link>`` and the hand's triangles under ``world/pair/hand``;
    :func:`log_pair` then only moves the links and replaces the hand's vertices."""
    rr_mod = _rr()
    if gripper is not None:
        for name, (v, f) in zip(gripper.link_names, gripper.link_meshes, strict=True):
            _log(
                rec,
                f"{PAIR_ROBOT}/{name}",
                rr_mod.Mesh3D(
                    vertex_positions=v,
                    triangle_indices=np.asarray(f, np.uint32),
                    albedo_factor=PAIR_GRIPPER_COLOR,
                ),
            )
    if hand_faces is not None:
        _log(
            rec,
            PAIR_HAND,
            rr_mod.Mesh3D.from_fields(
                triangle_indices=np.asarray(hand_faces, np.uint32), albedo_factor=HAND_COLOR
            ),
        )


def log_no_pairs(rec: rr.RecordingStream, object_id: str, reason: str) -> None:
    """The text panel of an object that has no pairs to show (e.g. no grasp fits)."""
    rr_mod = _rr()
    _log(
        rec,
        PAIR_TEXT,
        rr_mod.TextDocument(f"### {object_id}: no pairs\n\n{reason}", media_type="text/markdown"),
    )


@dataclass(frozen=True)
class PairRecord:
    """One robot/hand pair as the viewer shows it (object frame, metres).

    row : row of the pair in labels.h5; robot_index, hand_index : rows in robot.h5 / hands.h5
    object_from_gripper : (4, 4); opening : metres
    hand_vertices : (V, 3); hand_approach : (3,) unit a_h
    net_score : the pruning net's score, or None
    verdicts : annotator verdicts of this pair (``cograsp.viz.review.Verdict``), oldest first
    hand_region : what steered the object's hands (:func:`hand_region_text`), or None
    """

    object_id: str
    row: int
    robot_index: int
    hand_index: int
    S_d: float
    S_a: float
    S_n: float
    hull_overlap: bool
    label: bool
    lambda_d: float
    lambda_a: float
    object_from_gripper: np.ndarray | None = None
    opening: float | None = None
    hand_vertices: np.ndarray | None = None
    hand_approach: np.ndarray | None = None
    net_score: float | None = None
    verdicts: Sequence[Any] = field(default_factory=tuple)
    hand_region: str | None = None


def pair_markdown(pair: PairRecord) -> str:
    """The text panel of one pair (markdown)."""
    overlap = " (hulls intersect)" if pair.hull_overlap else ""
    lines = [
        f"### {pair.object_id}: pair {pair.row}",
        f"robot grasp **{pair.robot_index}**, hand **{pair.hand_index}**",
        *([f"hands steered by: {pair.hand_region}"] if pair.hand_region else []),
        "",
        "| score | value | threshold | passes |",
        "|---|---|---|---|",
        f"| S_d | {pair.S_d:.4f} m | λ_d = {pair.lambda_d:.4f} | "
        f"{'yes' if pair.S_d > pair.lambda_d else 'no'} |",
        f"| S_a | {pair.S_a:.3f} | λ_a = {pair.lambda_a:.3f} | "
        f"{'yes' if pair.S_a > pair.lambda_a else 'no'} |",
        f"| S_n | {pair.S_n:.4f} m{overlap} | | |",
        "",
        f"computed label **c = {int(pair.label)}** ({'positive' if pair.label else 'negative'})",
    ]
    if pair.net_score is not None and np.isfinite(pair.net_score):
        lines += ["", f"net score: **{pair.net_score:.3f}**"]
    if pair.verdicts:
        lines += ["", "verdicts:"]
        for v in pair.verdicts:
            note = f" — {v.note}" if v.note else ""
            lines.append(
                f"- {v.annotator}: **{v.verdict}** of c = {int(v.label_judged)} ({v.time}){note}"
            )
    else:
        lines += ["", "verdicts: none yet"]
    return "\n".join(lines)


def log_pair(
    rec: rr.RecordingStream,
    pair: PairRecord,
    gripper: Gripper | None = None,
    *,
    previous: PairRecord | None = None,
) -> None:
    """The current pair at the current time: the gripper posed by forward kinematics at its
    opening, the hand mesh and its a_h arrow, and the text panel. Geometry that equals
    ``previous``'s (same robot grasp or same hand of the same object) is not logged again:
    the viewer's latest-at lookup finds it."""
    rr_mod = _rr()
    same_object = previous is not None and previous.object_id == pair.object_id
    if (
        gripper is not None
        and pair.object_from_gripper is not None
        and not (same_object and previous.robot_index == pair.robot_index)
    ):
        _log(rec, PAIR_ROBOT, transform(rr_mod, pair.object_from_gripper))
        gripper_from_link = gripper.link_transforms(np.array([pair.opening]))[0]
        for name, t in zip(gripper.link_names, gripper_from_link, strict=True):
            _log(rec, f"{PAIR_ROBOT}/{name}", transform(rr_mod, t))
    if pair.hand_vertices is not None and not (
        same_object and previous.hand_index == pair.hand_index
    ):
        _log(
            rec,
            PAIR_HAND,
            rr_mod.Mesh3D.from_fields(vertex_positions=np.asarray(pair.hand_vertices, np.float32)),
        )
        if pair.hand_approach is not None:
            _log(
                rec,
                f"{PAIR_HAND}/approach",
                rr_mod.Arrows3D(
                    origins=[_palm_origin(pair.hand_vertices)],
                    vectors=[APPROACH_LENGTH_M * np.asarray(pair.hand_approach, np.float64)],
                    radii=APPROACH_RADIUS_M,
                    colors=[(230, 81, 0)],
                ),
            )
    _log(rec, PAIR_TEXT, rr_mod.TextDocument(pair_markdown(pair), media_type="text/markdown"))


def log_picks(
    rec: rr.RecordingStream,
    method: str,
    picks: Mapping[str, np.ndarray],
    gripper: Gripper,
    *,
    failure_types: Sequence[str],
    n_points: int = DEFAULT_GRIPPER_POINTS,
) -> int:
    """One object's pick checks of one method (``cograsp`` or ``robot-centric``): each checked
    grasp's PC^g at its opening, coloured by its success rate over the trials (red 0 -> green
    1), a Markdown table per grasp, and the object's rates as scalars on the current time.

    picks : the datasets of ``picks.h5`` (``poses`` (m, 4, 4), ``openings`` (m,), ``failure``,
        ``stable``, ``region_free`` (m, T))
    Returns m.
    """
    if method not in PICK_METHODS:
        raise DataError(f"pick method {method!r}: use one of {', '.join(PICK_METHODS)}")
    rr_mod = _rr()
    poses = np.asarray(picks["poses"], np.float64)
    failure = np.asarray(picks["failure"], np.int64)
    m = len(poses)
    if m == 0:
        _log(rec, f"{PICK_TEXT}/{method}", rr_mod.TextDocument(f"{method}: no grasp to check"))
        return 0
    success = (failure == 0).mean(axis=1)
    stable = np.asarray(picks["stable"], bool).mean(axis=1)
    free = np.asarray(picks["region_free"], bool).mean(axis=1)
    colors = ramp_colors(success)
    pts = gripper.points(np.asarray(picks["openings"], np.float64), n_points)
    for j in range(m):
        path = f"{PICKS}/{method}/{j}"
        _log(rec, path, transform(rr_mod, poses[j]))
        _log(rec, path, rr_mod.Points3D(pts[j], radii=GRIPPER_POINT_RADIUS_M, colors=colors[j]))
    names = list(failure_types)
    lines = [f"### {method}: {m} grasp(s) x {failure.shape[1]} trial(s)", "",
             "| grasp | success | stable | region free | failures |", "|---|---|---|---|---|"]
    for j in range(m):
        counts = np.bincount(failure[j], minlength=len(names))
        fails = ", ".join(f"{names[k]} {int(c)}" for k, c in enumerate(counts) if k and c) or "none"
        lines.append(f"| {j} | {success[j]:.0%} | {stable[j]:.0%} | {free[j]:.0%} | {fails} |")
    _log(rec, f"{PICK_TEXT}/{method}", rr_mod.TextDocument("\n".join(lines), media_type="text/markdown"))
    for name, values in (("success", success), ("stable", stable), ("region_free", free)):
        _log(rec, f"{PICK_RATES}/{method}/{name}", rr_mod.Scalars([float(values.mean())]))
    return m


def log_scalar(rec: rr.RecordingStream, path: str, value: float, step: int) -> None:
    """A training curve point: ``metrics/<path>`` at ``step`` on the ``step`` timeline."""
    rr_mod = _rr()
    rec.set_time(TIMELINE_STEP, sequence=int(step))
    _log(rec, f"{METRICS}/{path.strip('/')}", rr_mod.Scalars([float(value)]))


INFER = "world/infer"  # `cograsp infer`: one camera frame, in its table-aligned object frame
INFER_TEXT = "pairs/infer"
INFER_TOP = 10  # ranked grasps drawn by default


def log_inference(rec: rr.RecordingStream, inference: Any, *, top: int = INFER_TOP) -> int:
    """One :class:`~cograsp.infer.Inference` over the usual tree, in its object frame (table
    top at z = 0): the camera with its depth image, the observed points (blue), the clutter
    (grey), the completed cloud coloured by the predicted probability that a person holds it
    (:func:`prob_colors`), the predicted hands, and the ``top`` ranked robot grasps coloured
    by ĉ (red → green); a text panel lists the ranking. Returns the grasps drawn."""
    rr_mod = _rr()
    inf = inference
    object_from_camera = np.linalg.inv(np.asarray(inf.camera_from_object, np.float64))
    _log(rec, f"{INFER}/camera", transform(rr_mod, object_from_camera))
    depth = inf.depth
    if depth is not None and inf.intrinsics is not None:
        k_matrix = inf.intrinsics.matrix()
        height, width = np.asarray(depth).shape
        # OpenCV camera (x right, y down, z forward) = Rerun's RDF
        _log(rec, f"{INFER}/camera/image", rr_mod.Pinhole(
            image_from_camera=np.asarray(k_matrix), resolution=[width, height],
            camera_xyz=rr_mod.ViewCoordinates.RDF, image_plane_distance=0.05))
        _log(rec, f"{INFER}/camera/image/depth", rr_mod.DepthImage(np.asarray(depth, np.float32), meter=1.0))
    _log(rec, f"{INFER}/partial", rr_mod.Points3D(inf.partial, radii=CLOUD_POINT_RADIUS_M, colors=(30, 136, 229)))
    if len(inf.obstacles):
        _log(rec, f"{INFER}/obstacles", rr_mod.Points3D(inf.obstacles, radii=CLOUD_POINT_RADIUS_M,
                                                         colors=(140, 140, 140)))
    _log(rec, f"{INFER}/completion", rr_mod.Points3D(
        inf.points, radii=1.5 * CLOUD_POINT_RADIUS_M, colors=prob_colors(inf.region_prob)))
    log_hands(rec, {"vertices": inf.hands.vertices, "faces": inf.hand_faces, "approach": inf.hands.approach})
    rows = np.asarray(inf.ranking[:top], np.int64)
    robot = {"poses": np.asarray(inf.robot.poses)[rows], "openings": np.asarray(inf.robot.openings)[rows],
             "quality": np.asarray(inf.robot.quality)[rows]}
    drawn = log_robot_grasps(rec, robot, inf.gripper, share=np.asarray(inf.scores)[rows]) if len(rows) else 0
    lines = [f"### infer: {inf.info.get('source') or 'camera frame'}", "",
             f"{len(inf.robot.poses)} candidates, {len(inf.hands.vertices)} predicted hands, "
             f"completion {inf.info.get('completion')}, table by {inf.info['table']['method']}", "",
             "| rank | candidate | ĉ | quality | width (mm) |", "|---|---|---|---|---|"]
    for rank, j in enumerate(rows):
        lines.append(f"| {rank} | {j} | {inf.scores[j]:.3f} | {inf.robot.quality[j]:.4f} | "
                     f"{1000 * inf.robot.widths[j]:.1f} |")
    _log(rec, INFER_TEXT, rr_mod.TextDocument("\n".join(lines), media_type="text/markdown"))
    return drawn
