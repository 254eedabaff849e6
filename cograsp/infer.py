"""From one depth image to ranked human-aware robot grasps: the CoGrasp system on a camera frame.

:func:`infer` takes what a robot has -- a depth image, the camera's intrinsics, an instance mask
of the object to grasp and, when known, the camera's pose in the robot base frame -- and runs
the paper's chain without any mesh:

1. **Lift** the masked depth pixels to the partial cloud, and the other valid pixels to the
   scene cloud (the table and any neighbours).
2. **Table.** The supporting plane by RANSAC over the scene cloud (normal within
   ``MAX_TILT_DEG`` of the base's up axis when ``camera_from_base`` is given; facing the camera
   otherwise). Its points are removed from the scene cloud; what stays near the object is the
   clutter the gripper must not hit. Without a visible table (the mask fills the image) the
   table is taken at the object's lowest point along the base's up axis, which needs
   ``camera_from_base``.
3. **Object frame.** Origin on the table below the partial cloud's centroid, ``z`` up, ``x`` the
   horizontal part of the camera's optical axis (the completion's view frame,
   :func:`cograsp.datagen.completion.world_from_view`). The object's canonical frame is unknown
   to a robot: every output in "object" coordinates is in this table-aligned frame.
4. **Complete** the partial cloud (``complete.method``: learned by default, the shipped net).
5. **Human region**: the predictor's per-point probability on the completed cloud
   (:mod:`cograsp.training.affordance`; ``region.model``, by default the shipped predictor for
   the completion: ``region_net_camera.pt``, trained on learned completions of rendered views
   too, for ``learned``); the points at or above its threshold steer the hands.
6. **Hands**: ``n_hands`` hand grasps synthesised on the completed cloud (cloud mode), steered to
   the predicted region -- the predicted human grasps the robot must leave room for.
7. **Robot candidates**: antipodal 2F-85 grasps with contacts on the completed cloud, collision
   checked against the cloud, the table and the scene's other points.
8. **Prune**: the pruning net's ĉ of every (candidate, hand) pair, aggregated per candidate
   (``select.aggregate``), ranked among the ``select.quality_share`` best-quality candidates.

The settings are the pipeline's own config sections (``complete``, ``region``, ``robot``,
``hands``, ``select``), so a run and an inference share one vocabulary.
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.config import Config
from cograsp.errors import ConfigError, DataError

TABLE_DISTANCE_M = 0.008  # a scene point within this of the table plane is the table
MAX_TILT_DEG = 20.0  # largest angle between the fitted table normal and the base's up axis
RANSAC_ITERATIONS = 256
MIN_TABLE_POINTS = 200  # fewer inliers than this: no table found
SCENE_RADIUS_M = 0.25  # scene points farther than this from the object are not obstacles
MAX_SCENE_POINTS = 30_000  # scene points used (a seeded random subset of larger clouds)
MAX_OBJECT_POINTS = 20_000  # partial-cloud points kept (a seeded random subset)
MIN_OBJECT_POINTS = 32  # fewer masked pixels with depth than this: nothing to complete
MAX_DEPTH_M = 10.0  # a median masked depth above this is not metres (likely millimetres)
MIN_DEPTH_M = 0.05
MAX_PNG_METRES = 10  # a 16-bit depth PNG whose largest value is at most this holds metres, not mm
INFER_HAND_ROUNDS = 2  # hand synthesis rounds at most (hands.rounds is for datasets)
INFER_HAND_BATCH = 16  # hands optimised per round at least (4 per hand asked for if more);
# one round of 32 was 0.94x the total in 0.82x the hand time (benchmarks/infer.py
# --hand-batches 16x2,32x1, BENCHMARKS.md), not taken: it changes every camera-fed table
INFER_HAND_PARALLEL = 2  # hand rounds optimised side by side on threads, at most torch's thread
# count (the hands are the same as one after the other; a second round, when needed, then runs
# on the second core: benchmarks/infer.py --hand-parallel 1,2, BENCHMARKS.md)
INFER_HAND_STEPS = 80  # Adam steps per hand round at most (hands.steps, 150, is for datasets):
# on the main job's 8 scene frames 80 steps accepted as many hands as 150 (19 vs 18 of 32)
# in 0.53x the hand time, side by side (benchmarks/infer.py --hand-steps; BENCHMARKS.md)
INFER_SCORE_ALL = False  # the net scores only the quality gate's candidates (the same ranking;
# True scores every candidate, as datasets do: benchmarks/infer.py --score-all compares both)
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
FRAMES = ("object", "camera", "base")
STEPS = ("lift and find the table", "complete", "predict the human region", "synthesise hands",
         "sample robot grasps", "score with the pruning net")  # the progress callback's names


# ---------------------------------------------------------------------------------------------
# Inputs: loading and checking
# ---------------------------------------------------------------------------------------------
def load_depth(path: str | Path) -> np.ndarray:
    """(H, W) float64 depth in metres from a 16-bit PNG in millimetres or a ``.npy`` in metres
    (0 = no measurement). Raises DataError naming the file for anything else."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth image not found")
    if path.suffix.lower() == ".npy":
        depth = _read_npy(path)
        if depth.dtype.kind not in "fiu":
            raise DataError(f"{path}: depth must be numeric, got dtype {depth.dtype}")
        if depth.dtype.kind in "iu":
            raise DataError(f"{path}: an integer .npy depth ({depth.dtype}) is ambiguous; save metres "
                            "as float, or millimetres as a 16-bit PNG")
        return np.asarray(depth, np.float64)
    if path.suffix.lower() == ".png":
        image = _read_png(path)
        if image.dtype != np.uint16:
            raise DataError(f"{path}: a PNG depth must be 16-bit (millimetres), got {image.dtype}")
        top = int(image.max()) if image.size else 0
        if 0 < top <= MAX_PNG_METRES:  # metres rounded to integers: 0, 1, 2 ... mm in the file
            raise DataError(f"{path}: the largest depth in this 16-bit PNG is {top} mm: a depth PNG holds "
                            "millimetres (these look like metres rounded to integers); save millimetres, "
                            "or metres as float in a .npy")
        return image.astype(np.float64) / 1000.0
    raise DataError(f"{path}: depth must be a 16-bit PNG (mm) or a .npy (m), got {path.suffix or 'no suffix'}")


def load_mask(path: str | Path) -> np.ndarray:
    """(H, W) int64 instance mask from a PNG (8 or 16 bit, one channel) or a ``.npy``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: instance mask not found")
    if path.suffix.lower() == ".npy":
        mask = _read_npy(path)
    else:
        mask = _read_png(path)
    if mask.ndim != 2:
        raise DataError(f"{path}: an instance mask must have one channel, got shape {mask.shape}")
    if mask.dtype.kind not in "biu":
        raise DataError(f"{path}: an instance mask must hold integer ids, got dtype {mask.dtype}")
    return np.asarray(mask, np.int64)


def _read_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)  # no pickles: an array file only
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a readable .npy array: {exc}") from None


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            array = np.asarray(image)
    except OSError as exc:
        raise DataError(f"{path}: not a readable PNG: {exc}") from None
    if mode in ("I;16", "I;16B", "I;16L"):
        return array.astype(np.uint16)
    if mode == "I":  # some writers store 16-bit data as 32-bit
        if array.min() < 0 or array.max() > 65535:
            raise DataError(f"{path}: 32-bit PNG values outside 0..65535")
        return array.astype(np.uint16)
    return array


def load_intrinsics(source: str | Path | Mapping[str, Any]):
    """:class:`~cograsp.datagen.camera.Intrinsics` from a JSON file or a mapping with ``fx, fy,
    cx, cy, width, height`` (pixels). Raises ConfigError naming every missing or bad key."""
    from cograsp.datagen.camera import Intrinsics

    where = "intrinsics"
    if not isinstance(source, Mapping):
        path = Path(source)
        where = str(path)
        if not path.is_file():
            raise ConfigError(f"{path}: intrinsics file not found")
        try:
            source = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(source, Mapping):
            raise ConfigError(f"{path}: expected a JSON object with {', '.join(INTRINSICS_KEYS)}")
    missing = [k for k in INTRINSICS_KEYS if k not in source]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(missing)} (need {', '.join(INTRINSICS_KEYS)}, pixels)")
    try:
        values = {k: float(source[k]) for k in INTRINSICS_KEYS}
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {', '.join(INTRINSICS_KEYS)} must be numbers") from None
    for k in ("width", "height"):
        if values[k] != int(values[k]):
            raise ConfigError(f"{where}: {k} must be an integer, got {source[k]!r}")
    try:
        return Intrinsics(int(values["width"]), int(values["height"]), values["fx"], values["fy"],
                          values["cx"], values["cy"], near=1e-3, far=1e3)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_transform(source: str | Path | np.ndarray, name: str = "camera_from_base") -> np.ndarray:
    """(4, 4) float64 rigid transform from a JSON file (a 4x4 nested list, or an object with
    that list under ``name`` or ``matrix``), a ``.npy`` file, or an array."""
    where = name
    if isinstance(source, (str, Path)):
        path = Path(source)
        where = str(path)
        if not path.is_file():
            raise ConfigError(f"{path}: {name} file not found")
        if path.suffix.lower() == ".npy":
            source = np.load(path, allow_pickle=False)
        else:
            try:
                doc = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"{path}: not valid JSON: {exc}") from None
            source = doc.get(name, doc.get("matrix")) if isinstance(doc, Mapping) else doc
    try:
        t = np.asarray(source, np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {name} must be a 4x4 matrix of numbers") from None
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise ConfigError(f"{where}: {name} must be a finite 4x4 matrix, got shape {t.shape}")
    r = t[:3, :3]
    if (not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(r) - 1.0) > 1e-4
            or not np.allclose(t[3], [0, 0, 0, 1])):
        raise ConfigError(f"{where}: {name} is not a rigid transform (rotation not orthonormal "
                          "with det +1, or last row not 0 0 0 1)")
    if np.abs(t[:3, 3]).max() > 50.0:
        raise ConfigError(f"{where}: {name} translation {t[:3, 3].round(3).tolist()} is over 50 m: "
                          "give metres, not millimetres")
    return t


def object_mask(mask: np.ndarray, instance: int | None, where: str = "the mask") -> np.ndarray:
    """(H, W) bool pixels of ``instance`` in an instance mask (``None``: every non-zero pixel
    of a binary mask). ``where`` names the mask in errors (its file)."""
    mask = np.asarray(mask)
    ids = np.unique(mask[mask > 0])
    listed = f"{', '.join(map(str, ids[:8]))}{'...' if len(ids) > 8 else ''}"
    if instance is None:
        if len(ids) > 1:
            raise DataError(f"{where} holds {len(ids)} instance ids ({listed}): name one with --instance")
        return mask > 0  # an empty mask: check_inputs says so, after the image sizes
    if len(ids) and int(instance) not in ids:
        raise DataError(f"{where}: no pixel has instance id {int(instance)}; its ids are {listed}")
    return mask == int(instance)


def check_inputs(depth: np.ndarray, intrinsics, mask: np.ndarray) -> None:
    """One clear error per bad input: shapes that differ, non-finite or negative depth, depth
    that is not in metres, an empty mask, a mask without depth."""
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    size = (intrinsics.height, intrinsics.width)
    if depth.ndim != 2:
        raise DataError(f"depth must be one (H, W) image, got shape {depth.shape}")
    if depth.shape != size:
        raise DataError(f"depth is {depth.shape[1]} x {depth.shape[0]} pixels but the intrinsics say "
                        f"{size[1]} x {size[0]}")
    if mask.shape != depth.shape:
        raise DataError(f"mask is {mask.shape[1]} x {mask.shape[0]} pixels but the depth is "
                        f"{depth.shape[1]} x {depth.shape[0]}")
    if not mask.any():
        raise DataError("the object's mask is empty: no pixel belongs to the object")
    if np.isnan(depth).any() or np.isinf(depth).any():
        raise DataError("depth holds NaN or inf; mark missing measurements with 0")
    if (depth < 0).any():
        raise DataError(f"depth holds negative values (min {depth.min():.4g}); mark missing ones with 0")
    valid = mask & (depth > 0)
    if valid.sum() < MIN_OBJECT_POINTS:
        raise DataError(f"only {int(valid.sum())} of the mask's {int(mask.sum())} pixels have depth "
                        f"(need {MIN_OBJECT_POINTS}): the object is not measured")
    median = float(np.median(depth[valid]))
    if median > MAX_DEPTH_M:
        raise DataError(f"the object's median depth is {median:.4g}: that is not metres (millimetres? "
                        "pass a 16-bit PNG in mm, or a .npy in metres)")
    if median < MIN_DEPTH_M:
        raise DataError(f"the object's median depth is {median:.4g} m, closer than {MIN_DEPTH_M} m: "
                        "depth in the wrong unit (kilometres?) or a bad image")


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame to infer on. depth (H, W) float64 metres, 0 = none; mask (H, W) bool,
    the object's pixels; camera_from_base (4, 4) or None; source says where it came from."""

    depth: np.ndarray
    intrinsics: Any
    mask: np.ndarray
    camera_from_base: np.ndarray | None = None
    source: str = ""
    object_id: str = ""  # known for a rendered scene: lets the output say whether the net saw it


def scene_frame(scene: str | Path, view: int, instance: int | str) -> CameraFrame:
    """A rendered cluttered scene (``RUN/scenes/ID`` or its ``scene.h5``) as a camera frame:
    view ``view``'s depth and the pixels of ``instance`` (a segmentation key, 1-based, or an
    object id of the scene). The scene's world (table top at z = 0) serves as the base frame.
    The segmentation's table and background labels are not used: the table is found as it
    would be on a real frame."""
    from cograsp.datagen.camera import Intrinsics
    from cograsp.store import read_file

    path = Path(scene)
    path = path / "scene.h5" if path.is_dir() else path
    arrays, attrs = read_file(path, "scene")
    ids = json.loads(attrs["object_ids"])
    n_views = len(arrays["depth"])
    if not 0 <= view < n_views:
        raise ConfigError(f"{path}: view {view} out of range (the scene has {n_views} views)")
    if isinstance(instance, str) and not instance.isdigit():
        if instance not in ids:
            raise ConfigError(f"{path}: object {instance!r} is not in the scene ({', '.join(ids)})")
        key = ids.index(instance) + 1
    else:
        key = int(instance)
        if not 1 <= key <= len(ids):
            raise ConfigError(f"{path}: instance {key} out of range: keys 1..{len(ids)} are "
                              + ", ".join(f"{i + 1}={o}" for i, o in enumerate(ids)))
    k = arrays["cameras/intrinsics"]
    intr = Intrinsics(int(attrs["width"]), int(attrs["height"]), float(k[0, 0]), float(k[1, 1]),
                      float(k[0, 2]), float(k[1, 2]))
    seg = arrays["segmentation"][view]
    camera_from_world = np.linalg.inv(arrays["cameras/world_from_camera"][view])
    return CameraFrame(np.asarray(arrays["depth"][view], np.float64), intr, seg == key,
                       camera_from_world, source=f"{path} view {view} instance {key} ({ids[key - 1]})",
                       object_id=ids[key - 1])


# ---------------------------------------------------------------------------------------------
# The table and the object frame
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Table:
    """The supporting plane in the camera frame: unit ``normal`` (up, towards the camera side)
    and ``offset`` with ``normal . p = offset`` on the plane; ``inliers`` points; ``method``:
    ransac | lowest-point."""

    normal: np.ndarray
    offset: float
    inliers: int
    method: str


def fit_table(scene_in_camera: np.ndarray, rng: np.random.Generator, *,
              up_in_camera: np.ndarray | None = None, threshold: float = TABLE_DISTANCE_M,
              iterations: int = RANSAC_ITERATIONS) -> Table | None:
    """The dominant plane of ``scene_in_camera`` (S, 3) by RANSAC, refined by least squares on
    its inliers; with ``up_in_camera`` only planes whose normal is within MAX_TILT_DEG of it.
    The normal is oriented towards the camera (the origin). None when no plane has
    MIN_TABLE_POINTS inliers."""
    pts = np.asarray(scene_in_camera, np.float64)
    if len(pts) < max(3, MIN_TABLE_POINTS):
        return None
    cos_tilt = math.cos(math.radians(MAX_TILT_DEG))
    tri = pts[rng.integers(0, len(pts), size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals[ok] /= norm[ok, None]
    if up_in_camera is not None:
        ok &= np.abs(normals @ up_in_camera) >= cos_tilt
    best, best_count = None, 0
    for i in np.flatnonzero(ok):
        count = int((np.abs((pts - tri[i, 0]) @ normals[i]) <= threshold).sum())
        if count > best_count:
            best, best_count = i, count
    if best is None or best_count < MIN_TABLE_POINTS:
        return None
    inliers = pts[np.abs((pts - tri[best, 0]) @ normals[best]) <= threshold]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    if normal @ (-centre) < 0:  # the camera (the origin) is above the table
        normal = -normal
    if up_in_camera is not None and normal @ up_in_camera < cos_tilt:
        return None
    return Table(normal, float(normal @ centre), len(inliers), "ransac")


def camera_from_object_frame(partial_in_camera: np.ndarray, table: Table) -> np.ndarray:
    """(4, 4) camera_from_object of the inference's object frame (module docstring, step 3)."""
    up = table.normal
    centroid = partial_in_camera.mean(axis=0)
    origin = centroid - up * (up @ centroid - table.offset)  # the centroid dropped onto the table
    axis = np.array([0.0, 0.0, 1.0])  # the optical axis, camera frame
    x = axis - up * (axis @ up)
    if np.linalg.norm(x) < 1e-6:  # looking straight down: image up (-y) on the table
        x = np.array([0.0, -1.0, 0.0]) - up * (-up[1])
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, np.cross(up, x), up, origin
    return out


# ---------------------------------------------------------------------------------------------
# The result
# ---------------------------------------------------------------------------------------------
@dataclass
class Inference:
    """What :func:`infer` found. Object-frame arrays are in the table-aligned object frame.

    camera_from_object, base_from_object (or None) : (4, 4)
    partial : (p, 3) the object's observed points; obstacles : (o, 3) the scene points near it
        that are not table (both object frame)
    points, normals : (n, 3) the completed cloud PC^c; region_prob : (n,) the predicted
        probability that a person holds each point; region : (n,) bool, the points that steered
        the hands
    hands : the predicted human grasps (:class:`~cograsp.datagen.hand_grasps.HandGrasps`)
    robot : every robot candidate (:class:`~cograsp.datagen.robot_grasps.RobotGrasps`)
    scores : (M,) ĉ per candidate (aggregated over the hands); pair_scores : (M, N); the net
        scores only the candidates the quality gate admits (NaN for the others)
    ranking : (R,) candidate rows, best first (the eligible ones: select.quality_share)
    timings : seconds per step; info : settings and outcomes (JSON-serialisable)
    depth, intrinsics : the input image and camera (for viewing; not written)
    """

    camera_from_object: np.ndarray
    base_from_object: np.ndarray | None
    partial: np.ndarray
    obstacles: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    region_prob: np.ndarray
    region: np.ndarray
    hands: Any
    hand_faces: np.ndarray
    robot: Any
    gripper: Any
    scores: np.ndarray
    pair_scores: np.ndarray
    ranking: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    depth: np.ndarray | None = None
    intrinsics: Any = None

    def poses(self, frame: str = "object") -> np.ndarray:
        """(M, 4, 4) every candidate's gripper pose in ``frame`` (object | camera | base):
        ``frame_from_gripper`` (columns b, a x b, a; origin the gripper base, DESIGN.md)."""
        if frame not in FRAMES:
            raise ConfigError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
        object_from_gripper = np.asarray(self.robot.poses, np.float64)
        if frame == "object":
            return object_from_gripper
        if frame == "camera":
            return self.camera_from_object @ object_from_gripper
        if self.base_from_object is None:
            raise ConfigError("base-frame poses need camera_from_base (--camera-from-base)")
        return self.base_from_object @ object_from_gripper

    def ranked(self) -> list[dict[str, Any]]:
        """The ranked grasps as plain records (rank, candidate, ĉ, quality, width, opening,
        poses per frame as nested lists), best first."""
        frames = [f for f in FRAMES if f != "base" or self.base_from_object is not None]
        poses = {f: self.poses(f) for f in frames}
        out = []
        for rank, j in enumerate(self.ranking):
            c_hat = float(self.scores[j])
            out.append({"rank": rank, "candidate": int(j), "c_hat": None if np.isnan(c_hat) else c_hat,
                        "quality": float(self.robot.quality[j]), "width_m": float(self.robot.widths[j]),
                        "opening_m": float(self.robot.openings[j]),
                        **{f"{f}_from_gripper": poses[f][j].round(6).tolist() for f in frames}})
        return out

    def write(self, out_dir: str | Path, *, config_json: str = "{}", seed: int = 0) -> tuple[Path, Path]:
        """``out_dir/inference.h5`` (schema kind ``inference``, docs/schema.md) and
        ``out_dir/grasps.json`` (the ranked grasps and the run's facts), each written atomically."""
        from cograsp.store import write_file

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        m = len(self.robot.poses)
        arrays = {
            "camera_from_object": self.camera_from_object,
            "partial": self.partial.astype(np.float32),
            "obstacles": self.obstacles.astype(np.float32).reshape(-1, 3),
            "completion/points": self.points.astype(np.float32),
            "completion/normals": self.normals.astype(np.float32),
            "completion/region_prob": self.region_prob.astype(np.float32),
            "completion/region": self.region.astype(bool),
            "robot/poses": np.asarray(self.robot.poses, np.float64).reshape(m, 4, 4),
            "robot/poses_in_camera": self.poses("camera").reshape(m, 4, 4),
            "robot/openings": np.asarray(self.robot.openings, np.float64),
            "robot/widths": np.asarray(self.robot.widths, np.float64),
            "robot/quality": np.asarray(self.robot.quality, np.float64),
            "robot/scores": self.scores.astype(np.float32),
            "robot/pair_scores": self.pair_scores.astype(np.float32).reshape(m, len(self.hands.vertices)),
            "robot/ranking": self.ranking.astype(np.int64),
            "hands/vertices": np.asarray(self.hands.vertices, np.float32),
            "hands/faces": self.hand_faces.astype(np.int64),
            "hands/approach": np.asarray(self.hands.approach, np.float32),
        }
        if self.base_from_object is not None:
            arrays["base_from_object"] = self.base_from_object
            arrays["robot/poses_in_base"] = self.poses("base").reshape(m, 4, 4)
        attrs = {"info": json.dumps(self.info, default=float),
                 "timings": json.dumps(self.timings), "gripper_id": str(self.robot.gripper_id)}
        h5 = out_dir / "inference.h5"
        write_file(h5, "inference", arrays, stage="infer", config_json=config_json, seed=seed,
                   object_id=str(self.info.get("source", "")), attrs=attrs)
        doc = {"grasps": self.ranked(), "timings_s": self.timings, **self.info}
        js = out_dir / "grasps.json"
        tmp = js.with_name(f"{js.name}.tmp")
        tmp.write_text(json.dumps(doc, indent=1, default=float))
        tmp.replace(js)
        return h5, js


# ---------------------------------------------------------------------------------------------
# The chain
# ---------------------------------------------------------------------------------------------
def infer(depth: np.ndarray, intrinsics, mask: np.ndarray, *, checkpoint: str | Path | None = None,
          camera_from_base: np.ndarray | None = None, cfg: Config | None = None,
          n_hands: int = 4, seed: int = 0, source: str = "", object_id: str = "",
          progress: Callable[[str], None] | None = None) -> Inference:
    """Ranked human-aware robot grasps of the masked object in one depth image.

    depth : (H, W) float, metres, 0 = no measurement (z-depth along the optical axis)
    intrinsics : :class:`~cograsp.datagen.camera.Intrinsics` or a mapping of fx, fy, cx, cy,
        width, height (pixels)
    mask : (H, W) bool, the object's pixels (:func:`object_mask` for an instance mask)
    checkpoint : the pruning net (.pt, from ``cograsp train``); default: the shipped pretrained
        net (docs/pretrained.md)
    camera_from_base : (4, 4) the robot base in the camera frame (points_in_camera =
        camera_from_base @ points_in_base); gives the up axis and base-frame poses
    cfg : the pipeline config whose complete, region, robot, hands and select sections apply
        (default: the defaults); robot.num candidates; hands.* synthesis settings
    n_hands : predicted human grasps (the paper's selection uses a few)
    seed : every random draw derives from it
    progress : called with each step's name as it starts
    object_id : the object's id when known (a rendered scene): the output then says whether
        the pruning net's training saw it (``info["checkpoint_saw_object"]``: its ĉ flatter it)

    Raises DataError / ConfigError for bad input (one message per problem found first).
    """
    from cograsp.datagen.camera import backproject
    from cograsp.datagen.completion import (
        complete_partial,
        load_completion_net,
        normals_kind,
        transform,
    )
    from cograsp.datagen.gripper import gripper_points, load_gripper
    from cograsp.datagen.hand_grasps import hand_point_ids, synthesize_hand_grasps
    from cograsp.datagen.robot_grasps import sample_robot_grasps
    from cograsp.training.affordance import MIN_REGION_SHARE, load_region_model, predict_points
    from cograsp.training.select import quality_gate, select_grasps
    from cograsp.training.train import load_model

    cfg = cfg or Config()
    if not isinstance(intrinsics, Mapping) and not hasattr(intrinsics, "fx"):
        raise ConfigError("intrinsics missing: give an Intrinsics or a mapping of "
                          + ", ".join(INTRINSICS_KEYS))
    intrinsics = load_intrinsics(intrinsics) if isinstance(intrinsics, Mapping) else intrinsics
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(mask, bool)
    try:
        check_inputs(depth, intrinsics, mask)
    except DataError as exc:  # name the files the frame came from
        raise DataError(f"{source}: {exc}" if source else str(exc)) from None
    if n_hands < 1:
        raise ConfigError(f"n_hands must be >= 1, got {n_hands}")
    from cograsp.training.stage import shipped_checkpoint

    ckpt = Path(checkpoint) if checkpoint is not None else shipped_checkpoint()
    if not ckpt.is_file():
        raise DataError(f"{ckpt}: pruning-net checkpoint not found (make one with `cograsp train`)")
    model = load_model(ckpt)  # a bad checkpoint is refused before any work, not at the last step
    base = None if camera_from_base is None else load_transform(np.asarray(camera_from_base))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1AFE]))
    timings: dict[str, float] = {}

    def step(name: str) -> float:
        if progress is not None:
            progress(name)
        return time.perf_counter()

    # 1-2. clouds and the table
    t = step("lift and find the table")
    partial_cam = backproject(depth, mask, intrinsics).astype(np.float64)
    if len(partial_cam) > MAX_OBJECT_POINTS:
        partial_cam = partial_cam[rng.choice(len(partial_cam), MAX_OBJECT_POINTS, replace=False)]
    scene_cam = backproject(depth, ~mask, intrinsics).astype(np.float64)
    if len(scene_cam) > MAX_SCENE_POINTS:
        scene_cam = scene_cam[rng.choice(len(scene_cam), MAX_SCENE_POINTS, replace=False)]
    up = None if base is None else base[:3, 2] / np.linalg.norm(base[:3, 2])
    table = fit_table(scene_cam, rng, up_in_camera=up)
    if table is None:
        if up is None:
            raise DataError("no table plane found in the scene's depth (fewer than "
                            f"{MIN_TABLE_POINTS} points on one plane outside the mask); pass "
                            "camera_from_base so the table can be placed under the object")
        low = float((partial_cam @ up).min())
        table = Table(up, low, 0, "lowest-point")
    camera_from_object = camera_from_object_frame(partial_cam, table)
    object_from_camera = np.linalg.inv(camera_from_object)
    partial = transform(object_from_camera, partial_cam)
    scene = transform(object_from_camera, scene_cam)
    keep = (scene[:, 2] > TABLE_DISTANCE_M) & (
        np.linalg.norm(scene[:, :2] - partial[:, :2].mean(0), axis=1) < SCENE_RADIUS_M)
    obstacles = scene[keep]
    if (partial[:, 2] < -0.02).mean() > 0.1:
        raise DataError("over 10 % of the object's points lie more than 2 cm below the table "
                        "plane found: the mask or the table fit is wrong")
    timings["table_s"] = time.perf_counter() - t

    # 3-4. completion, in the object (= view) frame: world_from_object = I
    t = step("complete")
    c = cfg.complete
    method = "learned" if c.method == "oracle" else c.method  # no mesh here: no oracle
    net = load_completion_net(c.model or None) if method == "learned" else None
    # the object frame plays the world: world_from_object = I, world_from_camera = object_from_camera
    points, normals = complete_partial(method, partial, np.eye(4), object_from_camera, c.n_points, rng,
                                       object_id=source or "the camera frame", net=net,
                                       merge_view=c.merge_view, seen_normals=c.view_normals)
    points, normals = points.astype(np.float64), normals.astype(np.float64)
    timings["complete_s"] = time.perf_counter() - t

    # 5. where people hold it
    t = step("predict the human region")
    region_model = load_region_model(cfg.region.model or None, completion=method)
    region_prob = predict_points(region_model.net, points, normals, n_points=region_model.n_points, rng=rng)
    threshold = cfg.region.threshold if cfg.region.threshold > 0 else region_model.threshold
    region = region_prob >= threshold
    if region.mean() < MIN_REGION_SHARE:
        region = np.zeros(len(points), bool)
    timings["region_s"] = time.perf_counter() - t

    # 6. predicted human grasps on the completed cloud
    t = step("synthesise hands")
    h = cfg.hands
    hand_model = default_hand_model()
    hands = synthesize_hand_grasps(
        hand_model, None, None, n_hands, rng, points=points, normals=normals,
        region_points=points[region] if region.any() else None, prior=h.prior,
        max_penetration_mm=h.max_penetration_mm, max_object_in_hand_mm=h.max_object_in_hand_mm,
        min_contacts=h.min_contacts, betas_scale=h.betas_scale, off_region=h.off_region,
        force_closure=h.force_closure,
        steps=min(h.steps, INFER_HAND_STEPS),
        # a robot waits for these: a small batch and at most INFER_HAND_ROUNDS rounds; with no
        # hand accepted the candidates are ranked by quality (info ranked_by says so)
        batch=min(h.batch, max(INFER_HAND_BATCH, 4 * n_hands)), rounds=min(h.rounds, INFER_HAND_ROUNDS),
        parallel_rounds=_hand_parallel())
    timings["hands_s"] = time.perf_counter() - t

    # 7. robot candidates from the cloud, against the cloud, the table and the clutter
    t = step("sample robot grasps")
    r = cfg.robot
    gripper = load_gripper(r.gripper)
    robot = sample_robot_grasps(None, None, np.eye(4), gripper, r.num, rng, points=points,
                                normals=normals, friction=r.friction, max_candidates=r.max_candidates,
                                cloud_tolerance_m=r.cloud_tolerance_mm / 1000.0,
                                obstacles=obstacles if len(obstacles) else None)
    timings["robot_s"] = time.perf_counter() - t

    # 8. the pruning net
    t = step("score with the pruning net")
    m = len(robot.poses)
    ranked_by = "c_hat"
    if m and hands.n_accepted == 0:  # nothing to be compatible with: robot quality alone
        ranked_by = "quality (no predicted hand was accepted)"
        eligible = quality_gate(robot.quality, cfg.select.quality_share)
        scores = np.full(m, np.nan, np.float32)
        pair_scores = np.zeros((m, 0), np.float32)
        order = np.argsort(-np.asarray(robot.quality), kind="stable")
        ranking = order[eligible[order]]
    elif m:
        g = gripper_points(gripper, robot.poses, robot.openings, n=r.n_points).astype(np.float32)
        hp = np.asarray(hands.vertices)[:, hand_point_ids(hand_model, h.n_points)].astype(np.float32)
        eligible = quality_gate(robot.quality, cfg.select.quality_share)
        sel = select_grasps(model, points.astype(np.float32), g, hp, top=int(eligible.sum()),
                            aggregate=cfg.select.aggregate, eligible=eligible, score_all=INFER_SCORE_ALL)
        scores, pair_scores, ranking = sel.scores, sel.pair_scores, sel.indices
    else:
        scores = np.zeros(0, np.float32)
        pair_scores = np.zeros((0, len(hands.vertices)), np.float32)
        ranking = np.zeros(0, np.int64)
    timings["score_s"] = time.perf_counter() - t
    timings["total_s"] = float(sum(timings.values()))

    from cograsp.store import sha256_file

    info = {
        "source": source, "object_id": object_id, "checkpoint_saw_object": _net_saw(ckpt, object_id),
        "checkpoint": str(ckpt), "checkpoint_sha256": sha256_file(ckpt),
        "completion": "learned+view" if method == "learned" and c.merge_view else method,
        "completion_model": "" if net is None else str(net.path),
        "normals": normals_kind(method, c.view_normals),
        "region_model": str(region_model.path), "region_threshold": float(threshold),
        "region_share": float(region.mean()),
        "table": {"method": table.method, "inliers": table.inliers,
                  "normal_in_camera": table.normal.round(6).tolist(), "offset_m": table.offset},
        "n_partial": int(len(partial)), "n_obstacles": int(len(obstacles)),
        "robot_outcome": robot.outcome, "robot_message": robot.message, "n_candidates": int(m),
        "hands_outcome": hands.outcome, "hands_message": hands.message,
        "n_hands": int(hands.n_accepted), "ranked_by": ranked_by, "aggregate": cfg.select.aggregate,
        "quality_share": float(cfg.select.quality_share), "seed": int(seed),
        "frames": {"object": "table-aligned: origin on the table under the object, z up, x the "
                             "horizontal part of the camera's optical axis",
                   "camera": "OpenCV (x right, y down, z forward)",
                   "base": "the robot base (camera_from_base given)" if base is not None else "not given"},
    }
    base_from_object = None if base is None else np.linalg.inv(base) @ camera_from_object
    faces = np.asarray(hand_model.faces.cpu().numpy(), np.int64)
    return Inference(camera_from_object, base_from_object, partial, obstacles, points, normals,
                     region_prob, region, hands, faces, robot, gripper, np.asarray(scores, np.float32),
                     np.asarray(pair_scores, np.float32), np.asarray(ranking, np.int64), timings, info,
                     depth=depth, intrinsics=intrinsics)


def _hand_parallel() -> int:
    """Hand rounds side by side: INFER_HAND_PARALLEL, at most the threads torch may use here
    (1 inside a stage's worker, whose numeric libraries the executors pin to one thread)."""
    import torch

    return max(1, min(INFER_HAND_PARALLEL, torch.get_num_threads(), os.cpu_count() or 1))


def default_hand_model():
    """``HandModel.default()`` (the user's MANO file or the open asset), loaded once per file
    for the process: a robot calls infer frame after frame, and the per-model work the hand
    synthesis caches on the model object (the hand's interior radii, 0.15-0.2 s) is then done
    once. Keyed by the file's path, size and modification time, so a replaced file is read
    again. infer only reads the model; callers that modify one (``.to()``) load their own."""
    from cograsp.datagen.hand_model import default_model_path

    path = default_model_path()
    st = Path(path).stat()
    return _hand_model_of(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=2)
def _hand_model_of(path: str, size: int, mtime_ns: int):
    from cograsp.datagen.hand_model import HandModel

    return HandModel.from_file(path)


def _net_saw(checkpoint: Path, object_id: str) -> bool | None:
    """Whether the training of ``checkpoint`` trained on or chose its checkpoint with
    ``object_id`` (its split.json or card: :func:`~cograsp.training.stage.seen_objects`);
    None when the object or the split is unknown."""
    from cograsp.training.stage import seen_objects, split_of

    if not object_id:
        return None
    try:
        split_of(checkpoint)
    except DataError:
        return None
    return object_id in seen_objects(checkpoint)


def infer_frame(frame: CameraFrame, **kwargs: Any) -> Inference:
    """:func:`infer` on a :class:`CameraFrame` (its camera_from_base, source and object id)."""
    kwargs.setdefault("camera_from_base", frame.camera_from_base)
    kwargs.setdefault("source", frame.source)
    kwargs.setdefault("object_id", frame.object_id)
    return infer(frame.depth, frame.intrinsics, frame.mask, **kwargs)
