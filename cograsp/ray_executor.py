"""The Ray executor: each unit of work (one object, one scene) is a Ray task.

Same contract as :class:`cograsp.executors.ProcessExecutor`: ``map(fn, items, fail_fast)``
yields one :class:`~cograsp.executors.Outcome` per item as the tasks complete, a unit's
exception comes back as an error outcome (``call_unit`` runs inside the task), and a worker
that dies (segfault, ``os._exit``, OOM kill, lost node) is reported for its item while the
others finish. Workers write their own files; only the parent records them in the manifest.

Where it runs:

- ``address`` given (or ``RAY_ADDRESS`` set, as ``ray job submit`` does): connect to that
  cluster and never shut it down. The run folder must be on a filesystem every node sees, and
  the nodes must be able to import ``cograsp`` (install it there, or ship it with a
  ``runtime_env``: see docs/scaling.md).
- Ray already initialised by the caller (a script, a test): use it as it is, never shut it
  down.
- Otherwise: start a local single node with ``num_cpus = workers or os.cpu_count()`` and shut
  it down in :meth:`RayExecutor.close`.

Every task asks for one CPU and runs with BLAS/OpenMP pinned to one thread (environment of
the task plus ``threadpoolctl`` inside ``call_unit``), so results do not depend on the node.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from cograsp.executors import Outcome, call_unit
from cograsp.extras import require

log = logging.getLogger(__name__)

# A task whose worker died is retried this many times before its object is reported failed:
# a lost node is worth a retry; a unit that kills its worker every time costs two more tries.
MAX_RETRIES = 2
# Environment every task gets: one thread per numeric pool, and the toolkit's own variables
# (catalogue folder, MANO model path) so remote workers find what the driver found.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
FORWARDED_PREFIX = "COGRASP_"
# Cancelling (fail-fast, or a consumer that stops early) waits until every cancelled task has
# ended, asking again every CANCEL_RETRY_S: Ray can lose a cancel that arrives while the task
# is being handed to a worker that has not started it (seen on a loaded 2-core node: the task
# then ran to its end and held its CPU). Past CANCEL_WAIT_S it warns and leaves them.
CANCEL_RETRY_S = 1.0
CANCEL_WAIT_S = 60.0


def task_env() -> dict[str, str]:
    """Environment variables set in every Ray task: thread pins and the ``COGRASP_*`` variables
    of the driver."""
    env = {var: "1" for var in THREAD_VARS}
    env.update({k: v for k, v in os.environ.items() if k.startswith(FORWARDED_PREFIX)})
    return env


class RayExecutor:
    """Units of work as Ray tasks, locally or on a cluster (see the module docstring)."""

    name = "ray"

    def __init__(self, workers: int = 0, address: str | None = None):
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        # locally: the node's CPUs; on a cluster: a cap on tasks in flight (0: no cap)
        self.workers = workers or (0 if self.address else os.cpu_count() or 1)
        self._ray: Any = None
        self._started_here = False

    def _ensure(self) -> Any:
        if self._ray is not None:
            return self._ray
        ray = require("ray", extra="ray")
        if not ray.is_initialized():
            if self.address:
                log.info("connecting to the Ray cluster at %s", self.address)
                ray.init(address=self.address, log_to_driver=True)
            else:
                log.info("starting a local Ray node with %d CPUs", self.workers)
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=True)
                self._started_here = True
        self._ray = ray
        return ray

    def map(
        self, fn: Callable[[Any], Any], items: Iterable[Any], fail_fast: bool = False
    ) -> Iterator[Outcome]:
        items = list(items)
        if not items:
            return
        ray = self._ensure()
        remote = ray.remote(call_unit).options(
            num_cpus=1, max_retries=MAX_RETRIES, runtime_env={"env_vars": task_env()}
        )
        cap = self.workers if self.workers > 0 else len(items)
        queue = list(reversed(items))  # popped from the end: submitted in the given order
        pending: dict[Any, Any] = {}  # ObjectRef -> item

        def submit() -> None:
            while queue and len(pending) < cap:
                item = queue.pop()
                pending[remote.remote(fn, item)] = item

        submit()
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    item = pending.pop(ref)
                    try:
                        out = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker died, or its node
                        out = Outcome(
                            item, error=f"Ray worker died: {_first_line(exc)}", detail=str(exc)
                        )
                    yield out
                    if fail_fast and not out.ok:
                        queue.clear()
                        return
                submit()
        finally:
            # fail-fast, or the consumer stopped early: cancel what has not finished
            queue.clear()
            cancel(ray, list(pending))

    def close(self) -> None:
        """Shut down the local node this executor started; leave any other Ray alone."""
        if self._ray is not None and self._started_here and self._ray.is_initialized():
            self._ray.shutdown()
        self._ray = None
        self._started_here = False


def cancel(ray: Any, refs: list[Any], wait_s: float | None = None) -> list[Any]:
    """Force-cancel the tasks behind ``refs`` and wait until each has ended (a cancelled
    task's ref becomes ready with ``TaskCancelledError``), cancelling again every
    ``CANCEL_RETRY_S`` the ones still running. Returns the refs still not ended after
    ``wait_s`` (default ``CANCEL_WAIT_S``; logged as a warning; empty when the cancel took).
    ``wait_s = 0`` asks once and waits one ``CANCEL_RETRY_S``."""
    left = list(refs)
    wait_s = CANCEL_WAIT_S if wait_s is None else wait_s
    deadline = time.monotonic() + wait_s
    while left:
        for ref in left:
            ray.cancel(ref, force=True)
        _, left = ray.wait(left, num_returns=len(left), timeout=CANCEL_RETRY_S, fetch_local=False)
        if left and time.monotonic() >= deadline:
            log.warning("%d cancelled Ray task(s) still running after %.0f s", len(left), wait_s)
            break
    return left


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip()
