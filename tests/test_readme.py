"""The README keeps itself true: every command of its tour, run as a user types it.

The tour block of README.md is extracted and each line runs literally, in order, in one
working folder (with ``../shared/ycb`` beside it, as in a clone), with two changes that keep
the test short and say nothing about correctness: the first command that creates the YCB run
gets ``--preset tiny``, and where the tour names the whole YCB mirror it gets three objects.
One change saves a minute: the tour's ``cograsp pipeline --preset tiny --out runs/tiny`` finds a
copy of the session's tiny run (tests/conftest.py ``tiny_run``: the same command, serial, which
tests/test_pipeline.py checks from an empty folder) and resumes it, as a user rerunning the
tour would; the lines after it use that run. Each command must exit 0, and at the end every file that the README's stage table names must
exist for every object of the run. The recording ``cograsp view`` wrote is then read back
with Rerun's own command-line tool.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
EXE = Path(sys.executable).parent / "cograsp"
TOUR_YCB = ("025_mug", "032_knife", "037_scissors")  # a handle, a blade, two loops
KEYS = {"review start": "aq"}  # keys an annotator types: accept one pair, quit


def tour_commands(text: str) -> list[str]:
    """The command lines of the README's tour block, comments removed."""
    section = text.split("## A short tour", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README.md: no ```bash block under '## A short tour'"
    lines = [ln.split("  #", 1)[0].strip() for ln in block.group(1).splitlines()]
    return [ln for ln in lines if ln]


def stage_table_paths(text: str) -> dict[str, list[str]]:
    """Per stage row of the README's table: the run-relative paths its 'writes' cell names."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[1].startswith("`cograsp"):
            continue
        rows[cells[0]] = [p for p in re.findall(r"`([^`]+)`", cells[2])
                          if re.match(r"(objects|scenes|reports|training)/", p) or p.endswith((".mcap", ".rrd"))]
    return rows


def limited(args: list[str], made: set[str]) -> list[str]:
    """The tour command with the test's two changes (tiny preset, three YCB objects)."""
    args = list(args)
    ycb = ",".join(f"ycb/{o}" for o in TOUR_YCB)
    for i, a in enumerate(args[:-1]):
        if a == "--objects" and args[i + 1] == "ycb/*":
            args[i + 1] = ycb
    if args[1:4] == ["objects", "import", "ycb"]:
        args += ["--objects", ",".join(TOUR_YCB)]
    if "--run" in args and args[0] == "cograsp":
        run = args[args.index("--run") + 1]
        if run not in made and "--preset" not in args:
            args += ["--preset", "tiny"]
        made.add(run)
    return args


def test_tour_parsing_finds_every_stage():
    text = README.read_text()
    cmds = [shlex.split(c) for c in tour_commands(text)]
    names = {c[1] for c in cmds} | {" ".join(c[1:3]) for c in cmds}
    assert {"render", "robot-grasps", "hand-grasps", "label", "label ablation", "train", "select",
            "evaluate", "check", "evaluate picks", "view", "review start", "inspect",
            "pipeline"} <= names
    rows = stage_table_paths(text)
    assert {"render", "train", "select", "evaluate", "check"} <= set(rows)
    assert "objects/<id>/picks.h5" in rows["check"] and "reports/table2.md" in rows["check"]
    assert "land next" not in text and "MAIN_JOB_TIMES" not in text


@pytest.fixture(scope="module")
def tour(tmp_path_factory, ycb_root, tiny_run):
    """Run the whole tour once in a folder laid out like a clone: work/ with ../shared/ycb."""
    base = tmp_path_factory.mktemp("tour")
    (base / "shared").mkdir()
    (base / "shared" / "ycb").symlink_to(ycb_root, target_is_directory=True)
    work = base / "work"
    work.mkdir()
    env = {**os.environ, "COGRASP_HOME": str(base / "home")}  # a new user's empty catalogue
    env.pop("DISPLAY", None)  # `review start` spawns a viewer: none opens, the review goes on
    made: set[str] = set()
    results = []
    for line in tour_commands(README.read_text()):
        args = limited(shlex.split(line), made)
        keys = next((k for name, k in KEYS.items() if " ".join(args[1:3]) == name), None)
        if args[1] == "pipeline" and args[args.index("--out") + 1] == "runs/tiny":
            shutil.copytree(tiny_run, work / "runs" / "tiny")  # resumed: see the docstring
        res = subprocess.run([str(EXE), *args[1:]], cwd=work, env=env, capture_output=True,
                             text=True, timeout=900, input=keys,
                             stdin=None if keys is not None else subprocess.DEVNULL)
        results.append((line, args, res))
        if res.returncode != 0:
            break
    return work, results


def test_every_tour_command_exits_0(tour):
    work, results = tour
    for line, args, res in results:
        assert res.returncode == 0, (f"README tour: `{line}` (run as {shlex.join(args)}) exited "
                                     f"{res.returncode}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
        assert "Traceback" not in res.stderr, f"`{line}`:\n{res.stderr[-3000:]}"
        if args[1] == "pipeline" and "runs/tiny" in args:  # the copy resumed, nothing recomputed
            assert "up to date" in res.stdout + res.stderr, res.stdout[-3000:]
    assert len(results) == len(tour_commands(README.read_text()))


# stage rows whose files the tour writes in another run than runs/ycb
ROW_RUNS = {"evaluate scenes": "tiny"}  # the tour evaluates the tiny pipeline's scene


def test_the_files_the_stage_table_names_exist(tour):
    work, results = tour
    assert all(r.returncode == 0 for _, _, r in results)
    missing = []
    for stage, paths in stage_table_paths(README.read_text()).items():
        run = work / "runs" / ROW_RUNS.get(stage, "ycb")
        for p in paths:
            where = work if p.endswith((".mcap", ".rrd")) else run
            targets = [p.replace("<id>", f"ycb/{o}") for o in TOUR_YCB] if "<id>" in p else [p]
            missing += [f"{stage}: {t}" for t in targets if not (where / t).is_file()]
    assert not missing, f"the README's stage table names files the tour did not write: {missing}"
    # the tiny pipeline wrote its tables too
    assert (work / "runs" / "tiny" / "reports" / "table2.md").is_file()


def test_the_tour_recording_lists_picks_with_rerun_tools(tour):
    """`cograsp view` on a run with every file kind (picks included) wrote a recording whose
    entities `rerun rrd print` lists: the object, grasps, hands, pairs and both pick methods."""
    pytest.importorskip("rerun")
    work, results = tour
    assert all(r.returncode == 0 for _, _, r in results)
    rrd = work / "ycb.rrd"
    rerun = Path(sys.executable).parent / "rerun"
    res = subprocess.run([str(rerun), "rrd", "print", str(rrd)], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    entities = set(re.findall(r"\) - (/\S+) - ", res.stdout))
    for prefix in ("/world/object", "/world/grasps/robot/", "/world/grasps/hand/", "/pairs/",
                   "/world/picks/cograsp/", "/world/picks/robot-centric/"):
        assert any(e.startswith(prefix) for e in entities), f"{prefix} not in {rrd}"


def test_the_docs_cite_only_pages_in_the_repository():
    """README.md, BENCHMARKS.md and docs/ name pages a user can open (DESIGN.md, the team's
    map, is not shipped)."""
    root = README.parent
    missing = []
    for doc in [README, root / "BENCHMARKS.md", *sorted((root / "docs").glob("*.md"))]:
        for name in set(re.findall(r"(?<![\w/.-])((?:docs/[\w-]+|[A-Z][A-Za-z_]*)\.md)\b", doc.read_text())):
            if not ((root / name).is_file() or (doc.parent / name).is_file()):
                missing.append(f"{doc.relative_to(root)} cites {name}")
    assert not missing, missing
