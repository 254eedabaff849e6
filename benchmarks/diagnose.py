"""Where CoGrasp's Table 2 loses, stage by stage, on a checked run's test objects.

    python benchmarks/diagnose.py --run RUN [--objects a,b] [--rules] [--json FILE]
    python benchmarks/diagnose.py --run RUN --camera [--nets shipped,other.pt] [--set K=V] [--json FILE]
    python benchmarks/diagnose.py --run RUN --ceiling [--p 2] [--trials T --workers 2 --max-checked 200]

Reads what `cograsp check` wrote for the K random candidates of each object
(``picks_candidates.h5``) beside the labels, the hands and the selection, and prints, per test
object and pooled (test objects of the run's split or folds by default):

1. **candidates**: shares of the checked candidates that are stable, leave the human grabbing
   portion free, and both (is there anything good to find?);
2. **hands**: of the run's hand vertices within 5 mm of the surface, the share within 5 mm
   of the annotated region (exact distances; do the hands the labels are made with sit where
   people hold?), NaN for an object without a region;
3. **labels**: AUROC of a candidate's share of positive pairs (labels.h5) for "leaves the
   portion free" (the rate over its trials >= 0.5) and for "both" (does label c agree with
   what Table 2 counts?);
4. **net**: AUROC of the net's aggregated score (selection.h5 ``scores``) for the same two
   outcomes, and of robot-only quality for "stable";
5. **selection**: the both-rates of the CoGrasp, robot-centric, random and oracle rows
   (Table 2's numbers), so each stage's loss shows beside the end result;
6. **selection rules** on the checked candidates alone (``--rules``): each rule picks P of an
   object's K checked candidates from what it may know (robot quality, the net's score ĉ of
   selection.h5, over all m candidates where a rule ranks by percentile) and is scored by
   their pick outcomes: the quality gate at several shares then ĉ (the select stage's rule at
   ``select.quality_share``), ĉ times the quality percentile, quality alone, random, and the
   two oracles. On K random candidates, not all m, so a rule's rate estimates what it would
   achieve choosing among K; with K near m it is the rule itself. Choose a rule on objects
   that are not the ones it is then reported on.

``--camera`` asks the same of the camera-fed picks of ``cograsp evaluate scenes`` instead: for
every checked frame of ``reports/scenes/<completion>/table2.json`` it reruns ``infer`` with the
seed ``evaluate scenes`` used (so the same clouds, hands and candidates), maps them into the true
object's frame, and prints per object: the completed cloud's normals (median angle to the true
surface's normal at the closest mesh point, and the share pointing inwards, over 90 degrees off),
the candidates planned off the object (share with a contact more than 3 mm from the true
surface: of all, and of the two the first ``--nets`` net ranks first),
the region predictor (AUROC of its probability on the
completed cloud against "within 1 cm of the true region"; the share of the points that steered
the hands lying on the true region), the predicted hands (share of their contact vertices, within
5 mm of the completed cloud, within 1 cm of the true region), the candidates (share whose
gripper keeps 1 cm off the true region, ``region_clear``: of all, of the quality-gated ones the
net ranks, and of the P = 2 that each ``--nets`` net ranks first), and beside them the camera
CoGrasp picks' stability and the *both* rates oracle-fed → camera from the table::

    python benchmarks/diagnose.py --run RUN --camera [--nets shipped,other.pt] [--set KEY=VALUE]

``--set`` overrides the run's config for the reruns (e.g. ``complete.view_normals=true``: then
the run's table must come from an ``evaluate scenes`` with the same setting).

``--ceiling`` asks what *any* selection could reach, from ``robot.h5`` alone (a run after
``cograsp robot-grasps`` is enough): per object, how many of all m candidates keep 1 cm off
the human grasp region (``region_clear``, which *both* requires), so the most *both* any P of
them can give, ``min(clear, P) / P``, pooled like Table 2 (``region_ceiling``, the note Table 2
prints). With ``--trials T`` the clear candidates are pick-checked too (no hands unless the
run has ``hands.h5``: a looser bound), and the bound tightens to the oracle over all of them;
objects with more than ``--max-checked`` clear candidates keep the geometric ceiling::

    cograsp robot-grasps --run R --objects 'ycb/*'
    python benchmarks/diagnose.py --run R --ceiling --trials 10 --workers 2 --max-checked 150

AUROC is computed within each object (candidates of different objects are not ranked against
each other) and averaged over the objects where both classes occur; "n/a" where none does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


def _within(scores: list[np.ndarray], labels: list[np.ndarray]) -> tuple[float, int]:
    from cograsp.training.train import auroc

    vals = [auroc(s, y) for s, y in zip(scores, labels, strict=True) if 0 < y.sum() < len(y)]
    return (float(np.mean(vals)) if vals else float("nan")), len(vals)


def diagnose(run: Path, objects: list[str] | None = None) -> dict:
    from cograsp.datagen.hand_grasps import region_contact_share
    from cograsp.labelers.picks import PickResults
    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.store import read_file
    from cograsp.training.stage import report_objects, run_net

    folder = RunFolder(run)
    if objects is None:  # those the net of the run's selections never saw, as the tables
        objects = report_objects(run_net(run), sorted(folder.units("picks_candidates")))
    rows, acc = [], {k: [] for k in ("label_free", "label_both", "net_free", "net_both", "quality_stable", "free", "both")}
    for oid in objects:
        if not folder.path(oid, "picks_candidates").is_file():
            continue
        arrays, attrs = read_file(folder.path(oid, "picks_candidates"), "picks_candidates")
        res = PickResults.from_arrays(arrays, {**attrs, "object_id": oid})
        if res.shape[0] == 0:
            continue
        idx = np.asarray(arrays["candidate_indices"], np.int64)
        # per candidate, over its simulated trials (Table 2's stability; NaN: never simulated)
        sims = res.simulated.sum(1)
        stable = np.where(sims > 0, (res.stable & res.simulated).sum(1) / np.maximum(sims, 1), np.nan)
        free, both = res.region_free.mean(1), res.both.mean(1)
        labels, _ = read_file(folder.path(oid, "labels"), "labels")
        pos = np.zeros(idx.max() + 1)
        for j in range(len(pos)):
            sel = labels["robot_index"] == j
            pos[j] = labels["label"][sel].mean() if sel.any() else 0.0
        sel_arrays, sel_attrs = read_file(folder.path(oid, "selection"), "selection")
        robot, _ = read_file(folder.path(oid, "robot"), "robot")
        hands, _ = read_file(folder.path(oid, "hands"), "hands")
        rec = ObjectRecord.load(folder.path(oid, "object"))
        share = region_contact_share(rec.vertices, rec.faces, rec.region_mask, hands["vertices"])
        y_free, y_both, y_stable = free >= 0.5, both >= 0.5, np.nan_to_num(stable) >= 0.5
        for key, s, y in (("label_free", pos[idx], y_free), ("label_both", pos[idx], y_both),
                          ("net_free", sel_arrays["scores"][idx], y_free),
                          ("net_both", sel_arrays["scores"][idx], y_both),
                          ("quality_stable", robot["quality"][idx], y_stable)):
            acc[key].append((np.asarray(s, np.float64), y))
        acc["free"].append(free)
        acc["both"].append(both)
        rows.append({"object_id": oid, "candidates": int(len(idx)), "stable": float(np.nanmean(stable)) if np.isfinite(stable).any() else float("nan"),
                     "free": float(free.mean()), "both": float(both.mean()),
                     "hands_on_region": share, "selection_hands": str(sel_attrs.get("hands", "?"))})
    pooled = {key: _within([s for s, _ in v], [y for _, y in v]) for key, v in acc.items()
              if key not in ("free", "both")}
    table2 = json.loads((run / "reports" / "table2.json").read_text()) if (run / "reports" / "table2.json").is_file() else None
    return {"objects": rows, "auroc": pooled, "table2": table2}


def ceiling(run: Path, objects: list[str] | None = None, p: int = 2, trials: int = 0,
            workers: int = 1, max_checked: int = 200) -> dict:
    """The most *both* that any selection of ``p`` grasps from each object's robot candidates
    can reach, from ``robot.h5`` alone (no selection, labels or checks needed).

    *both* needs the gripper to keep 1 cm off the human grasp region (``region_clear``, at the
    grasp's nominal pose, as Table 2), so per object no selection passes more than
    ``min(clear, P) / P`` of its picks (:func:`~cograsp.labelers.picks.region_ceiling`; P =
    ``min(p, m)``, as a selection keeps; ``clear`` the candidates that keep off the region, an
    object without a region: every candidate). Pooled like Table 2: objects weighted by P. With ``trials`` > 0 the clear candidates
    are also pick-checked under that many trials (the object's hands from ``hands.h5`` where
    the run has them, else none, which can only raise the bound), and the bound tightens to
    the two oracles of Table 2 over **all** m candidates: the best ``p`` by the same trials
    (optimistic) and by the other trials (held out). A candidate that is not clear fails
    *both* in every trial, so leaving it unchecked changes neither oracle. An object with more
    than ``max_checked`` clear candidates is not checked (its bound stays the clear ceiling:
    ``bound`` is the oracle where checked, else the clear ceiling; pooled over the objects
    with candidates, an upper bound on Table 2's *both* for any selection of these candidates)."""
    from cograsp.labelers.picks import PickResults, bound_rows, region_ceiling, region_clear
    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.store import read_file

    folder = RunFolder(run)
    objects = objects or sorted(folder.units("robot"))
    cfg = folder.load_config()
    seed = cfg.run.seed if cfg is not None else 0  # the run's seed: trials of its own
    jobs = []
    for oid in objects:
        robot, _ = read_file(folder.path(oid, "robot"), "robot")
        rec = ObjectRecord.load(folder.path(oid, "object"))
        rec = dataclasses.replace(rec, world_from_object=robot["world_from_object"])
        clear = region_clear(rec, robot["poses"], robot["openings"])
        hand_mesh = None
        if trials and folder.path(oid, "hands").is_file():
            hands, _ = read_file(folder.path(oid, "hands"), "hands")
            hand_mesh = (hands["vertices"], hands["faces"]) if len(hands["vertices"]) else None
        jobs.append((oid, rec, robot, clear, hand_mesh, seed))

    checked: dict[str, PickResults] = {}
    if trials:
        todo = [j for j in jobs if 0 < j[3].sum() <= max_checked]
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers) as pool:
                checked = dict(zip([j[0] for j in todo], pool.map(_simulate_job, todo, [trials] * len(todo)),
                                   strict=True))
        else:
            checked = {j[0]: _simulate_job(j, trials) for j in todo}
    sizes = {j[0]: min(p, len(j[3])) for j in jobs}  # P per object, as a selection keeps
    ceil = region_ceiling({j[0]: j[3] for j in jobs}, sizes)
    rows = []
    for oid, rec, _robot, clear, _, _ in jobs:
        e = ceil["objects"].get(oid, {"ceiling": float("nan")})
        row = {"object_id": oid, "region": bool(np.asarray(rec.region_mask, bool).any()),
               "candidates": len(clear), "clear": int(clear.sum()), "size": sizes[oid],
               "ceiling_clear": e["ceiling"], "bound": e["ceiling"]}
        if trials and sizes[oid]:
            row.update(clear_stable=float("nan"), clear_both=float("nan"))
            if oid in checked and checked[oid].shape[0]:
                r = checked[oid]
                k = min(sizes[oid], r.shape[0])
                bounds, _ = bound_rows({oid: r}, {oid: k})
                # fewer clear candidates than P: the other picks cannot leave the region free
                row["oracle"] = float(bounds["oracle"][oid].both.mean()) * k / sizes[oid]
                row["oracle_held_out"] = float(bounds["oracle-held-out"][oid].both.mean()) * k / sizes[oid]
                row["clear_stable"] = float(r.stable_samples().mean()) if r.stable_samples().size else float("nan")
                row["clear_both"] = float(r.both.mean())
                row["bound"] = row["oracle"]
            elif row["clear"] == 0:
                row["oracle"] = row["oracle_held_out"] = 0.0
            else:  # not checked: only the clear ceiling is known
                row["oracle"] = row["oracle_held_out"] = float("nan")
        rows.append(row)
    scored = [r for r in rows if r["size"]]
    weight = sum(r["size"] for r in scored)
    pooled = {"ceiling_clear": ceil["overall"],
              "bound": sum(r["bound"] * r["size"] for r in scored) / weight if weight else float("nan")}
    return {"objects": rows, "pooled": pooled, "p": p, "trials": trials, "no_clear_candidate": ceil["none_clear"]}


def _simulate_job(job, trials: int):
    """Pick checks of one object's clear candidates (a process-pool unit of :func:`ceiling`)."""
    from cograsp.labelers.picks import check_picks
    from cograsp.seeds import rng_for

    oid, rec, robot, clear, hand_mesh, seed = job
    rows = np.flatnonzero(clear)
    return check_picks(rec, robot["poses"][rows], robot["openings"][rows], hand_mesh,
                       rng_for(seed, oid, "ceiling/trials"), trials=trials)


RULE_SHARES = (0.1, 0.25, 0.5, 1.0)


def rule_choices(quality: np.ndarray, scores: np.ndarray, checked: np.ndarray, p: int) -> dict[str, np.ndarray]:
    """Rows (into ``checked``) of the P candidates each rule keeps among the K checked ones.

    quality, scores : (m,) robot quality and the net's aggregated ĉ of every candidate
    checked : (K,) candidate rows that were checked, in their seeded random order
    A gate rule ranks the checked candidates inside the gate (``quality_gate`` over all m) by
    ĉ, then, if fewer than P are inside, the others by ĉ.
    """
    from cograsp.training.select import quality_gate

    q, c = np.asarray(quality, np.float64)[checked], np.asarray(scores, np.float64)[checked]
    m = len(quality)
    pct = np.argsort(np.argsort(quality, kind="stable"), kind="stable")[checked] / max(m - 1, 1)
    out = {}
    for share in RULE_SHARES:
        inside = quality_gate(quality, share)[checked]
        out[f"gate {share:g} -> c_hat"] = np.lexsort((np.arange(len(c)), -c, ~inside))[:p]
    out["c_hat x quality percentile"] = np.argsort(-(c * pct), kind="stable")[:p]
    out["quality"] = np.argsort(-q, kind="stable")[:p]
    out["random (first P)"] = np.arange(min(p, len(checked)))
    return out


def compare_rules(run: Path, objects: list[str]) -> dict:
    """Pooled *both*, stable and leaves-free rates (95% Wilson) of every rule of
    :func:`rule_choices` and of the two oracles, over the objects' checked candidates."""
    from cograsp.labelers.picks import PickResults, _rate, bound_rows
    from cograsp.run import RunFolder
    from cograsp.store import read_file

    folder = RunFolder(run)
    picked: dict[str, list] = {}
    used = []
    for oid in objects:
        if not (folder.path(oid, "picks_candidates").is_file() and folder.path(oid, "selection").is_file()):
            continue
        arrays, attrs = read_file(folder.path(oid, "picks_candidates"), "picks_candidates")
        res = PickResults.from_arrays(arrays, {**attrs, "object_id": oid})
        sel, _ = read_file(folder.path(oid, "selection"), "selection")
        p = len(sel["indices"])
        if res.shape[0] == 0 or p == 0:
            continue
        robot, _ = read_file(folder.path(oid, "robot"), "robot")
        idx = np.asarray(arrays["candidate_indices"], np.int64)
        for name, rows in rule_choices(robot["quality"], sel["scores"], idx, p).items():
            picked.setdefault(name, []).append(res.subset(rows))
        bounds, _ = bound_rows({oid: res}, {oid: p})  # Table 2's two oracles, the same code
        picked.setdefault("oracle (same trials)", []).append(bounds["oracle"][oid])
        picked.setdefault("oracle, held-out trials", []).append(bounds["oracle-held-out"][oid])
        used.append(oid)

    out = {}
    for name, rs in picked.items():
        both = np.concatenate([r.both.reshape(-1) for r in rs])
        free = np.concatenate([r.region_free.reshape(-1) for r in rs])
        stable = np.concatenate([r.stable_samples() for r in rs])
        out[name] = {"both": _rate(both), "stable": _rate(stable), "free": _rate(free)}
    return {"objects": used, "rules": out}


def normal_errors(rec, points: np.ndarray, normals: np.ndarray) -> dict:
    """The completed cloud's normals against the true surface's (the face normal of the closest
    point of the object's mesh, its own frame): the median angle (degrees) and the share of
    normals more than 90 degrees off (pointing inwards)."""
    import trimesh

    mesh = rec.mesh
    _, _, tri = trimesh.proximity.closest_point(mesh, points)
    cos = np.einsum("ij,ij->i", normals / np.linalg.norm(normals, axis=1, keepdims=True), mesh.face_normals[tri])
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return {"normal_error_deg": float(np.median(angle)), "normals_flipped": float((angle > 90).mean())}


def contacts_off_surface(rec, contacts: np.ndarray, true_from_frame: np.ndarray,
                         tolerance_m: float = 0.003) -> np.ndarray:
    """(m,) bool: a candidate has a contact (``contacts`` (m, 2, 3), inference frame) more than
    ``tolerance_m`` from the true surface (exact distance to the object's mesh): a grasp
    planned on a part of the completed cloud that is not where the object is."""
    import trimesh

    if not len(contacts):
        return np.zeros(0, bool)
    t = true_from_frame
    pts = contacts.reshape(-1, 3) @ t[:3, :3].T + t[:3, 3]
    _, dist, _ = trimesh.proximity.closest_point(rec.mesh, pts)
    return (dist.reshape(-1, 2) > tolerance_m).any(axis=1)


def camera_stages(run: Path, nets: list[str], completion: str = "learned", sets: list[str] | None = None) -> dict:
    """Per checked camera frame of ``evaluate scenes``: region, hands and candidates against the
    true region (see the module docstring); ``nets``: pruning nets ("shipped" or a path)."""
    import dataclasses

    from scipy.spatial import cKDTree

    from cograsp.config import build_config
    from cograsp.errors import DataError
    from cograsp.infer import infer_frame, scene_frame
    from cograsp.labelers.picks import region_clear, region_samples
    from cograsp.labelers.scene_picks import _infer_seed
    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.store import read_file
    from cograsp.training.stage import resolve_checkpoint
    from cograsp.training.train import auroc

    folder = RunFolder(run)
    table = folder.reports / "scenes" / completion / "table2.json"
    if not table.is_file():
        raise DataError(f"{table}: missing; run `cograsp evaluate scenes --run {run}` first")
    t2 = json.loads(table.read_text())
    cfg = build_config(base=folder.load_config(), sets=sets)
    cfg = dataclasses.replace(cfg, complete=dataclasses.replace(cfg.complete, method=completion))
    paths = [resolve_checkpoint("" if n == "shipped" else n) for n in nets]
    rows = []
    for frame in t2["object_ids"]:
        sid, _, view, oid = frame.split(" ")
        arrays, attrs = read_file(folder.path(sid, "scene"), "scene")
        k = json.loads(attrs["object_ids"]).index(oid)
        rec = ObjectRecord.from_arrays(*read_file(folder.path(oid, "object"), "object"))
        true_from_world = np.linalg.inv(np.asarray(arrays["world_from_object"][k], np.float64))
        region = region_samples(rec)
        tree = cKDTree(region) if len(region) else None
        row: dict = {"frame": frame, "object_id": oid, "has_region": tree is not None}
        for i, (name, path) in enumerate(zip(nets, paths, strict=True)):
            res = infer_frame(scene_frame(folder.path(sid, "scene"), int(view), k + 1), checkpoint=path,
                              cfg=cfg, n_hands=cfg.scene_check.hands,
                              seed=_infer_seed(cfg.run.seed, sid, int(view), oid))
            t = true_from_world @ res.base_from_object  # true object <- inference frame
            clear = region_clear(rec, true_from_world @ res.poses("base"), np.asarray(res.robot.openings))
            ranked = np.asarray(res.ranking, np.int64)
            row[f"top2_clear/{name}"] = float(clear[ranked[:2]].mean()) if len(ranked) else None
            if i:
                continue  # the clouds, region, hands and candidates do not depend on the net
            row["candidates"] = len(clear)
            row["clear_all"] = float(clear.mean()) if len(clear) else None
            row["clear_gated"] = float(clear[ranked].mean()) if len(ranked) else None
            pts = res.points @ t[:3, :3].T + t[:3, 3]
            row.update(normal_errors(rec, pts, res.normals @ t[:3, :3].T))
            off = contacts_off_surface(rec, np.asarray(res.robot.contacts, np.float64), t)
            row["contacts_off"] = float(off.mean()) if len(off) else None
            row["contacts_off_top2"] = float(off[ranked[:2]].mean()) if len(ranked) else None
            if tree is None:
                continue
            on = tree.query(pts)[0] < 0.01
            row["region_auroc"] = float(auroc(res.region_prob, on)) if 0 < on.sum() < len(on) else None
            row["steering_on_true"] = float(on[res.region].mean()) if res.region.any() else None
            hv = np.asarray(res.hands.vertices, np.float64).reshape(-1, 3) @ t[:3, :3].T + t[:3, 3]
            touching = cKDTree(pts).query(hv)[0] < 0.005 if len(hv) else np.zeros(0, bool)
            row["hand_contacts_on_true"] = (float((tree.query(hv[touching])[0] < 0.01).mean())
                                            if touching.any() else None)
        rows.append(row)
    cam = next(m for m in t2["methods"] if m.startswith("CoGrasp, from the camera"))
    orc = next(m for m in t2["methods"] if m.startswith("CoGrasp, oracle-fed"))

    def rate(frames: list[str], method: str, key: str) -> float:
        cells = [t2["objects"][f][method][key] for f in frames]
        return sum(c["successes"] for c in cells) / max(sum(c["n"] for c in cells), 1)

    def mean(vals: list) -> float:
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else float("nan")

    keys = ["normal_error_deg", "normals_flipped", "contacts_off", "contacts_off_top2", "region_auroc", "steering_on_true", "hand_contacts_on_true",
            "clear_all", "clear_gated",
            *(f"top2_clear/{n}" for n in nets)]
    objects = {}
    for oid in sorted({r["object_id"] for r in rows}) + ["all"]:
        sel = [r for r in rows if oid in ("all", r["object_id"])]
        frames = [r["frame"] for r in sel]
        objects[oid] = {"frames": len(sel), **{k: mean([r.get(k) for r in sel]) for k in keys},
                        "camera_stable": rate(frames, cam, "stable"),
                        "both_oracle_fed": rate(frames, orc, "both"), "both_camera": rate(frames, cam, "both")}
    return {"run": str(run), "completion": completion, "nets": [str(p) for p in paths], "frames": rows,
            "objects": objects}


def _fmt(x: float) -> str:
    return "n/a" if x != x else f"{x:.3f}"


def _pct0(x: float) -> str:
    return "not checked" if x != x else f"{100 * x:.0f} %"


def _fmt2(x: float) -> str:
    return "—" if x != x else f"{x:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: the objects the tables report)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--rules", action="store_true", help="also compare selection rules on the checked candidates")
    ap.add_argument("--camera", action="store_true",
                    help="instead: the camera-fed picks of `cograsp evaluate scenes`, stage by stage")
    ap.add_argument("--nets", default="shipped",
                    help="--camera: comma-separated pruning nets whose top 2 to score (shipped or a .pt)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="--camera: a config override on top of the run's (e.g. complete.view_normals=true)")
    ap.add_argument("--ceiling", action="store_true",
                    help="instead: the most *both* any selection of --p grasps from the run's robot candidates can "
                         "reach (robot.h5 alone; with --trials T the clear candidates are also pick-checked)")
    ap.add_argument("--p", type=int, default=2, help="--ceiling: grasps selected per object (Table 2's P)")
    ap.add_argument("--trials", type=int, default=0, help="--ceiling: pick trials per clear candidate (0: none)")
    ap.add_argument("--workers", type=int, default=1, help="--ceiling --trials: processes for the pick checks")
    ap.add_argument("--max-checked", type=int, default=200,
                    help="--ceiling --trials: objects with more clear candidates keep the clear ceiling unchecked")
    a = ap.parse_args(argv)
    if a.ceiling:
        d = ceiling(a.run, a.objects.split(",") if a.objects else None, a.p, a.trials, a.workers, a.max_checked)
        sim = a.trials > 0
        print("| object | region | candidates | keep 1 cm off the region | ceiling (clear) |"
              + (" clear: stable | clear: both | oracle | oracle, held-out trials | bound |" if sim else ""))
        print("|---|---|---|---|---|" + ("---|---|---|---|---|" if sim else ""))
        for r in d["objects"]:
            cells = (f"| {r['object_id']} | {'yes' if r['region'] else 'anywhere'} | {r['candidates']} | "
                     f"{r['clear']} | {_pct0(r['ceiling_clear']) if r['size'] else '—'} |")
            if sim and not r["size"]:
                cells += " no grasp fits |" * 5
            elif sim:
                cells += (f" {_fmt2(r['clear_stable'])} | {_fmt2(r['clear_both'])} | {_pct0(r['oracle'])} | "
                          f"{_pct0(r['oracle_held_out'])} | {_pct0(r['bound'])} |")
            print(cells)
        pooled = d["pooled"]
        print(f"| **all** ({sum(1 for r in d['objects'] if r['size'])} with candidates) | | | | "
              f"**{100 * pooled['ceiling_clear']:.1f} %** |"
              + f" | | | | **{100 * pooled['bound']:.1f} %** |" * sim)
        print(f"\nno candidate keeps off the region: {', '.join(d['no_clear_candidate']) or 'none'}")
        if a.json:
            a.json.write_text(json.dumps(d, indent=2, default=float))
        return 0
    if a.camera:
        nets = [n.strip() for n in a.nets.split(",") if n.strip()]
        d = camera_stages(a.run, nets, sets=a.sets)
        print("| object (frames) | normal error (median °) / flipped | candidates with a contact > 3 mm off "
              "the true surface: all / top 2 | region AUROC | steering points on the true region | hand contacts on the "
              "true region | candidates clear of it | gated clear | top 2 clear (" + " / ".join(nets)
              + ") | camera CoGrasp stable | both: oracle-fed → camera |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for oid, e in d["objects"].items():
            name = oid.split("/")[-1] if oid != "all" else "**all**"
            top = " / ".join(_fmt2(e[f"top2_clear/{n}"]) for n in nets)
            print(f"| {name} ({e['frames']}) | {e['normal_error_deg']:.1f} / {_fmt2(e['normals_flipped'])} | "
                  f"{_fmt2(e['contacts_off'])} / {_fmt2(e['contacts_off_top2'])} | "
                  f"{_fmt2(e['region_auroc'])} | {_fmt2(e['steering_on_true'])} | "
                  f"{_fmt2(e['hand_contacts_on_true'])} | {_fmt2(e['clear_all'])} | {_fmt2(e['clear_gated'])} | "
                  f"{top} | {100 * e['camera_stable']:.0f} % | {100 * e['both_oracle_fed']:.0f} → "
                  f"{100 * e['both_camera']:.0f} % |")
        if a.json:
            a.json.write_text(json.dumps(d, indent=2, default=float))
        return 0
    d = diagnose(a.run, a.objects.split(",") if a.objects else None)
    print("| object | checked candidates | stable | leaves free | both | hand contacts on region | selection hands |")
    print("|---|---|---|---|---|---|---|")
    for r in d["objects"]:
        print(f"| {r['object_id']} | {r['candidates']} | {_fmt(r['stable'])} | {_fmt(r['free'])} | "
              f"{_fmt(r['both'])} | {_fmt(r['hands_on_region'])} | {r['selection_hands']} |")
    print()
    print("| ranking (within object, mean over objects with both classes) | AUROC | objects |")
    print("|---|---|---|")
    names = {"label_free": "label c (share of positive pairs) -> leaves free",
             "label_both": "label c -> both", "net_free": "net score -> leaves free",
             "net_both": "net score -> both", "quality_stable": "robot quality -> stable"}
    for key, (v, n) in d["auroc"].items():
        print(f"| {names[key]} | {_fmt(v)} | {n} |")
    if a.rules:
        d["rules"] = compare_rules(a.run, [r["object_id"] for r in d["objects"]])
        print()
        print(f"Selection rules on the checked candidates ({len(d['rules']['objects'])} objects), %:")
        print()
        print("| rule | both | stable | leaves free | picks |")
        print("|---|---|---|---|---|")
        from cograsp.labelers.picks import _pct as pct  # Table 2's "rate [low, high]" cells

        for name, e in d["rules"]["rules"].items():
            print(f"| {name} | {pct(e['both'])} | {pct(e['stable'])} | {pct(e['free'])} | {e['both']['n']} |")
    if a.json:
        a.json.write_text(json.dumps(d, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
