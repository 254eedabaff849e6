"""Shared fixtures: a private catalogue per session, the YCB mirror, tiny runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

YCB = Path(__file__).resolve().parents[2] / "shared" / "ycb"


# the user's own settings that would change what the tests see: their catalogue (imported
# objects, the hand asset) and their MANO model (a tests' hand is the open asset)
USER_ENV = ("COGRASP_HOME", "COGRASP_MANO_MODEL")


@pytest.fixture(scope="session", autouse=True)
def _private_catalog(tmp_path_factory):
    """Never touch the user's catalogue or MANO file: every test session gets its own
    COGRASP_HOME and no COGRASP_MANO_MODEL, whatever the shell running pytest exports."""
    saved = {k: os.environ.get(k) for k in USER_ENV}
    os.environ.pop("COGRASP_MANO_MODEL", None)
    os.environ["COGRASP_HOME"] = str(tmp_path_factory.mktemp("cograsp_home"))
    yield Path(os.environ["COGRASP_HOME"])
    _restore(saved)


@pytest.fixture(autouse=True)
def _no_env_leaks_between_tests():
    """A CLI test's --catalog or --mano-model sets these for spawned workers; the next test
    gets the session's values back."""
    saved = {k: os.environ.get(k) for k in USER_ENV}
    yield
    _restore(saved)


def _restore(saved: dict[str, str | None]) -> None:
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture(scope="session")
def ycb_root() -> Path:
    if not YCB.is_dir():
        pytest.skip(f"YCB mirror not found at {YCB}")
    return YCB


@pytest.fixture(scope="session")
def ycb_catalog(tmp_path_factory, ycb_root):
    """A catalogue with four representative YCB objects imported (shipped collision.obj)."""
    from cograsp.config import build_config
    from cograsp.datasets.catalog import Catalog, import_ycb

    cat = Catalog(tmp_path_factory.mktemp("ycb_catalog"))
    cfg = build_config(preset="tiny")
    failures = import_ycb(cat, ycb_root, cfg, ids=["025_mug", "032_knife", "037_scissors", "003_cracker_box"])
    assert failures == {}
    return cat


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """`cograsp pipeline --preset tiny` (serial), made once per session: tests/test_pipeline.py
    reads it (and must not change it), tests/test_readme.py's tour resumes a copy of it."""
    from typer.testing import CliRunner

    from cograsp.cli import app
    from cograsp.run import RunFolder

    run = tmp_path_factory.mktemp("runs") / "tiny"
    res = CliRunner().invoke(app, ["--quiet", "pipeline", "--preset", "tiny", "--out", str(run), "--executor", "serial"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    # the pipeline selects and checks what its selecting net never saw: with the shipped net
    # (trained on other objects) every built-in of the run, not only the run's own test objects
    from cograsp.training.stage import seen_objects, shipped_checkpoint

    objects = RunFolder(run).units("object")
    assert not set(objects) & seen_objects(shipped_checkpoint())
    assert RunFolder(run).units("selection") == RunFolder(run).units("picks") == objects
    return run
