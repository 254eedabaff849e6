"""Stage glue for partial views, cluttered scenes and completion.

The rendering itself lives in :mod:`cograsp.datagen.render` (pure functions over arrays);
these functions turn an object record into its inputs and a :class:`~cograsp.datagen.render.ViewSet`
into the datasets of ``views.h5`` / ``scene.h5`` (``cograsp.schema``).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import json
import multiprocessing

import numpy as np

from cograsp.config import Config
from cograsp.records import ObjectRecord
from cograsp.stages import Product, Stage, UnitContext, register

_RENDERERS: dict[str, object] = {}


@contextlib.contextmanager
def _renderer(prefer: str):
    """A renderer for one unit of work. Worker processes keep one per backend preference and
    reuse it across objects (starting EGL costs ~0.4 s); the main process (serial executor)
    opens and closes one per call, so it never holds pybullet's one EGL scene per process."""
    from cograsp.datagen.render import Renderer

    if multiprocessing.parent_process() is None:
        with Renderer(prefer) as r:
            yield r
        return
    if prefer not in _RENDERERS:
        r = Renderer(prefer)
        atexit.register(r.close)
        _RENDERERS[prefer] = r
    yield _RENDERERS[prefer]


def _intrinsics(cfg: Config):
    from cograsp.datagen.camera import Intrinsics

    return Intrinsics.d435(cfg.render.width, cfg.render.height)


def _noise(cfg: Config):
    if not cfg.render.noise:
        return None
    from cograsp.datagen.camera import DepthNoise

    return DepthNoise()


def _noise_json(noise) -> str:
    return json.dumps(dataclasses.asdict(noise) if noise is not None else None, default=float)


def _scene_object(rec: ObjectRecord, key: int, world_from_object: np.ndarray | None = None):
    from cograsp.datagen.render import SceneObject

    return SceneObject(key=key, vertices=rec.vertices, faces=rec.faces,
                       world_from_object=rec.world_from_object if world_from_object is None
                       else world_from_object,
                       collision_hulls=list(rec.collision_hulls), mass_kg=rec.mass_kg)


def _view_arrays(views, keys: list[int]) -> dict[str, np.ndarray]:
    """Common datasets of views.h5 / scene.h5 from a ViewSet (objects in ``keys`` order)."""
    clouds = [views.clouds[k] for k in keys]
    single = len(keys) == 1

    def stack(name: str, dtype) -> np.ndarray:
        a = np.stack([np.asarray(getattr(c, name)) for c in clouds]).astype(dtype)
        return a[0] if single else a

    pts_cam = np.concatenate([c.points_in_camera for c in clouds]).astype(np.float32).reshape(-1, 3)
    pts_obj = np.concatenate([c.points_in_object for c in clouds]).astype(np.float32).reshape(-1, 3)
    # offsets of object n are shifted by the points of the objects before it
    shift = np.cumsum([0] + [len(c.points_in_camera) for c in clouds[:-1]])
    offsets = np.stack([np.asarray(c.offsets, np.int64) + s for c, s in zip(clouds, shift, strict=True)])
    return {
        "cameras/world_from_camera": np.asarray(views.world_from_camera, np.float64),
        "cameras/intrinsics": np.asarray(views.intrinsics.matrix(), np.float64),
        "depth": np.asarray(views.depth, np.float32),
        "segmentation": np.asarray(views.segmentation, np.int16),
        "cloud/points_in_camera": pts_cam,
        "cloud/points_in_object": pts_obj,
        "cloud/offsets": offsets[0] if single else offsets,
        "cloud/visible_pixels": stack("visible_pixels", np.int64),
        "cloud/visible_fraction": stack("visible_fraction", np.float32),
        "cloud/occluded": stack("occluded", bool),
    }


def render_stage(ctx: UnitContext) -> Product:
    from cograsp.datagen.render import render_object_views
    from cograsp.errors import DataError

    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    r = ctx.cfg.render
    noise = _noise(ctx.cfg)
    with _renderer(r.renderer) as renderer:
        views = render_object_views(
            _scene_object(rec, 1), r.n_views, _intrinsics(ctx.cfg), ctx.rng(), noise=noise,
            renderer=renderer, radius=(r.radius_min, r.radius_max),
            elevation_deg=(r.elevation_min_deg, r.elevation_max_deg),
            occlusion_threshold=r.occlusion_threshold)
    if not np.asarray(views.clouds[1].visible_pixels).any():  # a camera that never sees it
        raise DataError(
            f"{rec.object_id}: the object is in none of the {r.n_views} rendered views (0 pixels in "
            f"every one): check render.radius_min / radius_max (metres from the object, now "
            f"{r.radius_min:g} / {r.radius_max:g}) and the image size ({r.width} x {r.height})")
    arrays = _view_arrays(views, [1])
    arrays["world_from_object"] = np.asarray(rec.world_from_object, np.float64)
    intr = views.intrinsics
    attrs = {"backend": views.backend, "width": intr.width, "height": intr.height,
             "near": intr.near, "far": intr.far, "noise": _noise_json(noise)}
    return Product(arrays, attrs, {"renderer": views.backend})


def plan_scenes(cfg: Config, object_ids: list[str]) -> dict[str, list[str]]:
    """Scene id -> member objects, drawn from the selection by the run seed (not positions:
    the draw is over the sorted ids, so the same selection always gives the same scenes)."""
    from cograsp.seeds import rng_for

    ids = sorted(object_ids)
    n = min(cfg.render.objects_per_scene, len(ids))
    scenes = {}
    for i in range(cfg.render.scenes):
        sid = f"scene-{i:03d}"
        rng = rng_for(cfg.run.seed, sid, "render/scene-members")
        scenes[sid] = sorted(rng.choice(ids, size=n, replace=False).tolist()) if n else []
    return scenes


def scene_stage(ctx: UnitContext) -> Product:
    from cograsp.datagen.render import drop_objects, render_scene_views

    records = [ObjectRecord.from_arrays(*ctx.read("object", oid)) for oid in ctx.members]
    objects = [_scene_object(rec, i + 1) for i, rec in enumerate(records)]
    r = ctx.cfg.render
    poses = drop_objects(objects, ctx.rng("drop"))
    placed = [_scene_object(rec, i + 1, poses[i + 1]) for i, rec in enumerate(records)]
    noise = _noise(ctx.cfg)
    with _renderer(r.renderer) as renderer:
        views = render_scene_views(placed, r.scene_views, _intrinsics(ctx.cfg), ctx.rng("views"),
                                   noise=noise, renderer=renderer,
                                   occlusion_threshold=r.occlusion_threshold)
    keys = list(range(1, len(records) + 1))
    arrays = _view_arrays(views, keys)
    if len(keys) == 1:  # keep the scene layout (N, ...) even for one object
        for name in ("cloud/offsets", "cloud/visible_pixels", "cloud/visible_fraction", "cloud/occluded"):
            arrays[name] = arrays[name][None]
    arrays["world_from_object"] = np.stack([poses[k] for k in keys]).astype(np.float64)
    intr = views.intrinsics
    attrs = {"object_ids": json.dumps(list(ctx.members)), "backend": views.backend,
             "width": intr.width, "height": intr.height}
    return Product(arrays, attrs, {"renderer": views.backend})


def oracle_completion(rec: ObjectRecord, n_points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """PC^c sampled evenly (area-weighted, then blue-noise thinned) on the object's surface.

    Returns points (n, 3) float32 and outward unit normals (n, 3) float32, object frame, metres.
    Sampled on the repaired volume, whose normals point outwards by construction.
    """
    import trimesh

    volume = trimesh.Trimesh(rec.volume_vertices, rec.volume_faces, process=False)
    # oversample, then farthest-point thin to n for an even spread
    dense, face_idx = trimesh.sample.sample_surface(volume, count=max(8 * n_points, 4096), seed=rng)
    chosen = _farthest_point_indices(np.asarray(dense), n_points, rng)
    points = np.asarray(dense)[chosen]
    normals = np.asarray(volume.face_normals)[face_idx[chosen]]
    return points.astype(np.float32), normals.astype(np.float32)


def _farthest_point_indices(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of ``points`` (P, 3), start drawn from ``rng``."""
    n = min(n, len(points))
    chosen = np.empty(n, np.int64)
    chosen[0] = int(rng.integers(len(points)))
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def complete_stage(ctx: UnitContext) -> Product:
    """PC^c of one object by ``complete.method`` (:mod:`cograsp.datagen.completion`): oracle
    samples the mesh; partial, symmetry and learned start from view ``complete.view`` of
    views.h5 alone (its points and camera pose)."""
    c = ctx.cfg.complete
    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    method = "learned+view" if c.method == "learned" and c.merge_view else c.method
    attrs: dict[str, object] = {"method": method, "view": -1, "model": "", "model_sha256": ""}
    if c.method == "oracle":
        points, normals = oracle_completion(rec, c.n_points, ctx.rng())
        return Product({"points": points, "normals": normals}, {**attrs, "normals": "mesh"})
    from cograsp.datagen.completion import complete_partial, load_completion_net, normals_kind
    from cograsp.errors import DataError

    arrays, _ = ctx.read("views")
    offsets = arrays["cloud/offsets"]
    n_views = len(offsets) - 1
    if not 0 <= c.view < n_views:
        raise DataError(f"{ctx.unit}: complete.view = {c.view}, but views.h5 has {n_views} views")
    pts = arrays["cloud/points_in_object"][offsets[c.view]:offsets[c.view + 1]]
    net = load_completion_net(c.model) if c.method == "learned" else None
    points, normals = complete_partial(
        c.method, pts, arrays["world_from_object"], arrays["cameras/world_from_camera"][c.view],
        c.n_points, ctx.rng(), object_id=f"{ctx.unit} (view {c.view})", net=net,
        merge_view=c.merge_view, seen_normals=c.view_normals)
    attrs.update(view=c.view, normals=normals_kind(c.method, c.view_normals))
    if net is not None:
        attrs.update(model=net.path, model_sha256=net.sha256)
    return Product({"points": points, "normals": normals}, attrs)


def complete_reads(cfg: Config) -> tuple[str, ...]:
    """File kinds the complete stage reads: the views too, unless the oracle samples the mesh."""
    return ("object",) if cfg.complete.method == "oracle" else ("object", "views")


register(Stage(name="render", kind="views", sections=("render",), reads=("object",),
               compute="cograsp.datagen.views:render_stage",
               help="partial views of each object on a table: depth, segmentation, clouds"))
register(Stage(name="scenes", kind="scene", sections=("render",), reads=("object",),
               compute="cograsp.datagen.views:scene_stage", unit="scene",
               plan="cograsp.datagen.views:plan_scenes",
               help="cluttered scenes: objects dropped on a table, settled and rendered"))
def complete_fingerprint(cfg: Config) -> str:
    """The completion net the learned method loads, by content ("" for the other methods), and
    ``complete.view_normals`` where it is on and read (learned, symmetry)."""
    from cograsp.stages import model_fingerprint

    c = cfg.complete
    out = model_fingerprint(c.model, "completion_net.pt") if c.method == "learned" else ""
    if c.view_normals:  # (the import only then: it loads torch)
        from cograsp.datagen.completion import SEEN_NORMAL_METHODS

        out += "+view_normals" if c.method in SEEN_NORMAL_METHODS else ""
    return out


register(Stage(name="complete", kind="completion", sections=("complete",), reads=("object",),
               compute="cograsp.datagen.views:complete_stage", fingerprint="cograsp.datagen.views:complete_fingerprint",
               reads_for="cograsp.datagen.views:complete_reads",
               help="completed clouds PC^c (oracle: sampled from the mesh; partial, symmetry or "
                    "learned: from one partial view)"))
