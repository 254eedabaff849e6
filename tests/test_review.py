"""The annotator review loop: reviews.sqlite, scripted keys, kills, resume, two annotators at
once, agreement statistics (Cohen's kappa against hand-computed values) and the reviewed-label
reader of the trainer.

Runs are synthetic but schema-valid (robot.h5, hands.h5, labels.h5 written with
``cograsp.store.write_file`` and recorded in the manifest, as tests/test_reader.py does).
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cograsp.errors import ConfigError, DataError, SchemaError
from cograsp.labelers import reader as reader_mod
from cograsp.labelers.reader import PairIndex, resolve_labels
from cograsp.run import RunFolder
from cograsp.store import sha256_file
from cograsp.viz.cli import app
from cograsp.viz.review import (
    REVIEWS_FILE,
    PairKey,
    ReviewStore,
    TerminalKeys,
    cohen_kappa,
    format_stats,
    install_review_reader,
    read_verdicts,
    review_items,
    review_loop,
    review_stats,
    reviewed_labels,
)

OBJECTS = {"builtin/box-0": (3, 2), "builtin/mug-0": (4, 3)}  # (robot grasps m, hands n)
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# A synthetic labelled run: the reader tests' writer of robot.h5, hands.h5 and labels.h5
# ---------------------------------------------------------------------------------------------
from test_reader import write_synthetic_grasps as write_pairs  # noqa: E402


def make_run(root: Path) -> Path:
    run = RunFolder(root)
    for i, (oid, (m, n)) in enumerate(sorted(OBJECTS.items())):
        write_pairs(run, oid, m, n, seed=20 + i)
    return root


N_PAIRS = sum(m * n for m, n in OBJECTS.values())  # 6 + 12


@pytest.fixture
def run(tmp_path) -> Path:
    return make_run(tmp_path / "run")


def rows(run: Path) -> list[tuple]:
    """(annotator, object_id, robot_index, hand_index, label_judged, verdict, note) by id."""
    with sqlite3.connect(run / REVIEWS_FILE) as conn:
        out = conn.execute(
            "SELECT annotator, object_id, robot_index, hand_index, label_judged, "
            "verdict, note FROM verdicts ORDER BY id"
        ).fetchall()
    conn.close()
    return out


def integrity(run: Path) -> str:
    conn = sqlite3.connect(run / REVIEWS_FILE)
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


def count_rows(run: Path) -> int:
    if not (run / REVIEWS_FILE).is_file():
        return 0
    conn = sqlite3.connect(run / REVIEWS_FILE, timeout=30)
    try:
        return conn.execute("SELECT count(*) FROM verdicts").fetchone()[0]
    except sqlite3.OperationalError:  # the table is not created yet
        return 0
    finally:
        conn.close()


def wait_rows(run: Path, n: int, proc: subprocess.Popen, timeout_s: float = 60) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        c = count_rows(run)
        if c >= n or proc.poll() is not None:
            return c
        time.sleep(0.05)
    return count_rows(run)


def start_cli(run: Path, annotator: str) -> subprocess.Popen:
    """``review start`` as a user runs it (no viewer), keys on a pipe."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cograsp.viz.cli",
            "review",
            "start",
            "--run",
            str(run),
            "--annotator",
            annotator,
            "--rerun",
            "none",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=ROOT.parent,
    )


# ---------------------------------------------------------------------------------------------
# Cohen's kappa, against hand-computed values
# ---------------------------------------------------------------------------------------------
def test_kappa_golden_two_labels():
    # 50 items: both yes 20, a yes / b no 5, a no / b yes 10, both no 15.
    # p_o = 35/50 = 0.70; P(a yes) = 25/50, P(b yes) = 30/50;
    # p_e = 0.5 * 0.6 + 0.5 * 0.4 = 0.50; kappa = (0.70 - 0.50) / (1 - 0.50) = 0.40
    a = [1] * 20 + [1] * 5 + [0] * 10 + [0] * 15
    b = [1] * 20 + [0] * 5 + [1] * 10 + [0] * 15
    assert cohen_kappa(a, b) == pytest.approx(0.40, abs=1e-12)
    assert cohen_kappa(b, a) == pytest.approx(0.40, abs=1e-12)


def test_kappa_golden_three_labels():
    # 10 items, labels x/y/z:  a = x x x x y y y z z z,  b = x x x y y y z z z x
    # agreements at items 0,1,2,4,5,7,8,9? -> a==b at 0,1,2 (x), 4,5 (y), 7,8 (z): 7 of 10
    # P_a = (.4, .3, .3), P_b = (.4, .3, .3): p_e = .16 + .09 + .09 = .34
    # kappa = (.7 - .34) / (1 - .34) = .36 / .66 = 0.545454...
    a = list("xxxxyyyzzz")
    b = list("xxxyyyzzzx")
    assert cohen_kappa(a, b) == pytest.approx(0.36 / 0.66, abs=1e-12)


def test_kappa_edge_cases():
    assert cohen_kappa([1, 0, 1], [1, 0, 1]) == pytest.approx(1.0)
    assert cohen_kappa([1, 0], [0, 1]) == pytest.approx(-1.0)
    assert np.isnan(cohen_kappa([1, 1, 1], [1, 1, 1]))  # p_e = 1: undefined
    assert np.isnan(cohen_kappa([], []))
    with pytest.raises(ConfigError):
        cohen_kappa([1, 0], [1])


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
def test_store_is_wal_and_append_only(tmp_path):
    path = tmp_path / REVIEWS_FILE
    with ReviewStore(path) as store:
        k = PairKey("builtin/mug-0", 1, 2)
        v1 = store.record("alice", k, True, "reject", "hand in the way")
        v2 = store.record("alice", k, True, "accept")
        assert [v.id for v in store.verdicts()] == [v1.id, v2.id]
        assert store.latest()[("alice", k)] == v2
        assert v1.reviewed_label is False and v2.reviewed_label is True
        with pytest.raises(ConfigError):
            store.record("alice", k, True, "maybe")
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.execute("UPDATE meta SET value = '9' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaError, match="schema 9"):
        ReviewStore(path)
    (tmp_path / "bad.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(SchemaError):
        ReviewStore(tmp_path / "bad.sqlite")


def test_review_order_is_deterministic(run):
    items = review_items(run)
    assert len(items) == N_PAIRS
    assert [i.key.object_id for i in items] == ["builtin/box-0"] * 6 + ["builtin/mug-0"] * 12
    assert [(i.key.robot_index, i.key.hand_index) for i in items[:6]] == [
        (0, 0),
        (0, 1),
        (1, 0),
        (1, 1),
        (2, 0),
        (2, 1),
    ]
    pos = review_items(run, pairs="positive")
    assert all(i.label for i in pos) and 0 < len(pos) < N_PAIRS
    assert [i.key for i in review_items(run, objects=["builtin/mug*"])] == [
        i.key for i in items[6:]
    ]


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def test_scripted_loop_rows_back_note_and_resume(run):
    labels_sha = sha256_file(RunFolder(run).path("builtin/box-0", "labels"))
    items = review_items(run)
    shown: list[str] = []
    s = review_loop(
        run, "alice", ["a", "r", "s", "n", "looks wrong", "r", "b", "a", "q"], show=shown.append
    )
    assert (s.judged, s.skipped, s.quit, s.start) == (4, 1, True, 0)
    got = rows(run)

    def row(i: int, verdict: str, note: str = "") -> tuple:
        k = items[i].key
        return (
            "alice",
            k.object_id,
            k.robot_index,
            k.hand_index,
            int(items[i].label),
            verdict,
            note,
        )

    # a -> 0; r -> 1; s skips 2; n + r -> 3 with the note; b back to 3; a -> 3 again
    assert got == [
        row(0, "accept"),
        row(1, "reject"),
        row(3, "reject", "looks wrong"),
        row(3, "accept"),
    ]
    assert any("[4/18]" in t and "your verdict: reject" in t for t in shown)
    assert integrity(run) == "ok"
    # the label files are never touched
    assert sha256_file(RunFolder(run).path("builtin/box-0", "labels")) == labels_sha
    # restarted, alice resumes at the first pair she has not judged: the skipped one (2)
    s2 = review_loop(run, "alice", ["a", "a"], show=shown.append)
    assert s2.start == 2
    assert rows(run)[4:] == [row(2, "accept"), row(4, "accept")]
    # another annotator starts at the beginning
    assert review_loop(run, "bob", ["q"]).start == 0


def test_loop_finishes_and_reports_nothing_to_do(run):
    items = review_items(run, objects=["builtin/box-0"])
    s = review_loop(run, "carol", iter("a" * 10), objects=["builtin/box-0"])
    assert (s.judged, s.remaining, s.quit) == (len(items), 0, False)
    msgs: list[str] = []
    again = review_loop(run, "carol", ["a"], objects=["builtin/box-0"], show=msgs.append)
    assert again.judged == 0 and "judged all 6 pairs" in msgs[-1]


def test_loop_without_labels_is_an_error(tmp_path):
    (tmp_path / "empty" / "objects").mkdir(parents=True)
    with pytest.raises(DataError, match="no labels.h5"):
        review_loop(tmp_path / "empty", "alice", ["a"])


def test_terminal_keys_from_a_pipe():
    r, w = os.pipe()
    os.write(w, b"a\nnmy note\nrq")
    os.close(w)
    keys = TerminalKeys(r)
    with keys:
        it = iter(keys)
        assert next(it) == "a"
        assert next(it) == "n"
        assert keys.read_line() == "my note"
        assert list(it) == ["r", "q"]
    os.close(r)


def test_loop_shows_pairs_in_a_saved_recording(run, tmp_path):
    pytest.importorskip("rerun")
    from test_viz import read_rrd

    rrd = tmp_path / "review.rrd"
    review_loop(run, "alice", ["a", "b", "s", "q"], sink=f"save:{rrd}")
    data = read_rrd(rrd)
    texts = [r for r in data["/pairs/current"] if "TextDocument:text" in r]
    # shown: pair 0, pair 1 (after a), pair 0 (after b), pair 1 (after s); then q
    assert [r["review"] for r in texts] == [0, 1, 2, 3]
    assert [r["pair"] for r in texts] == [0, 1, 0, 1]
    assert "verdicts:" in texts[2]["TextDocument:text"][0]
    assert "alice: **accept**" in texts[2]["TextDocument:text"][0]


# ---------------------------------------------------------------------------------------------
# Kills and concurrency (real processes)
# ---------------------------------------------------------------------------------------------
def test_kill_between_verdicts_loses_nothing_and_resumes(run):
    items = review_items(run)
    proc = start_cli(run, "alice")
    try:
        proc.stdin.write(b"arar")
        proc.stdin.flush()
        assert wait_rows(run, 4, proc) == 4
        time.sleep(0.2)  # it now waits for the fifth key
        assert count_rows(run) == 4
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    assert integrity(run) == "ok"
    got = rows(run)
    assert [(r[1], r[2], r[3], r[5]) for r in got] == [
        (i.key.object_id, i.key.robot_index, i.key.hand_index, v)
        for i, v in zip(items[:4], ["accept", "reject"] * 2, strict=True)
    ]
    # restarted, it resumes at the fifth pair
    s = review_loop(run, "alice", ["a", "q"])
    assert s.start == 4 and rows(run)[-1][1:4] == (
        items[4].key.object_id,
        items[4].key.robot_index,
        items[4].key.hand_index,
    )


def test_kill_at_any_moment_keeps_a_consistent_prefix(run):
    items = review_items(run)
    proc = start_cli(run, "dave")
    try:
        proc.stdin.write(b"a" * 15)
        proc.stdin.flush()
        seen = wait_rows(run, 3, proc)
        proc.send_signal(signal.SIGKILL)  # in the middle of the stream of verdicts
        proc.wait(10)
    finally:
        proc.kill()
    assert seen >= 3
    assert integrity(run) == "ok"
    got = rows(run)
    assert 3 <= len(got) <= 15
    assert [(r[1], r[2], r[3]) for r in got] == [
        (i.key.object_id, i.key.robot_index, i.key.hand_index) for i in items[: len(got)]
    ]
    assert review_loop(run, "dave", ["q"]).start == len(got)


def test_two_annotators_at_once(run):
    keys = {"alice": b"ar" * 9, "bob": b"ra" * 9}  # 18 verdicts each, then end of input
    procs = {name: start_cli(run, name) for name in keys}
    try:
        for name, p in procs.items():
            p.stdin.write(keys[name])
            p.stdin.close()
        for p in procs.values():
            assert p.wait(60) == 0, p.stderr.read().decode()
    finally:
        for p in procs.values():
            p.kill()
    assert integrity(run) == "ok"
    got = rows(run)
    items = review_items(run)
    for name in keys:
        mine = [r for r in got if r[0] == name]
        assert [(r[1], r[2], r[3]) for r in mine] == [
            (i.key.object_id, i.key.robot_index, i.key.hand_index) for i in items
        ]
        want = ["accept", "reject"] if name == "alice" else ["reject", "accept"]
        assert [r[5] for r in mine] == want * 9
    stats = review_stats(run)
    assert stats.rows == 36 and len(stats.between) == 1
    # every pair: alice and bob disagree exactly (alternating opposite verdicts)
    assert stats.between[0].overlap == N_PAIRS and stats.between[0].agreement == 0.0


# ---------------------------------------------------------------------------------------------
# Stats and the trainer's reviewed labels
# ---------------------------------------------------------------------------------------------
def _judge(run: Path, verdicts: dict[str, list[str]]) -> list:
    """Record verdicts for the first pairs in order: annotator -> list of accept/reject."""
    items = review_items(run)
    with ReviewStore(run / REVIEWS_FILE) as store:
        for name, vs in verdicts.items():
            for item, v in zip(items, vs, strict=False):
                store.record(name, item.key, item.label, v)
    return items


def test_stats_per_object_annotator_and_between(run):
    items = _judge(
        run,
        {"alice": ["accept"] * 6 + ["reject"] * 2, "bob": ["accept", "reject", "accept", "accept"]},
    )
    st = review_stats(run)
    assert st.rows == 12
    by_ann = {a.group: a for a in st.per_annotator}
    assert (by_ann["alice"].n, by_ann["alice"].accepted) == (8, 6)
    assert by_ann["alice"].agreement == pytest.approx(0.75)
    judged = [it.label for it in items[:8]]
    reviewed = [
        c if v == "accept" else not c
        for c, v in zip(judged, ["accept"] * 6 + ["reject"] * 2, strict=True)
    ]
    assert by_ann["alice"].kappa == pytest.approx(cohen_kappa(judged, reviewed), nan_ok=True)
    by_obj = {a.group: a for a in st.per_object}
    assert by_obj["builtin/box-0"].n == 6 + 4 and by_obj["builtin/mug-0"].n == 2
    (between,) = st.between
    assert (between.first, between.second, between.overlap) == ("alice", "bob", 4)
    assert between.agreement == pytest.approx(0.75)  # they differ on the second pair only
    assert st.overall.stale == 0
    text = format_stats(st)
    assert "alice / bob" in text and "builtin/mug-0" in text


def test_review_cli_stats(run):
    runner = CliRunner()
    res = runner.invoke(app, ["review", "stats", "--run", str(run)])
    assert res.exit_code == 1 and "no reviews.sqlite" in res.output
    _judge(run, {"alice": ["accept", "reject"]})
    res = runner.invoke(app, ["review", "stats", "--run", str(run)])
    assert res.exit_code == 0, res.output
    assert "2 verdict rows" in res.output and "alice" in res.output


@pytest.fixture
def installed_reader():
    """The review reader installed for one test, the previous state restored after."""
    before = reader_mod._REVIEW_READER
    install_review_reader()
    yield
    reader_mod.register_review_reader(before)


def test_readers_never_write_the_database(tmp_path):
    empty = tmp_path / REVIEWS_FILE
    empty.write_bytes(b"")  # an empty file is an empty SQLite database
    assert read_verdicts(empty) == []
    assert empty.stat().st_size == 0
    out = reviewed_labels(
        tmp_path, np.array(["a"], object), np.array([0]), np.array([0]), "reviewed"
    )
    assert np.isnan(out).all() and empty.stat().st_size == 0


def test_reviewed_and_majority_labels_for_the_trainer(run, installed_reader):
    items = review_items(run)
    # pair 0: alice accepts, bob rejects        -> majority tie: no decision
    # pair 1: alice rejects, bob rejects, carol accepts -> majority: rejected
    # pair 2: alice accepts                     -> both: the computed label
    # pair 3: bob rejects, then (later) accepts -> his latest counts: accepted
    with ReviewStore(run / REVIEWS_FILE) as store:

        def rec(name, i, v, when):
            store.record(name, items[i].key, items[i].label, v, when=when)

        rec("alice", 0, "accept", "2026-01-01T10:00:00")
        rec("bob", 0, "reject", "2026-01-01T11:00:00")
        rec("alice", 1, "reject", "2026-01-01T10:00:00")
        rec("bob", 1, "reject", "2026-01-01T10:30:00")
        rec("carol", 1, "accept", "2026-01-01T12:00:00")
        rec("alice", 2, "accept", "2026-01-01T10:00:00")
        rec("bob", 3, "reject", "2026-01-01T10:00:00")
        rec("bob", 3, "accept", "2026-01-01T10:05:00")
    c = np.array([it.label for it in items[:5]], np.float32)
    obj = np.array([it.key.object_id for it in items[:5]], object)
    j = np.array([it.key.robot_index for it in items[:5]])
    k = np.array([it.key.hand_index for it in items[:5]])
    reviewed = reviewed_labels(run, obj, j, k, "reviewed")
    # latest of anyone: bob rejects 0; carol accepts 1; alice accepts 2; bob accepts 3; 4 none
    np.testing.assert_array_equal(reviewed[:4], [1 - c[0], c[1], c[2], c[3]])
    assert np.isnan(reviewed[4])
    majority = reviewed_labels(run, obj, j, k, "majority")
    assert np.isnan(majority[0])  # the tie keeps the computed label
    np.testing.assert_array_equal(majority[1:4], [1 - c[1], c[2], c[3]])
    assert np.isnan(majority[4])
    # through the trainer's reader
    index = PairIndex.from_sources([run])
    for mode, want in (("reviewed", reviewed), ("majority", majority)):
        label, is_reviewed = resolve_labels(index, mode)
        np.testing.assert_array_equal(is_reviewed[:5], ~np.isnan(want))
        np.testing.assert_array_equal(label[:5], np.where(np.isnan(want), c, want))
        assert not is_reviewed[5:].any()
        np.testing.assert_array_equal(label[5:], index.label[5:].astype(np.float32))
    with pytest.raises(ConfigError):
        reviewed_labels(run, obj, j, k, "computed")


def _open_store(path: str, barrier, results) -> None:
    barrier.wait()  # every process opens the new file at the same moment
    try:
        ReviewStore(Path(path)).close()
        results.put("")
    except SchemaError as exc:
        results.put(str(exc))


def test_many_annotators_create_the_database_at_once(tmp_path):
    """Switching a new file to WAL needs it to itself, and SQLite then answers "database is
    locked" at once rather than after the busy timeout; before the switch was retried, 8 of 150
    such opens failed (6 processes at a time)."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    failures = []
    for trial in range(8):
        path = tmp_path / f"t{trial}" / REVIEWS_FILE
        path.parent.mkdir()
        barrier, results = ctx.Barrier(6), ctx.Queue()
        procs = [ctx.Process(target=_open_store, args=(str(path), barrier, results)) for _ in range(6)]
        for p in procs:
            p.start()
        failures += [r for r in (results.get(timeout=60) for _ in procs) if r]
        for p in procs:
            p.join(10)
        assert integrity(path.parent) == "ok"
    assert failures == []
