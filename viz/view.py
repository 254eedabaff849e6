"""``cograsp view``: a run in Rerun, one robot/hand pair per step of the ``pair`` timeline.

For every selected object (in id order) the recording holds, at the step of its first pair:
the object mesh coloured by part with the annotated human grasp region highlighted, the
predicted region (region.h5, when the run has one) in its own 3-D tab, its partial views
(depth images under OpenCV pinholes, per-view clouds), every robot grasp as ``PC^g`` coloured
by its share of positive pairs, every hand mesh with its ``a_h`` arrow and the region that
steered the hands, histograms of S_d and S_a and the label balance. Then each selected pair
gets one step: the pair's gripper (collision meshes posed by forward kinematics at its
opening) and hand in ``world/pair``, its scores, label, net score and annotator verdicts in
``pairs/current`` and ``pairs/scores``. The default blueprint lays this out so the user
arranges nothing.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cograsp.errors import ConfigError, DataError, SchemaError, SelectorError
from cograsp.extras import require
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.store import read_file
from cograsp.viz import rerun_log as rl

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    import rerun as rr

    from cograsp.viz.review import Verdict

PAIR_FILTERS = ("all", "positive", "negative")
MAX_VIEW_PANELS = 4  # depth views that get their own 2-D panel in the default blueprint
# Start of the 3-D eye: objects rest at the world origin (table top z = 0), cameras ~0.5 m away.
EYE_POSITION = (0.28, -0.28, 0.22)
EYE_TARGET = (0.0, 0.0, 0.04)


# ---------------------------------------------------------------------------------------------
# Reading a run
# ---------------------------------------------------------------------------------------------
def run_objects(run: Path) -> list[str]:
    """Object ids of a run that have an ``object.h5``, sorted (manifest first, else a scan)."""
    folder = RunFolder(Path(run))
    if not folder.root.is_dir():
        raise DataError(f"{folder.root}: no such run folder")
    ids = [u for u in folder.units("object") if folder.path(u, "object").is_file()]
    if not ids:
        base = folder.root / "objects"
        ids = sorted(p.parent.relative_to(base).as_posix() for p in base.glob("**/object.h5"))
    return ids


def select_run_objects(run: Path, objects: Sequence[str] | None) -> list[str]:
    """The run's object ids that the selectors name (ids, globs or categories), in id order.

    Raises
    ------
    DataError
        A run without objects.
    SelectorError
        Selectors that match nothing (naming them).
    """
    from cograsp.labelers.reader import select_objects

    ids = run_objects(run)
    if not ids:
        raise DataError(f"{run}: the run has no objects (run `cograsp objects` first)")

    def category(o: str) -> str:
        _, attrs = read_file(RunFolder(Path(run)).path(o, "object"), "object")
        return str(attrs.get("category", ""))

    chosen = select_objects(ids, objects, category)
    if objects is not None:
        missing = [t for t in objects if not select_objects(ids, [t], category)]
        if missing:
            raise SelectorError(
                f"{run}: selector(s) {', '.join(map(repr, missing))} match no "
                f"object (the run has {', '.join(ids)})"
            )
    return chosen


def pair_rows(labels: Mapping[str, np.ndarray], pairs: str | Sequence[int]) -> np.ndarray:
    """Rows of a pairs table to show: ``"all"``, ``"positive"``, ``"negative"`` or a list of
    row numbers (rows of ``labels.h5``; out-of-range rows are an error).

    Returns (R,) int64 rows in table order (a list keeps its own order).
    """
    label = np.asarray(labels["label"], bool)
    if isinstance(pairs, str):
        if pairs == "all":
            return np.arange(len(label))
        if pairs == "positive":
            return np.flatnonzero(label)
        if pairs == "negative":
            return np.flatnonzero(~label)
        raise ConfigError(
            f"pairs must be one of {', '.join(PAIR_FILTERS)} or a list of rows, got {pairs!r}"
        )
    rows = np.asarray(list(pairs), np.int64)
    bad = rows[(rows < 0) | (rows >= len(label))]
    if bad.size:
        raise ConfigError(f"pair rows {bad.tolist()} out of range [0, {len(label)})")
    return rows


@dataclass
class ObjectScene:
    """What the viewer shows of one object; missing files are None.

    record : the object; views/robot/hands/labels : (datasets, attributes) of each file
    """

    object_id: str
    record: ObjectRecord | None
    views: tuple[dict[str, np.ndarray], dict[str, Any]] | None
    robot: tuple[dict[str, np.ndarray], dict[str, Any]] | None
    hands: tuple[dict[str, np.ndarray], dict[str, Any]] | None
    labels: tuple[dict[str, np.ndarray], dict[str, Any]] | None
    selection: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None
    picks: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]] = field(default_factory=dict)
    region: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None

    @classmethod
    def load(cls, run: Path, object_id: str) -> ObjectScene:
        folder = RunFolder(Path(run))

        def opt(kind: str) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
            path = folder.path(object_id, kind)
            return read_file(path, kind) if path.is_file() else None

        def optional(kind: str) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
            """Results of the later steps: one that does not read (written by an older
            version, say) is left out of the view with a warning, not fatal."""
            try:
                return opt(kind)
            except (DataError, SchemaError) as exc:  # SchemaError: changed since recorded, say
                log.warning("view: %s left out (%s)", folder.path(object_id, kind), exc)
                return None

        obj_path = folder.path(object_id, "object")
        record = ObjectRecord.load(obj_path) if obj_path.is_file() else None
        picks = {m: p for m, k in zip(rl.PICK_METHODS, ("picks", "picks_baseline"), strict=True)
                 if (p := optional(k)) is not None}
        region = optional("region")
        n_prob = None if region is None else len(region[0]["face_prob"])
        if record is not None and n_prob is not None and n_prob != len(record.faces):
            # a region.h5 older than its object.h5: the faces no longer match
            log.warning("view: %s has %d face probabilities for %d render faces; left out",
                        folder.path(object_id, "region"), n_prob, len(record.faces))
            region = None
        return cls(object_id, record, opt("views"), opt("robot"), opt("hands"), opt("labels"),
                   optional("selection"), picks, region)

    def net_scores(self) -> np.ndarray | None:
        """(P,) the pruning net's score of every row of labels.h5, from selection.h5's
        ``pair_scores`` (robot candidate x hand); None without a selection that matches."""
        if self.selection is None or self.labels is None:
            return None
        if not str(self.selection[1].get("hands", "run")).startswith("run"):
            # columns are the selection's own hands (made from the predicted or no region)
            log.info("view: %s was selected against its own %s hands, not hands.h5's; "
                     "net scores of hands.h5's pairs left out", self.object_id, self.selection[1]["hands"])
            return None
        scores = np.asarray(self.selection[0]["pair_scores"], np.float64)
        table = self.labels[0]
        j = np.asarray(table["robot_index"], np.int64)
        k = np.asarray(table["hand_index"], np.int64)
        if scores.ndim != 2 or (len(j) and (j.max() >= scores.shape[0] or k.max() >= scores.shape[1])):
            log.warning("view: %s selection.h5 scores %s do not cover its pairs; net scores left out",
                        self.object_id, scores.shape)
            return None
        return scores[j, k]

    @property
    def gripper_id(self) -> str:
        return str(self.robot[1].get("gripper_id", "robotiq_2f85")) if self.robot else ""

    def lambdas(self) -> tuple[float, float]:
        if self.labels is None:
            return float("nan"), float("nan")
        attrs = self.labels[1]
        return float(attrs.get("lambda_d", "nan")), float(attrs.get("lambda_a", "nan"))

    def pair(
        self, row: int, *, net_score: float | None = None, verdicts: Sequence[Verdict] = ()
    ) -> rl.PairRecord:
        """The :class:`~cograsp.viz.rerun_log.PairRecord` of one row of labels.h5."""
        if self.labels is None:
            raise DataError(f"{self.object_id}: no labels.h5 (run `cograsp label` first)")
        t = self.labels[0]
        j, k = int(t["robot_index"][row]), int(t["hand_index"][row])
        lam_d, lam_a = self.lambdas()
        pose = opening = verts = appr = None
        if self.robot is not None:
            poses = self.robot[0]["poses"]
            if not 0 <= j < len(poses):
                raise DataError(
                    f"{self.object_id}: pair {row} names robot grasp {j}, robot.h5 has {len(poses)}"
                )
            pose, opening = poses[j], float(self.robot[0]["openings"][j])
        if self.hands is not None:
            hv = self.hands[0]["vertices"]
            if not 0 <= k < len(hv):
                raise DataError(
                    f"{self.object_id}: pair {row} names hand {k}, hands.h5 has {len(hv)}"
                )
            verts, appr = hv[k], self.hands[0]["approach"][k]
        return rl.PairRecord(
            object_id=self.object_id,
            row=int(row),
            robot_index=j,
            hand_index=k,
            S_d=float(t["S_d"][row]),
            S_a=float(t["S_a"][row]),
            S_n=float(t["S_n"][row]),
            hull_overlap=bool(t["hull_overlap"][row]),
            label=bool(t["label"][row]),
            lambda_d=lam_d,
            lambda_a=lam_a,
            object_from_gripper=pose,
            opening=opening,
            hand_vertices=verts,
            hand_approach=appr,
            net_score=net_score,
            verdicts=tuple(verdicts),
            hand_region=None if self.hands is None else rl.hand_region_text(self.hands[1]),
        )


def log_scene(rec: rr.RecordingStream, scene: ObjectScene, gripper: Any | None) -> None:
    """Everything of one object that does not change along its pairs, at the current time."""
    labels = scene.labels[0] if scene.labels else None
    rl.log_object_start(rec)
    if scene.record is not None:
        rl.log_object(rec, scene.record)
        if scene.region is not None:
            rl.log_region(rec, scene.record, *scene.region)
    if scene.views is not None:
        rl.log_views(rec, *scene.views)
    if scene.robot is not None and gripper is not None:
        share = (
            None
            if labels is None
            else rl.share_positive(labels, len(scene.robot[0]["poses"]), "robot_index")
        )
        rl.log_robot_grasps(rec, scene.robot[0], gripper, share=share)
    if scene.hands is not None:
        share = (
            None
            if labels is None
            else rl.share_positive(labels, len(scene.hands[0]["vertices"]), "hand_index")
        )
        rl.log_hands(rec, scene.hands[0], share=share, attrs=scene.hands[1])
    if scene.picks and gripper is not None:
        from cograsp.labelers.picks import FAILURE_TYPES

        for method, (arrays, _) in scene.picks.items():
            rl.log_picks(rec, method, arrays, gripper, failure_types=FAILURE_TYPES)
    n_pairs = 0 if labels is None else len(labels["label"])
    if n_pairs:
        rl.log_pair_geometry(rec, gripper, scene.hands[0]["faces"] if scene.hands else None)
    else:
        rl.log_no_pairs(rec, scene.object_id, _no_pairs_reason(scene))


def _no_pairs_reason(scene: ObjectScene) -> str:
    if scene.robot is not None and len(scene.robot[0]["poses"]) == 0:
        return f"no robot grasp: {scene.robot[1].get('message', 'robot.h5 is empty')}"
    if scene.hands is not None and len(scene.hands[0]["vertices"]) == 0:
        return f"no hand grasp: {scene.hands[1].get('message', 'hands.h5 is empty')}"
    if scene.labels is None:
        return "not labelled yet (run `cograsp label`)"
    return "the pairs table is empty"


# ---------------------------------------------------------------------------------------------
# The default blueprint
# ---------------------------------------------------------------------------------------------
def default_blueprint(
    n_views: int = 2,
    timeline: str = rl.TIMELINE_PAIR,
    play_state: str = "paused",
    active_3d: str | None = None,
) -> Any:
    """Left: the 3-D world (tabs: the current pair, all robot grasps, all hands, the pick
    checks, the predicted human grasp region, the depth views); right: the pair's, the
    object's, the predicted region's and the hands' text and the pick tables,
    then (tabs) the scores along the ``pair`` timeline, the training curves and the objects'
    pick rates, then the object's histograms; below: the time panel on ``timeline`` (``pair``
    for ``cograsp view``, ``object`` for a streamed run; the review loop uses its own,
    ``following`` the newest pair). ``active_3d`` names the 3-D tab shown first (default:
    "current pair")."""
    rrb = require("rerun.blueprint", extra="viz")

    def world_view(name: str, *hidden: str) -> Any:
        """A 3-D view of the whole world tree but the ``hidden`` subtrees."""
        return rrb.Spatial3DView(
            name=name,
            origin=rl.WORLD,
            contents=["+ $origin/**", *[f"- {path}/**" for path in hidden]],
            eye_controls=rrb.EyeControls3D(
                position=EYE_POSITION, look_target=EYE_TARGET, eye_up=(0.0, 0.0, 1.0)
            ),
        )

    # world/region lies exactly on world/object: the two never share a view
    pair_3d = world_view("current pair", rl.REGION, rl.GRASPS, rl.PICKS)
    robots_3d = world_view("robot grasps", rl.REGION, rl.PAIR, rl.VIEWS, rl.HAND, rl.PICKS)
    hands_3d = world_view("hands", rl.REGION, rl.PAIR, rl.VIEWS, rl.ROBOT, rl.PICKS)
    picks_3d = world_view("pick checks", rl.REGION, rl.PAIR, rl.VIEWS, rl.GRASPS)
    region_3d = world_view("predicted region", rl.OBJECT, rl.PAIR, rl.VIEWS, rl.GRASPS, rl.PICKS)
    depth = [
        rrb.Spatial2DView(name=f"depth {i}", origin=f"{rl.VIEWS}/{i}/image")
        for i in range(min(max(n_views, 0), MAX_VIEW_PANELS))
    ]
    plots = rrb.Tabs(
        rrb.BarChartView(name="S_d histogram", origin=f"{rl.HIST}/S_d"),
        rrb.BarChartView(name="S_a histogram", origin=f"{rl.HIST}/S_a"),
        rrb.BarChartView(name="label balance [neg, pos]", origin=rl.BALANCE),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(pair_3d, robots_3d, hands_3d, picks_3d, region_3d, *depth,
                     active_tab=active_3d),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TextDocumentView(name="pair", origin=rl.PAIR_TEXT),
                    rrb.TextDocumentView(name="object", origin=rl.OBJECT_TEXT),
                    rrb.TextDocumentView(name="predicted region", origin=rl.REGION_TEXT),
                    rrb.TextDocumentView(name="hands", origin=rl.HANDS_TEXT),
                    *[
                        rrb.TextDocumentView(name=f"picks: {m}", origin=f"{rl.PICK_TEXT}/{m}")
                        for m in rl.PICK_METHODS
                    ],
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="scores along the pair timeline", origin=rl.SCORES),
                    rrb.TimeSeriesView(name="training curves (step)", origin=rl.METRICS),
                    rrb.TimeSeriesView(name="pick rates per object", origin=rl.PICK_RATES),
                ),
                plots,
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        _panel(rrb.TimePanel, True, timeline=timeline, play_state=play_state),
        _panel(rrb.BlueprintPanel, False),
        _panel(rrb.SelectionPanel, False),
    )


def infer_blueprint() -> Any:
    """`cograsp infer`: left, the 3-D scene in the inference's object frame (tabs: everything;
    the ranked grasps with the hands; the predicted human region on the completed cloud); right,
    the ranking and the depth image."""
    rrb = require("rerun.blueprint", extra="viz")

    def view(name: str, *hidden: str) -> Any:  # the depth image is for the 2-D panel only
        return rrb.Spatial3DView(
            name=name, origin=rl.WORLD,
            contents=["+ $origin/**", f"- {rl.INFER}/camera/image/depth",
                      *[f"- {path}/**" for path in hidden]],
            eye_controls=rrb.EyeControls3D(position=EYE_POSITION, look_target=EYE_TARGET,
                                           eye_up=(0.0, 0.0, 1.0)))

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(view("scene"), view("grasps and hands", f"{rl.INFER}/completion", f"{rl.INFER}/camera"),
                     view("predicted region", rl.GRASPS, f"{rl.INFER}/partial", f"{rl.INFER}/camera")),
            rrb.Vertical(rrb.TextDocumentView(name="ranking", origin=rl.INFER_TEXT),
                         rrb.Spatial2DView(name="depth", origin=f"{rl.INFER}/camera/image"),
                         row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        _panel(rrb.BlueprintPanel, False),
        _panel(rrb.SelectionPanel, False),
    )


def _panel(cls: Any, expanded: bool, **options: Any) -> Any:
    """A blueprint panel, expanded or collapsed, across rerun-sdk versions: up to 0.44 a panel
    takes ``expanded`` (and the time panel ``play_state``); from 0.45 it takes ``state``, and
    the time panel has no play state, so ``play_state`` is dropped there."""
    if "expanded" in inspect.signature(cls.__init__).parameters:
        options["expanded"] = expanded
    else:
        options["state"] = "expanded" if expanded else "collapsed"
        options.pop("play_state", None)
    return cls(**options)


# ---------------------------------------------------------------------------------------------
# view
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewSummary:
    """What :func:`view` logged. steps : pair steps per object id (first, count)."""

    sink: str
    objects: tuple[str, ...]
    pairs: int
    steps: dict[str, tuple[int, int]]


def _verdicts_by_pair(run: Path) -> dict[tuple[str, int, int], list[Verdict]]:
    from cograsp.viz.review import REVIEWS_FILE, read_verdicts

    path = Path(run) / REVIEWS_FILE
    if not path.is_file():
        return {}
    out: dict[tuple[str, int, int], list[Verdict]] = {}
    for v in read_verdicts(path):
        out.setdefault((v.object_id, v.robot_index, v.hand_index), []).append(v)
    return out


def reviewed_column(
    labels: Mapping[str, np.ndarray],
    object_id: str,
    verdicts: Mapping[tuple[str, int, int], Sequence[Verdict]],
) -> np.ndarray:
    """(P,) the latest verdict's reviewed label per row (NaN where unjudged)."""
    out = np.full(len(labels["label"]), np.nan)
    for p, (j, k) in enumerate(zip(labels["robot_index"], labels["hand_index"], strict=True)):
        vs = verdicts.get((object_id, int(j), int(k)))
        if vs:
            out[p] = float(vs[-1].reviewed_label)
    return out


def view(
    run: Path,
    *,
    objects: Sequence[str] | None = None,
    pairs: str | Sequence[int] = "all",
    sink: str,
    net_scores: Mapping[str, np.ndarray] | None = None,
) -> ViewSummary:
    """Log a run to Rerun over the fixed entity tree (see :mod:`cograsp.viz.rerun_log`).

    run : run folder; objects : selectors (ids, globs, categories), None for all
    pairs : "all" | "positive" | "negative" | rows of each object's labels.h5
    sink : ``spawn`` | ``connect[:ADDR]`` | ``save:FILE``
    net_scores : optional object id -> (P,) pruning-net score per row of its labels.h5
        (default: from the run's selection.h5 where there is one)

    Objects without labels.h5 get one step (their geometry, no pairs). Returns at once for
    network sinks (data is sent in the background); a file is complete on return.
    """
    from cograsp.viz.sink import close_recording, open_recording, parse_sink

    run = Path(run)
    ids = select_run_objects(run, objects)
    verdicts = _verdicts_by_pair(run)
    scenes = [ObjectScene.load(run, o) for o in ids]
    n_views = max((len(s.views[0]["depth"]) for s in scenes if s.views), default=0)
    spec = parse_sink(sink)
    rec = open_recording(spec, blueprint=default_blueprint(n_views))
    grippers: dict[str, Any] = {}
    step, total, steps = 0, 0, {}
    try:
        rl.log_world(rec)
        for scene in scenes:
            gripper = None
            if scene.robot is not None:
                gid = scene.gripper_id
                if gid not in grippers:
                    from cograsp.datagen.gripper import load_gripper

                    grippers[gid] = load_gripper(gid)
                gripper = grippers[gid]
            rec.set_time(rl.TIMELINE_PAIR, sequence=step)
            log_scene(rec, scene, gripper)
            if scene.labels is None:
                steps[scene.object_id] = (step, 0)
                step += 1
                continue
            table = scene.labels[0]
            rows = pair_rows(table, pairs)
            net = scene.net_scores()  # the run's own selection, when there is one
            if net_scores is not None and scene.object_id in net_scores:
                net = np.asarray(net_scores[scene.object_id], np.float64)
                if net.shape != (len(table["label"]),):
                    raise DataError(
                        f"{scene.object_id}: {net.shape} net scores for {len(table['label'])} pairs"
                    )
            reviewed = reviewed_column(table, scene.object_id, verdicts)
            rl.log_labels(
                rec,
                table,
                rows=rows,
                first_step=step,
                net_scores=net,
                reviewed=reviewed if np.isfinite(reviewed).any() else None,
            )
            previous = None
            for i, row in enumerate(rows):
                rec.set_time(rl.TIMELINE_PAIR, sequence=step + i)
                j, k = int(table["robot_index"][row]), int(table["hand_index"][row])
                pair = scene.pair(
                    int(row),
                    net_score=None if net is None else float(net[row]),
                    verdicts=verdicts.get((scene.object_id, j, k), ()),
                )
                rl.log_pair(rec, pair, gripper, previous=previous)
                previous = pair
            steps[scene.object_id] = (step, len(rows))
            step += max(len(rows), 1)
            total += len(rows)
    except BaseException:
        close_recording(rec, spec, failed=True)  # no half-written .rrd under the name asked for
        raise
    close_recording(rec, spec)
    return ViewSummary(str(spec), tuple(ids), total, steps)


def parse_pairs(text: str) -> str | list[int]:
    """The ``--pairs`` option: all | positive | negative | comma-separated rows ("0,5,9")."""
    t = text.strip().lower()
    if t in PAIR_FILTERS:
        return t
    try:
        return [int(x) for x in t.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(
            f"--pairs {text!r}: use all, positive, negative or rows such as 0,5,9"
        ) from None
