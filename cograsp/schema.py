"""The file schema, declared once as data: every HDF5 file kind, its datasets, dtypes, shapes
and frames. Writers check what they write against it, :mod:`cograsp.inspect` validates files
with it, and ``docs/schema.md`` is generated from it (``cograsp inspect --schema-doc``).

Shapes use symbols (``"V"``, ``"F"``...) that must be consistent within one file; integers are
fixed sizes. A dataset may be optional.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SCHEMA_MAJOR = 1
SCHEMA_MINOR = 6  # 1.1: hands.h5 object_in_hand_mm (two-way penetration); 1.2: region.h5;
# 1.3: hands.h5 held (hold test); completion.h5 view, model, model_sha256, normals (completion
# methods other than oracle); 1.4: inference.h5 (cograsp infer); hands.h5 source, region_points,
# region_oracle (hands.source); robot.h5 contacts, collision (perception-fed robot grasps);
# 1.5: inference.h5 robot/pair_scores NaN (and robot/scores) outside the quality gate (not scored);
# 1.6: scenes/<id>/scene_picks.h5 (cograsp evaluate scenes)
SCHEMA = f"cograsp/{SCHEMA_MAJOR}.{SCHEMA_MINOR}"

# Root attributes every file carries (DESIGN.md "Data").
ROOT_ATTRS = {
    "schema": 'format and version, "cograsp/<major>.<minor>"',
    "kind": "file kind (a key of this schema: object, views, completion, ...)",
    "toolkit_version": "cograsp version that wrote the file",
    "stage": "stage that wrote the file",
    "config": "JSON of the stage's config section(s)",
    "seed": "run seed",
    "object_id": "object (or scene) the file belongs to",
    "provenance": "JSON: time, host, executor, renderer ... (excluded from determinism)",
}


@dataclass(frozen=True)
class Dataset:
    path: str
    dtype: str  # numpy kind + size, e.g. "f4", "f8", "i8", "i2", "u1", "b1"
    shape: tuple[str | int, ...]
    doc: str
    frame: str = ""
    optional: bool = False
    allow_nan: bool = False  # NaN marks "not defined" (e.g. joints of an unreachable pick)


@dataclass(frozen=True)
class FileKind:
    kind: str
    filename: str
    stage: str
    doc: str
    datasets: tuple[Dataset, ...]
    attrs: dict[str, str] = field(default_factory=dict)
    unit: str = "object"  # "object": <run>/objects/<id>/; "scene": <run>/scenes/<id>/


OBJECT = FileKind(
    kind="object",
    filename="object.h5",
    stage="objects",
    doc="A normalised object: render mesh, repaired volume, parts, human grasp region, physics.",
    datasets=(
        Dataset("mesh/vertices", "f8", ("V", 3), "render mesh (the scan for YCB), metres", "object"),
        Dataset("mesh/faces", "i8", ("F", 3), "triangles, indices into mesh/vertices"),
        Dataset("mesh/face_parts", "i2", ("F",), "part label per face, index into attr part_names"),
        Dataset("mesh/region_mask", "b1", ("F",), "faces in the human grasp region (where people hold it)"),
        Dataset("volume/vertices", "f8", ("Vv", 3), "repaired watertight volume for containment and distances", "object"),
        Dataset("volume/faces", "i8", ("Fv", 3), "triangles of the volume"),
        Dataset("collision/vertices", "f8", ("Hv", 3), "convex collision parts, concatenated", "object"),
        Dataset("collision/faces", "i8", ("Hf", 3), "faces of each part, indices local to the part"),
        Dataset("collision/vertex_offsets", "i8", ("H1",), "part p owns vertices [o[p], o[p+1])"),
        Dataset("collision/face_offsets", "i8", ("H1",), "part p owns faces [o[p], o[p+1])"),
        Dataset("pose/world_from_object", "f8", (4, 4), "most stable resting pose, table top z = 0", "world<-object"),
        Dataset("pose/resting_poses", "f8", ("R", 4, 4), "candidate resting poses, most probable first", "world<-object"),
        Dataset("pose/resting_probs", "f8", ("R",), "probability of each resting pose"),
        Dataset("pose/object_from_source", "f8", (4, 4), "transform from the source file's frame to the object frame", "object<-source"),
        Dataset("mass/center_of_mass", "f8", (3,), "centre of mass (uniform density)", "object"),
        Dataset("mass/inertia", "f8", (3, 3), "inertia about the centre of mass, kg m^2", "object"),
    ),
    attrs={
        "source": "builtin | ycb | mesh",
        "category": "tools | sharp objects | household | miscellaneous",
        "name": "human-readable name",
        "part_names": "JSON list, index = part label",
        "region_source": "parts | annotation | anywhere | none",
        "mass_kg": "mass in kg (published for YCB, density x volume otherwise)",
        "mesh_hash": "sha256 of the source mesh arrays (datasets/mesh.py mesh_hash)",
        "repair_report": "JSON: what the volume repair did",
        "collision_source": "shipped | vhacd | convex_hull",
        "params": "JSON of procedural shape parameters (builtin) or source path",
    },
)

VIEWS = FileKind(
    kind="views",
    filename="views.h5",
    stage="render",
    doc="Partial views of one object resting on the table: depth, segmentation, cameras, clouds.",
    datasets=(
        Dataset("cameras/world_from_camera", "f8", ("K", 4, 4), "camera poses, OpenCV convention (x right, y down, z forward)", "world<-camera"),
        Dataset("cameras/intrinsics", "f8", (3, 3), "pinhole matrix K, pixels"),
        Dataset("depth", "f4", ("K", "H", "W"), "z-depth along the optical axis, metres, 0 where nothing", "camera"),
        Dataset("segmentation", "i2", ("K", "H", "W"), "1 = the object, 0 = table, -1 = background"),
        Dataset("world_from_object", "f8", (4, 4), "the object's resting pose in the scene", "world<-object"),
        Dataset("cloud/points_in_camera", "f4", ("P", 3), "partial cloud of all views, concatenated", "camera"),
        Dataset("cloud/points_in_object", "f4", ("P", 3), "the same points in the object frame", "object"),
        Dataset("cloud/offsets", "i8", ("K1",), "view k owns points [o[k], o[k+1])"),
        Dataset("cloud/visible_pixels", "i8", ("K",), "object pixels per view"),
        Dataset("cloud/visible_fraction", "f4", ("K",), "visible / unoccluded pixels per view"),
        Dataset("cloud/occluded", "b1", ("K",), "view in which the object is (nearly) fully occluded"),
    ),
    attrs={"backend": "egl | tiny: renderer that ran", "width": "pixels", "height": "pixels",
           "near": "clip plane, m", "far": "clip plane, m", "noise": "JSON of the depth-noise model or null"},
)

SCENE = FileKind(
    kind="scene",
    filename="scene.h5",
    stage="render",
    doc="A cluttered scene: objects dropped on a table and settled, rendered from K cameras.",
    unit="scene",
    datasets=(
        Dataset("cameras/world_from_camera", "f8", ("K", 4, 4), "camera poses, OpenCV convention", "world<-camera"),
        Dataset("cameras/intrinsics", "f8", (3, 3), "pinhole matrix K, pixels"),
        Dataset("depth", "f4", ("K", "H", "W"), "z-depth, metres, 0 where nothing", "camera"),
        Dataset("segmentation", "i2", ("K", "H", "W"), "object key (index into attr object_ids, +1), 0 = table, -1 = background"),
        Dataset("world_from_object", "f8", ("N", 4, 4), "settled pose of each object", "world<-object"),
        Dataset("cloud/points_in_camera", "f4", ("P", 3), "partial clouds, per object then per view, concatenated", "camera"),
        Dataset("cloud/points_in_object", "f4", ("P", 3), "the same points in each object's frame", "object"),
        Dataset("cloud/offsets", "i8", ("N", "K1"), "object n, view k owns points [o[n,k], o[n,k+1])"),
        Dataset("cloud/visible_pixels", "i8", ("N", "K"), "object pixels per view"),
        Dataset("cloud/visible_fraction", "f4", ("N", "K"), "visible / unoccluded pixels"),
        Dataset("cloud/occluded", "b1", ("N", "K"), "object (nearly) fully occluded in that view"),
    ),
    attrs={"object_ids": "JSON list; segmentation key k is object_ids[k-1]", "backend": "egl | tiny",
           "width": "pixels", "height": "pixels"},
)

COMPLETION = FileKind(
    kind="completion",
    filename="completion.h5",
    stage="complete",
    doc="The completed cloud PC^c of one object.",
    datasets=(
        Dataset("points", "f4", ("N", 3), "PC^c (oracle: evenly sampled on the surface)", "object"),
        Dataset("normals", "f4", ("N", 3), "outward unit normals at the points", "object"),
    ),
    attrs={"method": "oracle (sampled from the mesh) | partial (the view's points) | symmetry (the view "
                     "and its mirror image) | learned (the completion net) | learned+view (the net's "
                     "points pooled with the view's, complete.merge_view); docs/perception.md",
           "view": "views.h5 view completed from (-1: oracle; since cograsp/1.3)",
           "model": "completion checkpoint (learned; else empty)",
           "model_sha256": "its sha256 (learned; else empty)",
           "normals": "mesh (face normals) | pca (k-NN PCA, oriented outward) | pca+view (pca, the seen "
                     "surface's from the view alone: complete.view_normals)"},
)

ROBOT = FileKind(
    kind="robot",
    filename="robot.h5",
    stage="robot-grasps",
    doc="Robot (parallel-jaw gripper) grasp candidates g_r = (R, T) of one object. Columns of R are "
        "[b, a x b, a] (closing direction b, approach a, det R = +1); T is the gripper base origin and "
        "the pad-centre midpoint sits at T + depth(opening) a. m may be 0 (no grasp fits).",
    datasets=(
        Dataset("poses", "f8", ("M", 4, 4), "grasp poses", "object<-gripper"),
        Dataset("openings", "f8", ("M",), "gripper opening at the grasp, metres"),
        Dataset("widths", "f8", ("M",), "object width between the two contacts, metres"),
        Dataset("contact_offsets", "f8", ("M",), "contact midpoint beyond the pad centre along a, metres"),
        Dataset("contacts", "f8", ("M", 2, 3), "the two contact points", "object"),
        Dataset("contact_normals", "f8", ("M", 2, 3), "outward surface normals at the contacts", "object"),
        Dataset("antipodal_angle", "f8", ("M",), "largest angle between a contact normal and the grasp line, radians"),
        Dataset("epsilon", "f8", ("M",), "Ferrari-Canny epsilon, two soft-finger contacts"),
        Dataset("quality", "f8", ("M",), "robot-only quality used by the robot-centric baseline (higher is better)"),
        Dataset("world_from_object", "f8", (4, 4), "resting pose on the table the grasps were checked against", "world<-object"),
    ),
    attrs={"gripper_id": "gripper description id", "outcome": "ok | shortfall | no_grasp_fits",
           "message": "a sentence on the outcome", "n_candidates": "contact pairs sampled",
           "n_checked": "candidates that reached the full collision check",
           "source": "robot.source: mesh | complete | partial (written as cloud before cograsp/1.4 "
                     "for complete)",
           "contacts": "where the contacts were sampled: mesh | cloud (since cograsp/1.4)",
           "collision": "what the gripper was collision-checked against: mesh (the repaired volume) | "
                        "cloud (a signed distance estimated from the cloud; since cograsp/1.4)",
           "friction": "friction coefficient of the cone test",
           "params": "JSON of the sampler's effective parameters",
           "resting_pose_index": "index of the resting pose used (0: the most probable)"},
)

HANDS = FileKind(
    kind="hands",
    filename="hands.h5",
    stage="hand-grasps",
    doc="Human (MANO-format) hand grasps g_h of one object in free space (a handover), with the hand "
        "vertices so reading never needs a MANO file.",
    datasets=(
        Dataset("pose", "f4", ("N", 45), "MANO finger pose, axis-angle per joint (15 x 3), radians"),
        Dataset("betas", "f4", ("N", 10), "MANO shape parameters, drawn per hand: "
                "betas_scale x N(0, I) clipped to +-2 (params)"),
        Dataset("global_orient", "f4", ("N", 3), "root rotation, axis-angle", "object<-hand"),
        Dataset("transl", "f4", ("N", 3), "root translation, metres", "object"),
        Dataset("vertices", "f4", ("N", "V", 3), "posed hand surface", "object"),
        Dataset("keypoints", "f4", ("N", 21, 3), "16 joints + 5 fingertips", "object"),
        Dataset("approach", "f4", ("N", 3), "a_h: mean palm-face normal, out of the palm", "object"),
        Dataset("faces", "i8", ("F", 3), "hand triangles (same for every grasp)"),
        Dataset("point_ids", "i8", ("Ph",), "vertex ids forming PC^h (a fixed subset)"),
        Dataset("penetration_mm", "f4", ("N",), "deepest hand vertex inside the object, mm"),
        Dataset("object_in_hand_mm", "f4", ("N",), "deepest object surface sample inside the closed "
                "hand surface (wrist capped), mm; written since cograsp/1.1", optional=True),
        Dataset("contact_vertices", "i8", ("N",), "hand vertices within the contact distance of the surface"),
        Dataset("region_vertices", "i8", ("N",), "hand vertices within 5 mm of the human grasp region"),
        Dataset("energy", "f4", ("N",), "final optimisation energy"),
        Dataset("held", "b1", ("N",), "passed the PyBullet hold test (hands.hold_test; docs/hand_grasps.md): "
                "the object's centre stayed within 2 cm under gravity along +-x, +-y, +-z for 1 s each; "
                "written with attributes hold_rate, n_tested, n_held, hold_params; with hands.keep_held every "
                "row is true and the attributes count every accepted hand tested during the synthesis; "
                "since cograsp/1.3",
                optional=True),
    ),
    attrs={"hand_model": "open asset id or 'mano' (user file)", "prior": "human-preference prior on/off",
           "region_used": "whether a human grasp region steered the hands",
           "n_requested": "hands asked for", "n_accepted": "hands delivered",
           "region_source": "the region the hands were steered to: annotation | predicted | anywhere | "
                            "none (hands.region; since cograsp/1.2)",
           "source": "what the hands were made on: mesh (the repaired volume) | complete (completion.h5's "
                     "cloud alone; hands.source; since cograsp/1.4)",
           "region_points": "cloud points in the region that steered the hands (source complete; 0 "
                            "otherwise; since cograsp/1.4)",
           "region_oracle": "the object's annotated region steered the hands (ground truth a deployed robot "
                            "does not see; with source complete carried from its faces to the cloud points "
                            "within 5 mm; since cograsp/1.4)",
           "outcome": "ok | shortfall", "message": "a sentence on the outcome"},
)

LABELS = FileKind(
    kind="labels",
    filename="labels.h5",
    stage="label",
    doc="Co-grasp scores and labels of every robot/hand pair of one object (the pairs table).",
    datasets=(
        Dataset("robot_index", "i8", ("P",), "row in robot.h5"),
        Dataset("hand_index", "i8", ("P",), "row in hands.h5"),
        Dataset("S_d", "f4", ("P",), "mean pairwise distance between PC^g and PC^h, metres"),
        Dataset("S_a", "f4", ("P",), "-(a_g . a_h) (or the variant's angle score)"),
        Dataset("S_n", "f4", ("P",), "minimum point distance, 0 where the hulls intersect, metres"),
        Dataset("hull_overlap", "b1", ("P",), "convex hulls of PC^g and PC^h intersect"),
        Dataset("label", "b1", ("P",), "c = 1 iff S_d > lambda_d and S_a > lambda_a"),
    ),
    attrs={"lambda_d": "median of S_d over the object's pairs", "lambda_a": "median of S_a",
           "n_gripper_points": "points in PC^g", "n_hand_points": "points in PC^h",
           "variant": "JSON of the label variant (angle, gripper points, hull test)",
           "positive_fraction": "share of pairs labelled 1"},
)

SELECTION = FileKind(
    kind="selection",
    filename="selection.h5",
    stage="select",
    doc="The pruning network's final robot grasps g_f of one object: candidates scored against "
        "the object's hands by the net alone (no labels), aggregated per candidate, top P kept.",
    datasets=(
        Dataset("indices", "i8", ("P",), "rows of robot.h5 kept, best first"),
        Dataset("scores", "f4", ("M",), "aggregated net score of every candidate"),
        Dataset("pair_scores", "f4", ("M", "N"), "net probability of every (candidate, hand) pair"),
        Dataset("poses", "f8", ("P", 4, 4), "the kept grasp poses", "object<-gripper"),
        Dataset("openings", "f8", ("P",), "their openings, metres"),
    ),
    attrs={"checkpoint": "checkpoint file used", "checkpoint_sha256": "its sha256",
           "aggregate": "mean | min over the hands", "top": "P requested",
           "hands": "hands the net selected against: predicted or none (synthesised from the predicted "
                    "region or from none; pair_scores' columns are those hands, not hands.h5's) or "
                    "run (<source> region) (hands.h5's own hands, made from that region)"},
)

REGION = FileKind(
    kind="region",
    filename="region.h5",
    stage="human-region",
    doc="The predicted human grasp region of one object: where a person would hold it, predicted "
        "from its completed cloud PC^c alone (cograsp.training.affordance); the object's annotation is "
        "never an input. The AUROC/IoU attributes compare with the annotation, for reading only.",
    datasets=(
        Dataset("point_prob", "f4", ("N",), "probability that a person holds the object at each PC^c point"),
        Dataset("face_prob", "f4", ("F",), "probability per render face (of the PC^c point nearest its centroid)"),
        Dataset("predicted", "b1", ("F",), "faces in the predicted region (face_prob >= threshold; none if "
                "under 2% of the area)"),
    ),
    attrs={"model": "predictor checkpoint", "model_sha256": "its sha256",
           "threshold": "decision threshold used", "share": "area share of faces at or above it",
           "annotation": "the object's own region source (parts | annotation | anywhere | none)",
           "trained_on_object": "whether the predictor trained or validated on this object id",
           "auroc": "area-weighted per-face AUROC against the annotation (NaN: no annotated region)",
           "iou": "area-weighted IoU of predicted and annotated region (NaN: no annotated region)"},
)

INFERENCE = FileKind(
    kind="inference",
    filename="inference.h5",
    stage="infer",
    doc="`cograsp infer` on one camera frame: the object's observed and completed clouds, the predicted "
        "human region and hands, every robot candidate with its pruning-net score, and the ranking. "
        "The object frame is table-aligned (origin on the table under the object, z up, x the "
        "horizontal part of the optical axis): a robot does not know an object's canonical frame.",
    datasets=(
        Dataset("camera_from_object", "f8", (4, 4), "the object frame in the camera frame", "camera<-object"),
        Dataset("base_from_object", "f8", (4, 4), "the object frame in the robot base frame (camera_from_base "
                "given)", "base<-object", optional=True),
        Dataset("partial", "f4", ("p", 3), "the object's observed points (masked depth pixels)", "object"),
        Dataset("obstacles", "f4", ("o", 3), "scene points near the object that are not table: clutter the "
                "gripper must not hit", "object"),
        Dataset("completion/points", "f4", ("N", 3), "the completed cloud PC^c", "object"),
        Dataset("completion/normals", "f4", ("N", 3), "its outward unit normals (PCA estimate)", "object"),
        Dataset("completion/region_prob", "f4", ("N",), "predicted probability that a person holds each point"),
        Dataset("completion/region", "b1", ("N",), "points that steered the hands (at or above the threshold)"),
        Dataset("robot/poses", "f8", ("M", 4, 4), "every robot candidate", "object<-gripper"),
        Dataset("robot/poses_in_camera", "f8", ("M", 4, 4), "the same poses", "camera<-gripper"),
        Dataset("robot/poses_in_base", "f8", ("M", 4, 4), "the same poses (camera_from_base given)",
                "base<-gripper", optional=True),
        Dataset("robot/openings", "f8", ("M",), "gripper opening at the grasp, metres"),
        Dataset("robot/widths", "f8", ("M",), "object width between the contacts, metres"),
        Dataset("robot/quality", "f8", ("M",), "robot-only quality (Ferrari-Canny epsilon)"),
        Dataset("robot/scores", "f4", ("M",), "pruning-net score c-hat, aggregated over the hands (NaN for a "
                "candidate outside the quality gate, which the net does not score, and for all when no "
                "predicted hand was accepted: info ranked_by says the ranking is by quality then)", allow_nan=True),
        Dataset("robot/pair_scores", "f4", ("M", "H"), "c-hat of every (candidate, hand) pair (NaN for a "
                "candidate outside the quality gate; since cograsp/1.5)", allow_nan=True),
        Dataset("robot/ranking", "i8", ("R",), "candidate rows, best first (those the quality gate admits)"),
        Dataset("hands/vertices", "f4", ("H", "V", 3), "the predicted human grasps' hand surfaces", "object"),
        Dataset("hands/faces", "i8", ("Fh", 3), "hand triangles"),
        Dataset("hands/approach", "f4", ("H", 3), "a_h, out of the palm", "object"),
    ),
    attrs={"info": "JSON: source, checkpoint and its sha256, completion and region models, the table fit, "
                   "outcomes and counts, frames", "timings": "JSON: seconds per step",
           "gripper_id": "gripper description id"},
)

CORE_KINDS = (OBJECT, VIEWS, SCENE, COMPLETION, REGION, ROBOT, HANDS, LABELS, SELECTION, INFERENCE)
KINDS: dict[str, FileKind] = {k.kind: k for k in CORE_KINDS}


def register(kind: FileKind) -> None:
    """Add a file kind (later stages call this at import)."""
    KINDS[kind.kind] = kind


def file_kind(name: str) -> FileKind:
    """The declaration of file kind ``name``. Kinds that later stages register at import
    (picks, shards...) are loaded on first use, so a reader never depends on which stage
    modules its command happened to import.

    Raises
    ------
    SchemaError
        ``name`` is no kind of any stage.
    """
    if name not in KINDS:
        from cograsp.stages import load_stages  # lazily: the stages import this module

        load_stages()
    if name not in KINDS:
        from cograsp.errors import SchemaError

        raise SchemaError(f"unknown file kind {name!r} (known: {', '.join(sorted(KINDS))})")
    return KINDS[name]


def markdown(kinds: dict[str, FileKind] | None = None) -> str:
    """``docs/schema.md``, generated from the declarations above (or the given ``kinds``): the
    core kinds in pipeline order, then the registered ones by name, so the page does not
    depend on which module happened to be imported first."""
    kinds = KINDS if kinds is None else kinds
    core = [k.kind for k in CORE_KINDS if k.kind in kinds]
    kinds = {name: kinds[name] for name in [*core, *sorted(set(kinds) - set(core))]}
    out = [
        "# cograsp file schema",
        "",
        f"Current version: `{SCHEMA}`. Generated from `cograsp/schema.py` by "
        "`cograsp inspect --schema-doc`; do not edit by hand.",
        "",
        "Readers refuse a file whose major version differs from theirs, naming the file and both "
        "versions. Units are metres and radians; frames are named `a<-b` for a transform that maps "
        "points in frame `b` to frame `a`. Shapes use symbols that are consistent within one file.",
        "",
        "## Run folder",
        "",
        "```",
        "<run>/config.toml                      effective config of the run",
        "<run>/manifest.json                    every file: object, stage, sha256, schema, config hash, inputs",
        "<run>/objects/<object_id>/<file>.h5    per-object files (object ids contain '/': builtin/mug-0)",
        "<run>/scenes/<scene_id>/scene.h5       cluttered scenes",
        "<run>/reports/                         tables and plots",
        "```",
        "",
        "Every file is written to a temporary name and renamed when complete, then never modified.",
        "",
        "## Root attributes of every file",
        "",
        "| attribute | meaning |",
        "|---|---|",
    ]
    out += [f"| `{k}` | {v} |" for k, v in ROOT_ATTRS.items()]
    for kind in kinds.values():
        out += ["", f"## `{kind.filename}` (kind `{kind.kind}`, stage `{kind.stage}`)", "", kind.doc, "",
                "| dataset | dtype | shape | frame | meaning |", "|---|---|---|---|---|"]
        for d in kind.datasets:
            shape = "(" + ", ".join(map(str, d.shape)) + ("," if len(d.shape) == 1 else "") + ")"
            opt_mark = " (optional)" if d.optional else ""
            out.append(f"| `{d.path}` | {d.dtype} | {shape} | {d.frame} | {d.doc}{opt_mark} |")
        if kind.attrs:
            out += ["", "| attribute | meaning |", "|---|---|"]
            out += [f"| `{k}` | {v} |" for k, v in kind.attrs.items()]
    return "\n".join(out) + "\n"
