"""Glue of the pruning-network commands: ``train`` (run level), the ``select`` stage (per
object), and ``evaluate`` (the paper's Table 1 on held-out objects).

The network and its training loop live in :mod:`cograsp.training.pointnet`,
:mod:`cograsp.training.train`, :mod:`cograsp.training.select` and
:mod:`cograsp.training.evaluate`; this module turns run folders and configs into their inputs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.config import Config
from cograsp.errors import DataError
from cograsp.run import RunFolder, atomic_write_text
from cograsp.seeds import rng_for
from cograsp.stages import Product, Stage, UnitContext, register

SPLIT_FILE = "split.json"


def train_settings(cfg: Config):
    from cograsp.training.pointnet import NetSettings
    from cograsp.training.train import TrainSettings

    t = cfg.train
    net = NetSettings(sa1_centres=t.sa1_centres, sa2_centres=t.sa2_centres)
    return TrainSettings(seed=cfg.run.seed, epochs=t.epochs, batch_size=t.batch_size, lr=t.lr,
                         split=t.split, val_fraction=t.val_fraction, test_fraction=t.test_fraction,
                         n_gripper_points=cfg.robot.n_points, n_hand_points=cfg.hands.n_points,
                         n_object_points=cfg.complete.n_points, augment=t.augment, net=net)


def _balanced_rows(labels: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``limit`` row indices with as many positives as negatives (all of the rarer class
    when it has fewer than limit / 2), in a seeded random order."""
    pos, neg = np.flatnonzero(labels), np.flatnonzero(~labels)
    half = limit // 2
    k = min(half, len(pos), len(neg)) if len(pos) and len(neg) else min(limit, len(labels))
    if not (len(pos) and len(neg)):
        return rng.permutation(len(labels))[:k]
    rows = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
    return rng.permutation(rows)


def train_run(sources: list[Path], out_dir: Path, cfg: Config, *, objects=None,
              device: str = "cpu", resume: bool = False, progress=None,
              fold: tuple[int, int] | None = None):
    """Train the pruning net on labelled runs: split train / validation / test by object
    (validation by pair with ``train.split = "pair"``), subsample a balanced training set of
    ``train.max_pairs`` pairs, validate on up to ``train.max_val_pairs``. Writes checkpoints,
    metrics and curves to ``out_dir`` and the split to ``split.json``.

    fold : (k, K): the test objects are cross-validation fold k of K
        (:func:`~cograsp.labelers.reader.split_fold`) instead of ``train.test_fraction``."""
    from cograsp.labelers.reader import (
        PairDataset,
        PairIndex,
        split_document,
        split_fold,
        split_three_way,
    )
    from cograsp.training.train import train

    settings = train_settings(cfg)
    index = PairIndex.from_sources(list(sources), objects=objects)
    if len(index) == 0:
        raise DataError(f"no labelled pairs in {', '.join(map(str, sources))}; run `cograsp label` first")
    rng = rng_for(cfg.run.seed, "train", "train/split")
    # test objects are never seen: not trained on, not used to choose the checkpoint
    if fold is None:
        train_idx, val_idx, test_idx = split_three_way(index, settings.val_fraction, settings.test_fraction,
                                                       mode=settings.split, rng=rng)
    else:
        train_idx, val_idx, test_idx = split_fold(index, fold[0], fold[1], settings.val_fraction,
                                                  mode=settings.split, rng=rng)
    train_idx = train_idx.subset(_balanced_rows(train_idx.label.astype(bool), cfg.train.max_pairs, rng))
    if len(val_idx) > cfg.train.max_val_pairs:
        val_idx = val_idx.subset(np.sort(rng.choice(len(val_idx), cfg.train.max_val_pairs, replace=False)))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = split_document(train_idx, val_idx, test_idx, split=settings.split,
                         val_fraction=settings.val_fraction,
                         test_fraction=settings.test_fraction if fold is None else None,
                         fold=None if fold is None else list(fold), sources=[str(s) for s in sources])
    doc["train_positive_fraction"] = float(train_idx.label.mean()) if len(train_idx) else 0.0
    atomic_write_text(out_dir / SPLIT_FILE, json.dumps(doc, indent=2) + "\n")

    def ds(ix: Any):
        return PairDataset(ix, n_gripper_points=settings.n_gripper_points,
                           n_hand_points=settings.n_hand_points,
                           n_object_points=settings.n_object_points, labels=cfg.train.labels)

    return train(ds(train_idx), ds(val_idx) if len(val_idx) else None, settings, out_dir,
                 device=device, resume=resume, progress=progress)


FOLDS_FILE = "folds.json"


def train_folds(sources: list[Path], out_dir: Path, cfg: Config, folds: int, *, objects=None,
                device: str = "cpu", progress=None, on_fold=None) -> Path:
    """Cross-validation: one net per fold (``out_dir/fold-k``), each never seeing its fold's
    test objects, so over all folds every object is a test object once. A fold whose training
    finished is kept (a rerun resumes the others). Writes ``out_dir/folds.json``, the
    checkpoint map that ``select``, ``evaluate`` and ``evaluate picks`` take as
    ``--checkpoint``, and returns its path.

    on_fold : called with (k, folds) before each fold trains."""
    from cograsp.training.train import epochs_done

    out_dir = Path(out_dir)
    entries = []
    for k in range(folds):
        fold_dir = out_dir / f"fold-{k}"
        ckpt = fold_dir / "checkpoints" / "best.pt"
        done = epochs_done(fold_dir / "checkpoints" / "last.pt")
        if not (ckpt.is_file() and done >= cfg.train.epochs):
            if on_fold is not None:
                on_fold(k, folds)
            train_run(sources, fold_dir, cfg, objects=objects, device=device, resume=done > 0,
                      progress=progress, fold=(k, folds))
        split = json.loads((fold_dir / SPLIT_FILE).read_text())
        entries.append({"fold": k, "checkpoint": f"fold-{k}/checkpoints/best.pt",
                        "test_objects": split["test_objects"], "val_objects": split["val_objects"],
                        "train_objects": split["train_objects"]})
    doc = {"folds": folds, "entries": entries,
           "test_objects": {o: e["fold"] for e in entries for o in e["test_objects"]}}
    atomic_write_text(out_dir / FOLDS_FILE, json.dumps(doc, indent=2) + "\n")
    return out_dir / FOLDS_FILE


def checkpoint_for(checkpoint: Path | str, object_id: str) -> Path:
    """The checkpoint that may score ``object_id``: ``checkpoint`` itself, or with a
    ``folds.json`` the net of the fold whose test objects hold it.

    Raises
    ------
    DataError
        ``object_id`` is a test object of no fold (every fold trained on it or chose its
        checkpoint with it).
    """
    path = Path(checkpoint)
    if path.suffix != ".json":
        return path
    doc = json.loads(path.read_text())
    fold = doc["test_objects"].get(object_id)
    if fold is None:
        raise DataError(f"{object_id}: a test object of no fold in {path} (each fold trained on it "
                        "or chose its checkpoint with it)")
    return path.parent / doc["entries"][int(fold)]["checkpoint"]


# -- selection stage ---------------------------------------------------------------------------


def blind_hands(rec, cfg: Config, read, n: int, rng: np.random.Generator, choice: str, model):
    """``n`` hands made as a deployed CoGrasp knows the object: steered to the region ``choice``
    (``select.hands``: predicted or none) picks from region.h5, on the repaired mesh
    (``hands.source = "mesh"``) or on the completed cloud alone (``"complete"``, completion.h5:
    a perception-fed run, where the mesh stays ground truth for scoring only).

    read : kind -> (arrays, attrs) of the object's files (``ctx.read``). Returns
    (HandGrasps, region source)."""
    from cograsp.datagen.grasps import hand_grasps_for, hands_region, predicted_region_points

    predicted, predicted_attrs = read("region")
    if cfg.hands.source == "complete":
        completion, _ = read("completion")
        cloud = {"points": completion["points"].astype(np.float64),
                 "normals": completion["normals"].astype(np.float64)}
        region, source = hands_region(
            rec, None, choice, cloud=cloud["points"],
            predicted_points=predicted_region_points(predicted["point_prob"], predicted_attrs["threshold"]))
        return hand_grasps_for(rec, cfg.hands, n, rng, region_points=region, model=model, **cloud), source
    region, source = hands_region(rec, predicted["predicted"].astype(bool), choice)
    return hand_grasps_for(rec, cfg.hands, n, rng, region_mask=region, model=model), source


def selection_hands(ctx: UnitContext) -> tuple[np.ndarray, str]:
    """(K, Ph, 3) hand points the net selects against, and where they came from.

    ``select.hands = "predicted"`` (default): hands synthesised from the object's predicted
    region (region.h5), as a deployed CoGrasp knows it from the object alone, on the mesh or,
    with ``hands.source = "complete"``, on the completed cloud (:func:`blind_hands`); the
    run's hands.h5 when they were made the same way. ``"none"``: hands made with no region
    (own seed stream). ``"run"``: the run's hands.h5, made from the annotation where there is
    one (the oracle-region upper bound)."""
    from cograsp.datagen.hand_grasps import hand_point_ids
    from cograsp.datagen.hand_model import HandModel
    from cograsp.records import ObjectRecord

    hands, hands_attrs = ctx.read("hands")
    stored = hands["vertices"][:, hands["point_ids"]]
    choice = ctx.cfg.select.hands
    if choice == "run":
        return stored, f"run ({hands_attrs.get('region_source', 'annotation')} region)"
    rec = ObjectRecord.from_arrays(*ctx.read("object"))
    # hands.h5 made with the same steering serves as is (its columns then match labels.h5)
    same = {"predicted": ("predicted",), "none": ("none", "anywhere")}[choice]
    if hands_attrs.get("region_source") in same and hands_attrs.get("source", "mesh") == ctx.cfg.hands.source:
        return stored, f"run ({hands_attrs['region_source']} region)"
    model = HandModel.default()
    made, source = blind_hands(rec, ctx.cfg, ctx.read, ctx.cfg.hands.num, ctx.rng(f"{choice}-hands"), choice, model)
    if made.n_accepted == 0:
        raise DataError(f"{ctx.unit}: no hand grasp from the {source} region was accepted"
                        f"{' on the completed cloud' if ctx.cfg.hands.source == 'complete' else ''}; "
                        "set select.hands = \"run\" to select against the run's hands")
    return made.vertices[:, hand_point_ids(model, ctx.cfg.hands.n_points)], source


def _stage_inputs(ctx: UnitContext, robot: dict, robot_attrs: dict):
    """The select stage's net inputs from the unit's robot grasps (read by the caller): the
    object cloud, every candidate's gripper points, the selection hands and their source."""
    from cograsp.datagen.gripper import gripper_points, load_gripper
    from cograsp.labelers.reader import object_point_ids

    cloud, _ = ctx.read("completion")
    points = cloud["points"][object_point_ids(ctx.unit, len(cloud["points"]), ctx.cfg.complete.n_points)]
    g = (gripper_points(load_gripper(str(robot_attrs["gripper_id"])), robot["poses"],
                        robot["openings"], n=ctx.cfg.robot.n_points)
         if len(robot["poses"]) else np.zeros((0, ctx.cfg.robot.n_points, 3)))
    h, source = selection_hands(ctx) if len(robot["poses"]) else (np.zeros((0, ctx.cfg.hands.n_points, 3)), "none")
    return points.astype(np.float32), g.astype(np.float32), h.astype(np.float32), source


def select_stage(ctx: UnitContext) -> Product:
    """Score every (robot candidate, hand) pair with the net alone and keep the top P."""
    import torch

    from cograsp.store import sha256_file
    from cograsp.training.select import quality_gate, select_grasps
    from cograsp.training.train import load_model

    s = ctx.cfg.select
    named = resolve_checkpoint(s.checkpoint)
    # an object with no robot grasp ("no grasp fits") has no pairs, so it is in no fold's
    # test objects: nothing to score, its empty selection needs no net
    robot, robot_attrs = ctx.read("robot")
    has_grasps = len(robot["poses"]) > 0
    ckpt = checkpoint_for(named, ctx.unit) if has_grasps else named
    if not ckpt.is_file():
        raise DataError(f"select: checkpoint {ckpt} not found; train first (`cograsp train`) or "
                        "pass --checkpoint")
    points, g, h, hands_source = _stage_inputs(ctx, robot, robot_attrs)
    m, n = len(g), len(h)
    if m == 0 or n == 0:
        indices = np.zeros(0, np.int64)
        scores = np.zeros(m, np.float32)
        pair_scores = np.zeros((m, n), np.float32)
    else:
        torch.manual_seed(0)
        model = load_model(ckpt)
        sel = select_grasps(model, points, g, h, top=min(s.top, m), aggregate=s.aggregate,
                            eligible=quality_gate(robot["quality"], s.quality_share))
        indices = np.asarray(sel.indices, np.int64)
        scores = np.asarray(sel.scores, np.float32)
        pair_scores = np.asarray(sel.pair_scores, np.float32)
    arrays = {"indices": indices, "scores": scores, "pair_scores": pair_scores,
              "poses": np.asarray(robot["poses"][indices], np.float64),
              "openings": np.asarray(robot["openings"][indices], np.float64)}
    attrs = {"checkpoint": str(ckpt), "checkpoint_sha256": sha256_file(ckpt),
             "aggregate": s.aggregate, "top": int(s.top), "hands": hands_source}
    return Product(arrays, attrs)


register(Stage(name="select", kind="selection", sections=("select", "hands"),
               reads=("object", "robot", "hands", "completion", "region"),
               compute="cograsp.training.stage:select_stage",
               fingerprint="cograsp.training.stage:select_fingerprint",
               help="the pruning net's choice of robot grasps g_f per object"))


# -- evaluation --------------------------------------------------------------------------------

def evaluate_run(run: RunFolder, checkpoint: Path, cfg: Config, *, objects: list[str] | None = None,
                 n_hands: int = 4, top: int = 1) -> tuple[Path, Path, dict]:
    """The paper's Table 1 on test objects (default: the split's ``test_objects``, which no
    training or checkpoint choice saw): for each, ``n_hands`` fresh hand grasps (a
    seed stream of their own, never the training hands); CoGrasp, robot-centric, random and
    oracle selections scored by S_a, S_d, S_n. Writes ``reports/table1.md`` and ``.json``."""
    from cograsp.datagen.grasps import hand_grasps_for
    from cograsp.datagen.hand_grasps import hand_point_ids
    from cograsp.datagen.hand_model import HandModel
    from cograsp.records import ObjectRecord
    from cograsp.training.evaluate import eval_object_from_run, evaluate_table1, write_table1
    from cograsp.training.train import load_model

    have = set(run.units("robot")) & set(run.units("completion"))
    if objects is None:
        objects = report_objects(checkpoint, sorted(have))
    refuse_seen(checkpoint, objects)
    requested = list(objects)
    objects = [o for o in objects if o in have]
    if not objects:
        raise DataError(f"{run.root}: none of the held-out objects has robot grasps and a completed cloud")
    models: dict[Path, Any] = {}  # one net per checkpoint (per fold with a folds.json)
    hand_model = HandModel.default()
    point_ids = hand_point_ids(hand_model, cfg.hands.n_points)
    records, nets = [], {}
    skipped: dict[str, str] = {}  # listed in the table, not hidden
    missing = [o for o in requested if o not in have]
    skipped.update({o: "no robot grasps or completed cloud in the run" for o in missing})
    for oid in objects:
        rec = ObjectRecord.load(run.path(oid, "object"))
        if _robot_count(run, oid) == 0:  # "no grasp fits": nothing to select from
            skipped[oid] = "no robot grasp"
            continue
        region = rec.region_mask if rec.region_mask.any() else None

        def synth(n: int, stream: str, region_mask: np.ndarray | None, rec=rec, oid=oid):
            return hand_grasps_for(rec, cfg.hands, n, rng_for(cfg.run.seed, oid, stream),
                                   region_mask=region_mask, model=hand_model)

        # the people of the evaluation hold where the annotation says (ground truth, scoring only)
        fresh = synth(n_hands, "evaluate/fresh-hands", region)
        if fresh.n_accepted == 0:
            skipped[oid] = "no evaluation hand accepted"
            continue
        e = eval_object_from_run(
            run.root, oid, fresh.vertices[:, point_ids], fresh.approach,
            n_gripper_points=cfg.robot.n_points, n_hand_points=cfg.hands.n_points,
            n_object_points=cfg.complete.n_points)
        # what CoGrasp may see of the hands: made from the region predicted from the object
        # alone (select.hands); the run's own hands, made from the annotation, give the
        # oracle-region bound
        if cfg.select.hands == "run":
            select_points = e.select_hand_points
        else:
            made, _ = blind_hands(rec, cfg, _region_reader(run, oid, rec, cfg), cfg.hands.num,
                                  rng_for(cfg.run.seed, oid, f"evaluate/selection-hands-{cfg.select.hands}"),
                                  cfg.select.hands, hand_model)
            if made.n_accepted == 0:
                skipped[oid] = f"no {cfg.select.hands}-region hand accepted for the selection"
                continue
            select_points = made.vertices[:, point_ids].astype(np.float32)
        records.append(dataclasses.replace(
            e, select_hand_points=select_points,
            oracle_region_hand_points=e.select_hand_points if region is not None else None))
        ckpt = checkpoint_for(checkpoint, oid)
        if ckpt not in models:
            models[ckpt] = load_model(ckpt)
        nets[oid] = models[ckpt]
    if not records:
        raise DataError("no test object could be evaluated (no robot grasps or no fresh hands)")
    result = evaluate_table1(records, nets, top=top, rng=rng_for(cfg.run.seed, "evaluate", "evaluate/random"),
                             aggregate=cfg.select.aggregate, quality_share=cfg.select.quality_share)
    result["settings"]["select_hands"] = cfg.select.hands
    result["settings"]["checkpoint"] = str(checkpoint)
    result["settings"]["pretrained"] = bool(checkpoint == shipped_checkpoint())
    result["settings"]["not_evaluated"] = skipped
    md, js = write_table1(result, run.reports)
    return md, js, result


def _region_reader(run: RunFolder, oid: str, rec, cfg: Config):
    """``read(kind)`` of ``oid``'s files for :func:`blind_hands`: its region.h5, or for runs
    made before the predictor, a prediction made now from its completed cloud."""
    from cograsp.store import read_file
    from cograsp.training.affordance import load_region_model, predict_region

    def read(kind: str):
        path = run.path(oid, kind)
        if kind != "region" or path.is_file():
            return read_file(path, kind)
        cloud, _ = read_file(run.path(oid, "completion"), "completion")
        pred = predict_region(load_region_model(cfg.region.model), cloud["points"], cloud["normals"],
                              rec.vertices, rec.faces, threshold=cfg.region.threshold,
                              rng=rng_for(cfg.run.seed, oid, "human-region"))
        return {"predicted": pred["mask"], "point_prob": pred["point_prob"]}, {"threshold": pred["threshold"]}

    return read


PRETRAINED = "pruning_net.pt"  # the shipped net in cograsp/training/data; its card: pruning_net.json


def shipped_checkpoint() -> Path:
    """The pretrained pruning net shipped in the package (docs/pretrained.md): what ``select``,
    ``evaluate``, ``check`` and ``infer`` use when no checkpoint is named."""
    from importlib import resources

    return Path(str(resources.files("cograsp.training").joinpath("data", PRETRAINED)))


def run_checkpoint(run_root: Path) -> Path:
    """A run's own training: its cross-validation map ``<run>/training/folds/folds.json`` when
    there is one, else ``<run>/training/checkpoints/best.pt``."""
    folds = Path(run_root) / "training" / "folds" / FOLDS_FILE
    return folds if folds.is_file() else Path(run_root) / "training" / "checkpoints" / "best.pt"


def resolve_checkpoint(value: str | Path | None) -> Path:
    """``select.checkpoint`` as a file: empty for the shipped net, a run folder for that run's
    own training (:func:`run_checkpoint`), else the ``.pt`` or ``folds.json`` itself."""
    if value is None or str(value) == "":
        return shipped_checkpoint()
    path = Path(value)
    return run_checkpoint(path) if path.is_dir() else path


def run_net(run_root: Path, given: str | Path | None = None) -> Path:
    """The pruning net a command on a run uses: ``given`` (a .pt, a folds.json or a run folder);
    else the run's cross-validation map when it has one; else the net its selections were made
    with (its config's ``select.checkpoint``); else the shipped pretrained net."""
    run_root = Path(run_root)
    if given is None:
        folds = run_root / "training" / "folds" / FOLDS_FILE
        if folds.is_file():
            given = folds
        elif run_root.is_dir():
            saved = RunFolder(run_root).load_config()
            if saved is not None and saved.select.checkpoint:
                given = saved.select.checkpoint
    return resolve_checkpoint(given)


def select_fingerprint(cfg: Config) -> str:
    """The select stage's model fingerprint: the sha256 of the checkpoint file it loads, so a
    retrained or updated net at the same path makes the selections stale; and the hands'
    settings outside their section's digest (:func:`~cograsp.datagen.grasps.hands_fingerprint`:
    select synthesises its own hands)."""
    from cograsp.datagen.grasps import hands_fingerprint
    from cograsp.stages import model_fingerprint

    net = model_fingerprint(str(resolve_checkpoint(cfg.select.checkpoint)), PRETRAINED)
    hands = hands_fingerprint(cfg)
    return net if hands is None else f"{net}+{hands}"


def seen_objects(checkpoint: Path) -> set[str]:
    """The objects the training of ``checkpoint`` trained on or chose it with (its split.json,
    or the card of the shipped net); empty for a ``folds.json``, whose nets
    :func:`checkpoint_for` picks per object, and for a net with no split."""
    if Path(checkpoint).suffix == ".json":
        return set()
    try:
        _, doc = split_of(checkpoint)
    except DataError:
        return set()
    return set(doc.get("train_objects", [])) | set(doc.get("val_objects", []))


def report_objects(checkpoint: Path, available: list[str]) -> list[str]:
    """The objects a table reports by default among ``available``: the test objects of the
    run's split or folds; with a net whose card says ``pretrained`` (the shipped one, trained
    on other objects), every available object it never saw."""
    if Path(checkpoint).suffix != ".json":
        _, doc = split_of(checkpoint)
        if doc.get("pretrained"):
            seen = seen_objects(checkpoint)
            return [o for o in available if o not in seen]
    have = set(available)
    return [o for o in test_objects(checkpoint) if o in have]


def refuse_seen(checkpoint: Path, objects: list[str]) -> None:
    """DataError naming the objects of ``objects`` that the training of ``checkpoint`` saw: a
    table on them would flatter the net."""
    seen = sorted(set(objects) & seen_objects(checkpoint))
    if seen:
        raise DataError(f"{checkpoint} trained on or chose its checkpoint with {', '.join(seen)}: "
                        "a table on them would flatter it; report other objects or use a net that "
                        "never saw them (`cograsp train --folds K` tests every object once)")


def split_of(checkpoint: Path) -> tuple[Path, dict]:
    """The ``split.json`` of the training that wrote ``checkpoint`` (beside it or one folder
    up), or the card ``<name>.json`` of a shipped net, and its content."""
    ckpt = Path(checkpoint)
    card = ckpt.with_suffix(".json")
    if ckpt.suffix == ".pt" and card.is_file():
        doc = json.loads(card.read_text())
        if "train_objects" in doc:
            return card, doc
    split = next((d / SPLIT_FILE for d in (ckpt.parent, ckpt.parent.parent)
                  if (d / SPLIT_FILE).is_file()), ckpt.parent / SPLIT_FILE)
    if not split.is_file():
        raise DataError(f"{split}: no split beside the checkpoint; pass --objects to name the test objects")
    return split, json.loads(split.read_text())


def test_objects(checkpoint: Path) -> list[str]:
    """The objects the training of ``checkpoint`` never saw (neither trained on nor used to
    choose the checkpoint): what the tables report by default.

    Raises
    ------
    DataError
        No split, a split written before test objects existed, or no test object.
    """
    if Path(checkpoint).suffix == ".json":  # cross-validation: every fold's test objects
        return sorted(json.loads(Path(checkpoint).read_text())["test_objects"])
    split, doc = split_of(checkpoint)
    if "test_objects" not in doc:
        raise DataError(f"{split}: written before the train/validation/test split (its held-out "
                        "objects chose the checkpoint, so they are no test objects); retrain, "
                        "or pass --objects")
    if not doc["test_objects"]:
        raise DataError(f"{split}: no test objects (train.test_fraction "
                        f"{doc.get('test_fraction')} of {len(doc['train_objects']) + len(doc['val_objects'])} "
                        "objects rounds to none); label more objects or raise it")
    return list(doc["test_objects"])


def _robot_count(run: RunFolder, oid: str) -> int:
    import h5py

    with h5py.File(run.path(oid, "robot"), "r") as f:
        return int(f["poses"].shape[0])
