"""Speed of `cograsp infer`, step by step, on the rendered cluttered scenes of a run.

    python benchmarks/infer.py --run runs/demo [--views 1] [--robot-grasps 200] [--hands 4]
    python benchmarks/infer.py --run runs/demo --hand-steps 150,80   # side by side
    python benchmarks/infer.py --run runs/demo --score-all           # side by side
    python benchmarks/infer.py --run runs/demo --hand-batches 16x2,32x1   # side by side

For every scene of the run (``RUN/scenes/*``; the main job renders two at 640 x 480), its first
``--views`` views and every object of the scene with at least ``--min-pixels`` visible pixels,
it runs :func:`cograsp.infer.infer_frame` with the shipped pretrained pruning net (or
``--checkpoint``) at the issue's setting (m = 200 robot candidates, 4 hands) and prints
seconds per step (table fit, completion, region, hands, robot grasps, scoring), the total, the
candidates and ranked grasps found, the predicted hands accepted (0: ranked by quality), and how far the table-aligned frame's up axis is from the
scene's (degrees). Medians over all frames come last, beside the 5 s target. Every frame is
timed in a warm process, as a robot stack calls infer; the first call (the first frame, run
once before the table: it loads the nets and builds the gripper's fields) is reported on its
own. Timings are wall clock on this machine as it is (torch's default threads); run it on a
quiet machine.

``--hand-steps A,B`` runs every frame once per cap on the hand optimisation's steps
(``cograsp.infer.INFER_HAND_STEPS``), one after the other per frame, and prints per cap the
median hand, scoring and total seconds, the hands accepted in all, and the ratio of the
medians to the first cap's: a comparison measured side by side in one run. ``--score-all``
compares the same way the net scoring every candidate (``INFER_SCORE_ALL``, as datasets do)
with scoring only the quality gate's (infer's default; the same ranking).
``--hand-batches 16x2,32x1`` compares hands optimised per round x rounds at most
(``INFER_HAND_BATCH``, ``INFER_HAND_ROUNDS``). Every comparison says whether each variant's
ranked grasps are identical to the first's, frame by frame. ``--region-models`` compares the
region predictors: the mesh one (``region_net.pt``, ``region.model`` set to it) against
infer's default for a learned completion, the camera one (``region_net_camera.pt``).
``--hand-parallel 1,2`` compares the hand rounds optimised one after the other with two side
by side on threads (``INFER_HAND_PARALLEL``; the same hands). ``--field-workers 1,2`` compares
the threads of the hand synthesis's cloud field (``hand_grasps.CLOUD_QUERY_WORKERS``; the same
field bit for bit). ``--link-order fixed,learned`` compares the collision checks testing the
gripper's links in their own order with the learned order (``gripper.LEARN_LINK_ORDER``,
:class:`~cograsp.datagen.gripper.LinkOrder`; the same answers). Every comparison prints the
robot step's median beside the hands'.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
from pathlib import Path

import numpy as np

import cograsp.infer as infer_module
from cograsp.config import build_config
from cograsp.infer import infer_frame, scene_frame
from cograsp.store import read_file
from cograsp.training.stage import shipped_checkpoint

TARGET_S = 5.0


def frames_of(scenes, args):
    """(scene, view, instance key, object id) of every frame the benchmark runs."""
    out = []
    for scene in scenes:
        arrays, attrs = read_file(scene / "scene.h5", "scene")
        ids = json.loads(attrs["object_ids"])
        for view in range(min(args.views, len(arrays["depth"]))):
            for key in range(1, len(ids) + 1):
                if int((arrays["segmentation"][view] == key).sum()) >= args.min_pixels:
                    out.append((scene, view, key, ids[key - 1]))
    return out


def _constant(name: str) -> tuple[object, str]:
    """(module, attribute) of a variant's setting: ``NAME`` is :mod:`cograsp.infer`'s,
    ``hand_grasps.NAME`` that of :mod:`cograsp.datagen.hand_grasps` (any module of
    ``cograsp.datagen`` the same way)."""
    module, _, attr = name.rpartition(".")
    return (importlib.import_module(f"cograsp.datagen.{module}") if module else infer_module), attr


def compare(scenes, args, ckpt, cfg, variants: list[tuple[str, dict[str, object]]],
            configs: dict[str, object] | None = None) -> None:
    """Every frame once per variant (settings of :mod:`cograsp.infer`'s module constants, and
    the variant's own config where ``configs`` names one), one after the other per frame, side
    by side (module doc); the constants are restored after."""
    configs = configs or {}
    frames = frames_of(scenes, args)
    if not frames:
        raise SystemExit("no object had enough visible pixels")
    names = sorted({k for _, v in variants for k in v})
    saved = {k: getattr(*_constant(k)) for k in names}
    rows: dict[str, list[tuple[float, float, float, float, int]]] = {label: [] for label, _ in variants}
    outputs: dict[str, list[np.ndarray]] = {label: [] for label, _ in variants}
    try:
        first = scene_frame(*frames[0][:3])
        infer_frame(first, checkpoint=ckpt, cfg=cfg, n_hands=args.hands, seed=1)  # warm the caches
        for scene, view, key, oid in frames:
            frame = scene_frame(scene, view, key)
            for label, settings in variants:
                for k in names:
                    setattr(*_constant(k), settings.get(k, saved[k]))
                inf = infer_frame(frame, checkpoint=ckpt, cfg=configs.get(label, cfg),
                                  n_hands=args.hands, seed=key)
                t = inf.timings
                rows[label].append((t["hands_s"], t["robot_s"], t["score_s"], t["total_s"],
                                    int(inf.info["n_hands"])))
                outputs[label].append(inf.poses()[inf.ranking])
                print(f"{scene.name} v{view} {oid:28s} {label:14s} hands {t['hands_s']:6.2f} s  "
                      f"robot {t['robot_s']:6.2f} s  score {t['score_s']:6.2f} s  "
                      f"total {t['total_s']:6.2f} s  hands accepted {rows[label][-1][4]}", flush=True)
    finally:
        for k, v in saved.items():
            setattr(*_constant(k), v)
    base = variants[0][0]
    same = {label: all(a.shape == b.shape and np.array_equal(a, b)
                       for a, b in zip(outputs[label], outputs[base], strict=True)) for label in rows}
    med = {label: [statistics.median(r[i] for r in rows[label]) for i in range(4)] for label in rows}
    for label in rows:
        h, rb, sc, tot = med[label]
        print(f"{label:14s}: median hands {h:.2f} s ({h / med[base][0]:.2f}x), robot {rb:.2f} s "
              f"({rb / max(med[base][1], 1e-9):.2f}x), score {sc:.2f} s "
              f"({sc / max(med[base][2], 1e-9):.2f}x), total {tot:.2f} s ({tot / med[base][3]:.2f}x), "
              f"max total {max(r[3] for r in rows[label]):.2f} s, hands accepted "
              f"{sum(r[4] for r in rows[label])} of {args.hands * len(frames)}, ranked grasps "
              f"{'identical to' if same[label] else 'DIFFERENT from'} {base!r}'s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a run with rendered scenes")
    parser.add_argument("--checkpoint", type=Path, default=None, help="pruning net (default: the shipped one)")
    parser.add_argument("--views", type=int, default=1, help="views per scene")
    parser.add_argument("--robot-grasps", type=int, default=200)
    parser.add_argument("--hands", type=int, default=4)
    parser.add_argument("--min-pixels", type=int, default=300, help="skip objects seen by fewer pixels")
    parser.add_argument("--json", type=Path, help="write every row here")
    parser.add_argument("--hand-steps", default="", help="compare these caps on the hand steps, e.g. 150,80")
    parser.add_argument("--score-all", action="store_true",
                        help="compare scoring every candidate with scoring the quality gate's only")
    parser.add_argument("--hand-batches", default="",
                        help="compare hands per round x rounds at most, e.g. 16x2,32x1")
    parser.add_argument("--hand-parallel", default="",
                        help="compare hand rounds optimised side by side, e.g. 1,2 (INFER_HAND_PARALLEL)")
    parser.add_argument("--field-workers", default="",
                        help="compare the cloud field's threads, e.g. 1,2 (hand_grasps.CLOUD_QUERY_WORKERS)")
    parser.add_argument("--link-order", default="",
                        help="compare the collision checks' link orders: fixed,learned (gripper.LEARN_LINK_ORDER)")
    parser.add_argument("--region-models", action="store_true",
                        help="compare the mesh region predictor with the camera one (infer's default)")
    args = parser.parse_args()
    ckpt = args.checkpoint or shipped_checkpoint()
    scenes = sorted(p for p in (args.run / "scenes").iterdir() if (p / "scene.h5").is_file())
    if not scenes:
        raise SystemExit(f"{args.run}: no rendered scenes (run the pipeline with render.scenes > 0)")
    explicit = {"robot": {"num": args.robot_grasps}}
    cfg = build_config(explicit=explicit)  # as `cograsp infer` does
    if args.hand_steps:
        compare(scenes, args, ckpt, cfg, [(f"steps {c}", {"INFER_HAND_STEPS": int(c)})
                                          for c in args.hand_steps.split(",")])
        return
    if args.hand_batches:
        variants = []
        for spec in args.hand_batches.split(","):
            batch, _, rounds = spec.partition("x")
            if not (batch.isdigit() and rounds.isdigit() and int(batch) > 0 and int(rounds) > 0):
                parser.error(f"--hand-batches: {spec!r} is not BATCHxROUNDS, e.g. 16x2")
            variants.append((f"{batch} x {rounds}", {"INFER_HAND_BATCH": int(batch),
                                                     "INFER_HAND_ROUNDS": int(rounds)}))
        compare(scenes, args, ckpt, cfg, variants)
        return
    if args.hand_parallel:
        compare(scenes, args, ckpt, cfg, [(f"parallel {p}", {"INFER_HAND_PARALLEL": int(p)})
                                          for p in args.hand_parallel.split(",")])
        return
    if args.field_workers:
        compare(scenes, args, ckpt, cfg, [(f"field x{w}", {"hand_grasps.CLOUD_QUERY_WORKERS": int(w)})
                                          for w in args.field_workers.split(",")])
        return
    if args.link_order:
        orders = {"fixed": False, "learned": True}
        labels = args.link_order.split(",")
        if not labels or any(o not in orders for o in labels):
            parser.error(f"--link-order: a list of fixed, learned; got {args.link_order!r}")
        compare(scenes, args, ckpt, cfg, [(f"order {o}", {"gripper.LEARN_LINK_ORDER": orders[o]})
                                          for o in labels])
        return
    if args.region_models:
        from cograsp.training.affordance import shipped_model_path

        mesh = build_config(explicit={**explicit, "region": {"model": str(shipped_model_path("oracle"))}})
        compare(scenes, args, ckpt, cfg, [("mesh region", {}), ("camera region", {})],
                configs={"mesh region": mesh})
        return
    if args.score_all:
        compare(scenes, args, ckpt, cfg, [("score all", {"INFER_SCORE_ALL": True}),
                                          ("score gated", {"INFER_SCORE_ALL": False})])
        return
    steps = ("table_s", "complete_s", "region_s", "hands_s", "robot_s", "score_s", "total_s")
    print(f"{'frame':44s} " + " ".join(f"{s.removesuffix('_s'):>8s}" for s in steps)
          + f" {'cand':>5s} {'ranked':>6s} {'hands':>5s} {'up err':>7s}")
    rows = []
    frames = frames_of(scenes, args)
    if frames:  # a robot stack calls infer in a warm process: the loading is timed on its own
        scene, view, key, _ = frames[0]
        cold = infer_frame(scene_frame(scene, view, key), checkpoint=ckpt, cfg=cfg, n_hands=args.hands,
                           seed=key).timings["total_s"]
    for scene, view, key, oid in frames:
        frame = scene_frame(scene, view, key)
        inf = infer_frame(frame, checkpoint=ckpt, cfg=cfg, n_hands=args.hands, seed=key)
        up_true = frame.camera_from_base[:3, 2]
        up_err = float(np.degrees(np.arccos(np.clip(inf.camera_from_object[:3, 2] @ up_true, -1, 1))))
        row = {"frame": f"{scene.name} v{view} {oid}", **inf.timings,
               "candidates": len(inf.robot.poses), "ranked": len(inf.ranking),
               "hands": int(inf.info["n_hands"]), "up_err_deg": up_err}
        rows.append(row)
        print(f"{row['frame']:44s} " + " ".join(f"{row[s]:8.2f}" for s in steps)
              + f" {row['candidates']:5d} {row['ranked']:6d} {row['hands']:5d} {up_err:7.3f}", flush=True)
    if not rows:
        raise SystemExit("no object had enough visible pixels")
    med = {s: statistics.median(r[s] for r in rows) for s in steps}
    print(f"{'median of ' + str(len(rows)) + ' frames':44s} " + " ".join(f"{med[s]:8.2f}" for s in steps))
    print(f"total per object: median {med['total_s']:.2f} s, max {max(r['total_s'] for r in rows):.2f} s "
          f"(target <= {TARGET_S:.0f} s at m = {args.robot_grasps}, {args.hands} hands); the first "
          f"call of the process, loading the nets and fields, took {cold:.2f} s (its frame, warm: "
          f"{rows[0]['total_s']:.2f} s)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
