"""Run folders: paths, the manifest, and the rule that decides whether a file is up to date.

A run folder is self-contained (DESIGN.md "Data"). ``manifest.json`` lists every file the
toolkit wrote with its sha256, schema, the digest of the config that made it and the sha256 of
the files it was computed from. A file is *fresh* when it exists, its sha256 matches the
manifest, its config digest matches the current config and its inputs are unchanged; only the
parent process writes the manifest, atomically, after each finished unit of work, so a killed
run leaves a valid manifest and a rerun redoes only what is missing.
"""

from __future__ import annotations

import fnmatch
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cograsp.config import Config, from_toml_text, to_toml
from cograsp.errors import DataError, SchemaError
from cograsp.schema import SCHEMA, file_kind
from cograsp.store import sha256_file

MANIFEST_VERSION = 1


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class Entry:
    """One file in the manifest."""

    unit: str  # object id or scene id
    stage: str
    kind: str
    sha256: str
    config_hash: str
    inputs: dict[str, str] = field(default_factory=dict)  # relative path -> sha256
    schema: str = SCHEMA
    created: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"unit": self.unit, "stage": self.stage, "kind": self.kind, "sha256": self.sha256,
                "config_hash": self.config_hash, "inputs": self.inputs, "schema": self.schema,
                "created": self.created}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Entry:
        return cls(**{k: d[k] for k in ("unit", "stage", "kind", "sha256", "config_hash", "inputs",
                                         "schema", "created")})


def check_recorded(path: Path) -> None:
    """Refuse a run file (RUN/objects/... or RUN/scenes/...) that RUN/manifest.json records
    with another sha256: changed or corrupted after its stage wrote it (bytes flipped in place
    can leave an HDF5 file that still opens, with garbage in it). Files outside a run, under a
    manifest.json that is not a run's (or is unreadable: inspect and the stages report that),
    or that the manifest does not list, pass. Raises SchemaError naming the file, the manifest
    and the stage that made it."""
    path = Path(path).absolute()
    folder = next((d for d in path.parents if d.name in ("objects", "scenes")
                   and (d.parent / "manifest.json").is_file()), None)
    if folder is None:
        return
    run = RunFolder(folder.parent)
    rel = path.relative_to(run.root).as_posix()
    try:
        entry = run.files.get(rel)
    except DataError:
        return
    if entry is not None and run.verified_sha(rel) is None:
        raise SchemaError(
            f"{path}: changed or corrupt since stage {entry.stage} wrote it (its sha256 differs "
            f"from the one in {run.manifest_path}); rerun the stage, e.g. `cograsp pipeline --out "
            f"{run.root}` or the stage's own command, and it is recomputed")


class RunFolder:
    """A run folder on disk. ``root`` need not exist yet."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.manifest_path = self.root / "manifest.json"
        self.config_path = self.root / "config.toml"
        self._files: dict[str, Entry] | None = None
        self._failures: dict[str, dict[str, str]] = {}

    @classmethod
    def existing(cls, root: Path, make: str = "") -> RunFolder:
        """The run folder at ``root`` for a command that only reads it: DataError when there
        is no folder there, or one that no stage has written to (no manifest.json, no objects/);
        ``make``: the command that would fill it (default: a render)."""
        folder = cls(root)
        if not folder.root.is_dir():
            raise DataError(f"{folder.root}: no such run folder")
        if not folder.manifest_path.is_file() and not (folder.root / "objects").is_dir():
            make = make or f"cograsp render --run {folder.root}"
            raise DataError(f"{folder.root}: not a run folder (no manifest.json): make one with "
                            f"`cograsp pipeline --out {folder.root}` or a stage command such as `{make}`")
        return folder

    # -- paths ---------------------------------------------------------------------------
    def object_dir(self, object_id: str) -> Path:
        return self.root / "objects" / object_id

    def rel_path(self, unit: str, kind: str) -> str:
        fk = file_kind(kind)
        folder = "scenes" if fk.unit == "scene" else "objects"
        return f"{folder}/{unit}/{fk.filename}"

    def path(self, unit: str, kind: str) -> Path:
        return self.root / self.rel_path(unit, kind)

    @property
    def reports(self) -> Path:
        return self.root / "reports"

    def create(self) -> None:
        """Make the folder (and its parents) if missing."""
        self._check_not_a_file()
        self.root.mkdir(parents=True, exist_ok=True)

    def _check_not_a_file(self) -> None:
        if self.root.exists() and not self.root.is_dir():
            raise DataError(f"{self.root}: is a file, not a run folder; pass --run a folder "
                            "(created if missing)")

    # -- config --------------------------------------------------------------------------
    def load_config(self) -> Config | None:
        self._check_not_a_file()
        if not self.config_path.is_file():
            return None
        return from_toml_text(self.config_path.read_text(), str(self.config_path))

    def save_config(self, cfg: Config) -> None:
        text = to_toml(cfg)
        if not self.config_path.is_file() or self.config_path.read_text() != text:
            atomic_write_text(self.config_path, text)

    # -- manifest ------------------------------------------------------------------------
    @property
    def files(self) -> dict[str, Entry]:
        if self._files is None:
            self._load_manifest()
        assert self._files is not None
        return self._files

    @property
    def failures(self) -> dict[str, dict[str, str]]:
        if self._files is None:
            self._load_manifest()
        return self._failures

    def _load_manifest(self) -> None:
        self._files, self._failures = {}, {}
        if not self.manifest_path.is_file():
            return
        try:
            data = json.loads(self.manifest_path.read_text())
            if data.get("version") != MANIFEST_VERSION:
                raise DataError(f"{self.manifest_path}: manifest version {data.get('version')!r}, "
                                f"expected {MANIFEST_VERSION}")
            self._files = {p: Entry.from_json(e) for p, e in data["files"].items()}
            self._failures = {s: dict(f) for s, f in data.get("failures", {}).items()}
        except (ValueError, KeyError, TypeError) as exc:
            raise DataError(f"{self.manifest_path}: unreadable manifest ({exc}); "
                            "move it aside and rerun with --force to rebuild the run") from None

    def _save_manifest(self) -> None:
        data = {"version": MANIFEST_VERSION, "schema": SCHEMA,
                "files": {p: e.to_json() for p, e in sorted(self.files.items())},
                "failures": {s: f for s, f in sorted(self._failures.items()) if f}}
        atomic_write_text(self.manifest_path, json.dumps(data, indent=1, sort_keys=True) + "\n")

    def record(self, rel: str, entry: Entry) -> None:
        """Add or replace one file's entry and clear a recorded failure of the same unit."""
        entry.created = entry.created or time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self.files[rel] = entry
        self._failures.get(entry.stage, {}).pop(entry.unit, None)
        self._save_manifest()

    def record_failure(self, stage: str, unit: str, message: str) -> None:
        self.failures.setdefault(stage, {})[unit] = message
        self._save_manifest()

    def forget(self, rel: str) -> None:
        if self.files.pop(rel, None) is not None:
            self._save_manifest()

    # -- freshness -----------------------------------------------------------------------
    def verified_sha(self, rel: str) -> str | None:
        """The file's sha256 if it exists and matches the manifest, else None."""
        entry = self.files.get(rel)
        path = self.root / rel
        if entry is None or not path.is_file():
            return None
        return entry.sha256 if sha256_file(path) == entry.sha256 else None

    def is_fresh(self, rel: str, config_hash: str, inputs: dict[str, str]) -> bool:
        entry = self.files.get(rel)
        if entry is None or entry.config_hash != config_hash or entry.inputs != inputs:
            return False
        return self.verified_sha(rel) is not None

    def remove_stale_temporaries(self) -> list[Path]:
        """Delete ``*.tmp-<pid>`` files left by processes that no longer run (a killed run);
        a temporary of a live process (another run writing now) is left alone."""
        removed = []
        if not self.root.is_dir():
            return removed
        for path in self.root.rglob("*.tmp-*"):
            pid = path.name.rsplit(".tmp-", 1)[-1]
            if not pid.isdigit() or _pid_alive(int(pid)):
                continue
            path.unlink(missing_ok=True)
            removed.append(path)
        return removed

    def select_units(self, kind: str, selector: str | None) -> list[str]:
        """Units with a ``kind`` file matching a comma-separated list of ids or globs (all when
        ``selector`` is None); an error names what the run has when nothing matches."""
        have = self.units(kind)
        if not have:
            raise DataError(f"{self.root}: no {kind} files yet; run the stage that writes them first")
        if selector is None:
            return have
        terms = [t.strip() for t in selector.split(",") if t.strip()]
        chosen = sorted({u for t in terms for u in have if fnmatch.fnmatch(u, t)})
        if not chosen:
            raise DataError(f"{self.root}: selector {selector!r} matches none of the run's {kind} "
                            f"files ({', '.join(have[:5])}{' ...' if len(have) > 5 else ''})")
        return chosen

    def units(self, kind: str) -> list[str]:
        """Units (object or scene ids) that have a file of ``kind`` in the manifest."""
        return sorted(e.unit for e in self.files.values() if e.kind == kind)
