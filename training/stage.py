"""Glue of the pruning-network commands: ``train`` (run level), the ``select`` stage (per
object), and ``evaluate`` (the paper's Table 1 on held-out objects).

The network and its training loop live in :mod:`cograsp.training.pointnet`,
:mod:`cograsp.training.train`, :mod:`cograsp.training.select` and
:mod:`cograsp.training.evaluate`; this module turns run folders and configs into their inputs.
"""

from __future__ import annotations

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
                         split=t.split, val_fraction=t.val_fraction,
                         n_gripper_points=cfg.robot.n_points, n_hand_points=cfg.hands.n_points,
                         n_object_points=cfg.complete.n_points, net=net)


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
              device: str = "cpu", resume: bool = False, progress=None):
    """Train the pruning net on labelled runs: split by object (or pair), subsample a balanced
    training set of ``train.max_pairs`` pairs, validate on up to ``train.max_val_pairs``.
    Writes checkpoints, metrics and curves to ``out_dir`` and the split to ``split.json``."""
    from cograsp.labelers.reader import PairDataset, PairIndex, split_by_object, split_by_pair
    from cograsp.training.train import train

    settings = train_settings(cfg)
    index = PairIndex.from_sources(list(sources), objects=objects)
    if len(index) == 0:
        raise DataError(f"no labelled pairs in {', '.join(map(str, sources))}; run `cograsp label` first")
    rng = rng_for(cfg.run.seed, "train", "train/split")
    split_fn = split_by_object if settings.split == "object" else split_by_pair
    train_idx, val_idx = split_fn(index, settings.val_fraction, rng=rng)
    train_idx = train_idx.subset(_balanced_rows(train_idx.label.astype(bool), cfg.train.max_pairs, rng))
    if len(val_idx) > cfg.train.max_val_pairs:
        val_idx = val_idx.subset(np.sort(rng.choice(len(val_idx), cfg.train.max_val_pairs, replace=False)))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"split": settings.split, "train_pairs": len(train_idx), "val_pairs": len(val_idx),
           "train_positive_fraction": float(train_idx.label.mean()) if len(train_idx) else 0.0,
           "train_objects": sorted(set(train_idx.row_object_ids().tolist())),
           "val_objects": sorted(set(val_idx.row_object_ids().tolist())),
           "sources": [str(s) for s in sources]}
    atomic_write_text(out_dir / SPLIT_FILE, json.dumps(doc, indent=2) + "\n")

    def ds(ix: Any):
        return PairDataset(ix, n_gripper_points=settings.n_gripper_points,
                           n_hand_points=settings.n_hand_points,
                           n_object_points=settings.n_object_points, labels=cfg.train.labels)

    return train(ds(train_idx), ds(val_idx) if len(val_idx) else None, settings, out_dir,
                 device=device, resume=resume, progress=progress)


# -- selection stage ---------------------------------------------------------------------------

def _stage_inputs(ctx: UnitContext):
    from cograsp.datagen.gripper import gripper_points, load_gripper
    from cograsp.labelers.reader import object_point_ids

    robot, robot_attrs = ctx.read("robot")
    hands, _ = ctx.read("hands")
    cloud, _ = ctx.read("completion")
    points = cloud["points"][object_point_ids(ctx.unit, len(cloud["points"]), ctx.cfg.complete.n_points)]
    g = (gripper_points(load_gripper(str(robot_attrs["gripper_id"])), robot["poses"],
                        robot["openings"], n=ctx.cfg.robot.n_points)
         if len(robot["poses"]) else np.zeros((0, ctx.cfg.robot.n_points, 3)))
    h = hands["vertices"][:, hands["point_ids"]]
    return robot, points.astype(np.float32), g.astype(np.float32), h.astype(np.float32)


def select_stage(ctx: UnitContext) -> Product:
    """Score every (robot candidate, hand) pair with the net alone and keep the top P."""
    import torch

    from cograsp.store import sha256_file
    from cograsp.training.select import select_grasps
    from cograsp.training.train import load_model

    s = ctx.cfg.select
    ckpt = Path(s.checkpoint) if s.checkpoint else None
    if ckpt is None or not ckpt.is_file():
        raise DataError(f"select: checkpoint {s.checkpoint or '(none)'} not found; train first "
                        "(`cograsp train`) or pass --checkpoint")
    robot, points, g, h = _stage_inputs(ctx)
    m, n = len(g), len(h)
    if m == 0 or n == 0:
        indices = np.zeros(0, np.int64)
        scores = np.zeros(m, np.float32)
        pair_scores = np.zeros((m, n), np.float32)
    else:
        torch.manual_seed(0)
        model = load_model(ckpt)
        sel = select_grasps(model, points, g, h, top=min(s.top, m), aggregate=s.aggregate)
        indices = np.asarray(sel.indices, np.int64)
        scores = np.asarray(sel.scores, np.float32)
        pair_scores = np.asarray(sel.pair_scores, np.float32)
    arrays = {"indices": indices, "scores": scores, "pair_scores": pair_scores,
              "poses": np.asarray(robot["poses"][indices], np.float64),
              "openings": np.asarray(robot["openings"][indices], np.float64)}
    attrs = {"checkpoint": str(ckpt), "checkpoint_sha256": sha256_file(ckpt),
             "aggregate": s.aggregate, "top": int(s.top)}
    return Product(arrays, attrs)


register(Stage(name="select", kind="selection", sections=("select",),
               reads=("robot", "hands", "completion"),
               compute="cograsp.training.stage:select_stage",
               help="the pruning net's choice of robot grasps g_f per object"))


# -- evaluation --------------------------------------------------------------------------------

def evaluate_run(run: RunFolder, checkpoint: Path, cfg: Config, *, objects: list[str] | None = None,
                 n_hands: int = 4) -> tuple[Path, Path, dict]:
    """The paper's Table 1 on held-out objects: for each, ``n_hands`` fresh hand grasps (a
    seed stream of their own, never the training hands); CoGrasp, robot-centric, random and
    oracle selections scored by S_a, S_d, S_n. Writes ``reports/table1.md`` and ``.json``."""
    from cograsp.datagen.hand_grasps import hand_point_ids, synthesize_hand_grasps
    from cograsp.datagen.hand_model import HandModel
    from cograsp.records import ObjectRecord
    from cograsp.training.evaluate import eval_object_from_run, evaluate_table1, write_table1
    from cograsp.training.train import load_model

    if objects is None:
        ckpt = Path(checkpoint)
        split = next((d / SPLIT_FILE for d in (ckpt.parent, ckpt.parent.parent)
                      if (d / SPLIT_FILE).is_file()), ckpt.parent / SPLIT_FILE)
        if not split.is_file():
            raise DataError(f"{split}: no split beside the checkpoint; pass --objects to name the held-out objects")
        objects = json.loads(split.read_text())["val_objects"]
    have = set(run.units("robot")) & set(run.units("completion"))
    objects = [o for o in objects if o in have]
    if not objects:
        raise DataError(f"{run.root}: none of the held-out objects has robot grasps and a completed cloud")
    model = load_model(checkpoint)
    hand_model = HandModel.default()
    point_ids = hand_point_ids(hand_model, cfg.hands.n_points)
    records = []
    for oid in objects:
        rec = ObjectRecord.load(run.path(oid, "object"))
        if _robot_count(run, oid) == 0:  # "no grasp fits": nothing to select from
            continue
        h = cfg.hands
        fresh = synthesize_hand_grasps(
            hand_model, rec.volume_vertices, rec.volume_faces, n_hands,
            rng_for(cfg.run.seed, oid, "evaluate/fresh-hands"), render_vertices=rec.vertices,
            render_faces=rec.faces, region_mask=rec.region_mask if rec.region_mask.any() else None,
            prior=h.prior, max_penetration_mm=h.max_penetration_mm,
            max_object_in_hand_mm=h.max_object_in_hand_mm, min_contacts=h.min_contacts,
            betas_scale=h.betas_scale, steps=h.steps, batch=h.batch, rounds=h.rounds)
        if fresh.n_accepted == 0:
            continue
        records.append(eval_object_from_run(
            run.root, oid, fresh.vertices[:, point_ids], fresh.approach,
            n_gripper_points=cfg.robot.n_points, n_hand_points=cfg.hands.n_points,
            n_object_points=cfg.complete.n_points))
    if not records:
        raise DataError("no held-out object could be evaluated (no robot grasps or no fresh hands)")
    result = evaluate_table1(records, model, top=1, rng=rng_for(cfg.run.seed, "evaluate", "evaluate/random"))
    md, js = write_table1(result, run.reports)
    return md, js, result


def _robot_count(run: RunFolder, oid: str) -> int:
    import h5py

    with h5py.File(run.path(oid, "robot"), "r") as f:
        return int(f["poses"].shape[0])
