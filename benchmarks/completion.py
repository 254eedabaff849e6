"""Shape completion on the test objects: partial / symmetry / learned / oracle side by side.

    python benchmarks/completion.py --model training/data/completion_net.pt --ycb ../shared/ycb

Reads the object split from the checkpoint's recipe (``<model>.json``), renders the *test*
objects alone (``--views`` views each at the render stage's defaults, 640 x 480) and in
``--scenes`` cluttered scenes of their own (so no training object is in them), and scores every
view with at least 32 object points: Chamfer-L1 (mm) and F-score@1 cm of each method's 1024-point
PC^c against 16,384 points sampled on the object's render mesh. Each object counts once (the
mean over its views), then the mean over objects. ``ms`` is the time of one completion
(resampling, the net, PCA normals, frames) on the CPU with the torch threads given.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None, help="checkpoint (default: the shipped one)")
    ap.add_argument("--ycb", type=Path, default=None, help="YCB folder holding the split's YCB objects")
    ap.add_argument("--work", type=Path, default=Path("/tmp/cograsp-completion-bench"),
                    help="folder for the rendered test views (kept: a rerun reuses them)")
    ap.add_argument("--views", type=int, default=8, help="single-object views per test object")
    ap.add_argument("--scenes", type=int, default=8, help="cluttered scenes of test objects")
    ap.add_argument("--points", type=int, default=1024, help="points in each PC^c")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--workers", type=int, default=2, help="render worker processes")
    ap.add_argument("--render-only", action="store_true", help="render the test views and stop")
    ap.add_argument("--run", type=Path, default=None,
                    help="score the views of this run folder (e.g. train-completion's train-run for "
                         "--split val) instead of rendering")
    ap.add_argument("--split", choices=("test", "val"), default="test",
                    help="objects scored: test (the reported table) or val (design choices)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows and summary here")
    args = ap.parse_args()

    from cograsp.datagen.completion import default_model_path, load_completion_net
    from cograsp.datagen.views import oracle_completion
    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder
    from cograsp.seeds import rng_for
    from cograsp.store import read_file
    from cograsp.training.completion import (
        DataSettings,
        collect_samples,
        render_data,
        score_samples,
        summarise,
        surface_truth,
    )

    model = args.model or default_model_path()
    recipe = json.loads(model.with_suffix(".json").read_text())
    test = recipe["split"][args.split]
    trained = set(recipe["split"]["train"]) | (set(recipe["split"]["val"]) if args.split == "test" else set())
    assert not trained & set(test), f"{args.split} objects overlap the objects trained on"
    data = DataSettings(n_views=args.views, scenes=args.scenes)
    t = time.perf_counter()
    run = args.run or render_data(args.work / f"{args.split}-run", test, data, catalog=args.work / "catalog", ycb=args.ycb,
                      workers=args.workers)
    if args.run is None:
        print(f"rendered {len(test)} {args.split} objects in {time.perf_counter() - t:.0f} s", flush=True)
    if args.render_only:
        return
    torch.set_num_threads(args.threads)
    samples = collect_samples(run, test)
    truth = surface_truth(run, test, 16384, seed=1)
    folder = RunFolder(run)
    oracle = {}
    for oid in test:
        rec = ObjectRecord.from_arrays(*read_file(folder.path(oid, "object"), "object"))
        oracle[oid] = oracle_completion(rec, args.points, rng_for(0, oid, "complete"))[0]
    net = load_completion_net(model)
    score_samples(samples[:1], truth, net, oracle, n_points=args.points)  # warm-up (imports, first calls)
    rows = score_samples(samples, truth, net, oracle, n_points=args.points)

    print(f"\ncompletion on {len(test)} {args.split} objects ({len(samples)} views), checkpoint {model} "
          f"(sha256 {net.sha256[:12]}), {args.points} points, torch threads {args.threads}")
    groups = [("all views", None, None), ("single-object views", "view", None),
              ("views in clutter", "scene", None), ("YCB objects", None, "ycb/"),
              ("procedural objects", None, "builtin/")]
    summary = {}
    for title, source, prefix in groups:
        sel = [r for r in rows if prefix is None or r["object_id"].startswith(prefix)]
        s = summarise(sel, source)
        if not s:
            continue
        summary[title] = s
        first = next(iter(s.values()))
        print(f"\n{title}: {first['objects']} objects, {first['views']} views")
        print(f"{'method':<10} {'Chamfer-L1 mm':>14} {'(std over obj)':>15} {'F@1cm':>7} {'precision':>10} "
              f"{'recall':>7} {'ms/object':>10}")
        for method, m in s.items():
            print(f"{method:<10} {m['chamfer_l1_mm']:>14.2f} {m['chamfer_std']:>15.2f} {m['f_score']:>7.3f} "
                  f"{m['precision']:>10.3f} {m['recall']:>7.3f} {m['ms']:>10.1f}")
    a = summary["all views"]
    for m in ("learned", "learned+view"):
        print(f"{m} / partial Chamfer-L1: {a[m]['chamfer_l1_mm'] / a['partial']['chamfer_l1_mm']:.3f}; "
              f"{m} / symmetry: {a[m]['chamfer_l1_mm'] / a['symmetry']['chamfer_l1_mm']:.3f}")
    per_obj = {}
    for oid in sorted(set(test)):
        per_obj[oid] = {m: float(np.mean([r["chamfer_l1_mm"] for r in rows
                                          if r["object_id"] == oid and r["method"] == m]))
                        for m in ("partial", "symmetry", "learned", "learned+view", "oracle") if any(
                            r["object_id"] == oid and r["method"] == m for r in rows)}
    print("\nper object Chamfer-L1 mm (partial / symmetry / learned / learned+view / oracle):")
    for oid, v in per_obj.items():
        print(f"  {oid:<28} " + " / ".join(f"{x:.1f}" for x in v.values()))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "per_object": per_obj, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
