"""Training the pruning network: loss, balance, seeding, checkpoints, resume, DDP, metrics.

``train(train_set, val_set, cfg, out_dir)`` fits a :class:`~cograsp.training.pointnet.
PruningNet` on any map-style dataset whose items are dicts with float32 tensors
``gripper_points (Pg, 3)``, ``hand_points (Ph, 3)``, ``object_points (Pc, 3)`` (object frame,
metres) and ``label ()`` in {0, 1} -- :class:`cograsp.labelers.reader.PairDataset` or
:class:`SyntheticPairs`. :func:`train_from_sources` is the stage: run folders or shards in,
split by object, train, checkpoints out (what ``cograsp train`` calls).

* **Loss**: binary cross-entropy on logits (``BCEWithLogitsLoss``), mean over the batch.
* **Class balance** (``balance``): ``"pos_weight"`` (default) weighs positives by
  ``n_neg / n_pos`` of the training labels, so both classes carry the same total weight
  (with the median labels of the paper about 25 % of pairs are positive); ``"sampler"`` draws
  each epoch's pairs with replacement, positives and negatives equally likely, and an
  unweighted loss; ``"none"`` uses neither.
* **Optimiser**: AdamW at a constant learning rate (a schedule that depends on the number of
  epochs would make "train 1 epoch, resume to 2" differ from "train 2").
* **Seeding**: the initial weights come from ``torch.Generator().manual_seed(seed)``; each
  epoch's order from ``seed + epoch`` (:class:`~torch.utils.data.DistributedSampler`'s rule, or
  the balanced sampler's). Nothing reads torch's global generator, so the same seed gives the
  same weights after N steps on CPU, and a resumed run continues the very same sequence.
* **Numbering**: the API's ``epoch`` fields (history, checkpoint dict, :class:`TrainEvent`,
  ``best_epoch``) are 0-based indices; everything a person reads (log lines, file names,
  curves, the CLI) numbers epochs from 1, so ``epoch-0001.pt`` holds index 0.
* **Ctrl-C** (SIGINT, single process): training stops after the batch in flight; the epoch it
  interrupted is dropped, so ``last.pt`` stays the last complete epoch and a resume repeats the
  same sequence as an uninterrupted run. :class:`TrainingInterrupted` says where it stopped. A
  second Ctrl-C stops at once. Under DDP (torchrun) the default handler stays.
* **Checkpoints**: after every epoch ``out_dir/checkpoints/epoch-XXXX.pt`` and ``last.pt``
  (and ``best.pt``, the epoch of highest validation AUROC, F1 where AUROC is undefined): a
  dict ``{"format", "model", "optim", "epoch", "settings", "metrics"}`` of state dicts and
  plain values, read back with ``torch.load(path, weights_only=True)``.
* **Resume**: ``resume=True`` loads ``last.pt`` and continues with epoch ``epoch + 1`` up to
  ``cfg.epochs`` (the settings must equal the checkpoint's except ``epochs``).
* **Augmentation** (``augment``): each training pair -- its three clouds together -- turned by
  its own random rotation, uniform about the frame's z (``"yaw"``) or over all rotations
  (``"rotation"``), before the step; validation pairs are not turned. The labels are functions
  of the pair's relative geometry (distances and angles between gripper, hand and object), so a
  rotated pair keeps its label, and the net, normalised for translation and scale only, learns
  to score a pair in whatever frame it is given: ``cograsp infer`` hands it clouds in a
  table-aligned frame, not the object's canonical one. Rotations come from
  ``seed, AUGMENT_STAGE, epoch, rank``, so a resumed run turns the same pairs the same way.
* **Validation** after each epoch: loss, accuracy, precision, recall, F1 at ``threshold``,
  and AUROC (:func:`auroc`, by ranks); ``out_dir/metrics.json`` and
  ``out_dir/learning_curves.png``.
* **DDP**: run under ``torchrun`` (``WORLD_SIZE`` set) the same function joins the process
  group (gloo on CPU, NCCL on CUDA), wraps the model in DistributedDataParallel, shards each
  epoch's order over the ranks and gathers validation scores to rank 0, which alone writes
  files. ``batch_size`` is per process. With equal shards, 2 processes with batch ``b`` take
  the same steps as 1 process with batch ``2b`` (tested). Entry point:
  ``torchrun --nproc_per_node 2 -m cograsp.training.train --data RUN --out DIR``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from cograsp.errors import ConfigError, DataError, Interrupted
from cograsp.training.pointnet import NetSettings, PruningNet

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "cograsp-pruning/1"
INPUT_KEYS = ("gripper_points", "hand_points", "object_points")
SPLIT_STAGE = 0x7E1  # seed salt of the train/validation split
BALANCE_MODES = ("pos_weight", "sampler", "none")
AUGMENT_MODES = ("none", "yaw", "rotation")
AUGMENT_STAGE = 0xA06  # seed salt of the training pairs' random rotations
SPLIT_MODES = ("object", "pair")


# ---------------------------------------------------------------------------------------------
# Settings and results
# ---------------------------------------------------------------------------------------------
def _f(default: Any, help: str, *, low: float | None = None, choices: tuple | None = None) -> Any:
    return field(default=default, metadata={"help": help, "low": low, "choices": choices})


@dataclass(frozen=True)
class TrainSettings:
    """Settings of one training run (each field's comment is its help)."""

    seed: int = _f(0, "seed of the initial weights, the epoch orders and the split", low=0)
    epochs: int = _f(10, "epochs to train (resume continues up to this many)", low=1)
    batch_size: int = _f(32, "pairs per step and process", low=1)
    lr: float = _f(1e-3, "AdamW learning rate (constant)", low=0.0)
    weight_decay: float = _f(1e-2, "AdamW decoupled weight decay", low=0.0)
    grad_clip: float = _f(1.0, "clip the gradient norm to this (0: no clipping)", low=0.0)
    balance: str = _f("pos_weight", "class balance: pos_weight, sampler or none",
                      choices=BALANCE_MODES)  # fmt: skip
    threshold: float = _f(0.5, "probability threshold of the accuracy/precision/recall/F1", low=0.0)
    val_batch_size: int = _f(64, "pairs per validation batch", low=1)
    num_workers: int = _f(0, "DataLoader worker processes", low=0)
    split: str = _f("object", "train/validation split of train_from_sources: object or pair",
                    choices=SPLIT_MODES)  # fmt: skip
    val_fraction: float = _f(0.2, "fraction of objects (or pairs) held out for validation",
                             low=0.0)  # fmt: skip
    test_fraction: float = _f(0.2, "fraction of objects held out as test objects (never seen)",
                              low=0.0)  # fmt: skip
    n_gripper_points: int = _f(256, "points of PC^g per pair (train_from_sources)", low=1)
    n_hand_points: int = _f(256, "points of PC^h per pair (train_from_sources)", low=1)
    n_object_points: int = _f(1024, "points of PC^c per pair (train_from_sources)", low=1)
    augment: str = _f("none", "each training pair rotated as a whole: none, yaw (about the frame's z) or "
                      "rotation (uniform over all rotations); the labels do not change", choices=AUGMENT_MODES)
    net: NetSettings = field(default_factory=NetSettings, metadata={"help": "network sizes"})

    def __post_init__(self):
        problems = []
        for f in fields(self):
            v, meta = getattr(self, f.name), f.metadata
            if meta.get("choices") and v not in meta["choices"]:
                problems.append(f"{f.name}: {v!r} is not one of {', '.join(meta['choices'])}")
            if meta.get("low") is not None and isinstance(v, int | float) and v < meta["low"]:
                problems.append(f"{f.name}: {v} is below the minimum {meta['low']}")
        if not 0.0 <= self.threshold <= 1.0:
            problems.append(f"threshold: {self.threshold} is not in [0, 1]")
        if not 0.0 <= self.val_fraction < 1.0:
            problems.append(f"val_fraction: {self.val_fraction} is not in [0, 1)")
        if not 0.0 <= self.test_fraction < 1.0 or self.val_fraction + self.test_fraction >= 1.0:
            problems.append(f"test_fraction: {self.test_fraction} is not in [0, 1) or leaves no "
                            f"training share beside val_fraction {self.val_fraction}")
        if not isinstance(self.net, NetSettings):
            problems.append(f"net: expected NetSettings, got {type(self.net).__name__}")
        if problems:
            raise ConfigError("TrainSettings: " + "; ".join(problems))

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "net"}
        out["net"] = self.net.as_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict) -> TrainSettings:
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"TrainSettings: unknown key(s) {', '.join(unknown)}")
        net = NetSettings.from_dict(d.pop("net")) if "net" in d else NetSettings()
        return cls(**d, net=net)


@dataclass(frozen=True)
class TrainEvent:
    """What the progress callback receives: after every step (``kind="step"``) and after every
    epoch's validation (``kind="epoch"``, with ``metrics``)."""

    kind: str  # "step" | "epoch"
    epoch: int  # 0-based index (shown as epoch + 1)
    step: int  # global step count after this step (1-based)
    steps_per_epoch: int
    loss: float  # this step's training loss (this process), or the epoch's mean
    metrics: dict | None = None


ProgressFn = Callable[[TrainEvent], None]


class TrainingInterrupted(Interrupted):
    """Ctrl-C stopped training after a batch; ``last`` (or None: no epoch finished) is the
    checkpoint of ``epochs_done`` complete epochs to resume from."""

    def __init__(self, out_dir: Path, epochs_done: int, last: Path | None):
        self.out_dir, self.epochs_done, self.last = out_dir, epochs_done, last
        if last is None:
            kept = "no epoch had finished, so there is nothing to resume; start it again"
        else:
            kept = f"{last} holds {epochs_done} complete epoch(s); the interrupted one is dropped"
        super().__init__(f"training interrupted: {kept}")


def epochs_done(last: Path | str) -> int:
    """Complete epochs in a ``last.pt`` checkpoint (0 when there is none)."""
    return int(load_checkpoint(last)["epoch"]) + 1 if Path(last).is_file() else 0


@contextlib.contextmanager
def _stop_on_sigint(enabled: bool) -> Iterator[Callable[[], bool]]:
    """Yield ``stop()``: True once SIGINT arrived. The first SIGINT only sets the flag (the
    loop stops at the next batch); a second raises KeyboardInterrupt as usual. Outside the
    main thread, or when not ``enabled``, signals keep their handlers and stop() stays False."""
    flag = {"stop": False}
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    before = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: Any) -> None:
        if flag["stop"]:
            raise KeyboardInterrupt
        flag["stop"] = True
        log.warning("Ctrl-C: stopping after this batch (press again to stop at once)")

    signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: flag["stop"]
    finally:
        signal.signal(signal.SIGINT, before)


@dataclass(frozen=True)
class TrainResult:
    """Where a run ended.

    history : one dict per epoch: ``epoch``, ``train_loss``, ``steps``, ``seconds``, and the
        validation metrics ``val_*`` of :func:`classification_metrics`
    """

    out_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path
    best_epoch: int
    history: list[dict]
    metrics_path: Path
    curves_path: Path | None
    steps: int


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------
def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve by ranks (Mann-Whitney U), ties counted one half.

    scores : (n,) float, higher = more likely positive; labels : (n,) {0, 1} or bool.
    ``AUROC = (R_pos - n_pos (n_pos + 1) / 2) / (n_pos n_neg)`` with ``R_pos`` the sum of the
    positives' average ranks. NaN when either class is absent.
    """
    from scipy.stats import rankdata

    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    if s.shape != y.shape:
        raise DataError(f"scores {s.shape} and labels {y.shape} differ in shape")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = rankdata(s)  # average ranks of ties
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def auroc_ref(scores: np.ndarray, labels: np.ndarray) -> float:
    """Brute-force reference of :func:`auroc`: the fraction of (positive, negative) pairs where
    the positive scores higher, ties one half."""
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    total = 0.0
    for p in pos:
        for q in neg:
            total += 1.0 if p > q else 0.5 if p == q else 0.0
    return total / (len(pos) * len(neg))


def classification_metrics(probs: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> dict:
    """accuracy, precision, recall, f1 (prediction ``probs >= threshold``), auroc, n,
    positives, predicted_positives. probs, labels : (n,). Precision/recall/F1 are 0 where their
    denominator is 0; auroc is NaN with one class."""
    p = np.asarray(probs, np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    pred = p >= threshold
    tp = int((pred & y).sum())
    fp = int((pred & ~y).sum())
    fn = int((~pred & y).sum())
    n = len(y)
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {
        "accuracy": float((pred == y).mean()) if n else float("nan"),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "auroc": auroc(p, y),
        "n": n,
        "positives": int(y.sum()),
        "predicted_positives": int(pred.sum()),
    }


# ---------------------------------------------------------------------------------------------
# Data plumbing
# ---------------------------------------------------------------------------------------------
def collate_pairs(items: Sequence[dict]) -> dict[str, torch.Tensor]:
    """Stack the network inputs and labels of dataset items: the three clouds (B, P, 3)
    float32 and ``label`` (B,) float32 (other keys are dropped)."""
    out = {k: torch.stack([torch.as_tensor(it[k], dtype=torch.float32) for it in items])
           for k in INPUT_KEYS}  # fmt: skip
    out["label"] = torch.as_tensor([float(it["label"]) for it in items], dtype=torch.float32)
    return out


def dataset_labels(ds: Dataset) -> np.ndarray:
    """(n,) float32 labels of a dataset: its ``labels`` array when it has one (PairDataset,
    SyntheticPairs), else read item by item."""
    labels = getattr(ds, "labels", None)
    if labels is not None and len(labels) == len(ds):
        return np.asarray(labels, np.float32)
    return np.array([float(ds[i]["label"]) for i in range(len(ds))], np.float32)


class BalancedSampler(Sampler[int]):
    """Per-epoch draws with replacement, positives and negatives equally likely, sharded over
    ``world`` ranks (rank ``r`` takes draws ``r, r + world, ...``; every rank the same count).

    labels : (n,) {0, 1}; seed, epoch (:meth:`set_epoch`) fix the draws; num_samples per epoch
    (all ranks together) defaults to n.
    """

    def __init__(self, labels: np.ndarray, seed: int, *, rank: int = 0, world: int = 1,
                 num_samples: int | None = None):  # fmt: skip
        y = np.asarray(labels).astype(bool)
        n_pos, n_neg = int(y.sum()), int((~y).sum())
        w = np.where(y, 0.5 / max(n_pos, 1), 0.5 / max(n_neg, 1))
        if n_pos == 0 or n_neg == 0:
            w = np.full(len(y), 1.0 / max(len(y), 1))
        self.weights = torch.as_tensor(w, dtype=torch.float64)
        self.seed, self.rank, self.world, self.epoch = int(seed), rank, world, 0
        total = len(y) if num_samples is None else int(num_samples)
        self.per_rank = int(math.ceil(total / world))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.per_rank

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(self.seed + self.epoch)
        draws = torch.multinomial(self.weights, self.per_rank * self.world, True, generator=g)
        return iter(draws[self.rank :: self.world].tolist())


# ---------------------------------------------------------------------------------------------
# Distributed helpers
# ---------------------------------------------------------------------------------------------
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world > 1


def _setup_distributed(dev: torch.device) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    owns = False
    if not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)  # one GPU per process before NCCL starts
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        owns = True
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                 owns)  # fmt: skip


def resolve_device(device: str | None, local_rank: int = 0) -> torch.device:
    """``None``/"auto": CUDA (``cuda:LOCAL_RANK``) when available, else CPU; "cpu"; "cuda".

    Raises ConfigError for CUDA asked for but absent or an unknown device."""
    if device in (None, "auto"):
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device: {device!r} is not a torch device ({exc})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device: {device!r} requested but CUDA is not available")
        if dev.index is None:
            dev = torch.device("cuda", local_rank)
    elif dev.type != "cpu":
        raise ConfigError(f"device: {device!r}; expected 'cpu', 'cuda' or 'auto'")
    return dev


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------
def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path | str) -> dict:
    """A checkpoint dict, read with ``weights_only=True`` and its format checked.

    Raises DataError if the file is missing, unreadable or of another format."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file; reported once here
        first = (str(exc).strip().splitlines() or [""])[0][:200]  # torch's advice runs for lines
        raise DataError(f"{path}: unreadable checkpoint, not a file `cograsp train` wrote "
                        f"({type(exc).__name__}: {first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise DataError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (format {got!r})")
    return ckpt


def load_model(path: Path | str, device: str | torch.device = "cpu") -> PruningNet:
    """The network of a checkpoint, in eval mode on ``device``."""
    ckpt = load_checkpoint(path)
    settings = TrainSettings.from_dict(ckpt["settings"])
    model = PruningNet(settings.net)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()


def _same_run(a: TrainSettings, b: TrainSettings) -> list[str]:
    da, db = a.as_dict(), b.as_dict()
    return [k for k in da if k != "epochs" and da[k] != db.get(k)]


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------
def predict_pairs(model: torch.nn.Module, loader, dev: torch.device | str = "cpu",
                  turn: np.random.Generator | None = None, mode: str = "rotation"
                  ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Probabilities and labels (n,) of every pair a loader of :func:`collate_pairs` batches
    yields, in order (the model in eval mode, no gradients). With ``turn``, each pair is first
    turned by its own random rotation of ``mode`` (:func:`pair_rotations`): how the net scores
    pairs in frames other than the one they were labelled in."""
    probs, labels = [], []
    model.eval()
    with torch.no_grad():
        for batch in loader:
            inputs = [batch[k].to(dev) for k in INPUT_KEYS]
            if turn is not None:
                inputs = rotate_pairs(inputs, pair_rotations(turn, len(inputs[0]), mode))
            z = model(*inputs)
            probs.append(torch.sigmoid(z).cpu().numpy())
            labels.append(batch["label"].numpy())
    p = np.concatenate(probs) if probs else np.zeros(0)
    y = np.concatenate(labels) if labels else np.zeros(0)
    return p, y


def _evaluate(model: torch.nn.Module, ds: Dataset, cfg: TrainSettings, dev: torch.device,
              dd: _Dist) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Probabilities and labels of the whole validation set (gathered to every rank)."""
    rows = list(range(dd.rank, len(ds), dd.world))  # contiguous-free shard, no padding
    loader = DataLoader(torch.utils.data.Subset(ds, rows), batch_size=cfg.val_batch_size,
                        shuffle=False, num_workers=cfg.num_workers, collate_fn=collate_pairs)  # fmt: skip
    p, y = predict_pairs(model, loader, dev)
    if dd.enabled:
        import torch.distributed as dist

        parts: list[Any] = [None] * dd.world
        dist.all_gather_object(parts, (rows, p, y))
        order = np.concatenate([np.asarray(r, np.int64) for r, _, _ in parts])
        p = np.concatenate([q for _, q, _ in parts])[np.argsort(order)]
        y = np.concatenate([t for _, _, t in parts])[np.argsort(order)]
    return p, y


def _bce(probs: np.ndarray, labels: np.ndarray) -> float:
    q = np.clip(probs, 1e-7, 1 - 1e-7)
    return float(-(labels * np.log(q) + (1 - labels) * np.log(1 - q)).mean()) if len(q) else 0.0


def train(
    train_set: Dataset,
    val_set: Dataset | None,
    cfg: TrainSettings,
    out_dir: Path,
    *,
    device: str | None = "cpu",
    resume: bool = False,
    progress: ProgressFn | None = None,
) -> TrainResult:
    """Train the pruning network; see the module docstring for every choice.

    train_set, val_set : map-style datasets of pair dicts (``val_set`` may be None or empty:
        then no validation metrics)
    cfg : TrainSettings
    out_dir : folder for ``checkpoints/``, ``metrics.json``, ``learning_curves.png``
    device : "cpu" (default), "cuda" or "auto"/None (CUDA when present)
    resume : continue the run in ``out_dir`` from ``checkpoints/last.pt``
    progress : called with a :class:`TrainEvent` after each step and epoch (rank 0 only)

    Raises
    ------
    ConfigError
        ``out_dir`` already holds a run and ``resume`` is False; resumed settings differ; a
        device that is not available.
    DataError
        An empty training set; ``resume`` without a checkpoint.
    """
    if len(train_set) == 0:
        raise DataError("train: the training set is empty")
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "checkpoints"
    last_path = ckpt_dir / "last.pt"
    dev = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    dd = _setup_distributed(dev)
    signals = contextlib.ExitStack()  # the Ctrl-C handler, restored however training ends
    try:
        labels = dataset_labels(train_set)
        n_pos = float(labels.sum())
        n_neg = float(len(labels) - n_pos)

        model = PruningNet(cfg.net, generator=torch.Generator().manual_seed(cfg.seed)).to(dev)
        optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        history: list[dict] = []
        start_epoch = 0
        if resume:
            ckpt = load_checkpoint(last_path)  # DataError when missing
            differ = _same_run(cfg, TrainSettings.from_dict(ckpt["settings"]))
            if differ:
                raise ConfigError(f"{last_path}: cannot resume with different settings "
                                  f"({', '.join(differ)}); only epochs may change")  # fmt: skip
            model.load_state_dict(ckpt["model"])
            optim.load_state_dict(ckpt["optim"])
            history = list(ckpt["metrics"]["history"])
            start_epoch = int(ckpt["epoch"]) + 1
        elif last_path.exists():
            raise ConfigError(f"{out_dir}: already holds a training run ({last_path}); pass "
                              "resume=True to continue it or choose another folder")  # fmt: skip
        if dd.rank == 0:
            ckpt_dir.mkdir(parents=True, exist_ok=True)

        net: torch.nn.Module = model
        if dd.enabled:
            from torch.nn.parallel import DistributedDataParallel

            net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda"
                                          else None)  # fmt: skip
        if cfg.balance == "pos_weight" and n_pos > 0 and n_neg > 0:
            pos_weight = torch.tensor(n_neg / n_pos, device=dev)
        else:
            pos_weight = None
        loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=pos_weight)
        if cfg.balance == "sampler":
            sampler: Any = BalancedSampler(labels, cfg.seed, rank=dd.rank, world=dd.world)
        else:
            sampler = DistributedSampler(train_set, num_replicas=dd.world, rank=dd.rank,
                                         shuffle=True, seed=cfg.seed)  # fmt: skip
        loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler,
                            num_workers=cfg.num_workers, collate_fn=collate_pairs)  # fmt: skip
        steps_per_epoch = len(loader)
        step = sum(int(h["steps"]) for h in history)
        stop = signals.enter_context(_stop_on_sigint(not dd.enabled))
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            net.train()
            losses = []
            turn = np.random.default_rng([cfg.seed, AUGMENT_STAGE, epoch, dd.rank])
            for batch in loader:
                if stop():
                    done = len(history)
                    raise TrainingInterrupted(out_dir, done, last_path if done else None)
                inputs = [batch[k].to(dev) for k in INPUT_KEYS]
                y = batch["label"].to(dev)
                if cfg.augment != "none":
                    inputs = rotate_pairs(inputs, pair_rotations(turn, len(y), cfg.augment))
                loss = loss_fn(net(*inputs), y)
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optim.step()
                step += 1
                losses.append(float(loss.detach()))
                if progress is not None and dd.rank == 0:
                    progress(TrainEvent("step", epoch, step, steps_per_epoch, losses[-1]))
            record: dict[str, Any] = {
                "epoch": epoch,
                "train_loss": float(np.mean(losses)) if losses else float("nan"),
                "steps": len(losses),
                "seconds": time.perf_counter() - t0,
            }
            if val_set is not None and len(val_set):
                p, yv = _evaluate(model, val_set, cfg, dev, dd)
                m = classification_metrics(p, yv, cfg.threshold)
                m["loss"] = _bce(p, yv)
                record.update({f"val_{k}": v for k, v in m.items()})
            history.append(record)
            if dd.rank == 0:
                ckpt = {
                    "format": CHECKPOINT_FORMAT,
                    "model": model.state_dict(),
                    "optim": optim.state_dict(),
                    "epoch": epoch,
                    "settings": cfg.as_dict(),
                    "metrics": {"history": history},
                }
                _atomic_save(ckpt, ckpt_dir / f"epoch-{epoch + 1:04d}.pt")  # numbered from 1, as logged
                _atomic_save(ckpt, last_path)
                best = _best_epoch(history)
                if best == epoch:
                    _atomic_save(ckpt, ckpt_dir / "best.pt")
                _write_metrics(out_dir, cfg, history, n_pos, n_neg, dd.world)
            if progress is not None and dd.rank == 0:
                progress(TrainEvent("epoch", epoch, step, steps_per_epoch,
                                    record["train_loss"], record))  # fmt: skip
        curves = None
        if dd.rank == 0:
            curves = plot_learning_curves(history, out_dir / "learning_curves.png")
        if dd.enabled:
            import torch.distributed as dist

            dist.barrier()
        return TrainResult(
            out_dir=out_dir,
            last_checkpoint=last_path,
            best_checkpoint=ckpt_dir / "best.pt",
            best_epoch=_best_epoch(history) if history else -1,
            history=history,
            metrics_path=out_dir / "metrics.json",
            curves_path=curves,
            steps=step,
        )
    finally:
        signals.close()
        if dd.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _best_epoch(history: list[dict]) -> int:
    def key(h: dict) -> float:
        for k in ("val_auroc", "val_f1"):
            v = h.get(k)
            if v is not None and not math.isnan(v):
                return float(v)
        return -float(h["train_loss"])

    return int(max(history, key=key)["epoch"])


def json_safe(x: Any) -> Any:
    """``x`` with NaN/inf floats replaced by None, for strict JSON (metrics, tables)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def _write_metrics(out_dir: Path, cfg: TrainSettings, history: list[dict], n_pos: float,
                   n_neg: float, world: int) -> None:  # fmt: skip
    doc = {
        "settings": cfg.as_dict(),
        "train_pairs": int(n_pos + n_neg),
        "train_positive_fraction": n_pos / max(n_pos + n_neg, 1.0),
        "world_size": world,
        "best_epoch": _best_epoch(history),
        "history": history,
    }
    tmp = out_dir / "metrics.json.tmp"
    tmp.write_text(json.dumps(json_safe(doc), indent=2))
    os.replace(tmp, out_dir / "metrics.json")


def plot_learning_curves(history: list[dict], path: Path) -> Path:
    """PNG of training loss and validation loss/F1/AUROC per epoch (matplotlib, Agg canvas;
    imported here, no global backend change)."""
    from cograsp.extras import require

    require("matplotlib", extra="train")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = [h["epoch"] + 1 for h in history]
    fig = Figure(figsize=(9, 3.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(ep, [h["train_loss"] for h in history], "o-", label="train (weighted BCE)")
    if "val_loss" in history[0]:
        ax1.plot(ep, [h["val_loss"] for h in history], "s-", label="validation BCE")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("loss")
    ax1.legend()
    plotted = False
    for key in ("val_auroc", "val_f1", "val_accuracy"):
        if key in history[0]:
            vals = [np.nan if h[key] is None else h[key] for h in history]
            ax2.plot(ep, vals, "o-", label=key[4:])
            plotted = True
    ax2.set_xlabel("epoch")
    ax2.set_ylim(0, 1)
    if plotted:
        ax2.legend()
    else:
        ax2.set_title("no validation set")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------
# The stage over run folders / shards
# ---------------------------------------------------------------------------------------------
def train_from_sources(
    sources: Sequence[Path | str],
    cfg: TrainSettings,
    out_dir: Path,
    *,
    objects: Sequence[str] | None = None,
    device: str | None = "cpu",
    resume: bool = False,
    progress: ProgressFn | None = None,
) -> TrainResult:
    """``cograsp train``: index the pairs of run folders / shards, split them (by object by
    default, seeded by ``cfg.seed``), train, and write ``out_dir/split.json`` (the held-out
    object ids or pair count) beside the checkpoints.

    sources : run folders, shard files or shard folders
        (:meth:`cograsp.labelers.reader.PairIndex.from_sources`)
    objects : selectors of the objects to use (None: all labelled objects)
    """
    from cograsp.labelers.reader import PairDataset, PairIndex, split_document, split_three_way

    index = PairIndex.from_sources(list(sources), objects=objects)
    if len(index) == 0:
        raise DataError(f"no labelled pairs in {', '.join(map(str, sources))}")
    rng = np.random.default_rng([cfg.seed, SPLIT_STAGE])
    train_idx, val_idx, test_idx = split_three_way(index, cfg.val_fraction, cfg.test_fraction,
                                                   mode=cfg.split, rng=rng)  # fmt: skip
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:
        doc = split_document(train_idx, val_idx, test_idx, split=cfg.split,
                             val_fraction=cfg.val_fraction, test_fraction=cfg.test_fraction)  # fmt: skip
        (out_dir / "split.json").write_text(json.dumps(doc, indent=2))

    def ds(ix: Any) -> PairDataset:
        return PairDataset(ix, n_gripper_points=cfg.n_gripper_points,
                           n_hand_points=cfg.n_hand_points, n_object_points=cfg.n_object_points)  # fmt: skip

    return train(ds(train_idx), ds(val_idx) if len(val_idx) else None, cfg, out_dir,
                 device=device, resume=resume, progress=progress)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# A learnable synthetic dataset (tests, benchmarks, the DDP smoke run)
# ---------------------------------------------------------------------------------------------
class SyntheticPairs(Dataset):
    """Pairs of random clouds with a geometric label the network can learn.

    Each of ``n_objects`` objects is a sphere of radius 3-6 cm at the origin (``PC^c`` on its
    surface); each pair puts a box-shaped "gripper" cloud (8 x 2 x 4 cm) and a blob-shaped
    "hand" cloud (radius 3 cm) just outside the sphere at random directions. ``label = 1`` iff
    the gripper and hand centroids are farther apart than the median of that distance over the
    dataset (about half the pairs are positive). Items are what :class:`PairDataset` yields
    (float32 tensors, object frame, metres) plus ``object_id``; ``labels`` (n,) float32 and
    ``object_of`` (n,) int give the columns without loading items.
    """

    def __init__(self, n_pairs: int, *, n_objects: int = 4, seed: int = 0,
                 n_gripper_points: int = 64, n_hand_points: int = 64,
                 n_object_points: int = 128):  # fmt: skip
        if n_pairs < 1 or n_objects < 1:
            raise ConfigError(f"n_pairs and n_objects must be >= 1, got {n_pairs}, {n_objects}")
        rng = np.random.default_rng([seed, 0x5E7])
        radius = rng.uniform(0.03, 0.06, n_objects)
        obj = _unit(rng.normal(size=(n_objects, n_object_points, 3))) * radius[:, None, None]
        self.object_points = obj.astype(np.float32)
        self.object_of = np.arange(n_pairs) % n_objects
        r = radius[self.object_of]
        dg = _unit(rng.normal(size=(n_pairs, 3)))
        dh = _unit(rng.normal(size=(n_pairs, 3)))
        box = rng.uniform(-0.5, 0.5, (n_pairs, n_gripper_points, 3)) * np.array([0.08, 0.02, 0.04])
        rot = _random_rotations(rng, n_pairs)
        self.gripper = (np.einsum("nij,nkj->nki", rot, box)
                        + (dg * (r + 0.03)[:, None])[:, None]).astype(np.float32)  # fmt: skip
        blob = _unit(rng.normal(size=(n_pairs, n_hand_points, 3))) * 0.03
        blob *= rng.uniform(0.5, 1.0, (n_pairs, n_hand_points, 1))
        self.hand = (blob + (dh * (r + 0.03)[:, None])[:, None]).astype(np.float32)
        dist = np.linalg.norm(self.gripper.mean(1) - self.hand.mean(1), axis=1)
        self.labels = (dist > np.median(dist)).astype(np.float32)
        self.object_ids = [f"synthetic/sphere-{k}" for k in range(n_objects)]

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict[str, Any]:
        k = int(self.object_of[i])
        return {
            "gripper_points": torch.from_numpy(self.gripper[i]),
            "hand_points": torch.from_numpy(self.hand[i]),
            "object_points": torch.from_numpy(self.object_points[k]),
            "label": torch.tensor(self.labels[i]),
            "object_id": self.object_ids[k],
        }


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pair_rotations(rng: np.random.Generator, n: int, mode: str) -> np.ndarray:
    """(n, 3, 3) rotations of the ``augment`` mode: uniform about z (``"yaw"``) or uniform
    over SO(3) (``"rotation"``, from unit quaternions of normal samples)."""
    if mode == "yaw":
        a = rng.uniform(0.0, 2.0 * math.pi, n)
        c, s, z, o = np.cos(a), np.sin(a), np.zeros(n), np.ones(n)
        return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                         np.stack([z, z, o], -1)], 1)  # fmt: skip
    if mode == "rotation":
        return _random_rotations(rng, n)
    raise ConfigError(f"augment: {mode!r} is not one of {', '.join(AUGMENT_MODES[1:])}")


def rotate_pairs(clouds: Sequence[torch.Tensor], rot: np.ndarray) -> list[torch.Tensor]:
    """Each pair's clouds (B, P, 3) turned by its rotation ``rot`` (B, 3, 3) about the frame's
    origin (the net normalises translation, so about its object centre alike)."""
    r = torch.as_tensor(rot, dtype=clouds[0].dtype, device=clouds[0].device)
    return [torch.einsum("bij,bpj->bpi", r, x) for x in clouds]


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = _unit(rng.normal(size=(n, 4)))
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Command-line entry point (torchrun-friendly)
# ---------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cograsp.training.train`` / ``torchrun --nproc_per_node 2 -m
    cograsp.training.train``: train on ``--data`` sources or ``--synthetic N`` pairs."""
    ap = argparse.ArgumentParser(prog="python -m cograsp.training.train", description=__doc__
                                 .split("\n\n")[0])  # fmt: skip
    ap.add_argument("--data", nargs="*", default=[], help="run folders / shards")
    ap.add_argument("--objects", nargs="*", default=None, help="object selectors")
    ap.add_argument("--synthetic", type=int, default=0, help="train on N synthetic pairs")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--settings", default="{}", help="TrainSettings fields as JSON")
    ap.add_argument(
        "--ddp",
        action="store_true",
        help="require a torchrun launch (WORLD_SIZE set); train works either way",
    )
    ap.add_argument("--quiet", action="store_true", help="no per-epoch lines")
    args = ap.parse_args(argv)
    if args.ddp and "WORLD_SIZE" not in os.environ:
        ap.error("--ddp: launch with torchrun --nproc_per_node N (WORLD_SIZE is not set)")
    cfg = TrainSettings.from_dict(json.loads(args.settings))
    rank = int(os.environ.get("RANK", "0"))

    def report(ev: TrainEvent) -> None:
        if ev.kind == "epoch" and not args.quiet:
            m = ev.metrics or {}
            print(
                f"epoch {ev.epoch + 1}: loss {ev.loss:.4f} val_auroc {m.get('val_auroc')}",
                flush=True,
            )

    if args.synthetic:
        full = SyntheticPairs(args.synthetic, seed=cfg.seed)
        res = train(full, None, cfg, args.out, device=args.device, resume=args.resume,
                    progress=report)  # fmt: skip
    elif args.data:
        res = train_from_sources(args.data, cfg, args.out, objects=args.objects,
                                 device=args.device, resume=args.resume, progress=report)  # fmt: skip
    else:
        ap.error("give --data RUN... or --synthetic N")
    if rank == 0 and not args.quiet:
        print(f"checkpoint {res.last_checkpoint} ({res.steps} steps)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
