"""Training and scoring the completion net (:class:`cograsp.datagen.completion.CompletionNet`).

Data: the render stage's own partial clouds -- every view of every object resting alone on the
table (views.h5) and every object's view in cluttered scenes (scene.h5, occluded by its
neighbours) -- of procedural instances (seeds from :data:`TRAIN_SEED_START`; the embedded
default set is seed 0) and YCB scans. Targets: points sampled on each object's render mesh.
Objects are split three ways (:class:`CompletionSplit`): train objects are trained on,
validation objects choose the checkpoint (best validation Chamfer-L1), test objects are only
ever scored (``benchmarks/completion.py``), in a run of their own so they never even appear in
a training scene. ``cograsp train-completion --out FILE`` is the one command that renders the
data and trains; the recipe, the split and the timings go into ``FILE.json``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cograsp.datagen.completion import (
    SCALE_M,
    CompletionNet,
    LoadedNet,
    chamfer_l1,
    complete_partial,
    completion_metrics,
    normalise,
    resample,
    transform,
    world_from_view,
)
from cograsp.errors import CograspError, DataError

TRAIN_SEED_START = 1000  # procedural training instances: seeds 1000, 1001, ...
VAL_SEED_START = 4000  # validation instances
TEST_SEED_START = 7000  # test instances
# YCB mirror objects held out (the rest of the folder trains): test ones are a can, a box,
# fruit, a mug, a tool and a thin object, so every kind of shape is scored on an unseen scan
YCB_TEST = ("005_tomato_soup_can", "003_cracker_box", "011_banana", "025_mug", "035_power_drill",
            "037_scissors")
YCB_VAL = ("010_potted_meat_can", "017_orange", "032_knife")
MIN_POINTS = 32  # views with fewer object points are skipped in training and scoring


@dataclass(frozen=True)
class CompletionSplit:
    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]

    def check(self) -> None:
        for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
            both = set(getattr(self, a)) & set(getattr(self, b))
            if both:
                raise CograspError(f"completion split: {a} and {b} share {sorted(both)}")


def default_split(per_family: int, val_per_family: int, test_per_family: int,
                  ycb_ids: Sequence[str] = ()) -> CompletionSplit:
    """Procedural instances per family in three disjoint seed ranges, YCB ids (``ycb/<id>``)
    split by :data:`YCB_TEST` / :data:`YCB_VAL`."""
    from cograsp.config import BUILTIN_FAMILIES

    def builtin(start: int, n: int) -> list[str]:
        return [f"builtin/{f}-{s}" for f in BUILTIN_FAMILIES for s in range(start, start + n)]

    ycb = sorted(ycb_ids)
    test = [y for y in ycb if y.removeprefix("ycb/") in YCB_TEST]
    val = [y for y in ycb if y.removeprefix("ycb/") in YCB_VAL]
    train = [y for y in ycb if y not in test and y not in val]
    split = CompletionSplit(tuple(builtin(TRAIN_SEED_START, per_family) + train),
                            tuple(builtin(VAL_SEED_START, val_per_family) + val),
                            tuple(builtin(TEST_SEED_START, test_per_family) + test))
    split.check()
    return split


# -- data ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DataSettings:
    n_views: int = 8  # single-object views per object (render.n_views)
    scenes: int = 24  # cluttered scenes per run
    objects_per_scene: int = 4
    scene_views: int = 4
    width: int = 640  # the render stage's defaults: the clouds the complete stage will see
    height: int = 480

    def sets(self) -> list[str]:
        return [f"render.n_views={self.n_views}", f"render.scenes={self.scenes}",
                f"render.objects_per_scene={self.objects_per_scene}",
                f"render.scene_views={self.scene_views}", f"render.width={self.width}",
                f"render.height={self.height}", "objects.decompose=false"]


@dataclass
class Sample:
    """One partial view of one object: what the completion sees, and how to score it."""

    object_id: str
    points_in_object: np.ndarray  # (p, 3) float32, the view's points
    world_from_object: np.ndarray  # (4, 4)
    world_from_camera: np.ndarray  # (4, 4)
    source: str  # "view" (alone on the table) | "scene" (in clutter)

    @property
    def view_from_object(self) -> np.ndarray:
        return np.linalg.inv(world_from_view(self.world_from_camera)) @ self.world_from_object

    @property
    def points_in_view(self) -> np.ndarray:
        return transform(self.view_from_object, self.points_in_object).astype(np.float32)


@contextlib.contextmanager
def _catalog_env(catalog: Path) -> Iterator[None]:
    # worker processes find the catalogue through the environment (as the CLI's --catalog)
    old = os.environ.get("COGRASP_HOME")
    os.environ["COGRASP_HOME"] = str(Path(catalog).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("COGRASP_HOME", None)
        else:
            os.environ["COGRASP_HOME"] = old


def render_data(run_dir: Path, ids: Sequence[str], data: DataSettings, *, catalog: Path,
                ycb: Path | None = None, seed: int = 0, workers: int = 2,
                reporter: Any = None) -> Path:
    """Render the views and scenes of ``ids`` into the run folder ``run_dir`` with the render
    stage itself (``objects``, ``render``, ``scenes``); YCB ids are imported from ``ycb`` into
    ``catalog`` first (a catalogue of this data's own, so a user's is never re-imported).
    Finished files are kept: a second call redoes only what is missing."""
    from cograsp.config import build_config
    from cograsp.datasets.catalog import Catalog, import_ycb
    from cograsp.run import RunFolder
    from cograsp.stages import run_stages

    cfg = build_config(preset="default", sets=[*data.sets(), f"run.seed={seed}",
                                               f"run.workers={workers}"])
    ycb_ids = [i for i in ids if i.startswith("ycb/")]
    with _catalog_env(catalog):
        if ycb_ids:
            if ycb is None:
                raise CograspError("YCB objects in the split need --ycb DIR")
            failed = import_ycb(Catalog(Path(catalog)), Path(ycb), cfg, ids=ycb_ids)
            if failed:
                raise DataError(f"YCB import failed: {failed}")
        summaries = run_stages(RunFolder(Path(run_dir)), ["render", "scenes"], sorted(ids), cfg,
                               reporter=reporter)
    failed = {f"{s.stage} {k}": v for s in summaries for k, v in s.failed.items()}
    if failed:
        raise DataError(f"rendering the completion data failed for {len(failed)} unit(s): "
                        + "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())[:5]))
    return Path(run_dir)


def collect_samples(run_dir: Path, ids: Sequence[str], min_points: int = MIN_POINTS) -> list[Sample]:
    """Every view (views.h5) and scene view (scene.h5) of the objects ``ids`` in a run folder
    with at least ``min_points`` object points, in a fixed order (objects, views, scenes)."""
    from cograsp.run import RunFolder
    from cograsp.store import read_file

    run = RunFolder(Path(run_dir))
    wanted = set(ids)
    out: list[Sample] = []
    for oid in sorted(ids):
        a, _ = read_file(run.path(oid, "views"), "views")
        o = a["cloud/offsets"]
        for k in range(len(o) - 1):
            if o[k + 1] - o[k] >= min_points:
                out.append(Sample(oid, a["cloud/points_in_object"][o[k]:o[k + 1]], a["world_from_object"],
                                  a["cameras/world_from_camera"][k], "view"))
    for sid in sorted(run.units("scene")):
        a, attrs = read_file(run.path(sid, "scene"), "scene")
        for n, oid in enumerate(json.loads(attrs["object_ids"])):
            if oid not in wanted:
                continue
            o = a["cloud/offsets"][n]
            for k in range(len(o) - 1):
                if o[k + 1] - o[k] >= min_points:
                    out.append(Sample(oid, a["cloud/points_in_object"][o[k]:o[k + 1]],
                                      a["world_from_object"][n], a["cameras/world_from_camera"][k], "scene"))
    return out


def surface_truth(run_dir: Path, ids: Sequence[str], n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """(n, 3) float32 points per object, area-weighted on its render mesh, object frame."""
    import trimesh

    from cograsp.run import RunFolder
    from cograsp.seeds import rng_for
    from cograsp.store import read_file

    run = RunFolder(Path(run_dir))
    out = {}
    for oid in sorted(ids):
        a, _ = read_file(run.path(oid, "object"), "object")
        mesh = trimesh.Trimesh(a["mesh/vertices"], a["mesh/faces"], process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=rng_for(seed, oid, "completion/truth"))
        out[oid] = np.asarray(pts, np.float32)
    return out


# -- training --------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 60  # passes over the training views (or until max_minutes)
    batch: int = 16
    lr: float = 1e-3  # Adam, cosine decay to 1 % over the run
    weight_decay: float = 0.0
    n_input: int = 256  # partial points per view fed to the net
    n_target: int = 1024  # surface points per target (the fine output's loss)
    n_coarse_target: int = 256  # of those, the first ones score the coarse output
    max_minutes: float = 14.0  # wall-clock budget; the schedule follows whichever ends first
    threads: int = 1  # torch threads (2 were 6x slower per step on the shared 2-core machine)
    seed: int = 0
    net: dict[str, Any] = field(default_factory=dict)  # CompletionNet kwargs (empty: defaults)


def _batch(samples: Sequence[Sample], idx: Sequence[int], truth: dict[str, np.ndarray],
           s: TrainSettings, rng: np.random.Generator, augment: bool) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = [], []
    for i in idx:
        smp = samples[i]
        x, centre = normalise(resample(smp.points_in_view, s.n_input, rng))
        gt = truth[smp.object_id]
        pick = rng.choice(len(gt), size=min(s.n_target, len(gt)), replace=False)
        y = ((transform(smp.view_from_object, gt[pick]) - centre) / SCALE_M).astype(np.float32)
        if augment:
            # a mirror image across the viewing plane is as plausible an object, seen the same way
            if rng.random() < 0.5:
                x[:, 1] *= -1
                y[:, 1] *= -1
            scale = np.float32(rng.uniform(0.9, 1.1))
            x, y = x * scale, y * scale
        xs.append(x)
        ys.append(y)
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


def validation_chamfer_mm(net: CompletionNet, samples: Sequence[Sample], truth: dict[str, np.ndarray],
                          s: TrainSettings, seed: int = 0) -> float:
    """Mean Chamfer-L1 (mm) of the net's fine output over ``samples`` (fixed resampling)."""
    rng = np.random.default_rng(seed)
    net.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(samples), 64):
            x, y = _batch(samples, range(start, min(start + 64, len(samples))), truth, s, rng, False)
            total += float(chamfer_l1(net(x)[1], y).sum())
    net.train()
    return 1000.0 * SCALE_M * total / max(len(samples), 1)


def _cpu_seconds() -> dict[str, float]:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"self": me.ru_utime + me.ru_stime, "children": kids.ru_utime + kids.ru_stime}


def train_completion_net(train: Sequence[Sample], val: Sequence[Sample], truth: dict[str, np.ndarray],
                         out: Path, settings: TrainSettings, *, extra: dict[str, Any] | None = None,
                         progress: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train on ``train``, keep the epoch with the best validation Chamfer-L1, write the
    checkpoint to ``out`` and its recipe/metrics JSON beside it (``out.with_suffix('.json')``).
    Returns that JSON document."""
    if not train or not val:
        raise DataError(f"completion training needs train and validation views "
                        f"(got {len(train)} and {len(val)})")
    threads_before = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    net = CompletionNet(**settings.net)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    cpu0, t0 = _cpu_seconds()["self"], time.perf_counter()
    budget = 60.0 * settings.max_minutes
    best, best_state, best_epoch, curve = math.inf, None, 0, []
    steps_per_epoch = max(1, len(train) // settings.batch)
    try:
        for epoch in range(1, settings.epochs + 1):
            order = rng.permutation(len(train))
            losses = []
            for step in range(steps_per_epoch):
                frac = min(1.0, max((epoch - 1 + step / steps_per_epoch) / settings.epochs,
                                    (time.perf_counter() - t0) / budget))
                for g in opt.param_groups:
                    g["lr"] = settings.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * frac)))
                x, y = _batch(train, order[step * settings.batch:(step + 1) * settings.batch], truth,
                              settings, rng, True)
                coarse, fine = net(x)
                loss = (chamfer_l1(coarse, y[:, :settings.n_coarse_target]) + chamfer_l1(fine, y)).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
            val_mm = validation_chamfer_mm(net, val, truth, settings)
            row = {"epoch": epoch, "loss": float(np.mean(losses)), "val_chamfer_l1_mm": val_mm,
                   "seconds": time.perf_counter() - t0}
            curve.append(row)
            if val_mm < best:
                best, best_epoch = val_mm, epoch
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            if progress:
                progress(row)
            if time.perf_counter() - t0 > budget:
                break
    finally:
        torch.set_num_threads(threads_before)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds()["self"] - cpu0
    assert best_state is not None
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"state_dict": best_state, "net": net.kwargs, "n_input": settings.n_input,
                "scale_m": SCALE_M}, tmp)
    tmp.replace(out)
    doc = {
        "recipe": asdict(settings) | {"net": net.kwargs},
        "n_parameters": sum(p.numel() for p in net.parameters()),
        "n_train_views": len(train), "n_val_views": len(val),
        "best_epoch": best_epoch, "val_chamfer_l1_mm": best,
        "train_wall_s": wall, "train_cpu_s": cpu, "epochs_run": len(curve), "curve": curve,
        **(extra or {}),
    }
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return doc


# -- scoring ---------------------------------------------------------------------------------

BENCH_METHODS = ("partial", "symmetry", "learned", "learned+view", "oracle")


def score_samples(samples: Sequence[Sample], truth_dense: dict[str, np.ndarray], net: LoadedNet,
                  oracle: dict[str, np.ndarray], n_points: int = 1024,
                  seed: int = 0) -> list[dict[str, Any]]:
    """One row per (sample, method): Chamfer-L1 (mm), F-score@1 cm, precision, recall, and the
    completion's time (ms). ``oracle[oid]`` is the object's oracle PC^c (the same for all its
    views); the others complete each view exactly as the complete stage does."""
    from cograsp.seeds import rng_for

    rows = []
    for i, smp in enumerate(samples):
        truth = truth_dense[smp.object_id]
        for method in BENCH_METHODS:
            t = time.perf_counter()
            if method == "oracle":
                pts = oracle[smp.object_id]
            else:
                pts, _ = complete_partial(method.split("+")[0], smp.points_in_object, smp.world_from_object,
                                          smp.world_from_camera, n_points,
                                          rng_for(seed, f"{smp.object_id}#{i}", "completion/bench"),
                                          object_id=smp.object_id, net=net, merge_view=method.endswith("+view"))
            ms = 1000.0 * (time.perf_counter() - t)
            sc = completion_metrics(pts, truth)
            rows.append({"object_id": smp.object_id, "sample": i, "source": smp.source,
                         "method": method, "ms": ms, **asdict(sc)})
    return rows


def summarise(rows: Sequence[dict[str, Any]], source: str | None = None) -> dict[str, dict[str, float]]:
    """Per method: mean over objects of the per-object mean over views (each object counts
    once), of Chamfer-L1 mm, F-score, precision, recall and ms; plus the object count."""
    out: dict[str, dict[str, float]] = {}
    for method in BENCH_METHODS:
        sel = [r for r in rows if r["method"] == method and (source is None or r["source"] == source)]
        objs = sorted({r["object_id"] for r in sel})
        if not objs:
            continue
        per = {k: [np.mean([r[k] for r in sel if r["object_id"] == o]) for o in objs]
               for k in ("chamfer_l1_mm", "f_score", "precision", "recall", "ms")}
        out[method] = {k: float(np.mean(v)) for k, v in per.items()}
        out[method]["chamfer_std"] = float(np.std(per["chamfer_l1_mm"]))
        out[method]["objects"] = len(objs)
        out[method]["views"] = len(sel)
    return out


def train_from_scratch(out: Path, work: Path, *, ycb: Path | None, per_family: int = 12,
                       val_per_family: int = 2, test_per_family: int = 2,
                       data: DataSettings | None = None, settings: TrainSettings | None = None,
                       workers: int = 2, command: str = "",
                       progress: Callable[[dict[str, Any]], None] | None = None,
                       reporter: Any = None) -> dict[str, Any]:
    """The whole recipe: split, render the train + validation objects' views and scenes in
    ``work/train-run`` (test objects are not rendered here), sample the targets, train, and
    write ``out`` + ``out.json`` (recipe, split, data and training CPU/wall times)."""
    from cograsp.datasets.ycb import scan_folder

    data = data or DataSettings()
    settings = settings or TrainSettings()
    ycb_ids = [s.object_id for s in scan_folder(Path(ycb))] if ycb is not None else []
    split = default_split(per_family, val_per_family, test_per_family, ycb_ids)
    work = Path(work)
    cpu0, t0 = _cpu_seconds(), time.perf_counter()
    run = render_data(work / "train-run", [*split.train, *split.val], data, catalog=work / "catalog",
                      ycb=ycb, seed=settings.seed, workers=workers, reporter=reporter)
    train = collect_samples(run, split.train)
    val = collect_samples(run, split.val)
    truth = surface_truth(run, [*split.train, *split.val], 8192, settings.seed)
    cpu1 = _cpu_seconds()
    data_cost = {"data_wall_s": time.perf_counter() - t0,
                 "data_cpu_s": (cpu1["self"] - cpu0["self"]) + (cpu1["children"] - cpu0["children"])}
    extra = {"split": asdict(split), "data": asdict(data), "command": command,
             "ycb": str(ycb) if ycb is not None else None,
             "views_by_source": {src: sum(s.source == src for s in train) for src in ("view", "scene")},
             **data_cost}
    return train_completion_net(train, val, truth, out, settings, extra=extra, progress=progress)
