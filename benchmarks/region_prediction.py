"""Human-grasp region prediction, measured on objects the predictor never saw (issue 16).

1. **Regions.** The shipped predictor (or ``--model``) on every YCB scan of ``../shared/ycb``
   with an authored region: area-weighted per-face AUROC and IoU against the annotation,
   prediction time per object (``cograsp regions evaluate``; pictures with ``--pictures DIR``).
2. **Hands.** On the YCB objects with a holding part (imported into a temporary catalogue):
   ``--hands`` hands synthesised with the hand stage's settings from the annotated region, the
   predicted region and no region, the same seed for each; the share of their contact
   vertices on the *annotated* region (``region_contact_share``) and the ratio predicted /
   annotated (target ≥ 0.8).
3. **Table 2** (``--run RUN``, a finished ``cograsp pipeline`` run): the run's selection is
   made against hands from the predicted region (``select.hands = predicted``, the default); a
   copy is selected against hands.h5 (made from the annotation: the oracle-region bound) and
   checked the same way; *both* (stable and leaves the portion free) of the two side by side
   (target: predicted within 10 points of the oracle region).

4. **Cross-validation with YCB scans** (``--cv K``): K predictors, each trained on procedural
   instances and the YCB scans of the other folds, every scan scored by the one that never saw
   it (a row beside the shipped, procedural-only predictor; not shipped, so that YCB runs can
   be scored with a predictor that saw none of them).

    python benchmarks/region_prediction.py [--hands 8] [--objects 025_mug,032_knife] [--run runs/demo] [--cv 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"


def regions_table(model: str | None, pictures: Path | None) -> dict:
    from cograsp.training.region_eval import evaluate_regions

    out = pictures or Path(tempfile.mkdtemp())
    md, _, result = evaluate_regions(YCB, out, model=model, pictures=pictures is not None)
    print(md.read_text())
    return result


def cross_validated(k: int, per_family: int, epochs: int, repeat: int, out: Path) -> dict:
    """K-fold cross-validation over the YCB objects with a holding part: fold f's predictor
    trains on the procedural instances and the YCB objects of the other folds (each repeated
    ``repeat`` times per epoch, as augmented copies, so a few scans are not drowned by
    ``per_family`` x 10 instances); every YCB object is scored by the predictor that never
    saw it."""
    from cograsp.datasets import regions
    from cograsp.training.affordance import (
        RegionTrainSettings,
        mesh_sample,
        procedural_train_val,
        train_region_net,
    )
    from cograsp.training.region_eval import evaluate_regions

    ids = [i for i in regions.annotated_ids() if (YCB / i).is_dir()]
    order = np.random.default_rng(0).permutation(len(ids))
    folds = [sorted(ids[j] for j in order[f::k]) for f in range(k)]
    rng = np.random.default_rng(0)
    base, val = procedural_train_val(per_family, 6, rng)
    scans = {}
    for oid in ids:
        v, f = regions._load_scan(YCB, oid)
        scans[oid] = mesh_sample(f"ycb/{oid}", v, f, regions.region_mask(oid, v, f), 2048, rng)
    rows = {}
    for fold, test in enumerate(folds):
        train = base + [scans[o] for o in ids if o not in test] * repeat
        t = time.perf_counter()
        train_region_net(train, val, out / f"fold{fold}.pt", RegionTrainSettings(epochs=epochs))
        print(f"fold {fold}: trained in {(time.perf_counter() - t) / 60:.1f} min; test objects {', '.join(test)}",
              flush=True)
        _, _, res = evaluate_regions(YCB, out / f"fold{fold}", model=str(out / f"fold{fold}.pt"), ids=test,
                                     pictures=False)
        rows.update(res["objects"])
    print(f"\n{k}-fold cross-validation over the YCB objects (procedural + the other folds' scans x {repeat}):")
    print("| object | AUROC | IoU |\n|---|---:|---:|")
    for oid in ids:
        print(f"| {oid} | {rows[oid]['auroc']:.3f} | {rows[oid]['iou']:.3f} |")
    mean = {key: float(np.mean([rows[o][key] for o in ids])) for key in ("auroc", "iou")}
    print(f"| mean of {len(ids)} | {mean['auroc']:.3f} | {mean['iou']:.3f} |")
    return {"folds": folds, "objects": rows, "mean": mean}


def hands_table(ids: list[str], n_hands: int, model: str | None) -> dict:
    from cograsp.config import build_config
    from cograsp.datagen.grasps import hand_grasps_for
    from cograsp.datagen.hand_grasps import region_contact_share
    from cograsp.datagen.hand_model import HandModel
    from cograsp.datasets.catalog import Catalog, import_ycb
    from cograsp.records import ObjectRecord
    from cograsp.seeds import rng_for
    from cograsp.training.affordance import load_region_model, predict_region, sample_surface

    cfg = build_config()
    cat = Catalog(Path(tempfile.mkdtemp()))
    t0 = time.perf_counter()
    failures = import_ycb(cat, YCB, cfg, ids=ids)
    print(f"imported {len(ids) - len(failures)} objects in {time.perf_counter() - t0:.0f} s; failures: {failures}")
    model_h = HandModel.default()
    predictor = load_region_model(model)
    rows = {}
    print("\n| object | contact share on the annotated region: annotated | predicted | none | "
          "predicted / annotated | hands/s (annotated) |\n|---|---:|---:|---:|---:|---:|")
    for oid in ids:
        if f"ycb/{oid}" in failures:
            continue
        rec = ObjectRecord.from_arrays(*cat.load(f"ycb/{oid}"))
        if not rec.region_mask.any():
            continue
        rng = np.random.default_rng([cfg.run.seed, int(oid[:3])])
        pts, nrm, _ = sample_surface(rec.vertices, rec.faces, cfg.complete.n_points, rng)
        predicted = predict_region(predictor, pts, nrm, rec.vertices, rec.faces, rng=rng)["mask"]
        row = {}
        for name, mask in (("annotated", rec.region_mask), ("predicted", predicted if predicted.any() else None),
                           ("none", None)):
            t = time.perf_counter()
            hands = hand_grasps_for(rec, cfg.hands, n_hands, rng_for(cfg.run.seed, rec.object_id, "bench/regions"),
                                    region_mask=mask, model=model_h)
            row[name] = (region_contact_share(rec.vertices, rec.faces, rec.region_mask, hands.vertices)
                         if hands.n_accepted else float("nan"))
            row[f"{name}_hands_per_s"] = hands.n_accepted / (time.perf_counter() - t)
        row["ratio"] = row["predicted"] / row["annotated"] if row["annotated"] > 0 else float("nan")
        rows[oid] = row
        print(f"| ycb/{oid} | {row['annotated']:.3f} | {row['predicted']:.3f} | {row['none']:.3f} | "
              f"{row['ratio']:.2f} | {row['annotated_hands_per_s']:.2f} |", flush=True)
    mean = {k: float(np.nanmean([r[k] for r in rows.values()])) for k in ("annotated", "predicted", "none")}
    print(f"| mean | {mean['annotated']:.3f} | {mean['predicted']:.3f} | {mean['none']:.3f} | "
          f"{mean['predicted'] / mean['annotated']:.2f} (target ≥ 0.8) | |")
    return {"objects": rows, "mean": mean}


def table2(run: Path) -> dict:
    """Both-rates of the run's selection (predicted-region hands) and of an oracle-region copy."""
    oracle = Path(tempfile.mkdtemp()) / "oracle"
    shutil.copytree(run, oracle)
    objects = sorted(json.loads((run / "reports" / "table2.json").read_text())["object_ids"])
    sel = ",".join(objects)
    for cmd in (["select", "--run", str(oracle), "--objects", sel, "--set", "select.hands=run", "--force"],
                ["check", "--run", str(oracle), "--objects", sel],
                ["evaluate", "picks", "--run", str(oracle), "--objects", sel]):
        subprocess.run([sys.executable, "-m", "cograsp.cli", "--quiet", *cmd], check=True)
    out = {}
    for name, folder in (("predicted region", run), ("oracle region", oracle)):
        doc = json.loads((folder / "reports" / "table2.json").read_text())
        out[name] = {m: doc["rows"]["overall"][m]["both"] for m in ("cograsp",)}
    print(f"\nTable 2 on {', '.join(objects)}: CoGrasp *both*")
    for name, d in out.items():
        b = d["cograsp"]
        print(f"  hands from the {name}: {100 * b['rate']:.1f}% [{100 * b['ci95'][0]:.1f}, "
              f"{100 * b['ci95'][1]:.1f}] of {b['n']} picks")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="predictor checkpoint (default: the shipped one)")
    ap.add_argument("--hands", type=int, default=8, help="hands per object and region condition")
    ap.add_argument("--objects", default=None, help="comma-separated YCB ids for the hand table "
                                                    "(default: every one with a holding part)")
    ap.add_argument("--pictures", type=Path, default=None, help="write predicted-vs-annotated PNGs here")
    ap.add_argument("--run", type=Path, default=None, help="a finished pipeline run for the Table 2 rows")
    ap.add_argument("--json", type=Path, default=None, help="write every number here")
    ap.add_argument("--cv", type=int, default=0, help="K-fold cross-validation with YCB scans in training (0: off)")
    ap.add_argument("--cv-per-family", type=int, default=100, help="procedural instances per family per fold")
    ap.add_argument("--cv-epochs", type=int, default=12)
    ap.add_argument("--cv-repeat", type=int, default=10, help="copies of each training scan per epoch")
    args = ap.parse_args()
    from cograsp.datasets import regions

    result = {"regions": regions_table(args.model, args.pictures)}
    ids = args.objects.split(",") if args.objects else [
        i for i in regions.annotated_ids() if (YCB / i).is_dir()]
    if args.hands > 0:
        result["hands"] = hands_table(ids, args.hands, args.model)
    if args.cv:
        result["cv"] = cross_validated(args.cv, args.cv_per_family, args.cv_epochs, args.cv_repeat,
                                       Path(tempfile.mkdtemp()))
    if args.run is not None:
        result["table2"] = table2(args.run)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
