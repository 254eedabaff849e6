"""The paper's Table 1 on held-out objects: S_a, S_d, S_n of the grasp each method selects.

Protocol (per held-out object, :class:`EvalObject`):

1. The caller provides the robot candidates (``PC^g``, approach ``a_g``, robot-only ``quality``)
   and **fresh** hand grasps (the paper uses 4 per object), never seen in training.
2. Each method picks ``top`` candidates:

   * ``cograsp`` -- :func:`~cograsp.training.select.select_grasps`: the network's ĉ against
     the hands it is given (``select_hand_points``: the hands a deployment would predict for
     the object; :func:`cograsp.training.stage.evaluate_run` synthesises them from the region
     *predicted* from the object (``select.hands``), never from the annotated region, which is
     ground truth for scoring only; when None, the fresh hands themselves), aggregated over
     hands (``aggregate``);
   * ``cograsp_oracle_region`` -- the same with ``oracle_region_hand_points``: hands made
     from the annotated region (the run's hand stage). An upper bound, present only when
     given: it sees where the evaluation's people hold the object;
   * ``robot_centric`` -- the highest robot-only ``quality`` (the role Contact-GraspNet plays
     in the paper: a stable grasp that ignores the human);
   * ``random`` -- uniformly without replacement (``rng``);
   * ``oracle`` -- the geometric labels against the fresh hands: the candidate with the
     largest fraction of positive pairs (``c = 1`` under the per-object medians of the fresh
     pairs), ties broken by the mean over its pairs of ``rank(S_d) + rank(S_a)``. An upper
     bound: it sees the evaluation hands' scores.

3. Each selected grasp is scored against every fresh hand with
   :func:`cograsp.labelers.metrics.pair_scores` (the label stage's definitions and variant).
   A method's ``S_a``, ``S_d``, ``S_n`` are the mean ± standard deviation over all its
   (object, selected grasp, fresh hand) pairs. ``S_a`` is the paper's printed formula
   ``−(a_g·a_h)`` (random directions: 0.00 ± 0.58); ``S_a_abs`` is ``|a_g·a_h|``, what the
   authors' released code computes and what the paper's Table 1 numbers fit (random
   directions: 0.50 ± 0.29), so the paper's rows sit in that column; ``positive_fraction`` is the share of those
   pairs labelled ``c = 1``. Higher ``S_a`` (opposed approaches) and larger ``S_d``/``S_n``
   (more room between hand and gripper) are better.
4. Beside the table: the network's label-prediction metrics (:func:`~cograsp.training.train.
   classification_metrics`) on every (candidate, fresh hand) pair of the held-out objects.

Paper numbers (:data:`PAPER_TABLE1`): CoGrasp (Keshari, Ren, Qureshi, ICRA 2023), Table 1,
simulation, 92 objects, 4 hands per scene, mean ± std, metres; PointNetGPD's S_d and S_n are
printed without a std there.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cograsp.errors import ConfigError, DataError
from cograsp.labelers.metrics import LabelVariant, median_labels, pair_scores
from cograsp.training.select import AGGREGATES, gated_top, quality_gate, score_pairs, top_indices
from cograsp.training.train import classification_metrics, json_safe

METHODS = ("cograsp", "cograsp_oracle_region", "robot_centric", "random", "oracle")
SCORES = ("S_a", "S_a_abs", "S_d", "S_n")
# The paper's Table 1 as {method: {score: (mean, std or None)}}; its S_a fits |a_g·a_h|.
PAPER_TABLE1: dict[str, dict[str, tuple[float, float | None]]] = {
    "CoGrasp": {"S_a_abs": (0.675, 0.21), "S_d": (0.129, 0.05), "S_n": (0.037, 0.04)},
    "Contact-GraspNet": {"S_a_abs": (0.527, 0.24), "S_d": (0.117, 0.04), "S_n": (0.029, 0.04)},
    "PointNetGPD": {"S_a_abs": (0.492, 0.27), "S_d": (0.128, None), "S_n": (0.013, None)},
}
PAPER_SETTING = "simulation, 92 objects, 4 hands per scene"


@dataclass(frozen=True)
class EvalObject:
    """One held-out object; every array in the object frame, metres.

    object_id : str
    object_points : (Pc, 3) float, ``PC^c``
    gripper_points : (M, Pg, 3) float, ``PC^g`` of each robot candidate
    gripper_approach : (M, 3) float, unit ``a_g`` (third rotation column of each pose)
    quality : (M,) float, robot-only quality (higher is better)
    hand_points : (N, Ph, 3) float, ``PC^h`` of the fresh evaluation hands
    hand_approach : (N, 3) float, unit ``a_h`` of the fresh hands
    select_hand_points : (K, Ph, 3) float or None, the hands the network sees when selecting
        (None: the fresh hands)
    oracle_region_hand_points : (K', Ph, 3) float or None, hands made from the annotated
        grasp region, for the upper-bound row ``cograsp_oracle_region`` (None: no such row)
    """

    object_id: str
    object_points: np.ndarray
    gripper_points: np.ndarray
    gripper_approach: np.ndarray
    quality: np.ndarray
    hand_points: np.ndarray
    hand_approach: np.ndarray
    select_hand_points: np.ndarray | None = None
    oracle_region_hand_points: np.ndarray | None = None

    def check(self) -> None:
        """Raise DataError naming every shape mismatch."""
        M = len(self.gripper_points)
        N = len(self.hand_points)
        problems = []
        if np.ndim(self.object_points) != 2:
            problems.append(f"object_points: expected (Pc, 3), got {np.shape(self.object_points)}")
        if np.ndim(self.gripper_points) != 3 or M < 1:
            problems.append(f"gripper_points: expected (M >= 1, Pg, 3), got "
                            f"{np.shape(self.gripper_points)}")  # fmt: skip
        if np.shape(self.gripper_approach) != (M, 3):
            problems.append(f"gripper_approach: expected ({M}, 3), got "
                            f"{np.shape(self.gripper_approach)}")  # fmt: skip
        if np.shape(self.quality) != (M,):
            problems.append(f"quality: expected ({M},), got {np.shape(self.quality)}")
        if np.ndim(self.hand_points) != 3 or N < 1:
            problems.append(f"hand_points: expected (N >= 1, Ph, 3), got "
                            f"{np.shape(self.hand_points)}")  # fmt: skip
        if np.shape(self.hand_approach) != (N, 3):
            problems.append(f"hand_approach: expected ({N}, 3), got {np.shape(self.hand_approach)}")
        if problems:
            raise DataError(f"{self.object_id}: " + "; ".join(problems))


def _ranks(x: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return rankdata(x.ravel()).reshape(x.shape)


def oracle_order(labels: np.ndarray, S_d: np.ndarray, S_a: np.ndarray) -> np.ndarray:
    """(M,) candidate rows best first by the geometric labels: fraction of positive pairs,
    then the mean of ``rank(S_d) + rank(S_a)`` (ranks over all M x N pairs), then lower row.

    labels, S_d, S_a : (M, N)."""
    frac = labels.mean(1)
    rank_sum = (_ranks(S_d) + _ranks(S_a)).mean(1)
    # lexsort: last key is primary; negate for descending; row index last tie-break
    return np.lexsort((np.arange(len(frac)), -rank_sum, -frac)).astype(np.int64)


def _summary(values: list[np.ndarray]) -> dict[str, float]:
    v = np.concatenate([np.ravel(x) for x in values]) if values else np.zeros(0)
    if not len(v):
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std())}


def evaluate_table1(
    records: list[EvalObject],
    model: torch.nn.Module | Mapping[str, torch.nn.Module],
    *,
    top: int = 1,
    rng: np.random.Generator,
    aggregate: str = "mean",
    batch: int = 128,
    variant: LabelVariant | None = None,
    quality_share: float = 1.0,
) -> dict[str, Any]:
    """Table 1 of the held-out ``records`` (protocol in the module docstring).

    Returns a JSON-ready dict:

    ``methods`` : {method: {"S_a"|"S_a_abs"|"S_d"|"S_n"|"positive_fraction": {"mean", "std"},
        "pairs": int}} (S_d, S_n in metres, S_a unitless; ``cograsp_oracle_region`` only when
        some record has ``oracle_region_hand_points``),
    ``per_object`` : [{"object_id", "candidates", "hands", method: {"indices": [...],
        "S_a"/"S_d"/"S_n"/"positive_fraction": mean over its pairs}}],
    ``label_metrics`` : the network's :func:`classification_metrics` on every (candidate,
        fresh hand) pair against the fresh median labels,
    ``settings`` : top, aggregate, variant, objects, hands per object, selection hands.

    model : the pruning net, or {object id: net} (cross-validation: each object scored by the
        net of the fold that held it out)
    variant : the score definitions (None: the paper's default :class:`LabelVariant`).
    quality_share : the CoGrasp rows rank only this share of the candidates, best robot-only
        quality first (:func:`~cograsp.training.select.quality_gate`; the select stage's
        ``select.quality_share``).
    """
    variant = LabelVariant() if variant is None else variant
    if aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {aggregate!r}")
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    if not records:
        raise DataError("evaluate_table1: no held-out objects")
    for r in records:
        r.check()
    methods_here = [m for m in METHODS if m != "cograsp_oracle_region"
                    or any(r.oracle_region_hand_points is not None for r in records)]
    per_method: dict[str, dict[str, list[np.ndarray]]] = {
        m: {k: [] for k in (*SCORES, "positive_fraction")} for m in methods_here
    }
    per_object = []
    net_probs, net_labels = [], []
    for r in records:
        net = model[r.object_id] if isinstance(model, Mapping) else model
        M = len(r.gripper_points)
        sc = pair_scores(r.gripper_points, r.hand_points, r.gripper_approach, r.hand_approach,
                         variant=variant)  # fmt: skip
        _, _, labels = median_labels(sc.S_d, sc.S_a)
        fresh_probs = score_pairs(net, r.object_points, r.gripper_points, r.hand_points,
                                  batch=batch)  # fmt: skip
        net_probs.append(fresh_probs.ravel())
        net_labels.append(labels.ravel())
        # the released code's convention beside the paper's formula (the labels stay the paper's)
        S_a_abs = np.abs(np.asarray(r.gripper_approach, np.float64) @ np.asarray(r.hand_approach, np.float64).T)

        def net_choice(hands: np.ndarray | None, r: EvalObject = r, fresh: np.ndarray = fresh_probs,
                       net: torch.nn.Module = net) -> np.ndarray:
            """The network's top candidates against ``hands`` (None: the fresh hands)."""
            probs = fresh if hands is None else score_pairs(
                net, r.object_points, r.gripper_points, hands, batch=batch)
            return gated_top(probs.mean(1) if aggregate == "mean" else probs.min(1), top,
                             quality_gate(r.quality, quality_share))

        picks = {
            "cograsp": net_choice(r.select_hand_points),
            "robot_centric": top_indices(np.asarray(r.quality, np.float64), top),
            "random": np.sort(rng.choice(M, size=min(top, M), replace=False)).astype(np.int64),
            "oracle": oracle_order(labels, sc.S_d, sc.S_a)[:top],
        }
        if "cograsp_oracle_region" in per_method:
            hands = r.oracle_region_hand_points
            picks["cograsp_oracle_region"] = net_choice(hands if hands is not None else r.select_hand_points)
        row: dict[str, Any] = {"object_id": r.object_id, "candidates": M,
                               "hands": len(r.hand_points)}  # fmt: skip
        for m, idx in picks.items():
            vals = {"S_a": sc.S_a[idx], "S_a_abs": S_a_abs[idx], "S_d": sc.S_d[idx],
                    "S_n": sc.S_n[idx], "positive_fraction": labels[idx].astype(np.float64)}  # fmt: skip
            for k, v in vals.items():
                per_method[m][k].append(v)
            row[m] = {"indices": idx.tolist(), **{k: float(v.mean()) for k, v in vals.items()}}
        per_object.append(row)
    methods = {
        m: {**{k: _summary(v) for k, v in d.items()},
            "pairs": int(sum(np.size(x) for x in d["S_a"]))}
        for m, d in per_method.items()
    }  # fmt: skip
    label_metrics = classification_metrics(np.concatenate(net_probs), np.concatenate(net_labels))
    return {
        "methods": methods,
        "per_object": per_object,
        "label_metrics": label_metrics,
        "settings": {
            "top": int(top),
            "aggregate": aggregate,
            "quality_share": float(quality_share),
            "variant": variant.as_dict(),
            "objects": len(records),
            "hands_per_object": sorted({len(r.hand_points) for r in records}),
            "selection_hands": "given"
            if any(r.select_hand_points is not None for r in records)
            else "fresh",
            "object_ids": [r.object_id for r in records],
        },
    }


def _fmt(d: dict[str, float], digits: int = 4) -> str:
    if d["mean"] is None or (isinstance(d["mean"], float) and math.isnan(d["mean"])):
        return "n/a"
    return f"{d['mean']:.{digits}f} ± {d['std']:.{digits}f}"


METHOD_NAMES = {
    "cograsp": "CoGrasp",
    "cograsp_oracle_region": "CoGrasp, oracle region (upper bound: hands from the annotated region)",
    "robot_centric": "robot-centric (robot-only quality)",
    "random": "random",
    "oracle": "oracle (upper bound: labels of the evaluation hands)",
}


SELECT_HANDS_NAMES = {
    "predicted": "selection hands from the region predicted from the object",
    "none": "selection hands made with no region",
    "run": "selection hands of the run: from the annotated region",
}


def _paper_cell(d: dict[str, tuple[float, float | None]], key: str) -> str:
    if key not in d:
        return "—"
    mean, std = d[key]
    return f"{mean:.3f}" if std is None else f"{mean:.3f} ± {std:.2f}"


def write_table1(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """Write ``table1.md`` and ``table1.json`` into ``out_dir``; returns their paths.

    The Markdown holds each method's S_a in both conventions, S_d, S_n (mean ± std; S_d and
    S_n in metres) and positive fraction, the paper's rows beside ours (:data:`PAPER_TABLE1`;
    its S_a in the ``|a_g·a_h|`` column), the test objects, and the network's
    label-prediction metrics."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = result["settings"]
    ids = s.get("object_ids", [])
    lines = [
        "# Table 1: human-aware grasp selection on test objects",
        "",
        f"{s['objects']} test object(s), {', '.join(map(str, s['hands_per_object']))} fresh hand "
        f"grasp(s) each, top {s['top']} grasp(s) per method, network aggregate "
        f"`{s['aggregate']}`, CoGrasp ranking the best {s.get('quality_share', 1.0):.0%} of the candidates "
        "by robot-only quality. Mean ± std over (object, selected grasp, fresh hand) pairs; S_d "
        "and S_n in metres. Higher is better. S_a is the paper's formula −(a_g·a_h) (random "
        "directions: 0.00 ± 0.58); |a_g·a_h| is the authors' released code, which the paper's "
        "numbers fit (random directions: 0.50 ± 0.29).",
        "",
        f"Test objects: {', '.join(ids) if ids else 'n/a'}.",
        "",
        *([f"Not evaluated: {'; '.join(f'{o} ({why})' for o, why in s['not_evaluated'].items())}.", ""]
          if s.get("not_evaluated") else []),
        *([f"Pruning net: `{s['checkpoint']}`"
           + (" (the shipped pretrained net, docs/pretrained.md; it never saw these objects)."
              if s.get("pretrained") else ".") , ""] if s.get("checkpoint") else []),
        "| method | S_a −(a_g·a_h) | S_a \\|a_g·a_h\\| | S_d (m) | S_n (m) | positive pairs | pairs |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        if m not in result["methods"]:
            continue
        r = result["methods"][m]
        name = METHOD_NAMES[m]
        if m == "cograsp":
            name += f" ({SELECT_HANDS_NAMES.get(s.get('select_hands', ''), 'selection hands as given')})"
        lines.append(f"| {name} | {_fmt(r['S_a'])} | {_fmt(r['S_a_abs'])} | {_fmt(r['S_d'])} | "
                     f"{_fmt(r['S_n'])} | {_fmt(r['positive_fraction'], 3)} | {r['pairs']} |")  # fmt: skip
    for m, d in PAPER_TABLE1.items():
        lines.append(f"| paper: {m} ({PAPER_SETTING}) | — | {_paper_cell(d, 'S_a_abs')} | "
                     f"{_paper_cell(d, 'S_d')} | {_paper_cell(d, 'S_n')} | — | — |")
    lm = result["label_metrics"]
    lines += [
        "",
        "The paper's rows are its Table 1 (Keshari, Ren, Qureshi, ICRA 2023); its robot-centric "
        "baselines are Contact-GraspNet and PointNetGPD, ours ranks the run's own candidates by "
        "robot-only quality.",
        "",
        "## Network label prediction on the test pairs",
        "",
        "| accuracy | precision | recall | F1 | AUROC | pairs | positives |",
        "|---|---|---|---|---|---|---|",
        "| " + " | ".join("n/a" if lm[k] is None or (isinstance(lm[k], float) and
                                                   math.isnan(lm[k])) else f"{lm[k]:.3f}"
                           for k in ("accuracy", "precision", "recall", "f1", "auroc"))
        + f" | {lm['n']} | {lm['positives']} |",
        "",
    ]  # fmt: skip
    md = out_dir / "table1.md"
    js = out_dir / "table1.json"
    paper = {m: {k: list(v) for k, v in d.items()} for m, d in PAPER_TABLE1.items()}
    for path, text in ((md, "\n".join(lines)),
                       (js, json.dumps(json_safe({**result, "paper": paper, "paper_setting": PAPER_SETTING}),
                                       indent=2))):  # fmt: skip
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return md, js


def eval_object_from_run(
    run_root: Path,
    object_id: str,
    hand_points: np.ndarray,
    hand_approach: np.ndarray,
    *,
    n_gripper_points: int = 256,
    n_hand_points: int = 256,
    n_object_points: int = 1024,
) -> EvalObject:
    """An :class:`EvalObject` from a run's files plus fresh hands the caller synthesised.

    Reads ``robot.h5`` (poses, openings, quality), ``PC^c`` and the stored hands (used as the
    selection hands, the first ``n_hand_points`` of ``point_ids``) through
    :mod:`cograsp.labelers.reader`; rebuilds ``PC^g`` with
    :func:`cograsp.datagen.gripper.gripper_points`. hand_points (N, Ph, 3), hand_approach
    (N, 3): fresh hands, object frame, metres.
    """
    from cograsp.datagen.gripper import approach, gripper_points, load_gripper
    from cograsp.labelers.reader import object_point_ids, open_checked, read_run_object
    from cograsp.run import RunFolder

    arrays = read_run_object(Path(run_root), object_id)
    with open_checked(RunFolder(Path(run_root)).path(object_id, "robot"), "robot") as f:
        if "quality" not in f:
            raise DataError(f"{f.filename}: missing dataset quality")
        quality = np.asarray(f["quality"][()], np.float64)
    G = gripper_points(load_gripper(arrays.gripper_id), arrays.poses, arrays.openings,
                       n=n_gripper_points)  # fmt: skip
    pc = arrays.object_points[object_point_ids(object_id, len(arrays.object_points),
                                               n_object_points)]  # fmt: skip
    return EvalObject(
        object_id=object_id,
        object_points=np.asarray(pc, np.float32),
        gripper_points=np.asarray(G, np.float32),
        gripper_approach=approach(arrays.poses),
        quality=quality,
        hand_points=np.asarray(hand_points, np.float32),
        hand_approach=np.asarray(hand_approach, np.float64),
        select_hand_points=np.asarray(arrays.hand_points[:, :n_hand_points], np.float32),
    )
