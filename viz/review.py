"""The annotator review loop: verdicts on computed co-grasp labels, kept in ``reviews.sqlite``.

**Store.** ``<run>/reviews.sqlite`` (never the label files) holds one row per verdict:
annotator, time (UTC, ISO 8601), the run-relative pair key ``(object_id, robot_index,
hand_index)``, the label judged (the computed label ``c`` shown at the time), the verdict
(``accept``: ``c`` is right; ``reject``: it is wrong) and an optional note. The database is in
WAL journal mode with ``synchronous=FULL`` and a busy timeout, and every verdict is its own
committed transaction, so a loop killed at any moment loses nothing already answered and two
annotators (two processes, two connections) can write at once. Rows are only appended: judging
a pair again (after ``b`` back) adds a row, and an annotator's *latest* row for a pair counts.

**Order and resume.** Pairs come in a fixed order: selected objects by id, then the rows of
each ``labels.h5``. A session starts at the first pair (in that order) that the annotator has
not judged, so a restarted loop resumes where that annotator stopped; skipped pairs (``s``)
are not verdicts and come back on the next start.

**Keys.** ``a`` accept, ``r`` reject, ``s`` skip, ``b`` back, ``n`` note (attached to the next
verdict of this pair), ``q`` quit (end of input and Ctrl-C/Ctrl-D quit too). The key source is
any iterable of strings, so tests script it; :class:`TerminalKeys` reads single keys from stdin.

**Reviewed labels** for the trainer (:func:`reviewed_labels`, registered with
:func:`cograsp.labelers.reader.register_review_reader` by :func:`install_review_reader`):

* ``reviewed``: the most recent verdict of any annotator (by time, then row id).
* ``majority``: each annotator's latest verdict is one vote for a label; the label with more
  votes wins. **Tie rule:** an equal number of votes (e.g. one accept, one reject) is no
  decision: the pair keeps its computed label and is not marked reviewed.

A verdict's label is ``c`` if accepted and ``1 - c`` if rejected, with ``c`` the label judged
(not today's label), so a relabelled run does not silently flip old verdicts; ``review stats``
counts such *stale* verdicts.
"""

from __future__ import annotations

import codecs
import logging
import os
import sqlite3
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from cograsp.errors import ConfigError, DataError, SchemaError
from cograsp.labelers.reader import (
    REVIEWS_FILE,
    register_review_reader,
    run_label_units,
    select_objects,
)
from cograsp.run import RunFolder
from cograsp.store import read_file

log = logging.getLogger(__name__)

SCHEMA_VERSION = "1"  # of reviews.sqlite (meta table, key "schema_version")
BUSY_TIMEOUT_S = 30.0  # how long a writer waits for another annotator's transaction
VERDICTS = ("accept", "reject")
KEYS = {"a": "accept", "r": "reject", "s": "skip", "b": "back", "n": "note", "q": "quit"}
QUIT_KEYS = ("\x03", "\x04")  # Ctrl-C, Ctrl-D in cbreak mode
REVIEW_TIMELINE = "review"  # one step per pair shown in a review session (always increasing)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS verdicts (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    annotator TEXT NOT NULL CHECK (length(annotator) > 0),
    time TEXT NOT NULL,
    object_id TEXT NOT NULL,
    robot_index INTEGER NOT NULL CHECK (robot_index >= 0),
    hand_index INTEGER NOT NULL CHECK (hand_index >= 0),
    label_judged INTEGER NOT NULL CHECK (label_judged IN (0, 1)),
    verdict TEXT NOT NULL CHECK (verdict IN ('accept', 'reject')),
    note TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS verdicts_by_pair ON verdicts (object_id, robot_index, hand_index);
CREATE INDEX IF NOT EXISTS verdicts_by_annotator ON verdicts (annotator, id);
"""


# ---------------------------------------------------------------------------------------------
# Records
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, order=True)
class PairKey:
    """A pair, relative to its run: rows of robot.h5 and hands.h5 of one object."""

    object_id: str
    robot_index: int
    hand_index: int


@dataclass(frozen=True)
class Verdict:
    """One row of reviews.sqlite. label_judged : the computed label the annotator saw."""

    id: int
    annotator: str
    time: str
    object_id: str
    robot_index: int
    hand_index: int
    label_judged: bool
    verdict: str
    note: str = ""

    @property
    def key(self) -> PairKey:
        return PairKey(self.object_id, self.robot_index, self.hand_index)

    @property
    def reviewed_label(self) -> bool:
        """The label this verdict stands for: c if accepted, 1 - c if rejected."""
        return self.label_judged if self.verdict == "accept" else not self.label_judged


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
def _switch_to_wal(conn: sqlite3.Connection, timeout_s: float) -> str:
    """``PRAGMA journal_mode = WAL``, retried while another annotator's connection holds the
    file: the switch needs the file to itself, and SQLite answers "database is locked" at
    once there instead of waiting out the busy timeout (two annotators opening a new database
    together met it on a loaded machine). Returns the journal mode the file is in."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02)


class ReviewStore:
    """``reviews.sqlite``: one connection, WAL, one committed transaction per verdict.

    Raises
    ------
    SchemaError
        A database of another schema version, or a file that is not SQLite.
    """

    def __init__(self, path: Path, *, timeout_s: float = BUSY_TIMEOUT_S):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None: no implicit transactions; each write is BEGIN IMMEDIATE ...
        # COMMIT, so it takes the write lock up front and waits (busy timeout) for another
        # annotator's commit instead of failing halfway.
        self.conn = sqlite3.connect(self.path, timeout=timeout_s, isolation_level=None)
        try:
            self.conn.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
            mode = _switch_to_wal(self.conn, timeout_s)
            if str(mode).lower() != "wal":
                raise SchemaError(f"{self.path}: cannot switch to WAL journal mode (got {mode})")
            self.conn.execute("PRAGMA synchronous = FULL")
            self.conn.execute("BEGIN IMMEDIATE")  # two annotators may create it at once
            for statement in filter(str.strip, _SCHEMA.split(";")):
                self.conn.execute(statement)
            self.conn.execute(
                "INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (SCHEMA_VERSION,)
            )
            self.conn.execute("COMMIT")
            (version,) = self.conn.execute(
                "SELECT value FROM meta WHERE key = 'schema_version'"
            ).fetchone()
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise SchemaError(f"{self.path}: not a usable reviews database ({exc})") from None
        if version != SCHEMA_VERSION:
            self.conn.close()
            raise SchemaError(
                f"{self.path}: reviews schema {version}, this toolkit reads {SCHEMA_VERSION}"
            )

    def __enter__(self) -> ReviewStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.conn.close()

    def record(
        self,
        annotator: str,
        key: PairKey,
        label_judged: bool,
        verdict: str,
        note: str = "",
        *,
        when: str | None = None,
    ) -> Verdict:
        """Append one verdict and commit it before returning."""
        if verdict not in VERDICTS:
            raise ConfigError(f"verdict must be one of {VERDICTS}, got {verdict!r}")
        if not annotator.strip():
            raise ConfigError("the annotator name is empty")
        stamp = when or datetime.now(UTC).isoformat(timespec="milliseconds")
        row = (
            annotator,
            stamp,
            key.object_id,
            int(key.robot_index),
            int(key.hand_index),
            int(bool(label_judged)),
            verdict,
            note,
        )
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(
                "INSERT INTO verdicts (annotator, time, object_id, robot_index, hand_index, "
                "label_judged, verdict, note) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                row,
            )
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return Verdict(
            int(cur.lastrowid),
            annotator,
            stamp,
            key.object_id,
            int(key.robot_index),
            int(key.hand_index),
            bool(label_judged),
            verdict,
            note,
        )

    def verdicts(self, annotator: str | None = None) -> list[Verdict]:
        """Every verdict (of one annotator), oldest first."""
        return _select_verdicts(self.conn, annotator)

    def latest(self, annotator: str | None = None) -> dict[tuple[str, PairKey], Verdict]:
        """(annotator, pair) -> that annotator's latest verdict on the pair."""
        return latest_verdicts(self.verdicts(annotator))


def _select_verdicts(conn: sqlite3.Connection, annotator: str | None) -> list[Verdict]:
    sql = (
        "SELECT id, annotator, time, object_id, robot_index, hand_index, label_judged, "
        "verdict, note FROM verdicts"
    )
    args: tuple[Any, ...] = ()
    if annotator is not None:
        sql, args = sql + " WHERE annotator = ?", (annotator,)
    rows = conn.execute(sql + " ORDER BY id", args).fetchall()
    return [Verdict(r[0], r[1], r[2], r[3], r[4], r[5], bool(r[6]), r[7], r[8]) for r in rows]


def latest_verdicts(verdicts: Iterable[Verdict]) -> dict[tuple[str, PairKey], Verdict]:
    """(annotator, pair) -> the annotator's latest verdict, from verdicts oldest first."""
    out: dict[tuple[str, PairKey], Verdict] = {}
    for v in verdicts:  # later rows replace earlier ones
        out[(v.annotator, v.key)] = v
    return out


def read_verdicts(path: Path, *, timeout_s: float = BUSY_TIMEOUT_S) -> list[Verdict]:
    """Every verdict in a reviews database, oldest first, without writing to it (readers such
    as the trainer and ``view`` never create or change the file). A database without the
    verdicts table (e.g. an empty file) holds no verdicts.

    Raises
    ------
    SchemaError
        Another schema version, or a file that is not SQLite.
    """
    conn = sqlite3.connect(Path(path), timeout=timeout_s)
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "verdicts" not in tables:
            return []
        if "meta" in tables:
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is not None and row[0] != SCHEMA_VERSION:
                raise SchemaError(
                    f"{path}: reviews schema {row[0]}, this toolkit reads {SCHEMA_VERSION}"
                )
        return _select_verdicts(conn, None)
    except sqlite3.DatabaseError as exc:
        raise SchemaError(f"{path}: not a usable reviews database ({exc})") from None
    finally:
        conn.close()


# ---------------------------------------------------------------------------------------------
# The order of pairs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReviewItem:
    """One pair in review order. row : row of labels.h5; label : its computed label now."""

    key: PairKey
    row: int
    label: bool


def _category(run: Path, object_id: str) -> str:
    path = RunFolder(run).path(object_id, "object")
    return str(read_file(path, "object")[1].get("category", "")) if path.is_file() else ""


def review_items(
    run: Path, objects: Sequence[str] | None = None, pairs: str | Sequence[int] = "all"
) -> list[ReviewItem]:
    """Every pair to review, in the fixed order: labelled objects by id (those the selectors
    name), then rows of each labels.h5 (filtered by ``pairs``, see
    :func:`cograsp.viz.view.pair_rows`)."""
    from cograsp.errors import SelectorError
    from cograsp.viz.view import pair_rows

    run = Path(run)
    ids = run_label_units(run)
    if not ids:
        raise DataError(f"{run}: no labels.h5 in the run (run `cograsp label` first)")
    chosen = select_objects(ids, objects, lambda o: _category(run, o))
    if objects is not None:
        missing = [t for t in objects if not select_objects(ids, [t], lambda o: _category(run, o))]
        if missing:
            raise SelectorError(
                f"{run}: selector(s) {', '.join(map(repr, missing))} match no labelled object"
            )
    out: list[ReviewItem] = []
    folder = RunFolder(run)
    for oid in chosen:
        table, _ = read_file(folder.path(oid, "labels"), "labels")
        for row in pair_rows(table, pairs):
            out.append(
                ReviewItem(
                    PairKey(oid, int(table["robot_index"][row]), int(table["hand_index"][row])),
                    int(row),
                    bool(table["label"][row]),
                )
            )
    return out


# ---------------------------------------------------------------------------------------------
# Input
# ---------------------------------------------------------------------------------------------
class TerminalKeys:
    """Single keys from a file descriptor (stdin by default).

    On a terminal it switches to cbreak mode (one key at a time, no echo) while iterating and
    restores the terminal on exit; from a pipe it reads one character at a time, so a script
    (or a test) can type keys and notes (a note is the text up to the end of its line).
    """

    def __init__(self, fd: int | None = None):
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.is_tty = os.isatty(self.fd)
        self._decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        self._saved: Any = None

    def __enter__(self) -> TerminalKeys:
        if self.is_tty:
            import termios
            import tty

            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        return self

    def __exit__(self, *exc: object) -> None:
        self._restore()

    def _restore(self) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def _char(self) -> str | None:
        while True:
            b = os.read(self.fd, 1)
            if not b:
                return None
            c = self._decoder.decode(b)
            if c:
                return c

    def __iter__(self) -> Iterator[str]:
        while (c := self._char()) is not None:
            if c in "\r\n":  # Enter alone is no key
                continue
            yield c

    def read_line(self) -> str:
        """A line of text (a note): cooked terminal mode while it is typed."""
        was_cbreak = self._saved is not None
        self._restore()
        try:
            chars = []
            while (c := self._char()) is not None and c != "\n":
                chars.append(c)
            return "".join(chars).strip()
        finally:
            if was_cbreak:
                self.__enter__()


# ---------------------------------------------------------------------------------------------
# The viewer side of a session
# ---------------------------------------------------------------------------------------------
class _PairViewer:
    """Shows the current pair through a ``--rerun`` sink (nothing when the option is None)."""

    def __init__(self, run: Path, option: str | None):
        from cograsp.viz.sink import OFF

        self.run = run
        self.option = None if option is None or option.strip().lower() in OFF else option
        self.rec: Any = None
        self.spec: Any = None
        self.counter = 0
        self.scene: Any = None
        self.gripper: Any = None  # of the current scene

    def show(self, position: int, item: ReviewItem, verdicts: Sequence[Verdict]) -> None:
        if self.option is None:
            return
        from cograsp.viz import rerun_log as rl
        from cograsp.viz.view import ObjectScene, default_blueprint, log_scene

        if self.rec is None:
            from cograsp.viz.sink import open_recording, parse_sink

            self.spec = parse_sink(self.option)
            try:
                self.rec = open_recording(
                    self.spec,
                    blueprint=default_blueprint(timeline=REVIEW_TIMELINE, play_state="following"),
                )
            except DataError as exc:  # no viewer here (no display, say): the review goes on
                log.warning("review: no viewer (%s); judging from the text alone", exc)
                self.option = None
                return
            rl.log_world(self.rec)
        # The review timeline always moves forward, so a live viewer that follows the newest
        # data shows the current pair even after "back"; the pair timeline is its position.
        self.rec.set_time(REVIEW_TIMELINE, sequence=self.counter)
        self.rec.set_time(rl.TIMELINE_PAIR, sequence=position)
        self.counter += 1
        if self.scene is None or self.scene.object_id != item.key.object_id:
            self.scene = ObjectScene.load(self.run, item.key.object_id)
            gripper = None
            if self.scene.robot is not None:
                from cograsp.datagen.gripper import load_gripper

                gripper = load_gripper(self.scene.gripper_id)  # cached per process
            self.gripper = gripper
            log_scene(self.rec, self.scene, gripper)
            rl.log_labels(self.rec, self.scene.labels[0])
        rl.log_pair(self.rec, self.scene.pair(item.row, verdicts=verdicts), self.gripper)

    def close(self) -> None:
        if self.rec is not None:
            from cograsp.viz.sink import close_recording

            close_recording(self.rec, self.spec)
            self.rec = None


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
@dataclass
class ReviewSession:
    """What one run of :func:`review_loop` did."""

    annotator: str
    total: int  # pairs in the order
    start: int  # position the session started at (first pair the annotator had not judged)
    judged: int = 0  # verdicts recorded in this session
    skipped: int = 0
    remaining: int = 0  # pairs the annotator has still not judged
    quit: bool = False
    verdicts: list[Verdict] = field(default_factory=list)


def _describe(position: int, total: int, item: ReviewItem, mine: Verdict | None, note: str) -> str:
    done = f"your verdict: {mine.verdict}" if mine else "not judged yet"
    extra = f"  note: {note!r}" if note else ""
    return (
        f"[{position + 1}/{total}] {item.key.object_id}  robot {item.key.robot_index}  "
        f"hand {item.key.hand_index}  computed label c = {int(item.label)}  ({done}){extra}\n"
        "  a accept  r reject  s skip  b back  n note  q quit"
    )


def review_loop(
    run: Path,
    annotator: str,
    keys: Iterable[str],
    *,
    objects: Sequence[str] | None = None,
    pairs: str | Sequence[int] = "all",
    sink: str | None = None,
    show: Callable[[str], None] | None = None,
    read_note: Callable[[], str] | None = None,
    timeout_s: float = BUSY_TIMEOUT_S,
) -> ReviewSession:
    """Review the run's pairs as ``annotator``, one key at a time.

    keys : the key source (see the module docstring); after ``n`` the note is ``read_note()``
        or, without it, the next item of ``keys``
    sink : ``--rerun`` option for the viewer (None: no viewer)
    show : called with the text of each pair and message (the CLI prints it)

    Every verdict is committed to ``<run>/reviews.sqlite`` before the next key is read.
    """
    run = Path(run)
    items = review_items(run, objects, pairs)
    if not items:
        raise DataError(f"{run}: no pairs to review with pairs={pairs!r}")
    say = show or (lambda _text: None)
    viewer = _PairViewer(run, sink)
    store = ReviewStore(run / REVIEWS_FILE, timeout_s=timeout_s)
    try:
        everyone = store.latest()
        mine = {k: v for (a, k), v in everyone.items() if a == annotator}
        by_pair: dict[PairKey, list[Verdict]] = {}
        for (_a, k), v in sorted(everyone.items(), key=lambda kv: kv[1].id):
            by_pair.setdefault(k, []).append(v)

        def next_unjudged(after: int) -> int | None:
            for i in list(range(after + 1, len(items))) + list(range(0, after + 1)):
                if items[i].key not in mine:
                    return i
            return None

        first = next_unjudged(-1)
        session = ReviewSession(annotator, len(items), len(items) if first is None else first)
        if first is None:
            say(f"{annotator} has judged all {len(items)} pairs; nothing to do")
            return session
        if first > 0:
            say(f"resuming {annotator} at pair {first + 1} of {len(items)}")
        pos: int | None = first
        note = ""
        it = iter(keys)
        while pos is not None and 0 <= pos < len(items):
            item = items[pos]
            viewer.show(pos, item, by_pair.get(item.key, []))
            say(_describe(pos, len(items), item, mine.get(item.key), note))
            key = next(it, None)
            if key is None or key in QUIT_KEYS or key.lower() == "q":
                session.quit = True
                break
            action = KEYS.get(key.lower())
            if action in VERDICTS:
                v = store.record(annotator, item.key, item.label, action, note)
                mine[item.key] = v
                by_pair.setdefault(item.key, []).append(v)
                session.verdicts.append(v)
                session.judged += 1
                note = ""
                pos = next_unjudged(pos)
            elif action == "skip":
                session.skipped += 1
                note = ""
                pos += 1
            elif action == "back":
                note = ""
                pos = max(pos - 1, 0)
            elif action == "note":
                note = read_note() if read_note is not None else next(it, "")
            else:
                say(f"unknown key {key!r}")
        session.remaining = sum(1 for i in items if i.key not in mine)
        if session.remaining == 0:
            say(f"{annotator} has judged all {len(items)} pairs")
        return session
    finally:
        store.close()
        viewer.close()


# ---------------------------------------------------------------------------------------------
# Agreement
# ---------------------------------------------------------------------------------------------
def cohen_kappa(a: Sequence[Any] | np.ndarray, b: Sequence[Any] | np.ndarray) -> float:
    """Cohen's kappa of two raters' labels on the same items.

    ``kappa = (p_o - p_e) / (1 - p_e)`` with ``p_o`` the observed agreement and ``p_e`` the
    agreement expected by chance from each rater's label frequencies. NaN when it is undefined:
    no items, or ``p_e = 1`` (both raters gave every item the same single label).
    """
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.ndim != 1:
        raise ConfigError(f"kappa needs two equal-length label lists, got {a.shape} and {b.shape}")
    if a.size == 0:
        return float("nan")
    p_o = float(np.mean(a == b))
    cats = np.union1d(a, b)
    p_e = float(sum(np.mean(a == c) * np.mean(b == c) for c in cats))
    if p_e >= 1.0 - 1e-12:
        return float("nan")
    return (p_o - p_e) / (1.0 - p_e)


@dataclass(frozen=True)
class Agreement:
    """Computed vs reviewed labels over one group (an object or an annotator).

    n : verdicts (latest per annotator and pair); accepted : of those, accepts
    agreement : accepted / n; kappa : Cohen's kappa of label judged vs reviewed label
    stale : verdicts whose judged label differs from today's computed label
    """

    group: str
    n: int
    accepted: int
    agreement: float
    kappa: float
    stale: int


@dataclass(frozen=True)
class PairAgreement:
    """Two annotators on the pairs both judged (latest verdicts)."""

    first: str
    second: str
    overlap: int
    agreement: float
    kappa: float


@dataclass(frozen=True)
class ReviewStats:
    rows: int  # rows in reviews.sqlite (every verdict, including re-judged ones)
    per_object: list[Agreement]
    per_annotator: list[Agreement]
    between: list[PairAgreement]
    overall: Agreement


def _current_labels(run: Path, object_ids: Iterable[str]) -> dict[PairKey, bool]:
    out: dict[PairKey, bool] = {}
    folder = RunFolder(run)
    for oid in sorted(set(object_ids)):
        path = folder.path(oid, "labels")
        if not path.is_file():
            continue
        t, _ = read_file(path, "labels")
        for j, k, c in zip(t["robot_index"], t["hand_index"], t["label"], strict=True):
            out[PairKey(oid, int(j), int(k))] = bool(c)
    return out


def _agreement(group: str, vs: Sequence[Verdict], current: Mapping[PairKey, bool]) -> Agreement:
    judged = np.array([v.label_judged for v in vs], bool)
    reviewed = np.array([v.reviewed_label for v in vs], bool)
    accepted = sum(v.verdict == "accept" for v in vs)
    stale = sum(1 for v in vs if v.key in current and current[v.key] != v.label_judged)
    return Agreement(
        group,
        len(vs),
        accepted,
        accepted / len(vs) if vs else float("nan"),
        cohen_kappa(judged, reviewed),
        stale,
    )


def review_stats(run: Path) -> ReviewStats:
    """Agreement between computed and reviewed labels per object, per annotator and overall,
    and between annotators where they overlap (Cohen's kappa), from ``<run>/reviews.sqlite``.

    Raises
    ------
    DataError
        When the run has no reviews.sqlite.
    """
    path = Path(run) / REVIEWS_FILE
    if not path.is_file():
        raise DataError(f"{run}: no {REVIEWS_FILE} yet (start with `cograsp review start`)")
    every = read_verdicts(path)
    rows, latest = len(every), latest_verdicts(every)
    vs = sorted(latest.values(), key=lambda v: v.id)
    current = _current_labels(Path(run), (v.object_id for v in vs))
    objects = sorted({v.object_id for v in vs})
    annotators = sorted({v.annotator for v in vs})
    per_object = [_agreement(o, [v for v in vs if v.object_id == o], current) for o in objects]
    per_annotator = [
        _agreement(a, [v for v in vs if v.annotator == a], current) for a in annotators
    ]
    between = []
    for i, a in enumerate(annotators):
        for b in annotators[i + 1 :]:
            la = {k: v.reviewed_label for (x, k), v in latest.items() if x == a}
            lb = {k: v.reviewed_label for (x, k), v in latest.items() if x == b}
            both = sorted(set(la) & set(lb))
            if not both:
                continue
            xa = np.array([la[k] for k in both])
            xb = np.array([lb[k] for k in both])
            between.append(
                PairAgreement(a, b, len(both), float(np.mean(xa == xb)), cohen_kappa(xa, xb))
            )
    return ReviewStats(rows, per_object, per_annotator, between, _agreement("all", vs, current))


def format_stats(stats: ReviewStats) -> str:
    """The stats as plain-text tables (the CLI prints this)."""

    def num(x: float, fmt: str = ".3f") -> str:
        return "n/a" if not np.isfinite(x) else format(x, fmt)

    def table(title: str, rows: Sequence[Agreement]) -> list[str]:
        width = max([len(title)] + [len(r.group) for r in rows])
        out = [f"{title:<{width}}  verdicts  accepted  agreement  kappa   stale"]
        for r in rows:
            out.append(
                f"{r.group:<{width}}  {r.n:8d}  {r.accepted:8d}  {num(r.agreement):>9}  "
                f"{num(r.kappa):>6}  {r.stale:5d}"
            )
        return out

    lines = [
        f"{stats.rows} verdict rows; computed vs reviewed labels (latest verdict per "
        "annotator and pair):",
        "",
    ]
    lines += table("object", stats.per_object + [stats.overall]) + [""]
    lines += table("annotator", stats.per_annotator) + [""]
    if stats.between:
        lines.append("between annotators (pairs both judged): overlap  agreement  kappa")
        for p in stats.between:
            lines.append(
                f"  {p.first} / {p.second}: {p.overlap:6d}  {num(p.agreement):>9}  "
                f"{num(p.kappa):>6}"
            )
    else:
        lines.append("between annotators: no pair judged by two annotators")
    lines.append("kappa n/a: undefined (a single label on both sides)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Reviewed labels for the trainer
# ---------------------------------------------------------------------------------------------
def reviewed_labels(
    run_root: Path,
    object_ids: np.ndarray,
    robot_index: np.ndarray,
    hand_index: np.ndarray,
    mode: str,
) -> np.ndarray:
    """(R,) float32 reviewed label per pair, NaN where there is none (see the module
    docstring: ``reviewed`` = the latest verdict of anyone; ``majority`` = one vote per
    annotator, ties give NaN so the computed label stays)."""
    if mode not in ("reviewed", "majority"):
        raise ConfigError(f"review mode must be reviewed or majority, got {mode!r}")
    out = np.full(len(object_ids), np.nan, np.float32)
    path = Path(run_root) / REVIEWS_FILE
    if not path.is_file():
        return out
    latest = latest_verdicts(read_verdicts(path))
    decided: dict[PairKey, float] = {}
    if mode == "reviewed":
        newest: dict[PairKey, Verdict] = {}
        for v in latest.values():
            best = newest.get(v.key)
            if best is None or (v.time, v.id) > (best.time, best.id):
                newest[v.key] = v
        decided = {k: float(v.reviewed_label) for k, v in newest.items()}
    else:
        votes: dict[PairKey, list[int]] = {}
        for v in latest.values():
            votes.setdefault(v.key, [0, 0])[int(v.reviewed_label)] += 1
        decided = {k: float(c[1] > c[0]) for k, c in votes.items() if c[0] != c[1]}
    for i, (o, j, k) in enumerate(zip(object_ids, robot_index, hand_index, strict=True)):
        value = decided.get(PairKey(str(o), int(j), int(k)))
        if value is not None:
            out[i] = value
    return out


def install_review_reader() -> None:
    """Make ``labels="reviewed" | "majority"`` of :mod:`cograsp.labelers.reader` read
    ``reviews.sqlite`` through :func:`reviewed_labels`. Importing this module does not do it
    (tests of the reader check the state without one); the trainer's entry point calls it."""
    register_review_reader(reviewed_labels)
