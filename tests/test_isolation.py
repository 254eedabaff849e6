"""The README's test command is isolated from the user's own setup: a pytest session never sees
the shell's COGRASP_HOME (imported objects, the hand asset) or COGRASP_MANO_MODEL, and what one
test sets for spawned workers (``--catalog``, ``--mano-model``) does not reach the next."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

INNER = textwrap.dedent('''
    import os

    def test_a_sees_none_of_the_users_settings():
        assert os.environ["COGRASP_HOME"] != os.environ["OUTER_USER_HOME"]
        assert "COGRASP_MANO_MODEL" not in os.environ

    def test_b_sets_them_as_a_cli_option_does():
        os.environ["COGRASP_HOME"] = "/elsewhere/catalog"
        os.environ["COGRASP_MANO_MODEL"] = "/elsewhere/MANO_RIGHT.pkl"

    def test_c_gets_the_sessions_values_back():
        assert os.environ["COGRASP_HOME"] not in ("/elsewhere/catalog", os.environ["OUTER_USER_HOME"])
        assert "COGRASP_MANO_MODEL" not in os.environ
''')


def test_a_test_session_never_sees_the_users_catalogue_or_mano_model(tmp_path):
    user_home = tmp_path / "user_home"
    (user_home / "objects").mkdir(parents=True)
    (user_home / "objects" / "mine.json").write_text("{}")
    mano = tmp_path / "MANO_RIGHT.pkl"
    mano.write_bytes(b"not a pickle")
    (tmp_path / "inner").mkdir()
    (tmp_path / "inner" / "test_inner.py").write_text(INNER)
    before = sorted(p.relative_to(user_home) for p in user_home.rglob("*"))
    env = {**os.environ, "COGRASP_HOME": str(user_home), "COGRASP_MANO_MODEL": str(mano),
           "OUTER_USER_HOME": str(user_home),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider",
                          str(tmp_path / "inner" / "test_inner.py")],
                         cwd=tmp_path / "inner", env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert "3 passed" in res.stdout
    assert sorted(p.relative_to(user_home) for p in user_home.rglob("*")) == before
