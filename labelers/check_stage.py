"""Stage glue of the simulated pick checks (``cograsp check``) and the Table-2 report
(``cograsp evaluate picks``). The simulation is :func:`cograsp.labelers.picks.check_picks`.

Three stages write the same file layout: ``check`` for the pruning net's selection
(``selection.h5``: CoGrasp's g_f), ``check-baseline`` for the robot-centric baseline (the
same number of candidates ranked by robot-only quality) and ``check-candidates`` for a seeded
random subset of K robot candidates (the random, candidates and oracle rows of Table 2). All
run under identical trials: the trial draws are seeded by the object, not the method.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cograsp.errors import ConfigError, DataError
from cograsp.records import ObjectRecord
from cograsp.run import RunFolder
from cograsp.schema import Dataset
from cograsp.schema import register as register_kind
from cograsp.seeds import rng_for
from cograsp.stages import Product, Stage, UnitContext, register
from cograsp.store import read_file


def _picks_kind():
    from cograsp.labelers.picks import PICKS

    baseline = dataclasses.replace(
        PICKS, kind="picks_baseline", filename="picks_baseline.h5", stage="check-baseline",
        doc="The same pick checks for the robot-centric baseline: the candidates of best "
            "robot-only quality, as many as the selection keeps.")
    register_kind(baseline)
    candidates = dataclasses.replace(
        PICKS, kind="picks_candidates", filename="picks_candidates.h5", stage="check-candidates",
        doc="The same pick checks for K robot candidates drawn at random (seeded by the object; "
            "all candidates when there are at most K): Table 2's random, candidates and oracle rows.",
        datasets=(*PICKS.datasets,
                  Dataset("candidate_indices", "i8", ("M",),
                          "rows of robot.h5 checked, in the seeded random order (random row: the first P)")),
        attrs={**PICKS.attrs, "n_candidates": "robot candidates of the object (m; K = min(m, check.candidates))"})
    register_kind(candidates)
    return PICKS, baseline, candidates


def _pick_inputs(read, baseline: bool):
    """What a pick check needs, from ``read(kind) -> (arrays, attrs)``: the object in the pose
    its grasps were checked against (robot.h5), the hand meshes (or None), and the grasps: the
    selection's, or with ``baseline`` as many robot-centric ones."""
    rec = ObjectRecord.from_arrays(*read("object"))
    robot, _ = read("robot")
    hands, _ = read("hands")
    sel, _ = read("selection")
    rec = dataclasses.replace(rec, world_from_object=robot["world_from_object"])
    hand_mesh = (hands["vertices"], hands["faces"]) if len(hands["vertices"]) else None
    if baseline:
        poses, openings = baseline_grasps(robot, len(sel["indices"]))
    else:
        poses, openings = sel["poses"], sel["openings"]
    return rec, hand_mesh, poses, openings


def _checked(ctx: UnitContext, rec: ObjectRecord, hand_mesh, poses, openings) -> Product:
    """Check these grasps under the object's trials: the generator is seeded by the object
    (``check/trials``), never the method, so every method meets the same placements and hands."""
    from cograsp.labelers.picks import check_picks

    results = check_picks(rec, poses, openings, hand_mesh,
                          rng_for(ctx.cfg.run.seed, ctx.unit, "check/trials"),
                          trials=ctx.cfg.check.trials,
                          execution_noise=tuple(ctx.cfg.check.execution_noise))
    attrs = results.to_attrs()
    attrs.pop("object_id", None)
    return Product(results.to_arrays(), attrs)


def _run_checks(ctx: UnitContext, baseline: bool) -> Product:
    return _checked(ctx, *_pick_inputs(ctx.read, baseline))


def check_stage(ctx: UnitContext) -> Product:
    return _run_checks(ctx, baseline=False)


def baseline_grasps(robot, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The robot-centric baseline: the ``k`` candidates of best robot-only quality."""
    best = np.argsort(-robot["quality"], kind="stable")[:k]
    return robot["poses"][best], robot["openings"][best]


def check_baseline_stage(ctx: UnitContext) -> Product:
    return _run_checks(ctx, baseline=True)


def candidate_subset(m: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Rows of ``k`` of ``m`` robot candidates in a random order (all ``m`` when ``m <= k``,
    still shuffled, so the first P rows are always a uniform random choice of P)."""
    return rng.permutation(m)[:k].astype(np.int64)


def check_candidates_stage(ctx: UnitContext) -> Product:
    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    robot, _ = ctx.read("robot")
    hands, _ = ctx.read("hands")
    rec = dataclasses.replace(rec, world_from_object=robot["world_from_object"])
    hand_mesh = (hands["vertices"], hands["faces"]) if len(hands["vertices"]) else None
    m = len(robot["poses"])
    rows = candidate_subset(m, ctx.cfg.check.candidates, ctx.rng("subset"))
    product = _checked(ctx, rec, hand_mesh, robot["poses"][rows], robot["openings"][rows])
    product.arrays["candidate_indices"] = rows
    product.attrs["n_candidates"] = m
    return product


def watch_pick(run: RunFolder, object_id: str, cfg, *, grasp: int = 0, baseline: bool = False):
    """One pick of one object's selected (or, with ``baseline``, robot-centric) grasp in
    PyBullet's GUI, in real time: the check of ``cograsp check`` for that grasp and its first
    trial, nothing written. Returns the :class:`~cograsp.labelers.picks.PickResults` (1 x 1)."""
    import os

    from cograsp.labelers.picks import check_picks

    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise DataError("--gui needs a display and $DISPLAY is not set; on a headless machine "
                        "run the same command under `xvfb-run -a`, or drop --gui")
    for kind in ("object", "robot", "hands", "selection"):
        if not run.path(object_id, kind).is_file():
            raise DataError(f"{run.path(object_id, kind)}: missing; run `cograsp select` first")
    rec, hand_mesh, poses, openings = _pick_inputs(
        lambda kind: read_file(run.path(object_id, kind), kind), baseline)
    if not 0 <= grasp < len(poses):
        raise DataError(f"{object_id}: grasp {grasp} out of range (the selection keeps {len(poses)})")
    return check_picks(rec, poses[grasp:grasp + 1], openings[grasp:grasp + 1], hand_mesh,
                       rng_for(cfg.run.seed, object_id, "check/trials"), trials=1, gui=True,
                       execution_noise=tuple(cfg.check.execution_noise))


METHOD_KINDS = (("cograsp", "picks"), ("robot-centric", "picks_baseline"))


def picks_report(run: RunFolder, out_dir: Path | None = None,
                 objects: Sequence[str] | None = None) -> tuple[Path, Path, dict]:
    """Table 2 in simulation (:func:`cograsp.labelers.picks.table2`) from a run's pick checks:
    per object, category and overall, *leaves human grabbing portion*, *stable* and *both*
    (the paper's success) with 95% Wilson intervals, for CoGrasp, the robot-centric baseline
    and, where ``check-candidates`` ran for every object, a random selection of as many
    candidates and the candidates / oracle bounds.

    objects : the object ids to report (e.g. the run's test objects); None: every object with
        CoGrasp pick checks. Each must have ``picks.h5`` and ``picks_baseline.h5``.
    Writes ``table2.md`` and ``table2.json`` in ``out_dir`` (default ``<run>/reports``), both
    naming the objects used. Returns (markdown path, json path, {method: summary}).
    """
    from cograsp.labelers.picks import PickResults, region_clear, table2

    have = {kind: set(run.units(kind)) for kind in ("picks", "picks_baseline", "picks_candidates")}
    ids = sorted(have["picks"]) if objects is None else list(dict.fromkeys(objects))
    if not ids:
        raise DataError(f"{run.root}: no picks.h5 with picks; run `cograsp check --run {run.root}` first")
    lacking = {kind: [o for o in ids if o not in have[kind]] for kind in ("picks", "picks_baseline")}
    if any(lacking.values()):
        parts = [f"no {kind}.h5 for {', '.join(miss)}" for kind, miss in lacking.items() if miss]
        raise DataError(f"{run.root}: {'; '.join(parts)}; run `cograsp check --run {run.root} "
                        f"--objects {','.join(sorted({o for miss in lacking.values() for o in miss}))}`")

    def load(oid: str, kind: str) -> PickResults:
        arrays, attrs = read_file(run.path(oid, kind), kind)
        return PickResults.from_arrays(arrays, {**attrs, "object_id": oid})

    results: dict[str, dict[str, PickResults]] = {m: {} for m, _ in METHOD_KINDS}
    candidates, categories, unchecked, clear = {}, {}, {}, {}
    for oid in ids:
        loaded = {m: load(oid, kind) for m, kind in METHOD_KINDS}
        if loaded["cograsp"].shape[0] == 0:  # no grasp to check
            robot = run.path(oid, "robot")
            why = read_file(robot, "robot")[1].get("outcome", "no grasp") if robot.is_file() else "no grasp"
            unchecked[oid] = str(why).replace("_", " ")
            continue
        for m, r in loaded.items():
            results[m][oid] = r
        if oid in have["picks_candidates"]:
            candidates[oid] = load(oid, "picks_candidates")
        rec = ObjectRecord.from_arrays(*read_file(run.path(oid, "object"), "object"))
        categories[oid] = rec.category
        robot, _ = read_file(run.path(oid, "robot"), "robot")
        clear[oid] = region_clear(rec, robot["poses"], robot["openings"])
    if not categories:
        raise DataError(f"{run.root}: none of {', '.join(ids)} has a grasp to check "
                        f"({'; '.join(f'{o}: {w}' for o, w in unchecked.items())})")
    try:
        nets = sorted({str(read_file(run.path(o, "selection"), "selection")[1].get("checkpoint", "?"))
                       for o in categories if run.path(o, "selection").is_file()})
        return table2(results, categories, Path(out_dir) if out_dir else run.reports,
                      candidates=candidates, unchecked=unchecked, objects=ids, nets=nets, clear=clear)
    except ConfigError as exc:  # e.g. checks of one object under different trials
        raise DataError(f"{run.root}: {exc}; rerun `cograsp check --run {run.root} --force`") from None


_picks_kind()
register(Stage(name="check", kind="picks", sections=("check",),
               reads=("object", "robot", "hands", "selection"),
               compute="cograsp.labelers.check_stage:check_stage",
               help="simulated UR5e pick checks of the selected grasps"))
register(Stage(name="check-baseline", kind="picks_baseline", sections=("check",),
               reads=("object", "robot", "hands", "selection"),
               compute="cograsp.labelers.check_stage:check_baseline_stage",
               help="the same pick checks for the robot-centric baseline"))
register(Stage(name="check-candidates", kind="picks_candidates", sections=("check",),
               reads=("object", "robot", "hands"),
               compute="cograsp.labelers.check_stage:check_candidates_stage",
               help="the same pick checks for K random robot candidates (Table 2's random and bound rows)"))
