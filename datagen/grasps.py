"""Stage glue for robot grasps (``robot.h5``), the predicted human grasp region (``region.h5``)
and hand grasps (``hands.h5``); the samplers are :mod:`cograsp.datagen.robot_grasps`,
:mod:`cograsp.training.affordance` and :mod:`cograsp.datagen.hand_grasps`."""

from __future__ import annotations

import json

import numpy as np

from cograsp.records import ObjectRecord
from cograsp.stages import Product, Stage, UnitContext, register


def robot_stage(ctx: UnitContext) -> Product:
    """Sample robot grasps against the table in the object's most probable resting pose; when
    no grasp fits there (a large box lying flat: its thickness is vertical, its other sides
    exceed the stroke), try the next resting poses in order of probability, as a person
    setting the object down for the robot would. The pose used is stored with the grasps.

    ``robot.source``: mesh samples contacts on the repaired volume and checks collisions
    against it; complete and partial (perception-fed: what a robot with a depth camera has)
    take both from a cloud (:func:`robot_cloud`) and never use the mesh, only the resting
    poses for the table."""
    import numpy as np

    from cograsp.datagen.gripper import load_gripper
    from cograsp.datagen.robot_grasps import sample_robot_grasps
    from cograsp.datagen.sdf import VoxelSDF

    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    cfg = ctx.cfg.robot
    gripper = load_gripper(cfg.gripper)
    if cfg.source == "mesh":
        vertices, faces, points, normals = rec.volume_vertices, rec.volume_faces, None, None
        sdf = VoxelSDF.from_mesh(rec.volume_vertices, rec.volume_faces)
    else:  # the cloud is checked against the gripper's link hulls (no field)
        vertices = faces = sdf = None
        points, normals = robot_cloud(ctx)
    poses = [rec.world_from_object] + [p for p in rec.resting_poses
                                       if not np.allclose(p, rec.world_from_object)]
    # another resting pose is used only when it offers a real choice of grasps, not a few
    # edge pinches (e.g. the lip of a can too wide for the stroke, which must stay "no grasp fits")
    enough = max(5, cfg.num // 10)
    tried, chosen = [], None
    for index, world_from_object in enumerate(poses):
        grasps = sample_robot_grasps(
            vertices, faces, world_from_object, gripper, cfg.num,
            ctx.rng(f"rest-{index}"), points=points, normals=normals, friction=cfg.friction,
            max_candidates=cfg.max_candidates, sdf=sdf,
            cloud_tolerance_m=0.0 if points is None else cfg.cloud_tolerance_mm / 1000.0)
        tried.append(f"{grasps.outcome}:{len(grasps)}")
        if index == 0 and grasps.outcome != "no_grasp_fits":
            chosen = (index, world_from_object, grasps)
            break
        if index == 0:
            primary = (index, world_from_object, grasps)
            if cfg.source != "mesh" and grasps.stats["n_fit"] == 0:
                # no antipodal pair of the cloud fits the stroke: the table cannot change that,
                # and a cloud's pair search costs seconds per pose (mesh runs keep trying, as
                # they always have, so their files stay as they were)
                break
        elif len(grasps) >= enough:
            chosen = (index, world_from_object, grasps)
            break
    if chosen is None:
        chosen = primary
    index, world_from_object, grasps = chosen
    message = grasps.message
    if index > 0:
        message += (f" (resting pose {index}, probability {rec.resting_probs[index]:.2f}: "
                    "no grasp fits in the more probable ones)")
    elif len(tried) > 1:
        message += f" (other resting poses gave too few grasps: {', '.join(tried[1:])})"
    arrays = grasps.to_arrays()
    arrays["world_from_object"] = np.asarray(world_from_object, np.float64)
    attrs = {"gripper_id": grasps.gripper_id, "outcome": grasps.outcome, "message": message,
             "n_candidates": int(grasps.n_candidates), "n_checked": int(grasps.n_checked),
             "source": cfg.source, "contacts": grasps.source,
             "collision": grasps.params["collision"], "friction": float(cfg.friction),
             "resting_pose_index": index, "params": json.dumps(grasps.params, default=float)}
    return Product(arrays, attrs, {"timings": grasps.stats, "tried": tried})


def robot_cloud(ctx: UnitContext) -> tuple[np.ndarray, np.ndarray]:
    """The cloud a perception-fed robot grasps from (``robot.source`` complete or partial):
    points and outward unit normals, (N, 3) float64 each, object frame, metres.

    complete: PC^c of completion.h5. partial: view ``complete.view`` of views.h5 as the
    ``partial`` completion method makes it (:func:`cograsp.datagen.completion.complete_partial`:
    thinned to ``complete.n_points``, PCA normals turned towards that view's camera). A
    partial view has no back side, so most of its points find no antipodal partner
    (docs/gripper.md)."""
    cfg = ctx.cfg
    if cfg.robot.source == "complete":
        cloud, _ = ctx.read("completion")
        return cloud["points"].astype(float), cloud["normals"].astype(float)
    from cograsp.datagen.completion import complete_partial
    from cograsp.errors import DataError

    arrays, _ = ctx.read("views")
    offsets = arrays["cloud/offsets"]
    view, n_views = cfg.complete.view, len(offsets) - 1
    if not 0 <= view < n_views:
        raise DataError(f"{ctx.unit}: complete.view = {view}, but views.h5 has {n_views} views "
                        "(robot.source = partial)")
    pts = arrays["cloud/points_in_object"][offsets[view]:offsets[view + 1]]
    points, normals = complete_partial(
        "partial", pts, arrays["world_from_object"], arrays["cameras/world_from_camera"][view],
        cfg.complete.n_points, ctx.rng("partial-cloud"), object_id=f"{ctx.unit} (view {view})")
    return points.astype(float), normals.astype(float)


def robot_reads(cfg) -> tuple[str, ...]:
    """File kinds the robot stage reads: views for robot.source = partial, else the object and
    its completion (mesh runs keep reading completion.h5, as they always have, so their
    upstream and freshness do not change)."""
    return ("object", "views") if cfg.robot.source == "partial" else ("object", "completion")


def robot_fingerprint(cfg) -> str | None:
    """What robot.h5 depends on outside the robot section: for robot.source = partial, the view
    and point count of the complete section it borrows (None otherwise, so the other sources'
    config hashes stay as they were)."""
    if cfg.robot.source != "partial":
        return None
    return json.dumps({"view": cfg.complete.view, "n_points": cfg.complete.n_points})


register(Stage(name="robot-grasps", kind="robot", sections=("robot",), reads=("object", "completion"),
               compute="cograsp.datagen.grasps:robot_stage",
               reads_for="cograsp.datagen.grasps:robot_reads",
               fingerprint="cograsp.datagen.grasps:robot_fingerprint",
               help="robot gripper grasp candidates with width, contacts and quality (robot.source: "
                    "from the mesh, or perception-fed from the completed or the partial cloud)"))


# -- the human grasp region the hands are steered to -------------------------------------------

ANNOTATED_SOURCES = ("parts", "annotation")  # ObjectRecord.region_source values of a real region


def region_stage(ctx: UnitContext) -> Product:
    """The predicted human grasp region of one object (``region.h5``), from its completed cloud
    alone (:mod:`cograsp.training.affordance`); beside it, for reading only, how it compares
    with the object's annotation where there is one."""

    from cograsp.datasets.regions import face_areas
    from cograsp.store import sha256_file
    from cograsp.training.affordance import load_region_model, predict_region, region_metrics

    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    cloud, _ = ctx.read("completion")
    model = load_region_model(ctx.cfg.region.model)
    pred = predict_region(model, cloud["points"], cloud["normals"], rec.vertices, rec.faces,
                          threshold=ctx.cfg.region.threshold, rng=ctx.rng())
    attrs = {"model": str(model.path), "model_sha256": sha256_file(model.path),
             "threshold": float(pred["threshold"]), "share": float(pred["share"]),
             "annotation": rec.region_source,
             "trained_on_object": rec.object_id in model.train_objects + model.val_objects,
             "auroc": float("nan"), "iou": float("nan")}
    if rec.region_source in ANNOTATED_SOURCES and rec.region_mask.any():
        m = region_metrics(pred["face_prob"], rec.region_mask, pred["threshold"],
                           weights=face_areas(rec.vertices, rec.faces))
        attrs.update({"auroc": m["auroc"], "iou": m["iou"]})
    arrays = {"point_prob": pred["point_prob"].astype(np.float32),
              "face_prob": pred["face_prob"].astype(np.float32), "predicted": pred["mask"]}
    return Product(arrays, attrs, {"seconds": pred["seconds"]})


def hands_region(rec: ObjectRecord, predicted: np.ndarray | None, choice: str, *,
                 cloud: np.ndarray | None = None, predicted_points: np.ndarray | None = None):
    """``(region or None, source)``: the region hands are steered to under ``choice``
    (``hands.region``: auto, annotated, predicted or none) and where it came from
    ("annotation", "predicted", "anywhere" or "none").

    auto: the object's annotation (built-in parts or an authored region) where it has one;
    nothing for an object annotated "anywhere" (fruit, boxes); the predicted region for an
    object nobody annotated. predicted: the prediction for every object (what a deployed
    CoGrasp knows). An empty predicted region steers nothing.

    The region is ``rec``'s faces, an (F,) bool mask, from ``predicted`` (F,) bool; or, given
    ``cloud`` (P, 3) (``hands.source = "complete"``: hands made on the completed cloud, no
    mesh), the (R, 3) cloud points in it: the predicted ones are ``predicted_points`` (P,)
    bool (:func:`predicted_region_points`), the annotated ones the points on the annotated
    faces (:func:`~cograsp.datagen.hand_grasps.region_points_from_faces`, within
    REGION_TRANSFER_M): an oracle, as the annotation is on a mesh.
    """
    has_region = rec.region_source in ANNOTATED_SOURCES and rec.region_mask.any()
    if choice == "none":
        return None, "none"
    if choice == "annotated" or (choice == "auto" and (has_region or rec.region_source == "anywhere")):
        if not has_region:
            return None, "anywhere" if rec.region_source == "anywhere" else "none"
        if cloud is None:
            return rec.region_mask, "annotation"
        from cograsp.datagen.hand_grasps import region_points_from_faces

        on = region_points_from_faces(rec.vertices, rec.faces, rec.region_mask, cloud)
        return (cloud[on], "annotation") if on.any() else (None, "none")
    if cloud is not None:
        if predicted_points is not None and predicted_points.any():
            return cloud[predicted_points], "predicted"
        return None, "none"
    if predicted is not None and predicted.any():
        return predicted, "predicted"
    return None, "none"


def predicted_region_points(point_prob: np.ndarray, threshold: float) -> np.ndarray:
    """(P,) bool: the cloud points of region.h5 (``point_prob`` (P,) over completion.h5's
    points) at or above ``threshold`` (region.h5's attribute); none when they are under
    ``MIN_REGION_SHARE`` of the points (the rule the face mask applies to the area)."""
    from cograsp.training.affordance import MIN_REGION_SHARE

    mask = np.asarray(point_prob) >= float(threshold)
    return mask if mask.mean() >= MIN_REGION_SHARE else np.zeros(len(mask), bool)


def hand_model_id(model) -> str:
    """'mano:<file name>' for a user's MANO file, 'open-hand:<sha>' for the open asset."""
    from cograsp.store import sha256_file

    if getattr(model, "is_official", False):
        return f"mano:{model.source.name}"
    return f"open-hand:{sha256_file(model.source)[:12]}"


def hand_grasps_for(rec: ObjectRecord, cfg, n: int, rng, *, region_mask=None, model,
                    region_points=None, points=None, normals=None, keep=None):
    """``n`` hand grasps of object ``rec`` with the hand stage's settings (``cfg``: the
    ``hands`` config section), from ``rng``, steered to ``region_mask`` ((F,) bool over the
    render faces; None: anywhere). The hand stage and the blind selection/evaluation hands
    all synthesise through here.

    Cloud mode (what a robot sees): ``points``, ``normals`` (P, 3), e.g. completion.h5's, and
    no mesh (the object's volume unused; acceptance against the cloud), steered to
    ``region_points`` ((R, 3), e.g. :func:`hands_region` with ``cloud``) instead of faces.
    ``keep``: the synthesiser's further test of accepted hands (the hold test for
    ``hands.keep_held``, :class:`~cograsp.datagen.hand_hold.HoldFilter`)."""
    from cograsp.datagen.hand_grasps import synthesize_hand_grasps

    cloud = points is not None
    mesh_region = {} if region_points is not None else {
        "render_vertices": rec.vertices, "render_faces": rec.faces, "region_mask": region_mask}
    return synthesize_hand_grasps(
        model, None if cloud else rec.volume_vertices, None if cloud else rec.volume_faces, n, rng,
        **mesh_region, region_points=region_points, points=points, normals=normals,
        prior=cfg.prior, max_penetration_mm=cfg.max_penetration_mm,
        max_object_in_hand_mm=cfg.max_object_in_hand_mm, object_in_hand_check=cfg.object_in_hand_check,
        min_contacts=cfg.min_contacts, betas_scale=cfg.betas_scale, off_region=cfg.off_region,
        force_closure=cfg.force_closure, steps=cfg.steps, batch=cfg.batch, rounds=cfg.rounds, keep=keep)


def hands_fingerprint(cfg) -> str | None:
    """What the hands depend on beyond the ``hands`` section's digest: ``hands.off_region``
    where it is not "near", the term every run made before the option had (a field left out of
    the digest, so adding it kept those runs' hands up to date; docs of ``opt(digest=False)``;
    "near" stays unmarked even if the default changes, since that is what their files hold),
    ``hands.force_closure`` where it is on (the same way: 0 leaves the term out, as every run
    before it), and ``hands.hold_friction`` where a hold test runs with other than 1.0 (also
    out of the digest). Every stage whose output the hands change folds it in: hand-grasps, select,
    check-scenes."""
    h = cfg.hands
    marks = [] if h.off_region == "near" else [f"off_region={h.off_region}"]
    if h.force_closure:  # 0 (the term left out) stays unmarked: what every earlier run's hands hold
        marks.append(f"force_closure={h.force_closure:g}")
    if (h.hold_test or h.keep_held) and h.hold_friction != 1.0:  # the tested hands' held column
        marks.append(f"hold_friction={h.hold_friction:g}")
    if h.keep_held:  # since 2026-12-25 synthesis goes on until num hands hold (before: a filter)
        marks.append("keep_held=until_num")
    return ";".join(marks) or None


def hands_stage(ctx: UnitContext) -> Product:
    """Hand grasps of one object (``hands.h5``) from its repaired mesh (``hands.source =
    "mesh"``), or from its completed cloud alone (``"complete"``, completion.h5), steered to
    the region ``hands.region`` picks (:func:`hands_region`: faces on the mesh, cloud points
    on the cloud). The hold test is a physics check against the true object either way."""
    import numpy as np

    from cograsp.datagen.hand_grasps import hand_point_ids
    from cograsp.datagen.hand_model import HandModel

    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    cfg = ctx.cfg.hands
    model = HandModel.default()
    predicted, predicted_attrs = ctx.read("region")
    cloud = {}
    if cfg.source == "complete":
        completion, _ = ctx.read("completion")
        cloud = {"points": completion["points"].astype(np.float64),
                 "normals": completion["normals"].astype(np.float64)}
        region, region_source = hands_region(
            rec, None, cfg.region, cloud=cloud["points"],
            predicted_points=predicted_region_points(predicted["point_prob"], predicted_attrs["threshold"]))
        steer = {"region_points": region}
    else:
        region, region_source = hands_region(rec, predicted["predicted"].astype(bool), cfg.region)
        steer = {"region_mask": region}
    # the hold test inside the synthesis: rounds go on until num hands hold
    keep = hold_filter(rec, model, cfg.hold_friction) if cfg.keep_held else None
    hands = hand_grasps_for(rec, cfg, cfg.num, ctx.rng(), model=model, **steer, **cloud, keep=keep)
    if region is not None and not hands.region_used:  # hands.prior off: no region steered them
        region_source = "none"
    arrays = {
        "pose": hands.pose, "betas": hands.betas, "global_orient": hands.global_orient,
        "transl": hands.transl, "vertices": hands.vertices, "keypoints": hands.keypoints,
        "approach": hands.approach,
        "faces": np.asarray(model.faces.cpu().numpy(), np.int64),
        "point_ids": np.asarray(hand_point_ids(model, cfg.n_points), np.int64),
        "penetration_mm": hands.penetration_mm, "object_in_hand_mm": hands.object_in_hand_mm,
        "contact_vertices": hands.contact_vertices,
        "region_vertices": hands.region_vertices, "energy": hands.energy,
    }
    arrays = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in arrays.items()}
    n_region_points = len(region) if cfg.source == "complete" and region is not None else 0
    attrs = {"hand_model": hand_model_id(model), "prior": bool(hands.prior),
             "region_used": bool(hands.region_used), "region_source": region_source,
             "source": cfg.source, "region_points": int(n_region_points),
             "region_oracle": region_source == "annotation",
             "n_requested": int(hands.n_requested),
             "n_accepted": int(hands.n_accepted), "outcome": hands.outcome,
             "message": hands.message, "params": json.dumps(hands.params, default=float)}
    stats = {"timings": hands.stats}
    if keep is not None:  # every delivered hand held; the rate over every hand tested
        arrays["held"] = np.ones(len(arrays["vertices"]), bool)
        attrs.update(hold_attrs(keep))
        stats["hold_s"] = keep.seconds
    elif cfg.hold_test:
        arrays, tested, stats["hold_s"] = hold_hands(rec, model, arrays, friction=cfg.hold_friction)
        attrs.update(tested)
    return Product(arrays, attrs, stats)


def hands_reads(cfg) -> tuple[str, ...]:
    """File kinds the hand stage reads: completion.h5 too when it works on the cloud."""
    return ("object", "region", "completion") if cfg.hands.source == "complete" else ("object", "region")


def hold_filter(rec: ObjectRecord, model, friction: float = 1.0):
    """The hold test (:func:`cograsp.datagen.hand_hold.hold_test`) around object ``rec`` for
    hands of ``model``, as a :class:`~cograsp.datagen.hand_hold.HoldFilter` (it counts every
    hand it tests)."""
    from cograsp.datagen.hand_hold import HoldFilter, hand_bones
    from cograsp.datagen.physics import SimObject

    return HoldFilter(SimObject.from_record(rec), hand_bones(model), friction)


def hold_attrs(keep) -> dict:
    """hands.h5's hold attributes from a HoldFilter: the rate and counts over every hand it
    tested, and the test's settings as JSON."""
    return {"hold_rate": keep.rate, "n_tested": int(keep.tested), "n_held": int(keep.held),
            "hold_params": json.dumps(keep.params, default=float)}


def hold_hands(rec: ObjectRecord, model, arrays: dict, friction: float = 1.0):
    """The hold test of the hands in ``arrays`` (hands.h5 datasets) around object ``rec``
    (``hands.hold_test``): returns the arrays with ``held`` added, the hold attributes
    (:func:`hold_attrs`) and the test's seconds."""
    keep = hold_filter(rec, model, friction)
    held = keep(arrays["vertices"])
    return {**arrays, "held": np.asarray(held, bool)}, hold_attrs(keep), keep.seconds


def region_fingerprint(cfg) -> str:
    """The predictor the human-region stage loads, by content (a retrained or upgraded
    checkpoint at the same path makes region.h5 stale)."""
    from cograsp.stages import model_fingerprint

    return model_fingerprint(cfg.region.model, "region_net.pt")


register(Stage(name="human-region", kind="region", sections=("region",), reads=("object", "completion"),
               compute="cograsp.datagen.grasps:region_stage", fingerprint="cograsp.datagen.grasps:region_fingerprint",
               help="predicted human grasp region: where a person would hold the object (no annotation used)"))
register(Stage(name="hand-grasps", kind="hands", sections=("hands",), reads=("object", "region"),
               compute="cograsp.datagen.grasps:hands_stage", reads_for="cograsp.datagen.grasps:hands_reads",
               fingerprint="cograsp.datagen.grasps:hands_fingerprint",
               help="human (MANO-format) hand grasps, steered to the human grasp region (hands.region)"))
