"""Faults: a full disk, a worker that dies on one object, a corrupt input mesh. Each time the
run reports the failing objects with their errors, finishes the rest, exits non-zero with a
summary, leaves nothing half-written in the manifest, and a rerun after the cause is fixed
completes with the datasets of an undisturbed run.

The faults are injected through the test hook of test_resume.py (an environment variable and
a ``sitecustomize.py`` on ``PYTHONPATH``: nothing in library code), or made for real (garbage
bytes in mesh files; a tiny tmpfs when the test may mount one).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import toy_stages  # noqa: F401 - registers the toy file kinds
from test_resume import (
    OBJECTS,
    assert_same_datasets,
    complete_files,
    hook_env,
    manifest_files,
    pipeline_cmd,
    reference_run,
    run_pipeline,
    temp_files,
)
from typer.testing import CliRunner

from cograsp.cli import app
from cograsp.datasets.catalog import Catalog
from cograsp.executors import ProcessExecutor
from cograsp.run import RunFolder
from cograsp.stages import STAGES, Product, Stage, register, run_stages

COGRASP = [sys.executable, "-m", "cograsp.cli"]


# -- a worker that dies ------------------------------------------------------------------------


def exit_on_bad(item: str) -> str:
    """A unit of work whose worker process dies on the bad item (imported by spawned workers)."""
    if item == "bad":
        os._exit(1)
    return item.upper()


def exit_compute(ctx) -> Product:
    """A toy stage whose worker dies on one unit, as a native crash would."""
    if "exit" in ctx.unit:
        os._exit(1)
    return Product({"values": ctx.rng().normal(size=8)})


@pytest.mark.timeout(300)
def test_process_pool_reports_a_dead_worker_and_finishes_the_rest():
    items = ["a", "b", "bad", "c", "d", "e", "f"]
    ex = ProcessExecutor(2)
    try:
        outs = {o.item: o for o in ex.map(exit_on_bad, items)}
    finally:
        ex.close()
    assert sorted(outs) == sorted(items)
    assert not outs["bad"].ok and "died" in (outs["bad"].error or "")
    # only the unit that killed its worker is blamed, not one that ran beside it
    assert {i: o.value for i, o in outs.items() if i != "bad"} == {
        i: i.upper() for i in items if i != "bad"
    }


def _children(pid: int) -> list[int]:
    """Pool workers (spawned) whose parent is pid."""
    out = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(line.split()[0]) for line in out.stdout.splitlines() if "multiprocessing.spawn" in line]


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (an orphan's exit is reaped by init, or not)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill_idle_workers() -> None:
    """SIGKILL this process's (idle) pool workers and wait until they are gone."""
    import signal

    workers = _children(os.getpid())
    assert workers, "the pool has no workers"
    for pid in workers:
        os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while any(map(_running, workers)) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # the pool's manager thread notices its dead workers


@pytest.mark.timeout(300)
def test_a_pool_broken_between_maps_recovers_unless_a_ctrl_c_broke_it():
    """Workers killed while the pool idles between two stages (the OOM killer): the next map
    starts a fresh pool rather than failing the command with BrokenProcessPool. Killed after a
    Ctrl-C (which reaches them from a terminal too), even when the command's own
    KeyboardInterrupt was lost (CI saw it swallowed in a weakref callback, the command then
    exited 1 with BrokenProcessPool instead of 130): the next map raises KeyboardInterrupt,
    whatever its size, once."""
    import signal

    from cograsp import executors

    before = signal.getsignal(signal.SIGINT)
    # Python's default, whatever this session inherited (a background job ignores SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    ex = ProcessExecutor(2)
    try:
        assert sorted(o.value for o in ex.map(exit_on_bad, ["a", "b"])) == ["A", "B"]
        _kill_idle_workers()
        assert sorted(o.value for o in ex.map(exit_on_bad, ["c", "d"])) == ["C", "D"]
        # the pool put its Ctrl-C handler in place (Python's default otherwise)
        assert signal.getsignal(signal.SIGINT) is executors._note_sigint
        with pytest.raises(KeyboardInterrupt):  # the handler, as the signal would run it
            executors._note_sigint(signal.SIGINT, None)
        _kill_idle_workers()
        with pytest.raises(KeyboardInterrupt):  # a one-unit stage runs in-process, and stops too
            list(ex.map(exit_on_bad, ["e"]))
        # once per Ctrl-C: a caller that caught it gets a fresh pool
        assert sorted(o.value for o in ex.map(exit_on_bad, ["f", "g"])) == ["F", "G"]
        # the next Ctrl-C stops that fresh pool too, before its dying worker is blamed
        with pytest.raises(KeyboardInterrupt):
            executors._note_sigint(signal.SIGINT, None)
        with pytest.raises(KeyboardInterrupt):
            list(ex.map(exit_on_bad, ["h", "bad"]))
    finally:
        ex.close()
        signal.signal(signal.SIGINT, before)
        executors._LAST_SIGINT[0] = float("-inf")


def mark_and_sleep(path: str) -> None:
    """A unit that says it started (a marker file), then outlasts any test."""
    Path(path).touch()
    time.sleep(60)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("when", ["starting", "in_unit"])
def test_pool_workers_exit_when_their_command_is_killed(tmp_path, when):
    """SIGKILL the command while its spawned workers still import ("starting": they used to
    read the reaper's pid as their parent and live on) or mid-unit: the workers exit instead of
    living on (finishing units nobody records, then waiting forever). Every wait is for an
    event (workers listed, markers written, workers gone), with generous deadlines for a
    loaded machine."""
    import signal

    script = textwrap.dedent(f"""
        import sys, threading, time
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_faults import mark_and_sleep
        from cograsp.executors import ProcessExecutor
        marks = [{str(tmp_path / "a")!r}, {str(tmp_path / "b")!r}]
        it = ProcessExecutor(2).map(mark_and_sleep, marks)
        threading.Thread(target=lambda: next(it), daemon=True).start()
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script])
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while len(workers := _children(parent.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(workers) == 2
        if when == "in_unit":
            while not all((tmp_path / m).exists() for m in "ab") and time.monotonic() < deadline:
                time.sleep(0.1)
            assert all((tmp_path / m).exists() for m in "ab"), "units never started"
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 60
        while any(map(_running, workers)) and time.monotonic() < deadline:
            time.sleep(0.2)
        alive = [w for w in workers if _running(w)]
        assert not alive, f"workers {alive} outlived their command"
    finally:
        if parent.poll() is None:
            parent.kill()
        for w in workers:  # a failed run leaves no sleeper behind
            if _running(w):
                os.kill(w, signal.SIGKILL)


@pytest.mark.timeout(300)
def test_run_stages_records_the_dead_worker_and_keeps_the_rest(tmp_path):
    stage = register(
        Stage(
            name="toy-exit",
            kind="toy",
            sections=("render",),
            reads=(),
            compute="test_faults:exit_compute",
        )
    )
    try:
        run = RunFolder(tmp_path / "run")
        units = ["u0", "u1-exit", "u2", "u3", "u4"]
        from cograsp.config import build_config

        cfg = build_config(preset="tiny")
        (summary,) = run_stages(run, [stage.name], units, cfg, executor="process", workers=2)
        assert sorted(summary.done) == ["u0", "u2", "u3", "u4"]
        assert list(summary.failed) == ["u1-exit"]
        assert sorted(RunFolder(run.root).units("toy")) == ["u0", "u2", "u3", "u4"]
        assert "u1-exit" in RunFolder(run.root).failures["toy-exit"]
    finally:
        STAGES.pop("toy-exit", None)


# -- a full disk -------------------------------------------------------------------------------


@pytest.mark.slow  # 62 s; the default run keeps the corrupt-input and dead-worker faults
@pytest.mark.timeout(600)
def test_disk_full_on_one_object_is_reported_and_a_rerun_completes(tmp_path_factory, tmp_path):
    reference = reference_run(tmp_path_factory)
    run = tmp_path / "run"
    bad, good = OBJECTS[0], OBJECTS[1]
    target = RunFolder(run).rel_path(bad, "views")
    env = hook_env(tmp_path, action="enospc", file=target)
    res = run_pipeline(run, "--executor", "process", "--workers", "2", env=env)
    assert res.returncode == 1, res.stderr
    assert f"render {bad}: OSError: [Errno 28] No space left on device" in res.stderr
    assert "unit(s) failed; the rest finished" in res.stderr
    files = manifest_files(run)
    assert target not in files and not (run / target).exists()
    assert temp_files(run) == [], "the store left a temp file after the failed write"
    # the other object went through every stage
    good_ref = {p for p, e in manifest_files(reference).items() if e["unit"] == good}
    assert good_ref <= set(files)
    assert "No space left" in RunFolder(run).failures["render"][bad]
    before = complete_files(run)
    # space freed: the same command again
    res = run_pipeline(run, "--executor", "process", "--workers", "2")
    assert res.returncode == 0, res.stderr
    assert_same_datasets(reference, run)
    assert RunFolder(run).failures == {}
    for rel, (_, mtime) in before.items():  # nothing complete was redone
        assert (run / rel).stat().st_mtime_ns == mtime, rel


def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return False
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m none /mnt"], capture_output=True
    )
    return probe.returncode == 0


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_really_full_disk_then_more_space(tmp_path_factory, tmp_path):
    """The run folder on a tmpfs too small for the run (in a private mount namespace, so
    nothing outside the test sees it); then the tmpfs is grown and the command rerun."""
    if not _can_mount_tmpfs():
        pytest.skip("needs root and unshare to mount a private tmpfs")
    reference = reference_run(tmp_path_factory)
    mnt, copy = tmp_path / "mnt", tmp_path / "copy"
    mnt.mkdir()
    cmd = " ".join(
        f"'{a}'" for a in pipeline_cmd(mnt / "run", "--executor", "process", "--workers", "2")
    )
    script = textwrap.dedent(f"""
        set -u
        mount -t tmpfs -o size=400k none '{mnt}'
        {cmd} > '{tmp_path}/out1' 2>&1; echo $? > '{tmp_path}/rc1'
        cp -a '{mnt}/run' '{tmp_path}/full'
        mount -o remount,size=64m '{mnt}'
        {cmd} > '{tmp_path}/out2' 2>&1; echo $? > '{tmp_path}/rc2'
        cp -a '{mnt}/run' '{copy}'
    """)
    subprocess.run(["unshare", "-m", "sh", "-c", script], check=True, timeout=800)
    rc1, out1 = int((tmp_path / "rc1").read_text()), (tmp_path / "out1").read_text()
    assert rc1 != 0, out1
    assert "No space left on device" in out1 or "Errno 28" in out1, out1
    full = tmp_path / "full"
    assert temp_files(full) == [], "a failed write left its temp file"
    assert set(complete_files(full)) == set(manifest_files(full)), "the manifest lists a bad file"
    assert int((tmp_path / "rc2").read_text()) == 0, (tmp_path / "out2").read_text()
    assert_same_datasets(reference, copy)


# -- a corrupt input mesh ----------------------------------------------------------------------

YCB_PAIR = ("008_pudding_box", "010_potted_meat_can")  # small scans with a shipped collision.obj


@pytest.mark.timeout(600)
def test_corrupt_input_meshes_are_reported_and_a_rerun_after_the_fix_completes(ycb_root, tmp_path):
    """Garbage bytes in a scan of the YCB folder fail that object's import; garbage bytes in an
    imported catalogue file fail that object in the pipeline. Both report, finish the rest,
    exit 1, and complete once the input is fixed."""
    src, cat, run = tmp_path / "ycb", tmp_path / "catalog", tmp_path / "run"
    for name in YCB_PAIR:
        shutil.copytree(ycb_root / name, src / name)
        for p in (src / name).rglob("*"):
            p.chmod(0o644 if p.is_file() else 0o755)
    bad_scan, bad_import = YCB_PAIR

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*COGRASP, *args], capture_output=True, text=True, timeout=400)

    # 1. a corrupt scan: the import reports it and imports the other
    mesh = src / bad_scan / "google_16k" / "textured.obj"
    original = mesh.read_bytes()
    mesh.write_bytes(os.urandom(4096))
    imp = ("objects", "import", "ycb", "--from", str(src), "--catalog", str(cat))
    res = cli(*imp)
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"failed ycb/{bad_scan}:" in res.stderr and "1 object(s) failed to import" in res.stderr
    assert Catalog(cat).ids() == [f"ycb/{bad_import}"]
    mesh.write_bytes(original)  # fixed: the rerun imports what is missing
    res = cli(*imp)
    assert res.returncode == 0, res.stderr
    assert Catalog(cat).ids() == sorted(f"ycb/{n}" for n in YCB_PAIR)

    # 2. garbage in an imported catalogue file: the pipeline refuses that object, finishes
    # the other, and says so
    imported = cat / "objects" / "ycb" / bad_import / "object.h5"
    data = imported.read_bytes()
    imported.write_bytes(data[:1000] + os.urandom(2000) + data[3000:])
    pipe = (
        "--quiet",
        "pipeline",
        "--until",
        "label",
        "--preset",
        "tiny",
        "--objects",
        "ycb/*",
        "--catalog",
        str(cat),
        "--out",
        str(run),
        "--executor",
        "process",
        "--workers",
        "2",
    )
    res = cli(*pipe)
    assert res.returncode == 1, res.stderr
    assert f"failed objects ycb/{bad_import}:" in res.stderr
    assert "does not match the catalogue index" in res.stderr
    assert "unit(s) failed; the rest finished" in res.stderr
    files = manifest_files(run)
    assert {e["unit"] for e in files.values() if e["kind"] != "scene"} == {f"ycb/{bad_scan}"}
    done_before = complete_files(run)

    # fixed: re-import that object, rerun the same command
    assert cli(*imp, "--objects", bad_import, "--force").returncode == 0
    res = cli(*pipe)
    assert res.returncode == 0, res.stderr
    final = RunFolder(run)
    assert final.failures == {}
    assert {e.unit for e in final.files.values()} >= {f"ycb/{bad_scan}", f"ycb/{bad_import}"}
    for rel, (_, mtime) in done_before.items():
        assert (run / rel).stat().st_mtime_ns == mtime, f"{rel} was recomputed"
    res = CliRunner().invoke(app, ["inspect", str(run)])
    assert res.exit_code == 0, res.output
