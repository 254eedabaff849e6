"""Executors: how independent units of work (one object, one scene) are spread over processes.

Every stage goes through :func:`make_executor`. A unit's failure is returned as an
:class:`Outcome` with its message, never raised, so the other units finish (``fail_fast``
cancels what has not started). Each unit runs with its BLAS/OpenMP pools pinned to one thread,
in every executor, so reductions do not depend on the executor or worker count.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from cograsp.errors import CograspError, ConfigError

log = logging.getLogger(__name__)


@dataclass
class Outcome:
    item: Any
    value: Any = None
    error: str | None = None
    detail: str | None = None  # traceback of an unexpected exception

    @property
    def ok(self) -> bool:
        return self.error is None


ORPHAN_POLL_S = 1.0  # how often a pool worker checks that the command that started it lives

_LAST_SIGINT = [float("-inf")]  # monotonic time of this process's last Ctrl-C (see _note_sigint)


def _note_sigint(signum: int, frame: Any) -> None:
    """SIGINT handler of a command that runs a pool: Python's default (KeyboardInterrupt), and
    the time it came. A Ctrl-C from a terminal reaches the pool's workers too and kills them;
    the command's own KeyboardInterrupt can be lost (raised inside a weakref callback, where
    Python prints "Exception ignored" and goes on), so the pool breaking is then the only sign
    left, and the time tells that it broke because of the Ctrl-C, not a crash."""
    _LAST_SIGINT[0] = time.monotonic()
    raise KeyboardInterrupt


def _watch_sigint() -> None:
    """Put :func:`_note_sigint` in place of Python's default SIGINT handler (main thread only;
    a handler someone else installed, or an inherited "ignore", is left as it is)."""
    import signal
    import threading

    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
        signal.signal(signal.SIGINT, _note_sigint)


def _pin_threads(parent: int) -> None:
    """Initializer of every pool worker: BLAS at one thread, and exit when orphaned.

    parent : pid of the command that started the pool, passed in rather than read here: a
        spawned worker runs this only after its imports, and a command killed before then
        has already made ``os.getppid()`` the reaper's pid."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    _exit_when_orphaned(parent)


def _exit_when_orphaned(parent: int) -> None:
    """A worker whose command was killed (SIGTERM, SIGKILL) would otherwise live on, finish
    its unit and wait forever; it exits within ORPHAN_POLL_S instead. Files are written
    atomically, so stopping mid-unit leaves only a temporary that the next run removes."""
    import threading

    if os.getppid() != parent:  # orphaned before this worker got here
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(ORPHAN_POLL_S)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="cograsp-orphan-watch").start()


@contextlib.contextmanager
def _single_threaded():
    """BLAS/OpenMP pools and torch's intra-op pool at one thread, restored afterwards."""
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")  # only if a stage already imported it
    before = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(limits=1):
        if torch is not None:
            torch.set_num_threads(1)
        try:
            yield
        finally:
            if torch is not None and before is not None:
                torch.set_num_threads(before)


def call_unit(fn: Callable[[Any], Any], item: Any) -> Outcome:
    """Run ``fn(item)`` with single-threaded numeric libraries (so results never depend on
    the executor or the worker count); catch and describe failures."""
    try:
        with _single_threaded():
            return Outcome(item, value=fn(item))
    except CograspError as exc:
        return Outcome(item, error=str(exc))
    except MemoryError:
        return Outcome(item, error="out of memory")
    except OSError as exc:  # disk full, permissions...
        return Outcome(item, error=f"{type(exc).__name__}: {exc}", detail=traceback.format_exc())
    except Exception as exc:  # noqa: BLE001 - one bad object must not stop the others
        return Outcome(item, error=f"{type(exc).__name__}: {exc}", detail=traceback.format_exc())


class SerialExecutor:
    name = "serial"
    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], fail_fast: bool = False) -> Iterator[Outcome]:
        for item in items:
            out = call_unit(fn, item)
            yield out
            if fail_fast and not out.ok:
                return

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A local process pool (spawned processes: safe with threads, PyBullet and torch)."""

    name = "process"

    def __init__(self, workers: int = 0):
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None
        self._started = float("inf")  # when the pool's workers were started (inf: no pool)

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is None:
            _watch_sigint()
            self._started = time.monotonic()
            ctx = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx,
                                             initializer=_pin_threads, initargs=(os.getpid(),))
        return self._pool

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], fail_fast: bool = False) -> Iterator[Outcome]:
        items = list(items)
        self._stop_if_interrupted()  # a Ctrl-C whose KeyboardInterrupt was lost since the last map
        if len(items) <= 1:
            # no pool to start for one unit; results are identical (threads pinned either way).
            # One worker still gets a pool of one: the same code path as N workers (a worker
            # keeps its renderer across objects; a crashing unit is named, not fatal), and the
            # benchmark's 1-vs-2-worker speed-up compares like with like.
            yield from SerialExecutor().map(fn, items, fail_fast)
            return
        try:
            pending: dict[Future, Any] = {self._ensure().submit(call_unit, fn, it): it for it in items}
        except BrokenProcessPool:
            # the pool's idle workers died since its last map (a Ctrl-C, the OOM killer):
            # stop if it was a Ctrl-C, else start a fresh pool
            self._stop_if_interrupted()
            self.close()
            pending = {self._ensure().submit(call_unit, fn, it): it for it in items}
        suspects: list[Any] = []  # units in flight when a worker died
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in done:
                    item = pending.pop(fut)
                    try:
                        out = fut.result()
                    except BrokenProcessPool:
                        suspects.append(item)
                        broken = True
                        continue
                    except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                        out = Outcome(item, error=f"{type(exc).__name__}: {exc}")
                    yield out
                    if fail_fast and not out.ok:
                        return
                if broken:
                    self._stop_if_interrupted()
                    # every unit still pending died with the pool: rerun them one by one in a
                    # fresh pool so the one that kills its worker is named, not its neighbours
                    suspects += list(pending.values())
                    pending.clear()
                    self.close()
                    for item in suspects:
                        out = self._run_alone(fn, item)
                        yield out
                        if fail_fast and not out.ok:
                            return
                    suspects = []
        finally:
            for f2 in pending:
                f2.cancel()

    def _run_alone(self, fn: Callable[[Any], Any], item: Any) -> Outcome:
        pool = self._ensure()
        try:
            return pool.submit(call_unit, fn, item).result()
        except BrokenProcessPool as exc:
            self._stop_if_interrupted()
            self.close()
            return Outcome(item, error=f"worker process died (killed or crashed: {exc})")

    def _stop_if_interrupted(self) -> None:
        """A pool that broke after a Ctrl-C came broke because of it: its workers got the
        signal too. Raise the KeyboardInterrupt the command may have lost, rather than
        rerunning units or blaming one of them. The pool is shut down first, so this fires
        once per Ctrl-C: a caller that caught the interrupt gets a fresh pool next time."""
        if _LAST_SIGINT[0] >= self._started:
            self.close()
            raise KeyboardInterrupt

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._started = float("inf")


def make_executor(name: str, workers: int = 0, address: str | None = None) -> Any:
    """``serial``, ``process`` (a local pool) or ``ray`` (the ``ray`` extra; a local node, or
    the cluster at ``address``); all share the ``map``/``close`` interface above."""
    if name == "serial":
        return SerialExecutor()
    if name == "process":
        return ProcessExecutor(workers)
    if name == "ray":
        from cograsp.ray_executor import RayExecutor  # lazily: ray is an optional extra

        return RayExecutor(workers, address=address)
    raise ConfigError(f"unknown executor {name!r} (known: serial, process, ray)")
