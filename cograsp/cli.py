"""The ``cograsp`` command line: parse options, call the library, show progress, pick exit codes.

Known errors (:class:`~cograsp.errors.CograspError`) print one line and exit 1; ``--verbose``
adds debug logs and the tracebacks of failed objects.
"""

from __future__ import annotations

import functools
import inspect as inspect_mod
import json
import logging
import os
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cograsp import __version__
from cograsp.config import PRESETS, Config, build_config
from cograsp.errors import CograspError, DataError, Interrupted
from cograsp.run import RunFolder

# piped or captured output gets 120 columns rather than rich's default 80, so tables stay readable
console = Console(stderr=True, width=None if sys.stderr.isatty() else 120)
out = Console(width=None if sys.stdout.isatty() else 120)
log = logging.getLogger("cograsp")

app = typer.Typer(
    name="cograsp",
    help="Build, label, inspect and use datasets for human-aware robot grasping (CoGrasp).\n\n"
         "Start with `cograsp pipeline --out runs/demo` (the embedded default objects), or see "
         "`cograsp objects --help` to import YCB meshes.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
)
objects_app = typer.Typer(help="The object catalogue: list, show, import and download objects.",
                          no_args_is_help=True)
import_app = typer.Typer(help="Import meshes into the catalogue.", no_args_is_help=True)
download_app = typer.Typer(help="Download official object sets.", no_args_is_help=True)
app.add_typer(objects_app, name="objects")
objects_app.add_typer(import_app, name="import")
objects_app.add_typer(download_app, name="download")

_state = {"quiet": False, "verbose": False}

F = TypeVar("F", bound=Callable[..., Any])


def command_line(*extra: str) -> str:
    """The command being run, as a user would type it again (plus ``extra`` arguments)."""
    args = sys.argv[1:]
    return shlex.join(["cograsp", *args, *(a for a in extra if a not in args)])


def handle_errors(fn: F) -> F:
    """Map known errors to one line on stderr and their exit code (1, or 130 when interrupted);
    Ctrl-C says what was kept and how to resume."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except CograspError as exc:
            # escaped: messages name config sections as [label], which rich would eat as markup
            label = "[bold yellow]stopped:[/]" if isinstance(exc, Interrupted) else "[bold red]error:[/]"
            console.print(f"{label} {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            # files are written atomically and recorded as each unit finishes: all of that stays
            run = kwargs.get("run") or kwargs.get("out_dir")
            kept = (f"every file finished so far is kept and recorded in {Path(run) / 'manifest.json'}; "
                    if run is not None else "")
            console.print(f"[bold yellow]interrupted:[/] {escape(kept)}the same command resumes "
                          f"where it stopped:\n  {escape(command_line())}", highlight=False, soft_wrap=True)
            raise typer.Exit(Interrupted.exit_code) from None

    return wrapper  # type: ignore[return-value]


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="debug logs and tracebacks of failures")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bars, only errors and results")] = False,
    rerun: Annotated[str | None, typer.Option(
        "--rerun", help="stream what the stages write to Rerun: spawn | connect[:ADDR] | save:FILE")] = None,
) -> None:
    _state.update(quiet=quiet, verbose=verbose)
    _RERUN["option"] = rerun
    if rerun not in (None, "none"):
        import atexit

        atexit.register(_close_rerun)
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


# -- shared options --------------------------------------------------------------------------
RunOpt = Annotated[Path, typer.Option("--run", help="run folder to read and write (created if missing)")]
ReadRunOpt = Annotated[Path, typer.Option("--run", help="run folder to read (it must exist)")]
ObjectsOpt = Annotated[str | None, typer.Option(
    "--objects", help="object selector: ids, globs or categories, comma-separated "
                      "(e.g. 'builtin/*', 'ycb/025_mug,ycb/03*', 'tools'); default: the run's config")]
PresetOpt = Annotated[str | None, typer.Option(
    "--preset", help=f"config preset ({'|'.join(PRESETS)}): tiny for tests, default for the main job, "
                     "paper for the paper's scale")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", help="TOML config file (see <run>/config.toml for every key)")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="override one key: section.key=value (repeatable)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="recompute even when the outputs are up to date")]
ExecutorOpt = Annotated[str | None, typer.Option(
    "--executor", help="serial | process | ray (default: process; ray needs the ray extra)")]
AddressOpt = Annotated[str | None, typer.Option(
    "--address", help="Ray cluster for --executor ray (ray://HOST:10001, HOST:6379 or auto); default: a local Ray node")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", help="worker processes (0: all cores)")]
FailFastOpt = Annotated[bool, typer.Option("--fail-fast", help="stop at the first failing object")]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="run seed")]
CatalogOpt = Annotated[Path | None, typer.Option(
    "--catalog", help="catalogue folder (default: $COGRASP_HOME or the user cache directory)")]


def _config(run: Path | None, preset: str | None, config_file: Path | None, sets: list[str] | None,
            explicit: dict[str, dict[str, Any]]) -> Config:
    """Defaults < the run's config.toml (or the default preset) < --preset < --config < --set < options."""
    base = RunFolder(run).load_config() if run is not None else None
    if base is None and preset is None:
        preset = "default"
    return build_config(base=base, preset=preset, file=config_file, sets=sets, explicit=explicit)


def _use_catalog(catalog: Path | None) -> None:
    # workers are spawned processes: they find the catalogue through the environment
    if catalog is not None:
        os.environ["COGRASP_HOME"] = str(catalog.resolve())


class RichReporter:
    """Progress bars for run_stages (one bar per stage); with a Rerun sink, each finished
    file is logged to the viewer as it arrives."""

    def __init__(self, progress: Progress | None, sink: Any = None, run: RunFolder | None = None):
        self.progress = progress
        self.tasks: dict[str, Any] = {}
        self.sink, self.run = sink, run

    def start(self, stage: str, total: int, skipped: int) -> None:
        if self.progress is None:
            return
        label = f"{stage}" + (f" ({skipped} up to date)" if skipped else "")
        self.tasks[stage] = self.progress.add_task(label, total=max(total, 0))

    def advance(self, stage: str, unit: str, ok: bool) -> None:
        if self.progress is not None:
            self.progress.update(self.tasks[stage], advance=1)
        if not ok:
            log.debug("%s failed for %s", stage, unit)
        elif self.sink is not None and self.run is not None:
            from cograsp.stages import STAGES

            self.sink.log_run_file(self.run, unit, STAGES[stage].kind)

    def finish(self, stage: str) -> None:
        pass


def _progress() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, disable=_state["quiet"], transient=False)


_RERUN: dict[str, Any] = {"option": None, "sink": None}


def _rerun_sink() -> Any:
    """The Rerun sink of --rerun (one per command, opened on first use), or None."""
    if _RERUN["option"] in (None, "none"):
        return None
    if _RERUN["sink"] is None:
        from cograsp.viz.sink import RerunSink

        _RERUN["sink"] = RerunSink.from_option(_RERUN["option"])
    return _RERUN["sink"]


def _run_and_report(run: Path, stages: list[str], selector: str | None, cfg: Config, force: bool) -> None:
    from cograsp.datasets.catalog import Catalog, catalog_root, resolve
    from cograsp.stages import run_stages

    folder = RunFolder(run)
    ids = resolve(selector or cfg.run.objects, cfg, Catalog(catalog_root()), folder)
    with _progress() as progress:
        reporter = RichReporter(progress, _rerun_sink(), folder)
        summaries = run_stages(folder, stages, ids, cfg, force=force, reporter=reporter)
    failed = {}
    table = Table(title=f"run {run}", show_edge=False)
    for col in ("stage", "done", "up to date", "failed"):
        table.add_column(col, justify="right" if col != "stage" else "left")
    for s in summaries:
        table.add_row(s.stage, str(len(s.done)), str(len(s.skipped)), str(len(s.failed)))
        failed.update({f"{s.stage} {k}": v for k, v in s.failed.items()})
    if not _state["quiet"]:
        out.print(table)
    if failed:
        for key, msg in sorted(failed.items()):
            console.print(f"[red]failed[/] {escape(key)}: {escape(msg)}", highlight=False, soft_wrap=True)
        raise CograspError(f"{len(failed)} unit(s) failed; the rest finished and are recorded in "
                           f"{folder.manifest_path}; fix the cause and rerun the same command")


def _stage_command(stages: list[str], run: Path, objects: str | None, preset: str | None,
                   config_file: Path | None, sets: list[str] | None, force: bool,
                   executor: str | None, workers: int | None, fail_fast: bool, seed: int | None,
                   explicit: dict[str, dict[str, Any]] | None = None) -> None:
    run_opts = {"executor": executor, "workers": workers, "seed": seed}
    if fail_fast:
        run_opts["fail_fast"] = True
    cfg = _config(run, preset, config_file, sets, {"run": run_opts, **(explicit or {})})
    _run_and_report(run, stages, objects, cfg, force)


# -- stage commands --------------------------------------------------------------------------

@app.command()
@handle_errors
def render(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    n_views: Annotated[int | None, typer.Option("--views", help="partial views per object")] = None,
    scenes: Annotated[int | None, typer.Option("--scenes", help="cluttered scenes to render (0: none)")] = None,
    renderer: Annotated[str | None, typer.Option("--renderer", help="auto | egl | tiny")] = None,
    noise: Annotated[bool | None, typer.Option("--noise/--no-noise", help="depth-noise model on/off")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Render partial views (depth, segmentation, clouds) of each object resting on a table,
    and cluttered scenes when --scenes > 0. Writes objects/<id>/views.h5 and scenes/*/scene.h5."""
    _use_catalog(catalog)
    explicit = {"render": {"n_views": n_views, "scenes": scenes, "renderer": renderer, "noise": noise}}
    _stage_command(["render", "scenes"], run, objects, preset, config, set_, force, executor,
                   workers, fail_fast, seed, explicit)


@app.command()
@handle_errors
def complete(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    method: Annotated[str | None, typer.Option("--method", help="oracle (sample the object mesh) | partial (the "
                                                               "view as is) | symmetry | learned")] = None,
    n_points: Annotated[int | None, typer.Option("--points", help="points in PC^c")] = None,
    view: Annotated[int | None, typer.Option("--view", help="view completed from (not oracle)")] = None,
    model: Annotated[str | None, typer.Option("--model", help="completion checkpoint for --method learned "
                                                              "(default: the shipped one)")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Complete each object's cloud into PC^c (objects/<id>/completion.h5): from the mesh
    (oracle) or from one rendered partial view (partial, symmetry, learned; docs/perception.md)."""
    _use_catalog(catalog)
    explicit = {"complete": {"method": method, "n_points": n_points, "view": view, "model": model}}
    _stage_command(["complete"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, explicit)


@app.command("train-completion")
@handle_errors
def train_completion(
    out_path: Annotated[Path, typer.Option("--out", help="checkpoint to write (a .json with the recipe, the "
                                                         "object split and timings is written beside it)")] = Path("completion_net.pt"),
    ycb: Annotated[Path | None, typer.Option("--ycb", help="YCB folder (official layout): its objects join the "
                                                           "split (test: see docs/perception.md)")] = None,
    work: Annotated[Path | None, typer.Option("--work", help="folder for the rendered training data (kept: a "
                                                             "rerun reuses it; default: <catalogue>/completion-data)")] = None,
    per_family: Annotated[int, typer.Option("--per-family", help="procedural training instances per family")] = 12,
    val_per_family: Annotated[int, typer.Option("--val-per-family", help="validation instances per family")] = 2,
    test_per_family: Annotated[int, typer.Option("--test-per-family", help="test instances per family "
                                                                           "(recorded, never rendered here)")] = 2,
    epochs: Annotated[int, typer.Option("--epochs", help="passes over the training views")] = 60,
    minutes: Annotated[float, typer.Option("--minutes", help="wall-clock training budget (the epochs run "
                                                           "depend on the machine's speed; the JSON "
                                                           "records them)")] = 14.0,
    scenes: Annotated[int, typer.Option("--scenes", help="cluttered scenes rendered for training")] = 24,
    threads: Annotated[int, typer.Option("--threads", help="torch threads while training (at most 2 on a "
                                                           "shared 2-core machine; 1 measured 6x faster under load)")] = 1,
    workers: WorkersOpt = None,
    seed: SeedOpt = None,
) -> None:
    """Train the completion net on rendered partial views (single objects and cluttered
    scenes) of procedural instances (seeds from 1000) and YCB scans, split by object. The
    shipped net is `cograsp train-completion --ycb DIR --out training/data/completion_net.pt`
    (the defaults; its JSON records the command, the split, the epochs run and the times)."""
    from cograsp.datasets.catalog import catalog_root
    from cograsp.training.completion import DataSettings, TrainSettings, train_from_scratch

    work = work or catalog_root() / "completion-data"
    with _progress() as bar:
        data_task = bar.add_task("rendering training views", total=None)
        task = bar.add_task("training the completion net", total=epochs)

        def report(row: dict) -> None:
            bar.update(data_task, completed=1, total=1)
            bar.update(task, completed=row["epoch"],
                       description=f"epoch {row['epoch']}: loss {row['loss']:.3f}, "
                                   f"val Chamfer-L1 {row['val_chamfer_l1_mm']:.2f} mm")

        doc = train_from_scratch(out_path, work, ycb=ycb, per_family=per_family,
                                 val_per_family=val_per_family, test_per_family=test_per_family,
                                 data=DataSettings(scenes=scenes),
                                 settings=TrainSettings(epochs=epochs, max_minutes=minutes, threads=threads,
                                                        seed=seed or 0),
                                 workers=workers or 2, command=command_line(), progress=report)
    out.print(f"wrote {out_path} ({doc['n_parameters']} parameters): best epoch {doc['best_epoch']} of "
              f"{doc['epochs_run']}, validation Chamfer-L1 {doc['val_chamfer_l1_mm']:.2f} mm; data "
              f"{doc['data_wall_s'] / 60:.1f} min wall ({doc['data_cpu_s'] / 60:.1f} CPU-min), training "
              f"{doc['train_wall_s'] / 60:.1f} min wall ({doc['train_cpu_s'] / 60:.1f} CPU-min)", highlight=False)


@app.command("robot-grasps")
@handle_errors
def robot_grasps(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    num: Annotated[int | None, typer.Option("--num", help="robot grasps kept per object (m)")] = None,
    source: Annotated[str | None, typer.Option("--source", help="mesh | complete | partial: what contacts and collisions are computed on (robot.source)")] = None,
    gripper: Annotated[str | None, typer.Option("--gripper", help="gripper description id (default robotiq_2f85)")] = None,
    friction: Annotated[float | None, typer.Option("--friction", help="friction coefficient of the cone test")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Sample m collision-checked antipodal robot grasps per object (objects/<id>/robot.h5).
    Objects wider than the stroke everywhere are recorded as "no grasp fits", not failures."""
    _use_catalog(catalog)
    explicit = {"robot": {"num": num, "source": source, "gripper": gripper, "friction": friction}}
    _stage_command(["robot-grasps"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, explicit)


@app.command("hand-grasps")
@handle_errors
def hand_grasps(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    num: Annotated[int | None, typer.Option("--num", help="hand grasps delivered per object (n)")] = None,
    prior: Annotated[str | None, typer.Option("--prior", help="on | off: steer hands to the human grasp region")] = None,
    region: Annotated[str | None, typer.Option(
        "--region", help="auto | annotated | predicted | none: the region hands are steered to (auto: the "
                         "object's annotation, else the predicted region of objects nobody annotated)")] = None,
    source: Annotated[str | None, typer.Option(
        "--source", help="mesh | complete: hands made on the repaired mesh, or on the completed cloud alone "
                         "(the region then as cloud points)")] = None,
    mano_model: Annotated[Path | None, typer.Option(
        "--mano-model", help="your MANO_RIGHT.pkl (MANO licence, https://mano.is.tue.mpg.de); "
                             "default: $COGRASP_MANO_MODEL, else the open hand asset")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Synthesise n MANO-format hand grasps per object for a handover (objects/<id>/hands.h5),
    in the object's human grasp region when it has one; a shortfall is reported per object."""
    _use_catalog(catalog)
    if mano_model is not None:  # workers are spawned: they read it from the environment
        if not mano_model.is_file():
            raise CograspError(f"{mano_model}: MANO model file not found")
        os.environ["COGRASP_MANO_MODEL"] = str(mano_model.resolve())
    if prior is not None and prior not in ("on", "off"):
        raise CograspError(f"--prior must be on or off, not {prior!r}")
    explicit = {"hands": {"num": num, "prior": None if prior is None else prior == "on", "region": region,
                          "source": source}}
    _stage_command(["hand-grasps"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, explicit)


regions_app = typer.Typer(help="Where people hold an object: the human-grasp region predictor "
                                "(predict per object, train, evaluate against annotations).",
                           no_args_is_help=True)
app.add_typer(regions_app, name="regions")


@regions_app.command("predict")
@handle_errors
def regions_predict(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    model: Annotated[str | None, typer.Option("--model", help="predictor checkpoint (default: the shipped one)")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Predict each object's human grasp region from its completed cloud alone
    (objects/<id>/region.h5); the hand stage uses it for objects nobody annotated."""
    _use_catalog(catalog)
    _stage_command(["human-region"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, {"region": {"model": model}})


@regions_app.command("train")
@handle_errors
def regions_train(
    out_path: Annotated[Path, typer.Option("--out", help="checkpoint to write (a .json with the recipe and "
                                                         "metrics is written beside it)")] = Path("region_net.pt"),
    per_family: Annotated[int, typer.Option("--per-family", help="procedural training instances per family")] = 150,
    val_per_family: Annotated[int, typer.Option("--val-per-family", help="validation instances per family")] = 6,
    epochs: Annotated[int, typer.Option("--epochs", help="passes over the training clouds")] = 16,
    ycb: Annotated[Path | None, typer.Option("--ycb", help="YCB folder: also train on its annotated scans "
                                                           "named by --ycb-objects")] = None,
    ycb_objects: Annotated[str | None, typer.Option("--ycb-objects", help="comma-separated YCB ids to train on "
                                                                           "(never score on these)")] = None,
    camera_per_family: Annotated[int, typer.Option(
        "--camera-per-family", min=0, help="also train on learned completions of rendered views (alone and "
                                           "in clutter) of this many instances per family (seeds from 20000), "
                                           "as `cograsp infer` completes a camera frame; 0: mesh clouds only")] = 0,
    camera_val_per_family: Annotated[int, typer.Option(
        "--camera-val-per-family", min=0, help="validation instances per family for the completed clouds")] = 3,
    completion_model: Annotated[str | None, typer.Option(
        "--completion-model", help="completion net for the completed clouds (default: the shipped one)")] = None,
    work: Annotated[Path | None, typer.Option(
        "--work", help="folder for the rendered views (kept: a rerun reuses them; default: "
                       "<catalogue>/region-camera-data)")] = None,
    workers: WorkersOpt = None,
    seed: SeedOpt = None,
) -> None:
    """Train the human-grasp region predictor on procedural instances (seeds from 1000: the
    embedded default set is seed 0), optionally on learned completions of their rendered views
    (--camera-per-family) and on annotated YCB scans. The shipped predictors: `cograsp regions
    train --out training/data/region_net.pt` (the defaults; runs' human-region stage) and
    `cograsp regions train --camera-per-family 12 --out training/data/region_net_camera.pt`
    (`cograsp infer` on a learned completion); the JSON beside each records its recipe."""
    import numpy as np

    from cograsp.training.affordance import (
        RegionTrainSettings,
        camera_train_val,
        mesh_sample,
        procedural_train_val,
        train_region_net,
    )

    rng = np.random.default_rng(seed or 0)
    with _progress() as bar:
        task = bar.add_task("sampling training clouds", total=None)
        train, val = procedural_train_val(per_family, val_per_family, rng,
                                          progress=lambda i, n: bar.update(task, completed=i, total=n))
    data: dict = {"command": command_line(), "per_family": per_family, "val_per_family": val_per_family,
                  "camera_per_family": camera_per_family}
    if camera_per_family > 0:
        from cograsp.datasets.catalog import catalog_root

        work = work or catalog_root() / "region-camera-data"
        with _progress() as bar:
            task = bar.add_task("rendering views, then completing them", total=None)
            cam_train, cam_val = camera_train_val(
                work, camera_per_family, camera_val_per_family, rng, completion_model=completion_model,
                workers=workers or 2, progress=lambda i, n: bar.update(task, completed=i, total=n))
        train, val = train + cam_train, val + cam_val
        data.update(camera_val_per_family=camera_val_per_family, completion_model=completion_model or "shipped",
                    work=str(work), completed_train_clouds=len(cam_train), completed_val_clouds=len(cam_val))
    if ycb_objects:
        from cograsp.datasets.regions import _load_scan, region_mask

        if ycb is None:
            raise CograspError("--ycb-objects needs --ycb DIR")
        for oid in [o.strip().removeprefix("ycb/") for o in ycb_objects.split(",") if o.strip()]:
            v, f = _load_scan(ycb, oid)
            mask = region_mask(oid, v, f)
            if mask is None or not mask.any():
                raise CograspError(f"ycb/{oid}: no annotated holding region to train on")
            train.append(mesh_sample(f"ycb/{oid}", v, f, mask, 2048, rng))
    with _progress() as bar:
        task = bar.add_task("training the region predictor", total=epochs)

        def report(row: dict) -> None:
            bar.update(task, completed=row["epoch"],
                       description=f"epoch {row['epoch']}: loss {row['loss']:.3f}, val AUROC {row['val_auroc']:.3f}")

        doc = train_region_net(train, val, out_path, RegionTrainSettings(epochs=epochs, seed=seed or 0),
                               progress=report, data=data)
    out.print(f"wrote {out_path} ({doc['n_parameters']} parameters, {doc['train_seconds'] / 60:.1f} min): "
              f"best epoch {doc['best_epoch']}, validation AUROC {doc['val_mean']['auroc']:.3f}, IoU "
              f"{doc['val_mean']['iou']:.3f} at threshold {doc['threshold']:.2f}", highlight=False)
    if len(doc["val_by_source"]) > 1:
        out.print("validation clouds by source: " + "; ".join(
            f"{src} AUROC {m['auroc']:.3f}, IoU {m['iou']:.3f}" for src, m in doc["val_by_source"].items()),
            highlight=False)


@regions_app.command("evaluate")
@handle_errors
def regions_evaluate(
    ycb: Annotated[Path, typer.Option("--ycb", help="YCB folder with the annotated scans")],
    out_dir: Annotated[Path, typer.Option("--out", help="folder for the table (.md/.json) and pictures")] = Path("reports/regions"),
    model: Annotated[str | None, typer.Option("--model", help="predictor checkpoint (default: the shipped one)")] = None,
    objects: Annotated[str | None, typer.Option("--objects", help="comma-separated YCB ids (default: every "
                                                                    "annotated object in the folder)")] = None,
    pictures: Annotated[bool, typer.Option("--pictures/--no-pictures", help="a PNG per object: predicted vs annotated")] = True,
) -> None:
    """Score the predictor against the authored YCB regions (per-face AUROC and IoU, area
    weighted) on objects it never trained on; objects it trained on are refused."""
    from cograsp.training.region_eval import evaluate_regions

    ids = [o.strip().removeprefix("ycb/") for o in objects.split(",")] if objects else None
    md, _, _ = evaluate_regions(ycb, out_dir, model=model, ids=ids, pictures=pictures)
    out.print(md.read_text(), highlight=False, markup=False)


label_app = typer.Typer(help="Co-grasp labels of every robot/hand pair (objects/<id>/labels.h5).",
                        invoke_without_command=True)
app.add_typer(label_app, name="label")


@label_app.callback()
@handle_errors
def label(
    ctx: typer.Context,
    run: Annotated[Path | None, typer.Option("--run", help="run folder to read and write")] = None,
    objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    angle: Annotated[str | None, typer.Option("--angle", help="signed (paper) | absolute (released code)")] = None,
    gripper_points: Annotated[str | None, typer.Option("--gripper-points", help="surface (paper) | panda7 (released code)")] = None,
    hull_test: Annotated[bool | None, typer.Option("--hull-test/--no-hull-test", help="S_n = 0 where the hulls intersect")] = None,
    mcap: Annotated[Path | None, typer.Option("--mcap", help="also write an MCAP log of the run to this file")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Score every robot/hand pair (S_d, S_a, S_n) and label it c = 1 iff S_d > median and
    S_a > median, per object. Runs the robot and hand grasp stages first if needed."""
    if ctx.invoked_subcommand is not None:
        return
    if run is None:
        raise CograspError("label: --run DIR is required")
    _use_catalog(catalog)
    explicit = {"label": {"angle": angle, "gripper_points": gripper_points, "hull_test": hull_test}}
    _stage_command(["label"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, explicit)
    if mcap is not None:
        _export_mcap(run, mcap, objects)


@label_app.command("ablation")
@handle_errors
def label_ablation(
    run: ReadRunOpt, objects: ObjectsOpt = None,
    steps: Annotated[int, typer.Option("--steps", help="quantiles swept from 0.2 to 0.8 (13: steps of 0.05)")] = 13,
    out_dir: Annotated[Path | None, typer.Option("--out", help="folder for the CSV and PNG (default <run>/reports)")] = None,
) -> None:
    """The paper's Fig. 5: sweep lambda_d and lambda_a over quantiles (the other fixed at the
    median) and count positive pairs; writes ablation.csv and ablation.png."""
    from cograsp.labelers.report import ablation_report

    paths = ablation_report(RunFolder.existing(run), objects, steps, out_dir)
    for p in paths:
        out.print(f"wrote {p}")


export_app = typer.Typer(help="Export a run: MCAP logs for Foxglove, training shards.", no_args_is_help=True)
app.add_typer(export_app, name="export")


def _export_mcap(run: Path, dest: Path, objects: str | None) -> None:
    from cograsp.labelers.mcap_export import export_mcap

    folder = RunFolder.existing(run)
    ids = _run_objects(folder, objects, "labels")
    summary = export_mcap(folder.root, dest, objects=ids)
    if not _state["quiet"]:
        out.print(f"wrote {dest}: {summary.get('messages', '?')} messages on "
                  f"{len(summary.get('topics', {}))} topics for {len(ids)} object(s)", highlight=False)


def _run_objects(folder: RunFolder, selector: str | None, kind: str) -> list[str]:
    return folder.select_units(kind, selector)


def _objects_in_run(run: Path, objects: str | None, kind: str, first: str) -> str:
    """``--objects`` of a command that works on finished data (select, check): without it, the
    objects of the run that have ``kind`` files, never the config's default set (which would
    compute every upstream stage for objects the run was never made for); none is an error
    that names ``first``, the command to run before."""
    if objects is not None:
        return objects
    have = RunFolder(run).units(kind)
    if not have:
        raise CograspError(f"{run}: no object has a {kind} file yet; run `{first} --run {run}` "
                           "first, or name the objects with --objects")
    return ",".join(have)


def _default_checkpoint(run: Path) -> Path:
    """The run's own training: its cross-validation map ``<run>/training/folds/folds.json``
    when there is one, else ``<run>/training/checkpoints/best.pt``."""
    from cograsp.training.stage import run_checkpoint

    return run_checkpoint(run)


def _run_checkpoint(run: Path, given: Path | None) -> Path:
    """The pruning net a command on ``run`` uses: ``--checkpoint`` (a .pt, a folds.json or a
    run folder, for its own training); else the run's cross-validation map
    (``training/folds/folds.json``) when it has one; else the net its selections were made with
    (its config's ``select.checkpoint``); else the shipped pretrained net."""
    from cograsp.training.stage import run_net

    ckpt = run_net(run, given)
    if not ckpt.is_file():
        hint = (f"; train first (`cograsp train --run {given}`) or name another with --checkpoint"
                if given is not None and Path(given).is_dir() else "")
        raise CograspError(f"{ckpt}: checkpoint not found{hint}")
    return ckpt


@export_app.command("mcap")
@handle_errors
def export_mcap_cmd(
    run: ReadRunOpt,
    dest: Annotated[Path, typer.Option("--out", help="MCAP file to write")],
    objects: ObjectsOpt = None,
) -> None:
    """Write the run as an MCAP file with Foxglove schemas: meshes, views' clouds and cameras,
    robot grasps coloured by their share of positive pairs, hands, and per-pair numbers (JSON)."""
    _export_mcap(run, dest, objects)


@export_app.command("shards")
@handle_errors
def export_shards_cmd(
    runs: Annotated[list[Path], typer.Option("--run", help="run folder(s) to pack (repeatable)")],
    dest: Annotated[Path, typer.Option("--out", help="folder for the shard files")],
    objects: ObjectsOpt = None,
    pairs_per_shard: Annotated[int, typer.Option("--pairs-per-shard", help="pairs per shard file")] = 200_000,
) -> None:
    """Pack labelled runs into a few large self-contained HDF5 shards for a cluster; the trainer's
    reader reads shards and run folders alike."""
    from cograsp.labelers.shards import export_shards

    ids = None
    if objects is not None:
        ids = sorted({o for r in runs for o in _run_objects(RunFolder(r), objects, "labels")})
    paths = export_shards(list(runs), dest, pairs_per_shard=pairs_per_shard, objects=ids)
    for p in paths:
        out.print(f"wrote {p}")


def _train_progress(progress: Progress):
    """Progress bar and log lines of training; with --rerun, the curves stream to Rerun too."""
    task = progress.add_task("train", total=None)
    sink = _rerun_sink()

    def on_event(event: Any) -> None:
        if sink is not None:
            sink.log_training(event)
        if event.kind == "epoch":
            auc = (event.metrics or {}).get("val_auroc")
            log.info("epoch %d: loss %.4f%s", event.epoch + 1, event.loss,
                     f", val AUROC {auc:.3f}" if isinstance(auc, float) else "")
            return
        progress.update(task, completed=event.step % max(event.steps_per_epoch, 1) or event.steps_per_epoch,
                        total=event.steps_per_epoch,
                        description=f"train epoch {event.epoch + 1} loss {event.loss:.3f}")

    return on_event


@app.command()
@handle_errors
def train(
    run: Annotated[Path, typer.Option("--run", help="labelled run folder (its config is used; it must exist)")],
    data: Annotated[list[Path] | None, typer.Option("--data", help="more labelled runs or shard files (repeatable)")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="folder for checkpoints and metrics (default <run>/training)")] = None,
    objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
    epochs: Annotated[int | None, typer.Option("--epochs", help="training epochs")] = None,
    split: Annotated[str | None, typer.Option("--split", help="object (unseen objects; default) | pair")] = None,
    max_pairs: Annotated[int | None, typer.Option("--max-pairs", help="balanced training subset size")] = None,
    device: Annotated[str, typer.Option("--device", help="cpu | cuda")] = "cpu",
    resume: Annotated[bool, typer.Option("--resume", help="continue from <out>/checkpoints/last.pt")] = False,
    labels: Annotated[str, typer.Option("--labels", help="computed | reviewed | majority (annotator verdicts where they exist; ties keep the computed label)")] = "computed",
    folds: Annotated[int | None, typer.Option(
        "--folds", help="cross-validation: K nets (<out>/folds/fold-k), every object a test object of one; "
                        "writes <out>/folds/folds.json for select/evaluate --checkpoint")] = None,
) -> None:
    """Train the pruning network on labelled pairs (BCE, AdamW, balanced subset), splitting the
    objects into training, validation (checkpoint choice) and test objects (never seen; what
    the tables report; split.json). Writes checkpoints, metrics.json and learning curves;
    resume with --resume. --folds K trains one net per fold so every object is tested once.
    Data-parallel: torchrun --nproc_per_node 2 -m cograsp.training.train (docs/training.md)."""
    from cograsp.training.stage import train_folds, train_run

    if labels != "computed":  # annotators' verdicts from <run>/reviews.sqlite (cograsp review)
        from cograsp.viz.review import install_review_reader

        install_review_reader()
    folder = RunFolder.existing(run)  # never a new, empty folder with only a config in it
    cfg = _config(run, preset, config, set_, {"train": {"epochs": epochs, "split": split,
                                                         "max_pairs": max_pairs, "labels": labels}})
    folder.save_config(cfg)
    out_dir = out_dir or run / "training"
    from cograsp.training.train import TrainingInterrupted

    sources, chosen = [run, *(data or [])], objects.split(",") if objects else None
    try:
        with _progress() as progress:
            if folds is not None:
                if folds < 2:
                    raise CograspError(f"--folds must be at least 2, got {folds}")
                path = train_folds(sources, out_dir / "folds", cfg, folds, objects=chosen, device=device,
                                   progress=_train_progress(progress),
                                   on_fold=lambda k, n: log.info("fold %d of %d", k + 1, n))
                out.print(f"wrote {path}: {folds} nets, every object a test object of one; select and "
                          f"evaluate with --checkpoint {path}", highlight=False)
                return
            result = train_run(sources, out_dir, cfg, objects=chosen,
                               device=device, resume=resume, progress=_train_progress(progress))
    except TrainingInterrupted as exc:
        if folds is not None:  # finished folds are kept; the same command trains the rest
            raise Interrupted(f"{exc}; the same command continues the folds:\n  {command_line()}") from None
        again = command_line("--resume") if exc.last is not None else command_line()
        raise Interrupted(f"{exc}; continue with:\n  {again}") from None
    last = result.history[-1] if result.history else {}
    if not _state["quiet"]:
        shown = ", ".join(f"{k.removeprefix('val_')} {v:.3f}" for k, v in last.items()
                          if k.startswith("val_") and isinstance(v, float))
        # epochs are numbered from 1 wherever a person reads them (log lines, file names, curves)
        out.print(f"best checkpoint {result.best_checkpoint} (epoch {result.best_epoch + 1}); {shown}", highlight=False)


@app.command()
@handle_errors
def select(
    run: RunOpt,
    checkpoint: Annotated[Path | None, typer.Option(
        "--checkpoint", help="pruning net: a .pt, a cross-validation folds.json, or a run folder for its own "
                             "training (folds.json if it has one, else best.pt); default: the run's "
                             "folds.json when it has one, else the net of its last selection (its config's "
                             "select.checkpoint), else the shipped pretrained net (docs/pretrained.md)")] = None,
    objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
    force: ForceOpt = False, executor: ExecutorOpt = None, workers: WorkersOpt = None,
    fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    top: Annotated[int | None, typer.Option("--top", help="grasps kept per object (P)")] = None,
    aggregate: Annotated[str | None, typer.Option("--aggregate", help="mean | min over the hands")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Per object, score every (robot candidate, hand) pair with the net alone and keep the
    top P robot grasps g_f (objects/<id>/selection.h5). Default objects: those of the run
    with robot grasps."""
    _use_catalog(catalog)
    from cograsp.training.stage import shipped_checkpoint

    checkpoint = _run_checkpoint(run, checkpoint)
    shipped = checkpoint == shipped_checkpoint()
    explicit = {"select": {"checkpoint": "" if shipped else str(checkpoint.resolve()), "top": top,
                           "aggregate": aggregate}}
    objects = _objects_in_run(run, objects, "robot", "cograsp robot-grasps")
    _stage_command(["select"], run, objects, preset, config, set_, force, executor, workers,
                   fail_fast, seed, explicit)


@app.command()
@handle_errors
def infer(
    out_dir: Annotated[Path, typer.Option("--out", help="folder for inference.h5 and grasps.json")],
    depth: Annotated[Path | None, typer.Option(
        "--depth", help="depth image: 16-bit PNG in millimetres or .npy in metres (0 = no measurement)")] = None,
    intrinsics: Annotated[Path | None, typer.Option(
        "--intrinsics", help="JSON with fx, fy, cx, cy, width, height (pixels)")] = None,
    mask: Annotated[Path | None, typer.Option(
        "--mask", help="instance mask, PNG or .npy of integer ids, the depth image's size")] = None,
    instance: Annotated[str | None, typer.Option(
        "--instance", help="id of the object in the mask (default: the only non-zero id); with "
                           "--scene a segmentation key (1, 2 ...) or an object id of the scene")] = None,
    camera_from_base: Annotated[Path | None, typer.Option(
        "--camera-from-base", help="JSON 4x4 (or .npy): the robot base in the camera frame, metres; "
                                   "gives the up axis and base-frame poses")] = None,
    scene: Annotated[Path | None, typer.Option(
        "--scene", help="instead of files: a rendered scene, RUN/scenes/ID (its world is the base frame)")] = None,
    view: Annotated[int, typer.Option("--view", help="with --scene: the view to use")] = 0,
    checkpoint: Annotated[Path | None, typer.Option(
        "--checkpoint", help="pruning net (.pt) or a run folder (its training/checkpoints/best.pt); "
                             "default: the shipped pretrained net (docs/pretrained.md)")] = None,
    robot_grasps: Annotated[int, typer.Option("--robot-grasps", help="robot candidates sampled (m)")] = 200,
    hands: Annotated[int, typer.Option("--hands", help="predicted human grasps the candidates are scored against")] = 4,
    top: Annotated[int, typer.Option("--top", help="ranked grasps printed and drawn")] = 5,
    seed: Annotated[int, typer.Option("--seed", help="seed of every random draw")] = 0,
    config: ConfigOpt = None, set_: SetOpt = None,
    rerun: Annotated[str | None, typer.Option(
        "--rerun", help="show the result in Rerun: spawn | connect[:ADDR] | save:FILE")] = None,
) -> None:
    """Human-aware robot grasps from one depth frame, no mesh: lift the masked pixels, find the
    table, complete the shape (learned), predict where a person holds it and their hands,
    sample 2F-85 grasps on the completed cloud (collision-checked against it, the table and
    the clutter), and rank them with the pruning net. Writes OUT/inference.h5 (every
    candidate, in object, camera and base frames) and OUT/grasps.json (the ranking).

    Settings come from the pipeline's config sections (complete, region, robot, hands,
    select): --config / --set as for a run (docs/perception.md)."""
    from cograsp.infer import (
        STEPS,
        CameraFrame,
        infer_frame,
        load_depth,
        load_intrinsics,
        load_mask,
        load_transform,
        object_mask,
        scene_frame,
    )

    if out_dir.exists() and not out_dir.is_dir():
        raise CograspError(f"--out {out_dir}: a file is there; name a folder for inference.h5 and grasps.json")
    for name, value, low in (("--top", top, 0), ("--hands", hands, 1)):
        if value < low:
            raise CograspError(f"{name} must be at least {low}, got {value}")
    files = [depth, intrinsics, mask]
    if scene is not None:
        if any(f is not None for f in files):
            raise CograspError("--scene replaces --depth, --intrinsics and --mask: give one or the other")
        if instance is None:
            raise CograspError("--scene needs --instance (a segmentation key 1, 2 ... or an object id)")
        frame = scene_frame(scene, view, instance)
        if camera_from_base is not None:
            frame = CameraFrame(frame.depth, frame.intrinsics, frame.mask,
                                load_transform(camera_from_base), frame.source, frame.object_id)
    else:
        missing = [n for n, f in zip(("--depth", "--intrinsics", "--mask"), files, strict=True) if f is None]
        if missing:
            raise CograspError(f"missing {', '.join(missing)} (or use --scene RUN/scenes/ID)")
        try:
            key = None if instance is None else int(instance)
        except ValueError:
            raise CograspError(f"--instance {instance!r}: the id of the object in the mask, an integer") from None
        frame = CameraFrame(load_depth(depth), load_intrinsics(intrinsics),
                            object_mask(load_mask(mask), key, where=str(mask)),
                            None if camera_from_base is None else load_transform(camera_from_base),
                            source=f"{depth} (mask {mask}, instance {key if key is not None else 'non-zero'})")
    if checkpoint is None:
        from cograsp.training.stage import shipped_checkpoint

        checkpoint = shipped_checkpoint()
    if checkpoint.is_dir():
        ckpt = _default_checkpoint(checkpoint)
        if ckpt.suffix == ".json":
            raise CograspError(f"{checkpoint}: trained by cross-validation; name one fold's checkpoint "
                               "with --checkpoint (a net that never saw the object)")
        checkpoint = ckpt
    explicit = {"robot": {"num": robot_grasps}}
    cfg = build_config(preset=None, file=config, sets=set_, explicit=explicit)
    with _progress() as progress:
        task = progress.add_task("infer", total=len(STEPS))

        def step(name: str) -> None:  # called as each step starts
            progress.update(task, description=f"infer: {name}", completed=STEPS.index(name))

        result = infer_frame(frame, checkpoint=checkpoint, cfg=cfg, n_hands=hands, seed=seed, progress=step)
        progress.update(task, description="infer: done", completed=len(STEPS))
    h5, js = result.write(out_dir, config_json=json.dumps(cfg.to_dict(), default=str), seed=seed)
    if rerun not in (None, "none"):
        from cograsp.viz import rerun_log as rl
        from cograsp.viz.sink import RerunSink
        from cograsp.viz.view import infer_blueprint

        with RerunSink.from_option(rerun, blueprint=infer_blueprint()) as sink:
            rl.log_inference(sink.recording, result, top=top)
    if not _state["quiet"]:
        table = Table(title=f"{len(result.ranking)} ranked of {len(result.robot.poses)} candidates "
                            f"({result.info['n_hands']} predicted hands, completion {result.info['completion']})",
                      show_edge=False)
        for col in ("rank", "c_hat", "quality", "width mm", "position in camera (m)"):
            table.add_column(col, justify="right")
        cam = result.poses("camera")
        for rec in result.ranked()[:top]:
            j = rec["candidate"]
            table.add_row(str(rec["rank"]), f"{rec['c_hat']:.3f}", f"{rec['quality']:.4f}",
                          f"{1000 * rec['width_m']:.1f}", " ".join(f"{v:+.3f}" for v in cam[j][:3, 3]))
        out.print(table)
        out.print(" ".join(f"{k.removesuffix('_s')} {v:.2f} s" for k, v in result.timings.items()))
        if result.info["checkpoint_saw_object"]:
            console.print(f"[yellow]note:[/] the pruning net trained on {escape(frame.object_id)} (or chose "
                          "its checkpoint with it): its c_hat flatter it", highlight=False)
        out.print(f"wrote {h5} and {js}")


evaluate_app = typer.Typer(help="Paper-style tables: Table 1 (S_a, S_d, S_n) and Table 2 (pick checks).",
                           invoke_without_command=True)
app.add_typer(evaluate_app, name="evaluate")


@evaluate_app.callback()
@handle_errors
def evaluate(
    ctx: typer.Context,
    run: Annotated[Path | None, typer.Option("--run", help="run folder to read (it must exist)")] = None,
    checkpoint: Annotated[Path | None, typer.Option(
        "--checkpoint", help=".pt, folds.json or a run folder (its own training); default: the run's "
                             "folds.json when it has one, else the net its selections were made with (its config's "
                             "select.checkpoint; empty: the shipped pretrained net)")] = None,
    objects: Annotated[str | None, typer.Option(
        "--objects", help="objects to report (default: those the net never saw: the test objects of its "
                          "training split or folds; with the shipped net, every object of the run it was "
                          "not trained on). Objects the net saw are refused")] = None,
    hands: Annotated[int, typer.Option("--hands", help="fresh hand grasps per object (the paper uses 4)")] = 4,
    top: Annotated[int, typer.Option("--top", help="grasps each method selects per object (top-1 as in the paper, or top-k)")] = 1,
) -> None:
    """The paper's Table 1 on test objects: S_a (both conventions), S_d, S_n (mean +- std) of
    CoGrasp's selection (hands made without the annotated region), its oracle-region bound, a
    robot-centric baseline (robot-only quality), random and an oracle, against fresh hand
    grasps, beside the paper's rows; writes <run>/reports/table1.md and table1.json.
    `cograsp evaluate picks` writes Table 2 from the pick checks."""
    if ctx.invoked_subcommand is not None:
        return
    if run is None:
        raise CograspError("evaluate: --run DIR is required")
    from cograsp.training.stage import evaluate_run

    folder = RunFolder.existing(run)
    cfg = _config(run, None, None, None, {})
    ckpt = _run_checkpoint(run, checkpoint)
    ids = [t.strip() for t in objects.split(",")] if objects else None
    if top < 1:
        raise CograspError(f"--top must be at least 1, got {top}")
    md, _, _ = evaluate_run(folder, ckpt, cfg, objects=ids, n_hands=hands, top=top)
    if not _state["quiet"]:
        out.print(md.read_text(), highlight=False)
        out.print(f"wrote {md}")


@evaluate_app.command("picks")
@handle_errors
def evaluate_picks(
    run: ReadRunOpt,
    objects: Annotated[str | None, typer.Option(
        "--objects", help="comma-separated object ids or globs to report (default: the checked test objects of "
                          "the run's training split or folds; every checked object when it has none)")] = None,
) -> None:
    """Table 2 in simulation: per object, category and overall, 'leaves human grabbing
    portion', stability and both (the paper's success) with 95% Wilson intervals, for CoGrasp,
    the robot-centric baseline, a random selection and the candidates / oracle bounds, and the
    ceiling (the most any selection of all the robot candidates could leave the portion free);
    writes <run>/reports/table2.md and .json, which list the objects used."""
    from cograsp.labelers.check_stage import picks_report
    from cograsp.training.stage import refuse_seen

    folder = RunFolder.existing(run)
    chosen = _report_objects(folder, objects)
    if chosen is None:
        chosen = _checked_test_objects(run, folder)
    else:
        refuse_seen(_run_checkpoint(run, None), chosen)
    md, _, _ = picks_report(folder, objects=chosen)
    if not _state["quiet"]:
        out.print(md.read_text(), highlight=False)
        out.print(f"wrote {md}")


@evaluate_app.command("scenes")
@handle_errors
def evaluate_scenes(
    run: Annotated[Path, typer.Option("--run", help="run folder with rendered scenes (it must exist)")],
    preset: PresetOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
    force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None,
    completions: Annotated[str | None, typer.Option(
        "--completions", help="comma-separated completions to infer with: learned, partial, symmetry "
                              "(default: scene_check.completions, learned,partial)")] = None,
    views: Annotated[int | None, typer.Option("--views", help="first views of each scene to use (0: all)")] = None,
    scenes: Annotated[str | None, typer.Option(
        "--scenes", help="comma-separated scene ids to evaluate and report, e.g. scene-008,scene-009 "
                         "(default: scene_check.scenes, empty: every rendered scene)")] = None,
) -> None:
    """Table 2 from a camera: `cograsp infer` on every view of the run's cluttered scenes and
    every object seen with enough points (depth and instance mask only: no mesh, no annotation),
    its grasps (CoGrasp's ranking, robot-centric, random) checked on the true object under the
    run's trials, beside the run's oracle-fed checks of the same objects. Needs rendered scenes
    (render.scenes > 0) and `cograsp check`. Writes scenes/<id>/scene_picks.h5,
    <run>/reports/scenes/<completion>/table2.md and .json, and reports/scenes/summary.md and
    .json beside them (docs/perception.md)."""
    from cograsp.labelers.scene_picks import check_scene_ids, scene_table2

    render = f"cograsp render --run {run} --set render.scenes=2"
    folder = RunFolder.existing(run, make=render)
    if not folder.units("scene"):
        raise CograspError(f"{run}: no rendered scene; render some first (`{render}`)")
    chosen = tuple(x.strip() for x in scenes.split(",") if x.strip()) if scenes is not None else None
    explicit = {"scene_check": {"completions": completions, "views": views, "scenes": chosen}}
    cfg = _config(run, preset, config, set_, {"run": {"executor": executor, "workers": workers,
                                                      "seed": None}, **explicit})
    check_scene_ids(cfg.scene_check.scenes, folder.units("scene"))  # before anything is run or saved
    _run_and_report(run, ["check-scenes"], None, cfg, force)
    # a fresh read of the manifest the stage wrote; the scenes it was asked for, else all
    md, _, _ = scene_table2(RunFolder(run), scenes=list(cfg.scene_check.scenes) or None)
    if not _state["quiet"]:
        out.print(md.read_text(), highlight=False)
        out.print(f"wrote {md}")


def _checked_test_objects(run: Path, folder: RunFolder) -> list[str] | None:
    """The checked objects that the net of the run's selections never saw (its split's or
    folds' test objects; with the shipped net, every object it was not trained on); None (every
    checked object, with a warning) when that net has no split."""
    from cograsp.training.stage import report_objects

    ckpt = _run_checkpoint(run, None)
    try:
        tested = report_objects(ckpt, sorted(folder.units("picks")))
    except DataError as exc:
        console.print(f"[yellow]warning:[/] {escape(str(exc))}; Table 2 covers every checked object, "
                      "training objects included", highlight=False, soft_wrap=True)
        return None
    chosen = tested
    if not chosen:
        raise CograspError(f"{run}: no checked object is a test object of {ckpt}; check one "
                           f"(`cograsp check --run {run} --objects ...`) that the net never saw")
    if not _state["quiet"]:
        console.print(f"Table 2 on the {len(chosen)} checked test object(s) of {ckpt}", highlight=False)
    return chosen


def _report_objects(folder: RunFolder, objects: str | None) -> list[str] | None:
    """``--objects`` of `evaluate picks`: ids as given (a missing one is an error in the report),
    globs expanded over the run's checked objects."""
    import fnmatch

    if objects is None:
        return None
    ids: list[str] = []
    for term in (t.strip() for t in objects.split(",") if t.strip()):
        if any(ch in term for ch in "*?["):
            matched = [u for u in folder.units("picks") if fnmatch.fnmatch(u, term)]
            if not matched:
                raise CograspError(f"{folder.root}: --objects {term!r} matches no checked object")
            ids += matched
        else:
            ids.append(term)
    return list(dict.fromkeys(ids))


CHECK_STAGES = ["check", "check-baseline", "check-candidates"]


@app.command()
@handle_errors
def check(
    run: RunOpt, objects: ObjectsOpt = None, preset: PresetOpt = None, config: ConfigOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    trials: Annotated[int | None, typer.Option("--trials", help="trials per grasp (yaw, position, robot placement, hand)")] = None,
    candidates: Annotated[int | None, typer.Option(
        "--candidates", help="random robot candidates per object checked for Table 2's random and bound rows")] = None,
    catalog: CatalogOpt = None,
    gui: Annotated[bool, typer.Option("--gui", help="watch one pick in PyBullet's window (the first --objects object, "
                                                      "grasp --grasp); writes nothing")] = False,
    grasp: Annotated[int, typer.Option("--grasp", help="with --gui: which selected grasp to watch")] = 0,
    baseline: Annotated[bool, typer.Option("--baseline", help="with --gui: watch a robot-centric grasp instead")] = False,
) -> None:
    """Simulated UR5e pick checks (analytic IK, static collisions with table and hand, a
    free-floating 2F-85 lifting and shaking the object) of the selected grasps and of the
    robot-centric baseline, and of K random robot candidates per object (Table 2's random and
    bound rows): objects/<id>/picks.h5, picks_baseline.h5 and picks_candidates.h5 (needs
    `cograsp select`; default objects: those with a selection). Each pick also records the grasp
    as a UR5e tool0 pose (object_from_tool0, base_from_tool0)."""
    _use_catalog(catalog)
    if gui:
        _watch_pick(run, objects, grasp, baseline)
        return
    objects = _objects_in_run(run, objects, "selection", "cograsp select")
    explicit: dict[str, dict[str, Any]] = {"check": {"trials": trials, "candidates": candidates}}
    # objects named with --objects may still need a selection: the run's config keeps the
    # checkpoint `select` used (empty: the shipped net), so a selection stays fresh
    _stage_command(CHECK_STAGES, run, objects, preset, config, set_, force,
                   executor, workers, fail_fast, seed, explicit)


def _watch_pick(run: Path, objects: str | None, grasp: int, baseline: bool) -> None:
    from cograsp.labelers.check_stage import watch_pick
    from cograsp.labelers.picks import FAILURE_TYPES

    folder = RunFolder(run)
    chosen = folder.select_units("selection", objects)[0]
    cfg = folder.load_config() or build_config()
    res = watch_pick(folder, chosen, cfg, grasp=grasp, baseline=baseline)
    out.print(f"{chosen} grasp {grasp}: {FAILURE_TYPES[int(res.failure[0, 0])]}, stable {bool(res.stable[0, 0])}, "
              f"leaves the region free {bool(res.region_free[0, 0])}, lift {res.lift_m[0, 0]:.3f} m", highlight=False)


PIPELINE_STAGES = ["objects", "render", "scenes", "complete", "human-region", "robot-grasps", "hand-grasps", "label"]
POST_STEPS = ["train", "select", "evaluate", "check"]


@app.command()
@handle_errors
def pipeline(
    out_dir: Annotated[Path, typer.Option("--out", help="run folder to write")] = Path("runs/default"),
    config: ConfigOpt = None, preset: PresetOpt = None, objects: ObjectsOpt = None,
    set_: SetOpt = None, force: ForceOpt = False, executor: ExecutorOpt = None,
    workers: WorkersOpt = None, fail_fast: FailFastOpt = False, seed: SeedOpt = None,
    catalog: CatalogOpt = None, address: AddressOpt = None,
    rerun: Annotated[str | None, typer.Option(
        "--rerun", help="stream every stage's output to Rerun: spawn | connect[:ADDR] | save:FILE")] = None,
    until: Annotated[str, typer.Option(
        "--until", help="last step: a data stage (render, robot-grasps, hand-grasps, label ...) for "
                        "datagen only, or train, select, evaluate, check (the default: the whole job)")] = "check",
) -> None:
    """The main job: every stage in order on the selected objects (default: the embedded
    built-in set), then a small pruning net, its selections, Table 1, pick checks and Table 2.
    Stages whose outputs are up to date are skipped, so rerunning after a kill resumes."""
    steps = [*PIPELINE_STAGES, *POST_STEPS]
    if until not in steps:
        raise CograspError(f"--until {until!r}: not a pipeline step ({', '.join(steps)})")
    stages = PIPELINE_STAGES[: PIPELINE_STAGES.index(until) + 1] if until in PIPELINE_STAGES else PIPELINE_STAGES
    post = POST_STEPS[: POST_STEPS.index(until) + 1] if until in POST_STEPS else []
    _use_catalog(catalog)
    if address is not None:
        set_ = [*(set_ or []), f"run.address={address!r}"]
    if rerun is not None:
        _RERUN["option"] = rerun
    from cograsp.training.train import TrainingInterrupted

    try:
        _stage_command(stages, out_dir, objects, preset, config, set_, force, executor,
                       workers, fail_fast, seed)
        _pipeline_reports(out_dir, objects)
        if post:
            _pipeline_training(out_dir, objects, force, post)
    except TrainingInterrupted as exc:  # the next run resumes the training from last.pt
        raise Interrupted(f"{exc}; the same command resumes it:\n  {command_line()}") from None
    finally:
        _close_rerun()
    if not _state["quiet"]:
        out.print(f"run written to [bold]{out_dir}[/]; validate it with `cograsp inspect {out_dir}`")


def training_state(training: Path, labels_mtime: float, force: bool) -> str:
    """What the main job does with the training folder of a run whose newest labels file was
    written at ``labels_mtime``: "new" (no folder), "fresh" (its best.pt, or last.pt without
    one, is newer than the labels: keep it, or resume it when it has fewer epochs than asked),
    "empty" (a folder with no checkpoint: a training stopped in its first epoch; start over),
    "stale" (its checkpoint predates the labels) or "forced" (``--force``)."""
    if not training.exists():
        return "new"
    best, last = (training / "checkpoints" / name for name in ("best.pt", "last.pt"))
    ref = best if best.is_file() else last
    if not ref.is_file():
        return "empty"
    if force:
        return "forced"
    return "fresh" if ref.stat().st_mtime >= labels_mtime else "stale"


def _pipeline_training(run: Path, objects: str | None, force: bool, steps: list[str]) -> None:
    """Train a small net on the run's labels (to show training), then select grasps with
    ``select.checkpoint`` (empty: the shipped pretrained net) for the objects that net never
    saw, write Table 1, check those picks and write Table 2 (``steps``: the prefix of
    POST_STEPS to run) — each step skipped when its output is newer than its inputs. The
    objects: with the shipped net, every object of the run it was not trained on (the whole
    embedded default set); with a net that has a split (the run's own, say), its test objects.
    `cograsp select` and `cograsp check` select and check any other object."""
    import shutil
    import time

    from cograsp.training.stage import evaluate_run, train_run
    from cograsp.training.train import epochs_done

    folder = RunFolder(run)
    labels = [folder.path(o, "labels") for o in folder.units("labels")]
    if len(labels) < 3:
        console.print("[yellow]training skipped:[/] needs labelled pairs of at least 3 objects "
                      "(training, validation and test objects)")
        return
    cfg = folder.load_config()
    assert cfg is not None
    training = run / "training"
    ckpt = training / "checkpoints" / "best.pt"
    newest = max(p.stat().st_mtime for p in labels)
    done = epochs_done(training / "checkpoints" / "last.pt")
    state = training_state(training, newest, force)
    fresh = state == "fresh"
    if state == "empty":  # stopped in its first epoch: no checkpoint, nothing to resume or keep
        shutil.rmtree(training)
        console.print(f"{training} holds no checkpoint (the last training stopped in its first "
                      "epoch): training from the start")
    elif state in ("stale", "forced"):  # trained on other labels (or --force): keep it aside
        stale = run / f"training.stale-{time.strftime('%Y%m%d-%H%M%S')}"
        shutil.move(str(training), stale)
        why = "--force" if state == "forced" else "labels changed since the last training"
        console.print(f"{why}: moved it to {stale}")
    resume = fresh and done < cfg.train.epochs  # an interrupted training of these labels
    if resume:
        console.print(f"resuming the training in {training} after epoch {done}")
    if not fresh or resume:
        with _progress() as progress:
            train_run([run], training, cfg, device="cpu", resume=resume,
                      progress=_train_progress(progress))
    if "select" not in steps:
        return
    # the selections and tables use select.checkpoint (empty: the shipped pretrained net,
    # which never saw the embedded default set); the run's own net shows training
    from cograsp.training.stage import refuse_seen, report_objects, resolve_checkpoint

    sel_ckpt = resolve_checkpoint(cfg.select.checkpoint)
    try:  # the tables report what the selecting net never saw: only that is selected and checked
        tested = report_objects(sel_ckpt, sorted(folder.units("robot")))
        refuse_seen(sel_ckpt, tested)
    except DataError as exc:
        console.print(f"[yellow]selection, tables and pick checks skipped:[/] {escape(str(exc))}")
        return
    if not tested:
        console.print(f"[yellow]selection, tables and pick checks skipped:[/] no object that {sel_ckpt} "
                      "never saw has robot grasps")
        return
    if not _state["quiet"]:
        console.print(f"selecting with {sel_ckpt} for the {len(tested)} object(s) it never saw; "
                      "Table 1 and Table 2 report them", highlight=False)
    _run_and_report(run, ["select"], ",".join(tested), cfg, force)
    if "evaluate" in steps:
        table = folder.reports / "table1.md"
        made = max(ckpt.stat().st_mtime, sel_ckpt.stat().st_mtime if sel_ckpt.is_file() else 0.0)
        if force or not table.is_file() or table.stat().st_mtime < made:
            try:
                md, _, _ = evaluate_run(RunFolder(run), sel_ckpt, cfg, objects=tested)
            except DataError as exc:  # e.g. no test object has a robot grasp
                console.print(f"[yellow]table 1 skipped:[/] {escape(str(exc))}")
            else:
                if not _state["quiet"]:
                    out.print(f"wrote {md}")
    if "check" in steps:
        from cograsp.labelers.check_stage import picks_report

        _run_and_report(run, CHECK_STAGES, ",".join(tested), cfg, force)
        try:
            md, _, _ = picks_report(RunFolder(run), objects=tested)  # a fresh view of the manifest
        except DataError as exc:  # e.g. no object has a grasp to check
            console.print(f"[yellow]table 2 skipped:[/] {escape(str(exc))}")
            return
        if not _state["quiet"]:
            out.print(f"wrote {md}")


def _pipeline_reports(run: Path, objects: str | None) -> None:
    """Run-level outputs after the stages: the MCAP log and the threshold ablation. Rewritten
    only when a labels file is newer than them, so a rerun of a finished run is a no-op."""
    from cograsp.labelers.report import ablation_report

    folder = RunFolder(run)
    labels = [folder.path(o, "labels") for o in folder.units("labels")]
    if not labels:
        return
    newest = max(p.stat().st_mtime for p in labels)
    mcap = folder.reports / "run.mcap"
    if not mcap.is_file() or mcap.stat().st_mtime < newest:
        folder.reports.mkdir(parents=True, exist_ok=True)
        _export_mcap(run, mcap, None)
    csv = folder.reports / "ablation.csv"
    if not csv.is_file() or csv.stat().st_mtime < newest:
        ablation_report(folder, None, 13)


# -- objects ---------------------------------------------------------------------------------

@objects_app.command("list")
@handle_errors
def objects_list(
    run: Annotated[Path | None, typer.Option("--run", help="list the objects of this run instead")] = None,
    catalog: CatalogOpt = None, preset: PresetOpt = None,
) -> None:
    """List the embedded default set and the imported objects (or a run's objects)."""
    from cograsp.datasets.catalog import Catalog, catalog_root
    from cograsp.inspect import object_rows

    folder = RunFolder.existing(run) if run is not None else None
    cfg = _config(run, preset, None, None, {})
    cat = Catalog(catalog_root(catalog))
    rows = object_rows(cfg, cat, folder)
    table = Table(show_edge=False, pad_edge=False)
    for col in ("id", "category", "faces", "size (cm)", "volume", "parts", "region"):
        table.add_column(col, no_wrap=col in ("id", "size (cm)"), overflow="fold")
    for r in rows:
        table.add_row(*[str(r[c]) for c in ("id", "category", "faces", "size", "volume", "parts", "region")])
    out.print(table)
    if not _state["quiet"]:
        console.print(f"catalogue: {cat.root} ({len(cat.ids())} imported)")


@objects_app.command("show")
@handle_errors
def objects_show(
    object_id: Annotated[str, typer.Argument(help="object id, e.g. builtin/mug-0 or ycb/025_mug")],
    run: Annotated[Path | None, typer.Option("--run", help="read the object from this run")] = None,
    catalog: CatalogOpt = None,
) -> None:
    """Everything about one object: size, faces, volume validity, parts, region, mass, pose."""
    from cograsp.datasets.catalog import Catalog, catalog_root
    from cograsp.inspect import describe_object, load_object

    cat = Catalog(catalog_root(catalog))
    rec = load_object(object_id, _config(run, None, None, None, {}), cat, RunFolder(run) if run else None)
    for key, value in describe_object(rec).items():
        out.print(f"[bold]{key}[/]: {value}", highlight=False)


@import_app.command("ycb")
@handle_errors
def import_ycb_cmd(
    from_dir: Annotated[Path, typer.Option("--from", help="folder in the official layout <id>_<name>/google_16k/textured.obj")],
    objects: Annotated[str | None, typer.Option("--objects", help="YCB ids to import, comma-separated (default: all found)")] = None,
    units: Annotated[str | None, typer.Option("--units", help="units of the mesh files: m | cm | mm (default: the config's objects.units, m)")] = None,
    catalog: CatalogOpt = None, force: ForceOpt = False, workers: WorkersOpt = None,
    executor: ExecutorOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
) -> None:
    """Import YCB meshes: repair each scan into a watertight volume (the scan is kept for
    rendering), add its human grasp region, resting pose, collision parts and published mass."""
    from cograsp.datasets.catalog import Catalog, catalog_root, import_ycb
    from cograsp.executors import make_executor

    cfg = _config(None, None, config, set_, {"objects": {"units": units},
                                            "run": {"executor": executor, "workers": workers}})
    _use_catalog(catalog)
    cat = Catalog(catalog_root(catalog))
    ids = [s.strip().removeprefix("ycb/") for s in objects.split(",")] if objects else None
    ex = make_executor(cfg.run.executor, cfg.run.workers)
    with _progress() as progress:
        task = progress.add_task("import ycb", total=0)

        counts = {"total": 0}

        def on_start(total: int, skipped: int) -> None:
            counts["total"] = total + skipped
            progress.update(task, total=total,
                            description="import ycb" + (f" ({skipped} up to date)" if skipped else ""))

        def on_done(oid: str, ok: bool, err: str | None) -> None:
            progress.update(task, advance=1)
            if not ok:
                console.print(f"[red]failed[/] {escape(oid)}: {escape(str(err))}", highlight=False, soft_wrap=True)

        try:
            failures = import_ycb(cat, from_dir, cfg, ids=ids, force=force, executor=ex,
                                  on_done=on_done, on_start=on_start)
        finally:
            ex.close()
    if failures:
        rest = (f"{counts['total'] - len(failures)} imported or up to date in {cat.root}"
                if counts["total"] > len(failures) else "none was imported")
        raise CograspError(f"{len(failures)} object(s) failed to import; {rest}")
    if not _state["quiet"]:
        out.print(f"catalogue {cat.root}: {len(cat.ids())} objects imported")


@download_app.command("ycb")
@handle_errors
def download_ycb_cmd(
    dest: Annotated[Path, typer.Option("--to", help="folder to download into (official layout)")],
    objects: Annotated[str | None, typer.Option("--objects", help="YCB ids, comma-separated (default: all in the table)")] = None,
    base_url: Annotated[str | None, typer.Option("--base-url", help="mirror of the official archive folder")] = None,
) -> None:
    """Download the official google_16k YCB archives with resume; checksums are recorded on
    first download and verified after. Then `cograsp objects import ycb --from DIR`."""
    from cograsp.datasets import ycb

    ids = [s.strip().removeprefix("ycb/") for s in objects.split(",")] if objects else sorted(ycb.ycb_table())
    kwargs = {"base_url": base_url} if base_url else {}
    with _progress() as progress:
        tasks: dict[str, Any] = {}

        def on_progress(name: str, done: int, total: int | None) -> None:
            if name not in tasks:
                tasks[name] = progress.add_task(name, total=total)
            progress.update(tasks[name], completed=done, total=total)

        paths = ycb.download(ids, dest, progress=on_progress, **kwargs)
    if not _state["quiet"]:
        out.print(f"{len(paths)} object(s) in {dest}; import with `cograsp objects import ycb --from {dest}`")


# -- viewing and reviewing (cograsp.viz; rerun-sdk from the viz extra, imported when used) ----

from cograsp.viz import cli as _viz_cli  # noqa: E402 - the sub-app only parses; rerun loads lazily

app.command("view")(_viz_cli.view_command)
app.add_typer(_viz_cli.review_app, name="review")


# -- inspect / doctor ------------------------------------------------------------------------

@app.command()
@handle_errors
def inspect(
    path: Annotated[Path | None, typer.Argument(help="a run folder or one .h5 file")] = None,
    schema_doc: Annotated[Path | None, typer.Option("--schema-doc", help="write docs/schema.md (generated from the schema) to this path")] = None,
) -> None:
    """Summarise a run or a file and validate it against the schema and the manifest
    (exit 1 with the list of problems)."""
    from cograsp import inspect as insp

    if schema_doc is not None:
        from cograsp.schema import markdown
        from cograsp.stages import load_stages

        load_stages()
        schema_doc.write_text(markdown())
        out.print(f"wrote {schema_doc}")
        if path is None:
            return
    if path is None:
        raise CograspError("give a run folder or a file to inspect")
    report = insp.inspect_path(path)
    insp.print_report(report, out)
    if report.problems:
        raise CograspError(f"{path}: {len(report.problems)} problem(s) found")


@app.command()
@handle_errors
def doctor() -> None:
    """What this machine can do: renderer, GPU, MANO model, catalogue, package versions."""
    from cograsp.doctor import checks

    for name, ok, text in checks():
        mark = "[green]ok[/]" if ok else "[yellow]--[/]"
        out.print(f"{mark} {name}: {text}", highlight=False)


@app.command()
def version() -> None:
    """Print the toolkit version."""
    out.print(__version__)


def _first_sentence(doc: str) -> str:
    """The first sentence of a docstring's first paragraph, on one line (for command lists)."""
    para = " ".join(inspect_mod.cleandoc(doc).split("\n\n", 1)[0].split())
    match = re.search(r"[.!?](?=\s+[A-Z`(]|$)", para)
    return para[: match.end()] if match else para


def _short_helps(typer_app: typer.Typer) -> None:
    """Give every command a one-line ``short_help`` (its docstring's first sentence) so the
    command lists read as one line each; ``COMMAND --help`` still shows the whole docstring."""
    for info in typer_app.registered_commands:
        doc = info.help or (info.callback.__doc__ if info.callback else None)
        if info.short_help is None and doc:
            info.short_help = _first_sentence(doc)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _short_helps(group.typer_instance)


_short_helps(app)


def _close_rerun() -> None:
    sink, _RERUN["sink"] = _RERUN["sink"], None
    if sink is not None:
        sink.close()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
