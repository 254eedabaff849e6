"""The recipe of the shipped pretrained pruning net (``cograsp/training/data/pruning_net.pt``).

One command makes it, from the YCB mirror and procedural instances that are not the embedded
default set (seeds from 1; the default set is seed 0)::

    python -m cograsp.training.pretrain --ycb ../shared/ycb --work runs/pretrain \\
        --out training/data/pruning_net.pt

Steps (each a command a user could type; a killed recipe resumes, every stage skips what is up
to date):

1. ``cograsp objects import ycb`` into ``WORK/catalog``;
2. ``cograsp pipeline --until label`` on ``ycb/*`` (``WORK/ycb``) and on ``--seeds`` of every
   procedural family (``WORK/procedural``);
3. ``cograsp train`` on both runs (``WORK/training``): the objects split three ways, the
   test objects never trained on nor used to choose the checkpoint;
4. the net's label metrics on the test objects' pairs, and the card ``pruning_net.json`` beside
   the checkpoint: the command, the settings, every object trained on (``train_objects``),
   chose the checkpoint (``val_objects``) or measured it (``test_objects``), the metrics and the
   times. ``pretrained: true`` in the card tells the tables that every other object is unseen.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cograsp.errors import DataError

DEFAULT_SEEDS = (1, 2, 3, 4, 5, 6)
DEFAULT_TRAIN = ("train.epochs=10", "train.max_pairs=20000", "train.max_val_pairs=4000",
                 "train.val_fraction=0.1", "train.test_fraction=0.1")
# labels made as a robot with a depth camera would make them: the learned completion of one
# rendered view, robot grasps and hands on that cloud (docs/perception.md)
PERCEPTION_FED = ("complete.method=learned", "robot.source=complete", "hands.source=complete")


def procedural_ids(seeds: tuple[int, ...]) -> list[str]:
    """``builtin/<family>-<seed>`` of every family and seed (never seed 0: the default set)."""
    from cograsp.datasets.procedural import FAMILIES

    if any(s <= 0 for s in seeds):
        raise DataError(f"--seeds {seeds}: seed 0 is the embedded default set, which the shipped "
                        "net must never see; use seeds from 1")
    return [f"builtin/{f}-{s}" for f in FAMILIES for s in seeds]


def _cograsp(args: list[str], env: dict[str, str], log: list[dict]) -> None:
    exe = str(Path(sys.executable).parent / "cograsp")
    t0 = time.perf_counter()
    print("+ cograsp " + shlex.join(args), flush=True)
    res = subprocess.run([exe, *args], env=env)
    log.append({"command": "cograsp " + shlex.join(args), "seconds": round(time.perf_counter() - t0, 1)})
    if res.returncode != 0:
        sys.exit(f"cograsp {shlex.join(args)} failed with exit status {res.returncode}")


def test_metrics(checkpoint: Path, sources: list[Path], test_objects: list[str], cfg: Any) -> dict:
    """Label metrics (accuracy, precision, recall, F1, AUROC) of ``checkpoint`` on every pair
    of ``test_objects``, overall and per source run."""
    import numpy as np
    import torch
    from torch.utils.data import DataLoader

    from cograsp.labelers.reader import PairDataset, PairIndex
    from cograsp.run import RunFolder
    from cograsp.training.train import (
        classification_metrics,
        collate_pairs,
        load_model,
        predict_pairs,
    )

    model = load_model(checkpoint)
    out: dict[str, Any] = {}
    labelled = {s: set(RunFolder(s).units("labels")) for s in sources}
    for name, srcs in (("all", sources), *((s.name, [s]) for s in sources)):
        objects = sorted(o for o in test_objects if any(o in labelled[s] for s in srcs))
        if not objects:
            continue
        index = PairIndex.from_sources(srcs, objects=objects)
        ds = PairDataset(index, n_gripper_points=cfg.robot.n_points, n_hand_points=cfg.hands.n_points,
                         n_object_points=cfg.complete.n_points)
        loader = DataLoader(ds, batch_size=64, shuffle=False, collate_fn=collate_pairs)
        torch.manual_seed(0)
        m = classification_metrics(*predict_pairs(model, loader))
        # the same pairs, each turned by a random rotation: a frame-free net scores them alike
        turned = classification_metrics(*predict_pairs(model, loader, turn=np.random.default_rng(0)))
        out[name] = {**m, "turned": turned, "objects": objects}
    return out


def ship(checkpoint: Path, out: Path) -> None:
    """``checkpoint`` without its optimiser state (a third of the size; it still loads with
    :func:`~cograsp.training.train.load_model`, and ``cograsp train --resume`` refuses it)."""
    import torch

    from cograsp.training.train import load_checkpoint

    slim = {k: v for k, v in load_checkpoint(checkpoint).items() if k != "optim"}
    tmp = out.with_name(out.name + ".tmp")
    torch.save(slim, tmp)
    os.replace(tmp, out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ycb", type=Path, required=True, help="YCB folder in the official layout (e.g. ../shared/ycb)")
    ap.add_argument("--work", type=Path, required=True, help="work folder: catalogue, runs, training")
    ap.add_argument("--out", type=Path, default=Path("training/data/pruning_net.pt"),
                    help="checkpoint to write; the card is the same name with .json")
    ap.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)),
                    help="procedural seeds of every family (comma-separated, from 1)")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help=f"train config override, repeatable (defaults: {' '.join(DEFAULT_TRAIN)})")
    ap.add_argument("--pipeline-set", dest="pipeline_sets", action="append", default=[],
                    help="config override of the labelling runs, repeatable (e.g. the perception-fed "
                         f"labels: {' '.join(PERCEPTION_FED)})")
    a = ap.parse_args(argv)
    seeds = tuple(int(s) for s in a.seeds.split(",") if s.strip())
    work = a.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "COGRASP_HOME": str(work / "catalog")}
    log: list[dict] = []
    t0 = time.perf_counter()
    _cograsp(["--quiet", "objects", "import", "ycb", "--from", str(a.ycb.resolve())], env, log)
    runs = {"ycb": (work / "ycb", "ycb/*"), "procedural": (work / "procedural", ",".join(procedural_ids(seeds)))}
    for run, selector in runs.values():
        _cograsp(["--quiet", "pipeline", "--out", str(run), "--objects", selector, "--until", "label",
                  *(x for s in a.pipeline_sets for x in ("--set", s))], env, log)
    t_data = time.perf_counter() - t0
    sets = [*DEFAULT_TRAIN, *a.sets]
    training = work / "training"
    (ycb_run, _), (proc_run, _) = runs.values()
    t1 = time.perf_counter()
    from cograsp.config import build_config
    from cograsp.training.train import epochs_done

    epochs = build_config(sets=sets).train.epochs
    done = epochs_done(training / "checkpoints" / "last.pt")
    if done < epochs or not (training / "metrics.json").is_file():  # else trained: keep it
        _cograsp(["train", "--run", str(ycb_run), "--data", str(proc_run), "--out", str(training),
                  *(x for s in sets for x in ("--set", s)), *(["--resume"] if done else [])], env, log)
    t_train = time.perf_counter() - t1

    from cograsp.run import RunFolder
    from cograsp.training.train import load_model

    best = training / "checkpoints" / "best.pt"
    split = json.loads((training / "split.json").read_text())
    metrics = json.loads((training / "metrics.json").read_text())
    cfg = RunFolder(ycb_run).load_config()
    test = test_metrics(best, [ycb_run, proc_run], split["test_objects"], cfg)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ship(best, a.out)
    best_epoch = metrics["best_epoch"]
    card = {
        "pretrained": True,
        "command": "python -m cograsp.training.pretrain " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "train_settings": sets,
        "pipeline_settings": a.pipeline_sets,
        "parameters": load_model(a.out).n_parameters(),
        "size_bytes": a.out.stat().st_size,
        "train_objects": split["train_objects"], "val_objects": split["val_objects"],
        "test_objects": split["test_objects"],
        "train_pairs": split["train_pairs"], "val_pairs": split["val_pairs"], "test_pairs": split["test_pairs"],
        "best_epoch": best_epoch + 1,
        "validation": {k: v for k, v in metrics["history"][best_epoch].items() if k.startswith("val_")},
        "test": test,
        "training_epoch_s": round(sum(h.get("seconds", 0.0) for h in metrics["history"]), 1),
        # this invocation's steps (a resumed recipe skips what was up to date)
        "steps": log, "this_invocation_s": {"data": round(t_data, 1), "training": round(t_train, 1)},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "torch": __import__("torch").__version__},
        "made": time.strftime("%Y-%m-%d"),
    }
    a.out.with_suffix(".json").write_text(json.dumps(card, indent=1) + "\n")
    print(f"wrote {a.out} and {a.out.with_suffix('.json')}: test AUROC "
          f"{test.get('all', {}).get('auroc', float('nan')):.3f} on {len(split['test_objects'])} objects")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
