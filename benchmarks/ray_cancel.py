"""Does ``--fail-fast`` on Ray free the node? Asking once against asking until the tasks end.

    python benchmarks/ray_cancel.py [--iterations 20] [--busy 3] [--sleep 120] [--modes once,again]

For each mode, on a fresh local node of 2 CPUs with ``--busy`` busy loops beside it (the load
under which CI lost a cancel), ``--iterations`` times: ``RayExecutor.map`` over
``["bad", "s1", ..., "s4"]`` with ``fail_fast=True``, where ``bad`` raises at once and the others
sleep ``--sleep`` s (only a cancel ends them early). An iteration is *freed* when both CPUs are
back within 10 s of ``map`` returning; one that is not is counted *stuck* and its node is
restarted (so a leftover task does not spoil the next iteration).

- ``once``: ``CANCEL_WAIT_S = 0``, one force-cancel per task and one second's wait: what the
  executor did before 2026-12-25 (it did not wait at all).
- ``again``: the default, cancelling every ``CANCEL_RETRY_S`` until the tasks end (up to
  ``CANCEL_WAIT_S``).

Prints per mode: freed / stuck, iterations that needed more than one cancel per task, and the
median and max time ``map`` took to return. The modes run one after the other in one process.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import ray

from cograsp import ray_executor
from cograsp.executors import make_executor

ITEMS = ["bad", "s1", "s2", "s3", "s4"]
DEFAULT_WAIT_S = ray_executor.CANCEL_WAIT_S  # the "again" mode's


def make_unit(sleep_s: float):
    def unit(item: str):
        if item == "bad":
            raise ValueError("bad object")
        time.sleep(sleep_s)
        return item

    return unit


def cpus() -> float:
    return ray.available_resources().get("CPU", 0)


def run_mode(mode: str, iterations: int, sleep_s: float) -> dict:
    ray_executor.CANCEL_WAIT_S = 0.0 if mode == "once" else DEFAULT_WAIT_S
    counted: list[int] = []
    real_cancel = ray.cancel

    def counting_cancel(ref, **kw):
        counted.append(1)
        return real_cancel(ref, **kw)

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.cancel = counting_cancel
    freed = stuck = repeated = 0
    map_s: list[float] = []
    unit = make_unit(sleep_s)
    try:
        for i in range(iterations):
            counted.clear()
            ex = make_executor("ray", 2)
            t0 = time.monotonic()
            outs = list(ex.map(unit, ITEMS, fail_fast=True))
            map_s.append(time.monotonic() - t0)
            assert [o.item for o in outs] == ["bad"], outs
            # one task was in flight beside "bad" (2 CPUs): more calls than that is a re-ask
            repeated += len(counted) > 1
            deadline = time.monotonic() + 10
            while cpus() < 2 and time.monotonic() < deadline:
                time.sleep(0.1)
            ok = cpus() == 2
            if ok:
                freed += 1
            else:
                stuck += 1
                ray.shutdown()  # kills the leftover task with its node
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                ray.cancel = counting_cancel
            print(f"{mode} {i}: map {map_s[-1]:.1f} s, cancels {len(counted)}, "
                  f"{'freed' if ok else 'stuck'}", flush=True)
    finally:
        ray.cancel = real_cancel
        ray.shutdown()
    return {"mode": mode, "freed": freed, "stuck": stuck, "re-asked": repeated,
            "map median s": statistics.median(map_s), "map max s": max(map_s)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--busy", type=int, default=3, help="busy loops beside the node")
    ap.add_argument("--sleep", type=float, default=120.0, help="seconds a task sleeps")
    ap.add_argument("--modes", default="once,again")
    args = ap.parse_args()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        rows = [run_mode(m, args.iterations, args.sleep) for m in args.modes.split(",")]
    finally:
        for p in busy:
            p.kill()
    print()
    print("| mode | freed | stuck | re-asked | map median (s) | map max (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['freed']} | {r['stuck']} | {r['re-asked']} | "
              f"{r['map median s']:.1f} | {r['map max s']:.1f} |")


if __name__ == "__main__":
    main()
