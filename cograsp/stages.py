"""The stage mechanism every command and ``cograsp pipeline`` share.

A :class:`Stage` names the file kind it writes, the config sections its output depends on, the
file kinds it reads and a compute function ``fn(ctx: UnitContext) -> Product`` over one unit
(an object or a scene). :func:`run_stages` resolves the upstream stages a request needs, skips
every unit whose file is fresh (:meth:`RunFolder.is_fresh`), sends the rest to an executor, and
records each finished file in the manifest as it arrives.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cograsp.config import Config
from cograsp.errors import CograspError
from cograsp.executors import make_executor
from cograsp.run import Entry, RunFolder
from cograsp.schema import file_kind
from cograsp.seeds import rng_for
from cograsp.store import provenance, read_file, sha256_file, write_file

log = logging.getLogger(__name__)


@dataclass
class Product:
    """What a compute function returns: the datasets and attributes of its one file."""

    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    name: str
    kind: str  # file kind written (a key of cograsp.schema.KINDS)
    sections: tuple[str, ...]  # config sections the output depends on
    reads: tuple[str, ...]  # file kinds of the same unit it reads
    compute: str  # "module:function", imported in the worker
    unit: str = "object"  # "object" | "scene"
    help: str = ""
    # for scene stages: plan(cfg, object_ids) -> {scene_id: [object ids]}
    plan: str | None = None
    # where what it reads depends on the config: "module:function", fn(cfg) -> kinds (else reads)
    reads_for: str | None = None
    # what else the output depends on, beyond its config and input files: "module:function",
    # fn(cfg) -> str (e.g. the sha256 of the model file it loads); part of the config hash, so a
    # retrained or upgraded model makes the stage's files stale. fn(cfg) -> None: nothing more
    # under this config (the hash is then what it would be without a fingerprint)
    fingerprint: str | None = None

    def reads_of(self, cfg: Config | None) -> tuple[str, ...]:
        """The file kinds this stage reads under ``cfg`` (``reads`` without a config)."""
        if self.reads_for is None or cfg is None:
            return self.reads
        return tuple(_import(self.reads_for)(cfg))


@dataclass(frozen=True)
class Task:
    run_root: str
    stage: Stage  # carried whole, so workers need no registry
    unit: str
    cfg: Config
    config_hash: str
    inputs: dict[str, str]  # relative path -> sha256 of every file read
    members: tuple[str, ...] = ()  # objects of a scene
    executor: str = "serial"


STAGES: dict[str, Stage] = {}

# Modules that register stages, in pipeline order; imported on first use (they depend on this
# module, not the other way round).
STAGE_MODULES = (
    "cograsp.datasets.catalog",
    "cograsp.datagen.views",
    "cograsp.datagen.grasps",
    "cograsp.labelers.pairs",
    "cograsp.labelers.shards",  # registers the shard file kind
    "cograsp.training.stage",
    "cograsp.labelers.picks",  # registers the picks file kind
    "cograsp.labelers.check_stage",
    "cograsp.labelers.scene_picks",
)


def load_stages() -> dict[str, Stage]:
    for module in STAGE_MODULES:
        importlib.import_module(module)
    return STAGES


def register(stage: Stage) -> Stage:
    STAGES[stage.name] = stage
    return stage


def producer_of(kind: str) -> Stage:
    for s in STAGES.values():
        if s.kind == kind:
            return s
    raise KeyError(kind)


def _import(ref: str) -> Callable[..., Any]:
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


class UnitContext:
    """What a compute function sees: its unit, config, seeded generator and input files."""

    def __init__(self, task: Task):
        self.task = task
        self.run = RunFolder(Path(task.run_root))
        self.unit = task.unit
        self.cfg = task.cfg
        self.stage = task.stage.name
        self.members = task.members

    def rng(self, salt: str = "") -> np.random.Generator:
        """A generator seeded from (run seed, unit id, stage[, salt]) — never from positions."""
        return rng_for(self.cfg.run.seed, self.unit, self.stage + (f"/{salt}" if salt else ""))

    def read(self, kind: str, unit: str | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        # verify=False: the planner compared every input with the manifest (task.inputs holds
        # their sha256) just before this task; hashing them again in the worker is work twice
        return read_file(self.run.path(unit or self.unit, kind), kind, verify=False)


def config_hash(cfg: Config, stage: Stage, members: tuple[str, ...] = ()) -> str:
    parts: dict[str, Any] = {"sections": cfg.hash_of(*stage.sections), "seed": cfg.run.seed,
                             "members": list(members)}
    if stage.fingerprint is not None:  # only then, so other stages' hashes stay as they were
        fingerprint = _import(stage.fingerprint)(cfg)
        if fingerprint is not None:
            parts["fingerprint"] = fingerprint
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def model_fingerprint(configured: str, shipped: str) -> str:
    """A stage ``fingerprint`` for the model file it loads: the sha256 of ``configured`` (empty:
    the checkpoint ``shipped`` in ``cograsp/training/data``), cached per process by (path,
    size, mtime); ``missing:<path>`` when there is none (the stage itself then says so)."""
    from importlib import resources

    path = Path(configured) if configured else Path(
        str(resources.files("cograsp.training").joinpath("data", shipped)))
    if not path.is_file():
        return f"missing:{path}"
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FINGERPRINTS:
        from cograsp.store import sha256_file

        _FINGERPRINTS[key] = sha256_file(path)
    return _FINGERPRINTS[key]


_FINGERPRINTS: dict[tuple[str, int, int], str] = {}


def execute(task: Task) -> Entry:
    """Compute one unit and write its file atomically (runs in a worker)."""
    stage = task.stage
    product: Product = _import(stage.compute)(UnitContext(task))
    run = RunFolder(Path(task.run_root))
    path = run.path(task.unit, stage.kind)
    sections = {s: json.loads(task.cfg.section_json(s)) for s in stage.sections}
    sha = write_file(path, stage.kind, product.arrays, stage=stage.name,
                     config_json=json.dumps(sections, sort_keys=True), seed=task.cfg.run.seed,
                     object_id=task.unit, attrs=product.attrs,
                     provenance_json=provenance(executor=task.executor, **product.provenance))
    return Entry(unit=task.unit, stage=stage.name, kind=stage.kind, sha256=sha,
                 config_hash=task.config_hash, inputs=task.inputs)


class Reporter(Protocol):
    def start(self, stage: str, total: int, skipped: int) -> None: ...
    def advance(self, stage: str, unit: str, ok: bool) -> None: ...
    def finish(self, stage: str) -> None: ...


class SilentReporter:
    def start(self, stage: str, total: int, skipped: int) -> None:
        pass

    def advance(self, stage: str, unit: str, ok: bool) -> None:
        pass

    def finish(self, stage: str) -> None:
        pass


@dataclass
class StageSummary:
    stage: str
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def upstream(names: list[str], cfg: Config | None = None) -> list[str]:
    """``names`` with every stage they need before them (under ``cfg``), in dependency order."""
    load_stages()
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order:
            return
        for kind in STAGES[name].reads_of(cfg):
            visit(producer_of(kind).name)
        order.append(name)

    for n in names:
        if n not in STAGES:
            raise CograspError(f"unknown stage {n!r} (known: {', '.join(STAGES)})")
        visit(n)
    return order


def run_stages(run: RunFolder, names: list[str], object_ids: list[str], cfg: Config, *,
               force: bool = False, reporter: Reporter | None = None,
               executor: str | None = None, workers: int | None = None) -> list[StageSummary]:
    """Run ``names`` (and what they need upstream) on ``object_ids``; ``force`` recomputes the
    named stages (not their upstream). Failures are recorded and summarised, never raised."""
    reporter = reporter or SilentReporter()
    run.create()
    for path in run.remove_stale_temporaries():
        log.info("removed %s, left by an interrupted run", path)
    run.save_config(cfg)
    ex = make_executor(executor or cfg.run.executor, cfg.run.workers if workers is None else workers,
                       address=cfg.run.address or None)
    summaries = []
    failed_units: set[str] = set()
    try:
        for name in upstream(names, cfg):
            stage = STAGES[name]
            summary = _run_one(run, stage, object_ids, cfg, ex, force and name in names,
                               reporter, failed_units)
            summaries.append(summary)
            failed_units |= set(summary.failed)
            if cfg.run.fail_fast and summary.failed:
                break
    finally:
        ex.close()
    return summaries


def _plan(stage: Stage, cfg: Config, object_ids: list[str]) -> dict[str, tuple[str, ...]]:
    if stage.unit == "object":
        return {oid: (oid,) for oid in object_ids}
    assert stage.plan is not None
    return {k: tuple(v) for k, v in _import(stage.plan)(cfg, object_ids).items()}


def _run_one(run: RunFolder, stage: Stage, object_ids: list[str], cfg: Config, ex: Any,
             force: bool, reporter: Reporter, failed_upstream: set[str]) -> StageSummary:
    summary = StageSummary(stage.name)
    tasks = []
    for unit, members in _plan(stage, cfg, object_ids).items():
        blocked = [m for m in members if m in failed_upstream]
        if blocked:
            summary.failed[unit] = f"skipped: upstream failure of {', '.join(blocked)}"
            continue
        inputs, missing = {}, []
        for kind in stage.reads_of(cfg):
            # a scene stage reads its members' object files and its own scene files
            owners = members if stage.unit == "scene" and file_kind(kind).unit == "object" else (unit,)
            for m in owners:
                rel = run.rel_path(m, kind)
                sha = run.verified_sha(rel)
                if sha is None:
                    missing.append(rel)
                else:
                    inputs[rel] = sha
        if missing:
            summary.failed[unit] = ("input missing or changed since it was recorded: "
                                    + ", ".join(missing))
            continue
        members_t = members if stage.unit == "scene" else ()
        chash = config_hash(cfg, stage, members_t)
        rel = run.rel_path(unit, stage.kind)
        if not force and run.is_fresh(rel, chash, inputs):
            summary.skipped.append(unit)
            continue
        tasks.append(Task(str(run.root), stage, unit, cfg, chash, inputs, members_t, ex.name))
    for unit, msg in summary.failed.items():
        run.record_failure(stage.name, unit, msg)
    reporter.start(stage.name, len(tasks), len(summary.skipped))
    unrecorded = {t.unit: t for t in tasks}
    before = {t.unit: _file_state(run.path(t.unit, stage.kind)) for t in tasks}
    try:
        for out in ex.map(execute, tasks, fail_fast=cfg.run.fail_fast):
            task: Task = out.item
            if out.ok:
                run.record(run.rel_path(task.unit, stage.kind), out.value)
                summary.done.append(task.unit)
            else:
                summary.failed[task.unit] = out.error or "failed"
                run.record_failure(stage.name, task.unit, summary.failed[task.unit])
                if out.detail:
                    log.debug("%s %s:\n%s", stage.name, task.unit, out.detail)
            unrecorded.pop(task.unit, None)
            reporter.advance(stage.name, task.unit, out.ok)
    except KeyboardInterrupt:
        # A unit can finish its file (renamed into place) before its result reaches this loop,
        # or, when only this process got the signal, while the pool winds down: stop every
        # worker first, then record what they finished, so the run stays valid and resumes.
        ex.close()
        for task in unrecorded.values():
            _record_finished(run, stage, task, before[task.unit])
        raise
    reporter.finish(stage.name)
    return summary


def _file_state(path: Path) -> tuple[int, int, int] | None:
    """(inode, mtime, size) of ``path``, None if missing: an atomic rename changes the inode."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def _record_finished(run: RunFolder, stage: Stage, task: Task, before: tuple[int, int, int] | None) -> None:
    """Record ``task``'s output if a worker put it in place during this run (its file changed
    since the task was planned) and it reads back whole; anything else is left as it was."""
    path = run.path(task.unit, stage.kind)
    state = _file_state(path)
    if state is None or state == before:
        return
    try:
        read_file(path, stage.kind, verify=False)  # the manifest still holds the file it replaced
    except (CograspError, OSError) as exc:
        log.warning("%s: finished as the run was interrupted but does not read back (%s); "
                    "not recorded, the next run recomputes it", path, exc)
        return
    run.record(run.rel_path(task.unit, stage.kind),
               Entry(unit=task.unit, stage=stage.name, kind=stage.kind, sha256=sha256_file(path),
                     config_hash=task.config_hash, inputs=task.inputs))
    log.info("%s: finished as the run was interrupted; recorded", path)
