"""Speed and region rates of the hand grasp synthesiser, on the built-in and YCB objects.

    python benchmarks/hand_grasps.py [--num 20] [--steps 80] [--batch 64] [--no-off]
                                     [--ycb all | --ycb 025_mug,032_knife] [--no-builtin]
    python benchmarks/hand_grasps.py --sweep 10000 --ycb all --no-builtin

For each object (builtin/mug-0, builtin/screwdriver-0 and the YCB 025_mug, 032_knife,
037_scissors, 043_phillips_screwdriver from ../shared/ycb, imported into a temporary
catalogue; ``--ycb all`` takes every object of the mirror instead) it runs :func:`synthesize_hand_grasps` with the human-preference prior on (and,
unless ``--no-off``, off) and prints:

- ``field``: seconds to build the voxel SDF, the region grid and the exact-test indexes;
- ``opt`` / ``meas``: seconds optimising / measuring (exact acceptance) all rounds;
- ``acc/s``: accepted hands per second of opt + meas (every accepted hand, not only the
  ``num`` kept), ``reject``: fraction of optimised hands rejected;
- ``sdf q``: seconds of the SDF lookups (forward) inside the loop, and ``sdf f+b``: the same
  number of lookups, forward and backward, timed alone in the same run;
- ``region``: fraction of kept hands with >= 3 vertices within 5 mm of the region faces;
- ``contact``: of all kept hands' vertices within 5 mm of the object's surface, the share
  within 5 mm of the region faces (exact distances, trimesh), beside ``area``, the region's
  share of the surface: where the region covers most of the object, ``region`` is high with
  the prior off too, and ``contact`` tells whether the prior still moves the hand onto it;
- two-way penetration of the kept hands, mm: ``h-in-o`` the deepest hand vertex inside the
  object (the synthesiser's exact measure) and ``o-in-h`` the deepest object surface sample
  inside the closed hand (:func:`object_in_hand` on a fresh draw of samples, seed 1, not the
  synthesiser's);
- ``hold``: share of the kept hands that pass the PyBullet hold test
  (:func:`~cograsp.datagen.hand_hold.hold_test`: the hand fixed, gravity along +-x, +-y, +-z
  of the object frame for 1 s each, the object's centre within 2 cm throughout); ``eject``:
  share of the kept hands whose initial overlap alone, with no gravity, pushes the object 2 cm
  away within 1 s (a diagnostic: unbalanced contact, not a missing grip); ``hold s``: seconds
  of the hold test per hand; with ``--hold-friction 1,3`` also ``held@3``: the same hands held
  with the hand's friction 3 (DexGraspNet's validator), counted beside the default's;
- diversity of the kept hands: ``q std`` the mean over the 45 pose DoF of their standard
  deviation (rad), ``palm std`` the RMS distance of the palm centres from their mean (mm),
  ``len std`` the standard deviation of the hand length (wrist joint to middle fingertip of
  the rest hand with the hand's betas, mm).

``--sweep N`` is the acceptance rule's stress test instead: about N hands in all over the
objects (``--ycb all --no-builtin`` for the mirror), prior on, as many rounds as it takes, and
per object the deepest hand vertex inside the object (the synthesiser's exact measure), the
deepest object point inside the hand by the synthesiser's own samples and by an independent,
denser draw (1 mm spacing, seed 1), and how many hands exceed the 5 mm bounds by each;
``synth s`` the synthesis alone. ``--object-in-hand-check dense`` runs either mode with the
certified check (:func:`object_in_hand_certified`, ``hands.object_in_hand_check``):

    python benchmarks/hand_grasps.py --sweep 1251 --ycb 024_bowl,025_mug,051_large_clamp \
        --no-builtin [--object-in-hand-check dense]

``--save DIR`` writes each run's kept hands (vertices, pose, betas, penetration) to
``DIR/<object>_<prior>.npz``; ``--metrics DIR`` prints the two-way and diversity columns for
hands saved so, by another version of the synthesiser (before/after comparisons).

``--off-region near,strict`` runs the prior-on synthesis once per mode of the off-region term
(``hands.off_region``), interleaved object by object on the same seeds, so the two compare
side by side in one run (the ``mode`` column; prior off has no region term and runs once):

    python benchmarks/hand_grasps.py --no-off --off-region near,strict --ycb all --num 10

``--force-closure 0,100`` does the same for the force-closure term's weight
(``hands.force_closure``; the ``fc`` column), crossed with the off-region modes:

    python benchmarks/hand_grasps.py --no-off --force-closure 0,100 --ycb all --num 10

``--object-in-hand-check samples,dense`` does the same for the object-in-hand check (the
``check`` column), crossed with both; with all three, one run sets every opt-in against the
default on the same seeds, the targets' trade-off side by side:

    python benchmarks/hand_grasps.py --no-off --steps 60 --off-region near,strict \
        --force-closure 0,100 --object-in-hand-check samples,dense

``--keep-held`` synthesises as ``hands.keep_held`` does, the hold test inside the rounds on
the accepted hands until ``--num`` hold (every delivered hand held): per object, the hands
delivered, held of tested and the tests' seconds; the hold columns are then over every hand
tested (``eject`` is not measured). Against the filter it replaced (the delivered hands
tested afterwards, the plain run's ``hold`` x ``kept``):

    python benchmarks/hand_grasps.py --no-off --num 10 --rounds 8 [--keep-held]

``--threads 1,2`` does the same for the synthesiser's ``threads`` (each batch optimised and
measured in that many parts side by side; the ``thr`` column). Whether the hands are the same
bit for bit as the first count's is printed per object (the optimisation's parts can round
differently, see ``synthesize_hand_grasps``); where they are, the hold test is not run again
(its columns print as ``-``). The ≥ 20 accepted hands/s comparison on 2 cores, quiet machine:

    python benchmarks/hand_grasps.py --no-off --steps 60 --threads 1,2

Torch runs on one thread per part inside the synthesiser (``TORCH_THREADS``); medians come
last.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from cograsp.config import build_config
from cograsp.datagen.hand_grasps import (
    OBJECT_IN_HAND_CHECKS,
    OFF_REGION_MODES,
    hand_interior_radii,
    object_in_hand,
    object_samples,
    region_contact_share,
    synthesize_hand_grasps,
    trilinear_torch,
)
from cograsp.datagen.hand_hold import (
    HOLD_MAX_DISPLACEMENT_M,
    MAX_FRICTION,
    HoldFilter,
    HoldSim,
    hand_bones,
    hold_test,
)
from cograsp.datagen.hand_model import HandModel
from cograsp.datagen.physics import SimObject
from cograsp.datagen.sdf import VoxelSDF
from cograsp.datasets.catalog import Catalog, build_builtin, import_ycb
from cograsp.records import ObjectRecord
from cograsp.seeds import rng_for

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"
BUILTIN = ("builtin/mug-0", "builtin/screwdriver-0")
YCB_IDS = ("025_mug", "032_knife", "037_scissors", "043_phillips_screwdriver")


def objects(tmp: Path, ycb_ids=YCB_IDS, builtin: bool = True, decompose: bool = False
            ) -> list[ObjectRecord]:
    """The benchmark's objects. ``decompose``: convex decomposition (V-HACD) of the collision
    parts, as a run's default config does; without it (the tiny preset) every object is one
    convex hull, too coarse for the hold test."""
    cfg = build_config(preset="tiny", explicit={"objects": {"decompose": decompose}})
    out = [build_builtin(name, cfg) for name in BUILTIN] if builtin else []
    if YCB.is_dir() and ycb_ids:
        if ycb_ids == "all":
            ycb_ids = sorted(p.name for p in YCB.iterdir() if (p / "google_16k").is_dir())
        cat = Catalog(tmp)
        import_ycb(cat, YCB, cfg, ids=list(ycb_ids))
        out += [ObjectRecord.from_arrays(*cat.load(f"ycb/{i}")) for i in ycb_ids]
    return out


def hold_columns(rec: ObjectRecord, vertices: np.ndarray, bones: np.ndarray,
                 frictions: tuple[float, ...] = (1.0,)) -> dict:
    """Hold rate, ejection share (no gravity) and seconds per hand of kept hands, at the first
    of ``frictions``; ``held@F``: hands held with the hand's friction F, for each of the others."""
    nan = float("nan")
    if len(vertices) == 0:
        return {"hold": nan, "eject": nan, "hold_s": nan, "held": 0, "n": 0,
                **{f"held@{f:g}": 0 for f in frictions[1:]}}
    from cograsp.datagen.hand_hold import hand_pieces

    sim_object = SimObject.from_record(rec)
    res = hold_test(sim_object, vertices, bones, friction=frictions[0])
    others = {f"held@{f:g}": int(hold_test(sim_object, vertices, bones, friction=f).held.sum())
              for f in frictions[1:]}
    with HoldSim(sim_object) as sim:
        still = np.array([sim.run(hand_pieces(v, bones), directions=np.zeros((1, 3)))[0]
                          for v in np.asarray(vertices, np.float64)])
    return {"hold": res.rate, "eject": float(np.mean(still >= HOLD_MAX_DISPLACEMENT_M)),
            "hold_s": res.seconds / len(vertices), "held": int(res.held.sum()),
            "n": len(vertices), **others}


def contact_share(rec: ObjectRecord, vertices: np.ndarray) -> float:
    return region_contact_share(rec.vertices, rec.faces, rec.region_mask, vertices)


def region_area(rec: ObjectRecord) -> float:
    area = trimesh.Trimesh(rec.vertices, rec.faces, process=False).area_faces
    return float(area[rec.region_mask].sum() / area.sum())


def kept_metrics(model, rec: ObjectRecord, vertices, pose, betas, penetration_mm) -> dict:
    """Two-way penetration (max, mm) and diversity of kept hands (see the module doc)."""
    from scipy.spatial import cKDTree

    nan = float("nan")
    if len(vertices) == 0:
        return {"h_in_o": nan, "o_in_h": nan, "q_std": nan, "palm_std": nan, "len_std": nan}
    samples = object_samples(rec.volume_vertices, rec.volume_faces, np.random.default_rng(1))
    closed = model.closed_vertices(np.asarray(vertices, np.float64))
    depth, _ = object_in_hand(closed, model.closed_faces.numpy(), samples, cKDTree(samples),
                              hand_interior_radii(model))
    palm = model.faces[model.palm_faces].reshape(-1).numpy()
    centres = np.asarray(vertices, np.float64)[:, palm].mean(axis=1)
    spread = np.sqrt(((centres - centres.mean(axis=0)) ** 2).sum(axis=1).mean())
    with torch.no_grad():
        kp = model.forward(betas=torch.as_tensor(np.asarray(betas), dtype=model.dtype)).keypoints
    length = (kp[:, 18] - kp[:, 0]).norm(dim=1).double().numpy()
    return {"h_in_o": float(np.max(penetration_mm)), "o_in_h": float(depth.max() * 1e3),
            "q_std": float(np.asarray(pose).std(axis=0).mean()), "palm_std": float(spread * 1e3),
            "len_std": float(length.std() * 1e3)}


def metrics_row(m: dict) -> str:
    return (f"{m['h_in_o']:6.1f} {m['o_in_h']:6.1f} {m['q_std']:5.3f} {m['palm_std']:8.1f} "
            f"{m['len_std']:7.1f}")


def sdf_alone(rec: ObjectRecord, n_points: int, chunk: int) -> float:
    """Seconds for ``n_points`` differentiable lookups (forward + backward) in chunks."""
    sdf = VoxelSDF.from_mesh(rec.volume_vertices, rec.volume_faces)
    grid = torch.as_tensor(sdf.grid)
    origin = torch.as_tensor(sdf.origin, dtype=torch.float32)
    lo, hi = sdf.bounds
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(chunk, 3, generator=gen) * torch.as_tensor(hi - lo, dtype=torch.float32)
    pts = (pts + origin).requires_grad_()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t0 = time.perf_counter()
        for _ in range(max(1, n_points // chunk)):
            (g,) = torch.autograd.grad(trilinear_torch(grid, origin, sdf.pitch, pts).sum(), pts)
        return time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)


SWEEP_SPACING_M = 0.001  # the sweep's independent object-in-hand samples: one per mm^2
SWEEP_MAX_SAMPLES = 160_000
SWEEP_CHUNK = 64  # hands measured together


def sweep(model, recs: list[ObjectRecord], total: int, steps: int, batch: int, check: str = "samples",
          off_region: str = "near", force_closure: float = 0.0) -> None:
    """The two-way depth of about ``total`` accepted hands over ``recs`` (module doc)."""
    from scipy.spatial import cKDTree

    per = max(1, -(-total // len(recs)))
    bound = 5.0
    print(f"object-in-hand check: {check}")
    print(f"{'object':30s} {'hands':>5s} {'tried':>6s} {'h-in-o':>6s} {'o-in-h':>6s} "
          f"{'o-in-h 1mm':>10s} {'>5 h-in-o':>9s} {'>5 o-in-h':>9s} {'>5 1mm':>7s} {'s':>6s} "
          f"{'synth s':>7s}", flush=True)
    faces = model.closed_faces.numpy()
    radii = hand_interior_radii(model)
    n_all = over = over_dense = over_h = 0
    worst = [0.0, 0.0, 0.0]
    for rec in recs:
        t0 = time.perf_counter()
        hg = synthesize_hand_grasps(
            model, rec.volume_vertices, rec.volume_faces, per,
            rng_for(0, rec.object_id, "hand-sweep"), render_vertices=rec.vertices,
            render_faces=rec.faces, region_mask=rec.region_mask, prior=True, steps=steps,
            batch=batch, rounds=max(4, 8 * per // batch + 8), object_in_hand_check=check,
            off_region=off_region, force_closure=force_closure)
        synth_s = time.perf_counter() - t0
        samples = object_samples(rec.volume_vertices, rec.volume_faces, np.random.default_rng(1),
                                 spacing=SWEEP_SPACING_M, max_samples=SWEEP_MAX_SAMPLES)
        tree = cKDTree(samples)
        dense = np.zeros(hg.n_accepted)
        closed = model.closed_vertices(np.asarray(hg.vertices, np.float64))
        for i in range(0, hg.n_accepted, SWEEP_CHUNK):
            dense[i:i + SWEEP_CHUNK] = object_in_hand(
                closed[i:i + SWEEP_CHUNK], faces, samples, tree, radii)[0] * 1e3
        h_in_o = np.asarray(hg.penetration_mm, np.float64)
        o_in_h = np.asarray(hg.object_in_hand_mm, np.float64)
        n = hg.n_accepted
        counts = (int((h_in_o > bound).sum()), int((o_in_h > bound).sum()), int((dense > bound).sum()))
        n_all += n
        over_h, over, over_dense = over_h + counts[0], over + counts[1], over_dense + counts[2]
        peaks = [float(a.max()) if n else 0.0 for a in (h_in_o, o_in_h, dense)]
        worst = [max(w, p) for w, p in zip(worst, peaks, strict=True)]
        print(f"{rec.object_id:30s} {n:5d} {hg.stats['n_tried']:6d} {peaks[0]:6.2f} {peaks[1]:6.2f} "
              f"{peaks[2]:10.2f} {counts[0]:9d} {counts[1]:9d} {counts[2]:7d} "
              f"{time.perf_counter() - t0:6.0f} {synth_s:7.0f}", flush=True)
    print(f"{'all':30s} {n_all:5d} {'':6s} {worst[0]:6.2f} {worst[1]:6.2f} {worst[2]:10.2f} "
          f"{over_h:9d} {over:9d} {over_dense:7d}")
    print(f"accepted hands with a depth > {bound:.0f} mm: {over_h} hand in object, {over} object in "
          f"hand (synthesiser's samples), {over_dense} object in hand (independent 1 mm samples), "
          f"of {n_all}")


def number_list(parser: argparse.ArgumentParser, flag: str, text: str, valid, bound: str
                ) -> tuple[float, ...]:
    """The comma-separated numbers of option ``flag`` (at least one, each ``valid``), or the
    parser's error naming the flag, the ``bound`` and what was given."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        parser.error(f"{flag}: comma-separated numbers, got {text!r}")
    if not values or not all(valid(v) for v in values):
        parser.error(f"{flag}: numbers {bound}, got {text!r}")
    return values


def name_list(parser: argparse.ArgumentParser, flag: str, text: str, choices) -> tuple[str, ...]:
    """The comma-separated names of option ``flag`` (at least one, each one of ``choices``), or
    the parser's error naming the flag, the choices and what was given."""
    names = tuple(n for n in text.split(",") if n)
    if not names or set(names) - set(choices):
        parser.error(f"{flag}: any of {', '.join(choices)}, got {text!r}")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num", type=int, default=20, help="hands to keep per object")
    parser.add_argument("--steps", type=int, default=80, help="Adam steps per batch")
    parser.add_argument("--batch", type=int, default=64, help="hands per batch")
    parser.add_argument("--rounds", type=int, default=4, help="batches at most")
    parser.add_argument("--no-off", action="store_true", help="skip the prior-off runs")
    parser.add_argument("--save", type=Path, help="write the kept hands here (npz per run)")
    parser.add_argument("--metrics", type=Path, help="only print metrics of hands saved here")
    parser.add_argument("--ycb", default=",".join(YCB_IDS),
                        help="YCB mirror objects: comma-separated ids, or all")
    parser.add_argument("--no-builtin", action="store_true", help="skip the built-in objects")
    parser.add_argument("--sweep", type=int, default=0,
                        help="instead: the two-way depth of about this many hands over the objects")
    parser.add_argument("--object-in-hand-check", default="samples",
                        help="the synthesiser's object-in-hand check(s), comma-separated: samples, dense "
                             "(hands.object_in_hand_check); with two, each object runs under both, side by "
                             "side (the sweep takes the first)")
    parser.add_argument("--hold-friction", default="1",
                        help="comma-separated hand frictions for the hold test: the first fills the hold "
                             "columns, each other adds held@F (e.g. 1,3: DexGraspNet's validator uses 3)")
    parser.add_argument("--off-region", default="near",
                        help="the off-region term(s), comma-separated: near, strict (hands.off_region); "
                             "with two, each object runs under both, side by side (the sweep takes the first)")
    parser.add_argument("--force-closure", default="0",
                        help="weight(s) of the force-closure term, comma-separated (hands.force_closure; "
                             "0: off); with two, each object runs under both, side by side (the sweep "
                             "takes the first)")
    parser.add_argument("--threads", default="1",
                        help="the synthesiser's threads, comma-separated (each batch in that many parts "
                             "side by side; the same hands); with two, each object runs under both")
    parser.add_argument("--keep-held", action="store_true",
                        help="synthesise with the hold test inside (hands.keep_held: rounds go on until "
                             "--num hands hold); the hold columns are then over every hand tested")
    args = parser.parse_args()
    thread_counts = [int(t) for t in number_list(parser, "--threads", args.threads,
                                                 lambda t: t >= 1 and t == int(t), "whole numbers >= 1")]
    fcs = number_list(parser, "--force-closure", args.force_closure, lambda w: w >= 0, ">= 0")
    modes = name_list(parser, "--off-region", args.off_region, OFF_REGION_MODES)
    checks = name_list(parser, "--object-in-hand-check", args.object_in_hand_check, OBJECT_IN_HAND_CHECKS)
    ycb_ids = "all" if args.ycb == "all" else tuple(i for i in args.ycb.split(",") if i)
    frictions = number_list(parser, "--hold-friction", args.hold_friction,
                            lambda f: 0 <= f <= MAX_FRICTION, f"in [0, {MAX_FRICTION:g}]")
    extra = [f"held@{f:g}" for f in frictions[1:]]
    model = HandModel.default()
    bones = hand_bones(model)
    if args.sweep:
        with tempfile.TemporaryDirectory() as tmp:
            sweep(model, objects(Path(tmp), ycb_ids, not args.no_builtin), args.sweep,
                  args.steps, args.batch, checks[0], modes[0], fcs[0])
        return
    if args.metrics:
        print(f"{'object':28s} {'prior':5s} {'h-in-o':>6s} {'o-in-h':>6s} {'q std':>5s} "
              f"{'palm std':>8s} {'len std':>7s}")
        with tempfile.TemporaryDirectory() as tmp:
            for rec in objects(Path(tmp), ycb_ids, not args.no_builtin):
                for prior in (True,) if args.no_off else (True, False):
                    f = args.metrics / f"{rec.object_id.replace('/', '_')}_{int(prior)}.npz"
                    if not f.is_file():
                        continue
                    d = np.load(f)
                    betas = d["betas"] if "betas" in d else np.zeros((len(d["pose"]), model.n_betas))
                    m = kept_metrics(model, rec, d["vertices"], d["pose"], betas, d["pen"])
                    print(f"{rec.object_id:28s} {'on' if prior else 'off':5s} {metrics_row(m)}")
        return
    header = (
        f"{'object':28s} {'prior':5s} {'mode':6s} {'fc':>5s} {'check':7s} {'thr':>3s} {'outcome':9s} {'kept':>4s} "
        f"{'field':>6s} "
        f"{'opt':>6s} {'meas':>5s} {'acc/s':>6s} {'reject':>6s} {'sdf q':>6s} "
        f"{'sdf f+b':>7s} {'region':>6s} {'contact':>7s} {'area':>5s} "
        f"{'h-in-o':>6s} {'o-in-h':>6s} {'q std':>5s} {'palm std':>8s} {'len std':>7s} "
        f"{'hold':>5s} {'eject':>5s} {'hold s':>6s}" + "".join(f" {k:>9s}" for k in extra)
    )
    print(header)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rec in objects(Path(tmp), ycb_ids, not args.no_builtin, decompose=True):
            runs = ([(True, m, w, c) for m in modes for w in fcs for c in checks]
                    + ([] if args.no_off else [(False, "near", 0.0, checks[0])]))
            first: dict[tuple, tuple] = {}  # per run: the first thread count's hands and hold columns
            for (prior, mode, fc, check), threads in ((r, t) for r in runs for t in thread_counts):
                keep = HoldFilter(SimObject.from_record(rec), bones, frictions[0]) if args.keep_held else None
                hg = synthesize_hand_grasps(
                    model,
                    rec.volume_vertices,
                    rec.volume_faces,
                    args.num,
                    rng_for(0, rec.object_id, "hand-grasps"),
                    render_vertices=rec.vertices,
                    render_faces=rec.faces,
                    region_mask=rec.region_mask,
                    prior=prior,
                    steps=args.steps,
                    batch=args.batch,
                    rounds=args.rounds,
                    object_in_hand_check=check,
                    off_region=mode,
                    force_closure=fc,
                    threads=threads,
                    keep=keep,
                )
                s = hg.stats
                work = s["optimise_s"] + s["measure_s"]
                rate = s["n_accepted_total"] / work
                reject = 1 - s["n_accepted_total"] / s["n_tried"]
                alone = sdf_alone(rec, s["sdf_points"], args.batch * 500) if prior else float("nan")
                region = float(np.mean(hg.region_vertices >= 3)) if hg.n_accepted else 0.0
                contact = contact_share(rec, hg.vertices) if hg.n_accepted else float("nan")
                m = kept_metrics(model, rec, hg.vertices, hg.pose, hg.betas, hg.penetration_mm)
                repeat = False
                if (prior, mode, fc, check) in first:  # another thread count: the same hands?
                    seen, h = first[(prior, mode, fc, check)]
                    same = seen.vertices.shape == hg.vertices.shape
                    diff = float(np.abs(seen.vertices - hg.vertices).max()) if same and len(hg.vertices) else 0.0
                    repeat = same and diff == 0.0 and np.array_equal(seen.pose, hg.pose)
                    print(f"{rec.object_id}: threads {threads} against {thread_counts[0]}: "
                          + ("the same hands, bit for bit" if repeat else
                             f"other hands ({len(hg.vertices)} against {len(seen.vertices)}"
                             + (f", vertices up to {1e6 * diff:.3g} um apart)" if same else ")")),
                          flush=True)
                if keep is not None:  # every delivered hand held: the rate over the hands tested
                    h = {"hold": keep.rate, "eject": float("nan"), "held": keep.held, "n": keep.tested,
                         "hold_s": keep.seconds / max(keep.tested, 1), **{k: 0 for k in extra}}
                    print(f"{rec.object_id}: keep_held: {hg.n_accepted} delivered, {keep.held} of "
                          f"{keep.tested} tested held, {keep.seconds:.1f} s of hold tests, "
                          f"{hg.stats['n_tried']} optimised", flush=True)
                elif not repeat:
                    h = hold_columns(rec, hg.vertices, bones, frictions)
                    first.setdefault((prior, mode, fc, check), (hg, h))
                rows.append(((prior, mode, fc, check, threads), rate, reject, region, contact, m["o_in_h"], h["hold"],
                             h["eject"], h["held"], h["n"], *(h[k] for k in extra)))
                if args.save:
                    args.save.mkdir(parents=True, exist_ok=True)
                    suffix = ("" if mode == "near" else f"_{mode}") + (f"_fc{fc:g}" if fc else "") + ("_dense" if check == "dense" else "")
                    np.savez(args.save / f"{rec.object_id.replace('/', '_')}_{int(prior)}{suffix}.npz",
                             vertices=hg.vertices, pose=hg.pose, betas=hg.betas,
                             pen=hg.penetration_mm)
                hold_text = ("    -     -      -" + "".join(f" {'-':>9s}" for _ in extra) if repeat else
                             f"{h['hold']:5.2f} {h['eject']:5.2f} {h['hold_s']:6.2f}"
                             + "".join(f" {h[k]:>4d}/{h['n']:<4d}" for k in extra))
                print(
                    f"{rec.object_id:28s} {'on' if prior else 'off':5s} {mode if prior else '-':6s} "
                    f"{fc:5g} {check:7s} {threads:3d} {hg.outcome:9s} "
                    f"{hg.n_accepted:4d} {s['field_s']:6.2f} {s['optimise_s']:6.2f} "
                    f"{s['measure_s']:5.2f} {rate:6.1f} {reject:6.2f} {s['sdf_query_s']:6.2f} "
                    f"{alone:7.2f} {region:6.2f} {contact:7.2f} {region_area(rec):5.2f} "
                    f"{metrics_row(m)} {hold_text}",
                    flush=True,
                )
    for key in dict.fromkeys(r[0] for r in rows):
        sel = [r for r in rows if r[0] == key]
        prior, mode, fc, check, threads = key
        if sel:
            med = np.nanmedian(np.array([r[1:] for r in sel]), axis=0)
            shares = [r[4] for r in sel if np.isfinite(r[4])]
            low = f"{min(shares):.2f}" if shares else "n/a"
            print(
                f"{'median':28s} {'on' if prior else 'off':5s} {mode if prior else '-':6s} "
                f"{fc:5g} {check:7s} {threads:3d} acc/s {med[0]:.1f}  "
                f"reject {med[1]:.2f}  region {med[2]:.2f} (pooled mean "
                f"{np.mean([r[3] for r in sel]):.2f})  contact {med[3]:.2f} (lowest {low})  o-in-h max "
                f"{np.nanmax([r[5] for r in sel]):.1f} mm  hold {med[5]:.2f} (pooled "
                f"{sum(r[8] for r in sel)}/{sum(r[9] for r in sel)} hands)  eject {med[6]:.2f}"
                + "".join(f"  {k} {sum(r[10 + i] for r in sel)}/{sum(r[9] for r in sel)}"
                          for i, k in enumerate(extra))
            )


if __name__ == "__main__":
    main()
