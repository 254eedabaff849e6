"""Wall time of the whole honest evaluation, step by step and per fold, on 2 cores.

    python benchmarks/evaluation.py --run DIR [--ycb N] [--folds 4] [--set KEY=VALUE ...]

The commands a user types, each timed (run it from the repository root):

1. with ``--ycb N``: import N YCB objects of ``../shared/ycb`` (evenly spaced over the sorted
   mirror; 0 = all 24) into a catalogue under DIR, and ``cograsp pipeline --until label`` on
   ``ycb/*`` into ``DIR/run`` (data generation; timed, not per fold); without it DIR/run must
   already be a labelled run;
2. ``cograsp train --folds K`` (one net per fold);
3. ``cograsp select``, ``cograsp evaluate`` (Table 1 over every fold's test objects),
   ``cograsp check`` and ``cograsp evaluate picks`` (Table 2 over the same objects).

It prints one line per step and the evaluation's wall time per fold (the steps after data
generation divided by K), and copies both tables to DIR. ``--set`` passes config overrides to
every step (e.g. ``train.epochs=4``). ``--json FILE`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
YCB = ROOT.parent / "shared" / "ycb"
EXE = str(Path(sys.executable).parent / "cograsp")


def _step(name: str, args: list[str], env: dict[str, str], log: list[dict]) -> float:
    t0 = time.perf_counter()
    res = subprocess.run([EXE, *args], env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    log.append({"step": name, "seconds": dt, "command": "cograsp " + shlex.join(args), "rc": res.returncode})
    print(f"{name:<16} {dt:8.1f} s   cograsp {shlex.join(args)}", flush=True)
    if res.returncode != 0:
        sys.exit(f"{name} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="work folder (DIR/run is the run)")
    ap.add_argument("--ycb", type=int, default=None, help="generate a YCB run of N objects first (0: all)")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override, repeatable")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    work = a.run.resolve()
    run = work / "run"
    env = {**os.environ, "COGRASP_HOME": str(work / "catalog")}
    sets = [x for s in a.sets for x in ("--set", s)]
    log: list[dict] = []
    if a.ycb is not None:
        names = sorted(p.name for p in YCB.iterdir() if (p / "google_16k" / "textured.obj").is_file())
        if a.ycb:
            step = len(names) / a.ycb
            names = [names[int(i * step)] for i in range(a.ycb)]
        _step("import", ["--quiet", "objects", "import", "ycb", "--from", str(YCB), "--objects", ",".join(names)], env, log)
        _step("datagen", ["--quiet", "pipeline", "--out", str(run), "--objects", "ycb/*", "--until", "label", *sets], env, log)
    t_eval = time.perf_counter()
    _step("train --folds", ["--quiet", "train", "--run", str(run), "--folds", str(a.folds), *sets], env, log)
    _step("select", ["--quiet", "select", "--run", str(run), *sets], env, log)
    _step("evaluate", ["--quiet", "evaluate", "--run", str(run)], env, log)
    _step("check", ["--quiet", "check", "--run", str(run), *sets], env, log)
    _step("evaluate picks", ["--quiet", "evaluate", "picks", "--run", str(run)], env, log)
    total = time.perf_counter() - t_eval
    print(f"evaluation (train, select, Table 1, checks, Table 2): {total:.1f} s = "
          f"{total / a.folds:.1f} s per fold over {a.folds} folds, on {os.cpu_count()} cores "
          f"(load average {os.getloadavg()[0]:.1f})")
    for name in ("table1.md", "table2.md"):
        src = run / "reports" / name
        if src.is_file():
            (work / name).write_text(src.read_text())
    if a.json:
        a.json.write_text(json.dumps({"steps": log, "evaluation_s": total, "folds": a.folds,
                                      "per_fold_s": total / a.folds}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
