"""Pick checks of `cograsp infer` on a run's cluttered scenes: Table 2 from a camera frame.

The ``check-scenes`` stage (one unit per scene, ``scenes/<id>/scene_picks.h5``) runs the whole
perception chain of :func:`cograsp.infer.infer` on every view of the scene and every member
object seen with at least ``scene_check.min_points`` points — the depth image and the object's
instance mask, nothing else: no mesh, no annotation — once per completion of
``scene_check.completions``. It maps the grasps from the inference's table-aligned frame into
the true object's frame through the scene's known camera and object poses (the ground truth
the renderer knows; a robot would not need it) and checks, with the same simulation as
``cograsp check``, the P grasps of three methods: CoGrasp (the inference's ranking), the
robot-centric baseline (the same candidates by robot-only quality) and random (P of the same
candidates). P is what the run's own selection keeps for that object.

Every check of an object meets the run's trials for it (``check/trials`` seeded by the object):
the same object yaws and shifts, robot placements and people's hands (the run's ``hands.h5``,
made on the true mesh) as the oracle-fed checks in ``picks.h5`` / ``picks_baseline.h5``, so
:func:`scene_table2` compares perception-fed and oracle-fed rows pick by pick. The object is
checked alone, in the resting pose nearest its scene pose (:func:`check_pose`); an object
leaning on a neighbour more than :data:`MAX_TILT_DEG` from any resting pose is listed, not
checked. The clutter shapes what the camera sees and which candidates survive the collision
check against it; the pick itself is of the object alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.errors import ConfigError, DataError
from cograsp.labelers.picks import TRIAL_ARRAYS
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.schema import Dataset, FileKind
from cograsp.schema import register as register_kind
from cograsp.seeds import rng_for
from cograsp.stages import Product, Stage, UnitContext, register
from cograsp.store import read_file

METHODS = ("cograsp", "robot-centric", "random")
MAX_TILT_DEG = 20.0  # an object leaning further from its nearest resting pose is not checked alone

# the PickResults arrays that belong to the trials, not the grasps: stored once per block
BLOCK_TRIAL_ARRAYS = (*TRIAL_ARRAYS, "world_from_robot")


def _scene_picks_kind() -> FileKind:
    from cograsp.labelers.picks import PICKS

    per_grasp = [d for d in PICKS.datasets if d.path not in BLOCK_TRIAL_ARRAYS]
    per_block = [d for d in PICKS.datasets if d.path in BLOCK_TRIAL_ARRAYS]
    rows = tuple(dataclasses.replace(d, shape=("R", *d.shape[1:])) for d in per_grasp)
    blocks = tuple(dataclasses.replace(d, path=f"blocks/{d.path}", shape=("B", *d.shape))
                   for d in per_block)
    kind = FileKind(
        kind="scene_picks", filename="scene_picks.h5", stage="check-scenes", unit="scene",
        doc="Pick checks of `cograsp infer` on every view and visible object of a cluttered scene: per "
            "block (view, object, completion, method) the checked grasps of CoGrasp's ranking, the "
            "robot-centric baseline and random (rows, `block` says whose), under the run's trials of "
            "that object (the per-trial arrays, per block).",
        datasets=(
            *rows,
            Dataset("block", "i8", ("R",), "block of each checked grasp"),
            Dataset("blocks/view", "i8", ("B",), "scene view inferred on"),
            Dataset("blocks/object", "i8", ("B",), "member object, index into attr object_ids"),
            Dataset("blocks/completion", "i8", ("B",), "index into attr completions"),
            Dataset("blocks/method", "i8", ("B",), "index into attr methods"),
            Dataset("blocks/candidates", "i8", ("B",), "robot candidates the inference sampled"),
            Dataset("blocks/tilt_deg", "f8", ("B",), "rotation from the scene pose to the pose checked, degrees"),
            Dataset("blocks/world_from_object", "f8", ("B", 4, 4), "the object pose checked", "world<-object"),
            *blocks,
        ),
        attrs={"object_ids": "JSON list of the scene's members", "completions": "JSON list",
               "methods": "JSON list: cograsp, robot-centric, random",
               "frames": "JSON list, one per (view, object, completion) inferred: n_candidates, n_hands, "
                         "ranked_by, timings, checkpoint",
               "skipped": "JSON list of {view, object, completion, reason}: frames not checked, and why",
               "failure_types": PICKS.attrs["failure_types"], "params": PICKS.attrs["params"]},
    )
    register_kind(kind)
    return kind


SCENE_PICKS = _scene_picks_kind()


def _up_in_object(world_from_object: np.ndarray) -> np.ndarray:
    return np.asarray(world_from_object, np.float64)[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def check_pose(rec: ObjectRecord, scene_pose: np.ndarray) -> tuple[np.ndarray, float]:
    """The pose to check the object alone in, and its tilt from ``scene_pose`` (degrees).

    A drop leaves an object on another face than its most stable one (a can on its side) or
    leaning on a neighbour (a tilt no resting pose has, which alone would topple). The check
    uses the object's resting pose (``rec.world_from_object`` or one of ``rec.resting_poses``)
    whose up axis is nearest the scene pose's, reached from the scene pose by the smallest
    rotation (so the camera's grasps keep their approach as far as the face allows) and set
    down on the table (lowest volume vertex at z = 0). The tilt is that rotation's angle:
    0 for an object left on a resting face."""
    from scipy.spatial.transform import Rotation

    scene_pose = np.asarray(scene_pose, np.float64)
    up = _up_in_object(scene_pose)
    poses = [np.asarray(rec.world_from_object, np.float64), *np.asarray(rec.resting_poses, np.float64)]
    nearest = max(poses, key=lambda pose: float(_up_in_object(pose) @ up))
    rest_up_in_world = scene_pose[:3, :3] @ _up_in_object(nearest)
    turn, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [rest_up_in_world])
    pose = np.eye(4)
    pose[:3, :3] = turn.as_matrix() @ scene_pose[:3, :3]
    pose[:3, 3] = scene_pose[:3, 3]
    z = rec.volume_vertices @ pose[:3, :3].T + pose[:3, 3]
    pose[2, 3] -= float(z[:, 2].min())
    tilt = math.degrees(math.acos(float(np.clip(rest_up_in_world[2], -1.0, 1.0))))
    return pose, tilt


def _infer_seed(seed: int, scene: str, view: int, oid: str) -> int:
    return int(rng_for(seed, f"{scene}/view-{view}/{oid}", "check-scenes/infer").integers(2**31))


def scene_picks_stage(ctx: UnitContext) -> Product:
    """Infer, map and check every (view, visible object, completion) of one scene."""
    from cograsp.infer import infer_frame, scene_frame
    from cograsp.labelers.check_stage import _pick_inputs
    from cograsp.labelers.picks import FAILURE_TYPES, check_picks
    from cograsp.training.stage import checkpoint_for, report_objects, resolve_checkpoint

    cfg, sc = ctx.cfg, ctx.cfg.scene_check
    scene_path = ctx.run.path(ctx.unit, "scene")
    arrays, attrs = ctx.read("scene")
    ids = json.loads(attrs["object_ids"])
    n_views = len(arrays["depth"])
    views = range(n_views if sc.views == 0 else min(sc.views, n_views))
    net = resolve_checkpoint(cfg.select.checkpoint)  # the run's selections (oracle-fed rows)
    camera_net = resolve_checkpoint(sc.checkpoint) if sc.checkpoint else net  # infer's ranking
    unseen = set(ids)
    for n in {net, camera_net}:
        if n.suffix != ".json":
            unseen &= set(report_objects(n, list(ids)))
    rows: list[dict[str, np.ndarray]] = []
    blocks: list[dict[str, Any]] = []
    frames, skipped, params = [], [], {}
    for k, oid in enumerate(ids):
        def skip(view: int, completion: str, reason: str, k=k) -> None:
            skipped.append({"view": view, "object": k, "completion": completion, "reason": reason})

        if oid not in unseen:
            for v in views:
                skip(v, "", "the selecting or the camera-fed pruning net trained on it or chose its checkpoint with it")
            continue
        rec, hand_mesh, sel_poses, _ = _pick_inputs(lambda kind, oid=oid: ctx.read(kind, oid), baseline=False)
        p = len(sel_poses)
        world_from_true = np.asarray(arrays["world_from_object"][k], np.float64)
        pose, tilt = check_pose(rec, world_from_true)
        checked_rec = dataclasses.replace(rec, world_from_object=pose)
        why = ("the run's selection keeps no grasp of it" if p == 0 else
               f"leaning in the scene: its nearest resting pose is {tilt:.0f} deg away (a check of the "
               f"object alone needs one within {MAX_TILT_DEG:.0f})" if tilt > MAX_TILT_DEG else None)
        for v in views:
            visible = int(arrays["cloud/visible_pixels"][k, v])
            if why is not None:  # the same for every view
                skip(v, "", why)
                continue
            if visible < sc.min_points:
                skip(v, "", f"{visible} visible points (fewer than scene_check.min_points = {sc.min_points})")
                continue
            frame = scene_frame(scene_path, v, k + 1)
            for ci, completion in enumerate(sc.completions):
                run_cfg = dataclasses.replace(cfg, complete=dataclasses.replace(cfg.complete, method=completion))
                try:
                    res = infer_frame(frame, checkpoint=checkpoint_for(camera_net, oid), cfg=run_cfg,
                                      n_hands=sc.hands, seed=_infer_seed(cfg.run.seed, ctx.unit, v, oid))
                except DataError as exc:
                    skip(v, completion, f"infer: {exc}")
                    continue
                m = len(res.robot.poses)
                frames.append({"view": v, "object": k, "completion": completion, "n_candidates": m,
                               "n_hands": int(res.info["n_hands"]), "ranked_by": res.info["ranked_by"],
                               "timings_s": res.timings, "checkpoint": res.info["checkpoint"]})
                if m == 0:
                    skip(v, completion, f"infer found no robot grasp ({res.info['robot_outcome']})")
                    continue
                object_from_gripper = np.linalg.inv(world_from_true) @ res.poses("base")
                q = min(p, m)
                picks = {
                    "cograsp": np.asarray(res.ranking[:q], np.int64),
                    "robot-centric": np.argsort(-np.asarray(res.robot.quality), kind="stable")[:q],
                    "random": np.sort(rng_for(cfg.run.seed, f"{ctx.unit}/view-{v}/{oid}/{completion}",
                                              "check-scenes/random").choice(m, size=q, replace=False)),
                }
                for mi, method in enumerate(METHODS):
                    chosen = picks[method]
                    results = check_picks(checked_rec, object_from_gripper[chosen],
                                          np.asarray(res.robot.openings)[chosen], hand_mesh,
                                          rng_for(cfg.run.seed, oid, "check/trials"), trials=cfg.check.trials,
                                          execution_noise=tuple(cfg.check.execution_noise))
                    params = results.params
                    out = results.to_arrays()
                    rows.append({n: out[n] for n in out if n not in BLOCK_TRIAL_ARRAYS})
                    blocks.append({"view": v, "object": k, "completion": ci, "method": mi, "candidates": m,
                                   "tilt_deg": tilt, "world_from_object": pose,
                                   **{n: out[n] for n in BLOCK_TRIAL_ARRAYS}})
    return Product(_pack(rows, blocks, cfg.check.trials),
                   {"object_ids": json.dumps(ids), "completions": json.dumps(list(sc.completions)),
                    "methods": json.dumps(list(METHODS)), "frames": json.dumps(frames, default=float),
                    "skipped": json.dumps(skipped), "failure_types": json.dumps(FAILURE_TYPES),
                    "params": json.dumps(params, default=float)})


def _pack(rows: list[dict[str, np.ndarray]], blocks: list[dict[str, Any]], trials: int) -> dict[str, np.ndarray]:
    """The file's datasets: grasp rows concatenated (``block`` says whose), blocks stacked."""
    from cograsp.labelers.picks import PICKS

    out: dict[str, np.ndarray] = {}
    shapes = {d.path: d for d in PICKS.datasets}
    dims = {"T": trials}
    for name, d in shapes.items():
        if name in BLOCK_TRIAL_ARRAYS:
            continue
        empty = np.zeros((0, *(dims.get(s, s) for s in d.shape[1:])), np.dtype(d.dtype))
        out[name] = np.concatenate([r[name] for r in rows]) if rows else empty
    out["block"] = np.concatenate([np.full(len(r["failure"]), b, np.int64) for b, r in enumerate(rows)]) \
        if rows else np.zeros(0, np.int64)
    for key, dtype in (("view", np.int64), ("object", np.int64), ("completion", np.int64),
                       ("method", np.int64), ("candidates", np.int64), ("tilt_deg", np.float64)):
        out[f"blocks/{key}"] = np.asarray([b[key] for b in blocks], dtype).reshape(len(blocks))
    out["blocks/world_from_object"] = np.asarray([b["world_from_object"] for b in blocks], np.float64).reshape(-1, 4, 4)
    for name in BLOCK_TRIAL_ARRAYS:
        d = shapes[name]
        empty = np.zeros((0, *(dims.get(s, s) for s in d.shape)), np.dtype(d.dtype))
        out[f"blocks/{name}"] = np.stack([b[name] for b in blocks]) if blocks else empty
    return out


@dataclasses.dataclass(frozen=True)
class SceneBlock:
    """One checked (scene, view, object, completion, method) and its pick results."""

    scene: str
    view: int
    object_id: str
    completion: str
    method: str
    candidates: int
    tilt_deg: float
    results: Any  # PickResults

    @property
    def frame(self) -> str:
        return f"{self.scene} view {self.view} {self.object_id}"


def read_scene_picks(path: Path, scene: str) -> tuple[list[SceneBlock], list[dict[str, Any]], list[dict[str, Any]]]:
    """The blocks of one ``scene_picks.h5`` as :class:`SceneBlock` (PickResults each), its
    skipped frames and its inferred frames (object indices resolved to ids)."""
    from cograsp.labelers.picks import PickResults

    arrays, attrs = read_file(path, "scene_picks")
    ids = json.loads(attrs["object_ids"])
    completions, methods = json.loads(attrs["completions"]), json.loads(attrs["methods"])
    out = []
    for b in range(len(arrays["blocks/view"])):
        sel = arrays["block"] == b
        per = {n: arrays[n][sel] for n in arrays if not n.startswith("blocks/") and n != "block"}
        per.update({n: arrays[f"blocks/{n}"][b] for n in BLOCK_TRIAL_ARRAYS})
        oid = ids[int(arrays["blocks/object"][b])]
        results = PickResults.from_arrays(per, {**attrs, "object_id": oid})
        out.append(SceneBlock(scene, int(arrays["blocks/view"][b]), oid,
                              completions[int(arrays["blocks/completion"][b])],
                              methods[int(arrays["blocks/method"][b])], int(arrays["blocks/candidates"][b]),
                              float(arrays["blocks/tilt_deg"][b]), results))

    def named(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{**e, "object": ids[e["object"]], "scene": scene} for e in entries]

    return out, named(json.loads(attrs["skipped"])), named(json.loads(attrs["frames"]))


def scene_label(method: str, completion: str) -> str:
    return f"{'CoGrasp' if method == 'cograsp' else method}, from the camera ({completion} completion)"


ORACLE_FED = {"cograsp": "CoGrasp, oracle-fed (the run's own selection; mesh)",
              "robot-centric": "robot-centric, oracle-fed (mesh)"}


def scene_table2(run: RunFolder, out_dir: Path | None = None,
                 scenes: Sequence[str] | None = None) -> tuple[Path, Path, dict[str, Any]]:
    """Table 2 of the camera-fed picks (``scene_picks.h5`` of every scene, or ``scenes``)
    beside the run's oracle-fed checks of the same objects, frame by frame.

    A *frame* is one (scene, view, object). Per completion, the rows cover the frames where it
    inferred a grasp (``<out_dir>/<completion>/table2.md`` and ``.json``); the oracle-fed rows
    count the run's checks of each frame's object once per frame (the same trials), so they
    weigh objects as the frames do. ``<out_dir>/summary.md`` and ``summary.json`` put the
    overall rows side by side with each completion's coverage (frames inferred, frames with a
    grasp): a frame where a completion finds no grasp is a frame a robot could not pick from,
    listed, never hidden. Default ``out_dir``: ``<run>/reports/scenes``.
    Returns (summary.md, summary.json, {completion: {row label: summary}}).
    """
    from cograsp.labelers.picks import PickResults, _pct, same_trials, summarise_picks, write_table2

    have = sorted(run.units("scene_picks"))
    chosen = list(scenes) if scenes is not None else have
    missing = [s for s in chosen if s not in have]
    if missing or not chosen:
        raise DataError(f"{run.root}: no scene_picks.h5 for {', '.join(missing) or 'any scene'}; run "
                        f"`cograsp evaluate scenes --run {run.root}` (the run needs rendered scenes: "
                        "render.scenes > 0)")
    blocks, skipped, inferred = [], [], []
    completions: list[str] = []
    for sid in chosen:
        b, s, f = read_scene_picks(run.path(sid, "scene_picks"), sid)
        blocks += b
        skipped += s
        inferred += f
        completions += [e["completion"] for e in f if e["completion"] not in completions]
    by_frame: dict[str, dict[tuple[str, str], SceneBlock]] = {}
    for blk in blocks:
        by_frame.setdefault(blk.frame, {})[(blk.completion, blk.method)] = blk

    def frame_of(e: dict[str, Any]) -> str:
        return f"{e['scene']} view {e['view']} {e['object']}"

    never = {frame_of(e): e["reason"] for e in skipped if not e["completion"]}
    cache: dict[tuple[str, str], PickResults] = {}

    def load(oid: str, kind: str) -> PickResults:
        if (oid, kind) not in cache:
            a, at = read_file(run.path(oid, kind), kind)
            cache[(oid, kind)] = PickResults.from_arrays(a, {**at, "object_id": oid})
        return cache[(oid, kind)]

    out_dir = Path(out_dir) if out_dir else run.reports / "scenes"
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries: dict[str, dict[str, Any]] = {}
    coverage: dict[str, dict[str, Any]] = {}
    for c in completions:
        full = {f: d for f, d in by_frame.items() if all((c, m) in d for m in METHODS)}
        inferred_c = sorted({frame_of(e) for e in inferred if e["completion"] == c})
        unchecked = dict(never)
        unchecked.update({frame_of(e): e["reason"] for e in skipped if e["completion"] == c})
        coverage[c] = {"frames": len(set(inferred_c) | set(unchecked)), "inferred": len(inferred_c),
                       "checked": len(full), "not_checked": unchecked}
        if not full:
            continue
        results: dict[str, dict[str, PickResults]] = {}
        categories: dict[str, str] = {}
        for f, d in sorted(full.items()):
            oid = d[(c, "cograsp")].object_id
            categories[f] = read_file(run.path(oid, "object"), "object")[1]["category"]
            for method, kind in (("cograsp", "picks"), ("robot-centric", "picks_baseline")):
                results.setdefault(ORACLE_FED[method], {})[f] = load(oid, kind)
            for method in METHODS:
                r = d[(c, method)].results
                if not same_trials(r, load(oid, "picks")):
                    raise DataError(f"{run.root}: {f}: the camera-fed checks and picks.h5 of {oid} met "
                                    "different trials; rerun `cograsp evaluate scenes --run ... --force`")
                results.setdefault(scene_label(method, c), {})[f] = r
        summary = {label: summarise_picks(r, categories) for label, r in results.items()}
        order = [ORACLE_FED["cograsp"], scene_label("cograsp", c), ORACLE_FED["robot-centric"],
                 scene_label("robot-centric", c), scene_label("random", c)]
        tilted = {f: full[f][(c, "cograsp")].tilt_deg for f in sorted(full) if full[f][(c, "cograsp")].tilt_deg > 1.0}
        by_quality = sorted(frame_of(e) for e in inferred if e["completion"] == c and e["ranked_by"] != "c_hat"
                            and frame_of(e) in full)
        notes = [
            f"{len(full)} of {coverage[c]['frames']} frames (scene, view, object) checked with {c} completion: "
            "cograsp infer on the depth image and the instance mask alone (no mesh, no annotation), each "
            "grasp mapped into the true object's frame by the scene's camera and object poses, then checked "
            "alone under the run's trials of that object (the people: its hands.h5).",
            "Oracle-fed rows: the run's own checks of the same objects (picks.h5, picks_baseline.h5), "
            "counted once per frame. Camera-fed robot-centric and random rows draw from the candidates "
            "infer sampled on the completed cloud, collision-checked against it, the table and the clutter.",
        ]
        if tilted:
            notes.append("Set on their nearest resting face for the check (tilt from the scene pose): "
                         + ", ".join(f"{f} ({t:.0f} deg)" for f, t in tilted.items()) + ".")
        if by_quality:
            notes.append("No predicted hand was accepted, so CoGrasp ranked by quality: " + ", ".join(by_quality) + ".")
        write_table2(summary, out_dir / c, order, unchecked=unchecked, objects=sorted(full), notes=notes)
        summaries[c] = summary

    camera_nets = sorted({str(e.get("checkpoint", "")) for e in inferred})
    lines = ["# Table 2 from a camera: cograsp infer on the run's cluttered scenes", "",
             f"Scenes: {', '.join(chosen)}. One frame is one (scene, view, object); per completion, the "
             "rows cover the frames it inferred a grasp on, beside the run's oracle-fed checks of the same "
             "objects (details and per object: `<completion>/table2.md`).", "",
             "Camera-fed rows ranked by the pruning net " + ", ".join(f"`{n}`" for n in camera_nets)
             + " (`scene_check.checkpoint`, else the run's `select.checkpoint`); oracle-fed rows: the run's "
             "own selections.", "",
             "| completion | frames | inferred on (net never saw it, enough points, not leaning) | "
             "with a grasp, checked |", "|---|---|---|---|"]
    lines += [f"| {c} | {v['frames']} | {v['inferred']} | {v['checked']} |" for c, v in coverage.items()]
    lines += ["", "| completion | method | leaves human grabbing portion (%) | stable (%) | both (%) | picks |",
              "|---|---|---|---|---|---|"]
    for c, summary in summaries.items():
        for label, e in summary.items():
            o = e["overall"]
            lines.append(f"| {c} | {label} | {_pct(o['region_free'])} | {_pct(o['stable'])} | "
                         f"{_pct(o['both'])} | {o['picks']} |")
    md, js = out_dir / "summary.md", out_dir / "summary.json"
    md.write_text("\n".join(lines) + "\n")
    doc = {"scenes": chosen, "camera_nets": camera_nets, "coverage": coverage,
           "overall": {c: {label: e["overall"] for label, e in s.items()} for c, s in summaries.items()}}
    js.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    if not summaries:
        raise DataError(f"{run.root}: no frame of {', '.join(chosen)} got a grasp to check; see {md}")
    return md, js, summaries


def scene_fingerprint(cfg) -> str:
    """The nets the inference loads: the pruning net, the completion net, the region predictor
    of each camera-fed completion (``scene_check.completions``)."""
    from cograsp.stages import model_fingerprint
    from cograsp.training.affordance import shipped_name
    from cograsp.training.stage import PRETRAINED, resolve_checkpoint, select_fingerprint

    regions = sorted({shipped_name(c) for c in cfg.scene_check.completions})
    nets = [select_fingerprint(cfg), model_fingerprint(cfg.complete.model, "completion_net.pt"),
            *[model_fingerprint(cfg.region.model, name) for name in regions]]
    if cfg.scene_check.checkpoint:  # only then, so runs that do not set it keep their hash
        nets.append(model_fingerprint(str(resolve_checkpoint(cfg.scene_check.checkpoint)), PRETRAINED))
    if cfg.complete.view_normals:  # (not in the section's digest: docs of opt(digest=False))
        nets.append("view_normals")
    return json.dumps(nets)


def plan_checked_scenes(cfg, object_ids: list[str]) -> dict[str, list[str]]:
    """The rendered scenes (:func:`~cograsp.datagen.views.plan_scenes`), only those named in
    ``scene_check.scenes`` when it names any (an unknown id is an error)."""
    from cograsp.datagen.views import plan_scenes

    scenes = plan_scenes(cfg, object_ids)
    chosen = cfg.scene_check.scenes
    check_scene_ids(chosen, scenes)
    return {k: v for k, v in scenes.items() if not chosen or k in chosen}


def check_scene_ids(chosen, scenes) -> None:
    """ConfigError naming the ids of ``chosen`` (``scene_check.scenes``) not among ``scenes``."""
    unknown = sorted(set(chosen) - set(scenes))
    if unknown:
        raise ConfigError(f"scene_check.scenes: {', '.join(unknown)} not among the run's scenes "
                          f"({', '.join(sorted(scenes)) or 'none'}; render more with render.scenes)")


register(Stage(name="check-scenes", kind="scene_picks",
               sections=("complete", "region", "robot", "hands", "select", "check", "scene_check"),
               reads=("scene", "object", "robot", "hands", "selection"),
               compute="cograsp.labelers.scene_picks:scene_picks_stage", unit="scene",
               plan="cograsp.labelers.scene_picks:plan_checked_scenes",
               fingerprint="cograsp.labelers.scene_picks:scene_fingerprint",
               help="cograsp infer on every view of the cluttered scenes, its grasps checked on the true object"))

