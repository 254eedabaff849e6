"""The Ray executor: same datasets as the serial run and the process pool, the Outcome contract
of the other executors (errors, dead workers, fail-fast), and a Ray it did not start left
running. Ray runs as a local single node (``ray.init(num_cpus=2)``; ``local_mode`` is gone in
Ray 2.60)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from test_resume import (
    OBJECTS,
    assert_same_datasets,
    datasets_of,
    reference_run,
    run_pipeline,
)
from typer.testing import CliRunner

from cograsp.cli import app
from cograsp.errors import MeshError
from cograsp.executors import make_executor
from cograsp.run import RunFolder
from cograsp.store import read_file

ray = pytest.importorskip("ray")


def _provenance(run, rel: str) -> dict:
    return json.loads(read_file(run / rel)[1]["provenance"])


@pytest.mark.slow  # 51 s (it starts its own node); the default run checks the Ray pipeline on
@pytest.mark.timeout(600)  # this module's node (test_pipeline_connects_to_a_cluster_...), 21 s
def test_pipeline_on_ray_gives_the_serial_datasets(tmp_path_factory, tmp_path):
    """``cograsp pipeline --executor ray --workers 2`` as a user types it: the executor starts
    a local node with 2 CPUs, runs every object as a task, and shuts the node down after."""
    from test_resume import TINY

    reference = reference_run(tmp_path_factory)
    assert not ray.is_initialized()
    run = tmp_path / "ray"
    res = CliRunner().invoke(
        app,
        ["--quiet", "pipeline", *TINY, "--out", str(run), "--executor", "ray", "--workers", "2"],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    assert not ray.is_initialized(), "the executor left the node it started running"
    assert_same_datasets(reference, run)
    # the files really came from Ray workers, not from this process
    for rel in RunFolder(run).files:
        prov = _provenance(run, rel)
        assert prov["executor"] == "ray" and prov["pid"] != os.getpid(), rel


@pytest.mark.slow  # tests/test_pipeline.py checks the pool against serial on the tiny set
@pytest.mark.timeout(600)
def test_process_pool_gives_the_serial_datasets(tmp_path_factory, tmp_path):
    reference = reference_run(tmp_path_factory)
    run = tmp_path / "pool"
    res = run_pipeline(run, "--executor", "process", "--workers", "2")
    assert res.returncode == 0, res.stderr
    assert_same_datasets(reference, run)


# -- the executor on its own, on a node this module starts -------------------------------------


@pytest.fixture(scope="module")
def ray_node():
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.mark.timeout(300)
def test_outcomes_errors_and_a_dead_worker(ray_node):
    def unit(item: str):
        if item == "exit":
            os._exit(1)  # the worker dies, as on a segfault
        if item == "mesh":
            raise MeshError("ycb/x: 0 faces after cleaning (was 12)")
        if item == "zero":
            return 1 / 0
        return item.upper(), os.environ.get("OMP_NUM_THREADS"), os.environ.get("COGRASP_HOME")

    items = ["a", "exit", "b", "mesh", "c", "zero", "d"]
    ex = make_executor("ray", 2)
    outs = {o.item: o for o in ex.map(unit, items)}
    ex.close()
    assert ray.is_initialized(), "close() shut down a Ray it did not start"
    assert sorted(outs) == sorted(items)
    for item in "abcd":
        assert outs[item].ok and outs[item].value == (item.upper(), "1", os.environ["COGRASP_HOME"])
    assert outs["exit"].error.startswith("Ray worker died")
    assert outs["mesh"].error == "ycb/x: 0 faces after cleaning (was 12)"
    assert outs["zero"].error == "ZeroDivisionError: division by zero"
    assert "ZeroDivisionError" in outs["zero"].detail


@pytest.mark.timeout(300)
def test_fail_fast_cancels_what_is_left(ray_node):
    def unit(item: str):
        if item == "bad":
            raise ValueError("bad object")
        time.sleep(600)  # only cancellation ends these
        return item

    ex = make_executor("ray", 2)
    outs = list(ex.map(unit, ["bad", "s1", "s2", "s3", "s4"], fail_fast=True))
    ex.close()
    assert [o.item for o in outs] == ["bad"] and not outs[0].ok
    # map() returned after the cancelled task ended, so both CPUs come back in seconds, long
    # before the task could finish (600 s). Before map() waited for its cancels, a cancel that
    # Ray lost (a loaded node) left the task sleeping with its CPU: CI failed after 300 s.
    deadline = time.monotonic() + 60
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 2, ray.available_resources()


class _LossyRay:
    """A stand-in for the ``ray`` module whose tasks ignore the first ``lose`` cancels each, as
    Ray does with a cancel that reaches a worker before the task has started."""

    def __init__(self, lose: int):
        self.lose, self.cancels = lose, {}

    def cancel(self, ref, force):
        assert force
        self.cancels[ref] = self.cancels.get(ref, 0) + 1

    def wait(self, refs, num_returns, timeout, fetch_local):
        assert num_returns == len(refs) and not fetch_local
        ended = [r for r in refs if self.cancels.get(r, 0) > self.lose]
        return ended, [r for r in refs if r not in ended]


def test_cancel_asks_again_until_the_tasks_end(monkeypatch, caplog):
    from cograsp import ray_executor

    monkeypatch.setattr(ray_executor, "CANCEL_RETRY_S", 0.0)
    fake = _LossyRay(lose=2)
    assert ray_executor.cancel(fake, ["t1", "t2"]) == []
    assert fake.cancels == {"t1": 3, "t2": 3}  # two lost, the third took
    assert ray_executor.cancel(fake, []) == [] and fake.cancels == {"t1": 3, "t2": 3}
    # a task no cancel ends is given up on after wait_s, with a warning, not waited on forever
    stuck = _LossyRay(lose=10**9)
    with caplog.at_level("WARNING", logger="cograsp.ray_executor"):
        assert ray_executor.cancel(stuck, ["t3"], wait_s=0.0) == ["t3"]
    assert "1 cancelled Ray task(s) still running" in caplog.text


@pytest.mark.timeout(300)
def test_pipeline_connects_to_a_cluster_by_address_and_leaves_it_running(
    ray_node, tmp_path_factory, tmp_path
):
    """``cograsp pipeline --executor ray --address ADDR`` in another process runs its tasks on
    this module's node, records the address in the run's config, and leaves the node up."""
    reference = reference_run(tmp_path_factory)
    run = tmp_path / "cluster"
    cmd = [
        sys.executable,
        "-m",
        "cograsp.cli",
        "--quiet",
        "pipeline",
        "--until",
        "label",
        "--preset",
        "tiny",
        "--objects",
        OBJECTS[0],
        "--out",
        str(run),
        "--executor",
        "ray",
        "--address",
        ray_node,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr
    assert f'address = "{ray_node}"' in (run / "config.toml").read_text()
    files = [rel for rel in RunFolder(run).files if rel.startswith(f"objects/{OBJECTS[0]}/")]
    assert files
    for rel in files:
        assert _provenance(run, rel)["executor"] == "ray"
        a, b = datasets_of(reference / rel), datasets_of(run / rel)
        assert sorted(a) == sorted(b), rel
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{rel}:{name}")
    assert ray.cluster_resources().get("CPU") == 2  # still up, still this one node
    assert len([n for n in ray.nodes() if n["Alive"]]) == 1


def test_unknown_executor_names_ray():
    from cograsp.errors import ConfigError

    with pytest.raises(ConfigError, match="serial, process, ray"):
        make_executor("dask")
