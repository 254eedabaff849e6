"""``--rerun spawn|connect[:ADDR]|save:FILE``: parse the option into a recording, and a stream
every stage can log to without waiting on a viewer.

* ``spawn`` starts a detached Rerun viewer (the ``rerun`` executable of the ``rerun-sdk``
  package) and streams to it over gRPC; it needs a display (on Linux with neither $DISPLAY
  nor $WAYLAND_DISPLAY set it is refused at once rather than timing out).
* ``connect`` streams to a running viewer at ``rerun+http://127.0.0.1:9876/proxy``;
  ``connect:HOST:PORT`` or ``connect:rerun+http://HOST:PORT/proxy`` elsewhere.
* ``save:FILE`` writes an ``.rrd`` file (folders are created).
* ``none`` / ``off`` (or no option at all) logs nothing.

Non-blocking: Rerun batches and sends from its own threads, so a ``log_*`` call returns at
once whether or not a viewer listens; :meth:`RerunSink.close` waits at most
:data:`FLUSH_TIMEOUT_S` for the data to leave (a file is flushed completely).
"""

from __future__ import annotations

import functools
import logging
import os
import re
import shutil
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cograsp.errors import ConfigError, DataError
from cograsp.extras import require
from cograsp.viz import rerun_log as rl

if TYPE_CHECKING:
    import rerun as rr

    from cograsp.records import ObjectRecord
    from cograsp.run import RunFolder

APPLICATION_ID = "cograsp"
DEFAULT_ADDR = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_PORT = 9876
FLUSH_TIMEOUT_S = 5.0  # longest close() waits for a viewer connection to drain

log = logging.getLogger(__name__)
MODES = ("spawn", "connect", "save")
OFF = ("", "none", "off")


@dataclass(frozen=True)
class SinkSpec:
    """A parsed ``--rerun`` option. mode : spawn | connect | save; target : URL, file or None."""

    mode: str
    target: str | None = None

    def __str__(self) -> str:
        return self.mode if self.target is None else f"{self.mode}:{self.target}"


def parse_sink(option: str) -> SinkSpec:
    """Parse ``spawn``, ``connect``, ``connect:HOST:PORT``, ``connect:URL`` or ``save:FILE``.

    Raises
    ------
    ConfigError
        For any other value (the message lists the accepted forms).
    """
    text = option.strip()
    mode, _, rest = text.partition(":")
    usage = (
        "use spawn, connect, connect:HOST:PORT, connect:rerun+http://HOST:PORT/proxy or save:FILE"
    )
    if mode == "spawn" and not rest:
        return SinkSpec("spawn")
    if mode == "connect":
        if not rest:
            return SinkSpec("connect", DEFAULT_ADDR)
        if rest.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            return SinkSpec("connect", rest)
        m = re.fullmatch(r"(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.\-]+)(?::(\d{1,5}))?", rest)
        if m:
            port = int(m.group(2) or DEFAULT_PORT)
            if not 0 < port < 65536:
                raise ConfigError(f"--rerun {option!r}: port {port} out of range")
            return SinkSpec("connect", f"rerun+http://{m.group(1)}:{port}/proxy")
        raise ConfigError(f"--rerun {option!r}: cannot read the address; {usage}")
    if mode == "save":
        if not rest:
            raise ConfigError(f"--rerun {option!r}: save needs a file, e.g. save:run.rrd")
        return SinkSpec("save", rest)
    raise ConfigError(f"--rerun {option!r}: unknown sink; {usage}")


def open_recording(
    spec: SinkSpec, *, blueprint: Any = None, recording_id: str | None = None
) -> rr.RecordingStream:
    """A new recording stream connected to the sink (never the global recording).

    Network sinks connect from a background thread: Rerun holds what is logged meanwhile and
    forwards it once connected, so a viewer that is slow to start (or absent: Rerun's gRPC
    client retries for about 5 s) never holds up the caller.

    Raises
    ------
    DataError
        ``spawn`` without the ``rerun`` viewer executable on the PATH.
    """
    rr_mod = require("rerun", extra="viz")
    rec = rr_mod.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    if spec.mode == "save":  # written beside, renamed into place by close_recording
        path = Path(spec.target or "")
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(path.name + ".part")
        rec.save(part, default_blueprint=blueprint)
        _SAVING[id(rec)] = (part, path)
        return rec
    if spec.mode == "connect":
        target = functools.partial(rec.connect_grpc, spec.target, default_blueprint=blueprint)
    elif spec.mode == "spawn":
        if headless():
            raise DataError("--rerun spawn needs a display for the viewer window and neither $DISPLAY "
                            "nor $WAYLAND_DISPLAY is set; use --rerun save:FILE (open it later with "
                            "`rerun FILE`) or --rerun connect:HOST:PORT to a viewer elsewhere")
        if shutil.which("rerun") is None:
            raise DataError(
                "--rerun spawn: the `rerun` viewer executable is not on the PATH "
                "(it comes with pip install rerun-sdk); use save:FILE instead"
            )
        # detach_process: the viewer outlives the pipeline and never holds it up.
        target = functools.partial(rec.spawn, detach_process=True, default_blueprint=blueprint)
    else:  # parse_sink never builds one
        raise ConfigError(f"unknown sink mode {spec.mode!r}")
    thread = threading.Thread(
        target=_connect, args=(target, str(spec)), daemon=True, name=f"rerun-{spec.mode}"
    )
    thread.start()
    _CONNECTING[id(rec)] = thread
    return rec


def headless() -> bool:
    """No display a viewer window could open on (Linux without $DISPLAY or $WAYLAND_DISPLAY;
    other systems have one)."""
    return sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


_CONNECTING: dict[int, threading.Thread] = {}  # recording -> thread still connecting it
_SAVING: dict[int, tuple[Path, Path]] = {}  # recording -> (.part file being written, final path)


def _connect(target: Any, what: str) -> None:
    try:
        target()
    except RuntimeError as exc:  # Rerun reports sink failures as RuntimeError
        log.warning("--rerun %s: could not connect (%s); nothing is shown", what, exc)


def connecting(rec: rr.RecordingStream) -> bool:
    """Whether the recording's sink is still being connected in the background."""
    thread = _CONNECTING.get(id(rec))
    return thread is not None and thread.is_alive()


def close_recording(rec: rr.RecordingStream, spec: SinkSpec, failed: bool = False) -> None:
    """Flush what was logged (a bounded wait for network sinks) and disconnect. A saved file
    is written as FILE.part and renamed to FILE here; with ``failed`` (the logging raised) the
    part is removed instead, so no half-written recording is left under the name asked for."""
    thread = _CONNECTING.pop(id(rec), None)
    if thread is not None:
        thread.join(FLUSH_TIMEOUT_S)
    timeout = 1e9 if spec.mode == "save" else FLUSH_TIMEOUT_S
    try:
        rec.flush(timeout_sec=timeout)
    except RuntimeError as exc:
        # The viewer did not take the data in time; it is dropped rather than holding up the
        # stage (the documented behaviour of a network sink).
        log.warning("--rerun %s: viewer did not receive everything (%s)", spec, exc)
    rec.disconnect()
    saving = _SAVING.pop(id(rec), None)
    if saving is not None:
        part, path = saving
        if failed:
            part.unlink(missing_ok=True)
        else:
            os.replace(part, path)


class RerunSink:
    """A stream of run data into Rerun that every stage can use; a no-op without an option.

    ``sink = RerunSink.from_option(opts.rerun)`` then, after a stage wrote a file,
    ``sink.log_object(rec)``, ``sink.log_views(object_id, arrays)``, ... or simply
    ``sink.log_run_file(run, object_id, kind)``. Each object gets its own step on the
    ``object`` timeline (the first time any of its data is logged), and its data is shown
    over the fixed tree of :mod:`cograsp.viz.rerun_log`.
    """

    def __init__(self, spec: SinkSpec | None, recording: rr.RecordingStream | None):
        self.spec = spec
        self.recording = recording
        self._steps: dict[str, int] = {}
        self._objects: dict[str, ObjectRecord] = {}
        self._grippers: dict[str, Any] = {}

    @classmethod
    def from_option(cls, option: str | None, *, blueprint: Any = None) -> RerunSink:
        """Open the sink named by a ``--rerun`` value; ``None``/``"none"`` gives a no-op sink."""
        if option is None or option.strip().lower() in OFF:
            return cls(None, None)
        spec = parse_sink(option)
        if blueprint is None:
            from cograsp.viz.view import default_blueprint

            blueprint = default_blueprint(timeline=rl.TIMELINE_OBJECT, play_state="following")
        rec = open_recording(spec, blueprint=blueprint)
        rl.log_world(rec)
        return cls(spec, rec)

    @property
    def enabled(self) -> bool:
        return self.recording is not None

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(failed=exc_type is not None)

    def close(self, failed: bool = False) -> None:
        if self.recording is not None and self.spec is not None:
            close_recording(self.recording, self.spec, failed=failed)
            self.recording = None

    # -- time ----------------------------------------------------------------------------
    def _at(self, object_id: str) -> rr.RecordingStream:
        """Set the ``object`` time of this object (a new step, clearing the last object's
        entities, the first time it is seen)."""
        assert self.recording is not None
        rec = self.recording
        if object_id not in self._steps:
            self._steps[object_id] = len(self._steps)
            rec.set_time(rl.TIMELINE_OBJECT, sequence=self._steps[object_id])
            rl.log_object_start(rec)
        rec.set_time(rl.TIMELINE_OBJECT, sequence=self._steps[object_id])
        return rec

    def _gripper(self, gripper_id: str) -> Any:
        if gripper_id not in self._grippers:
            from cograsp.datagen.gripper import load_gripper

            self._grippers[gripper_id] = load_gripper(gripper_id)
        return self._grippers[gripper_id]

    # -- one call per record type ----------------------------------------------------------
    def log_object(self, obj: ObjectRecord) -> None:
        if not self.enabled:
            return
        self._objects[obj.object_id] = obj
        rl.log_object(self._at(obj.object_id), obj)

    def log_views(
        self,
        object_id: str,
        views: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        if self.enabled:
            rl.log_views(self._at(object_id), views, attrs)

    def log_robot_grasps(
        self,
        object_id: str,
        robot: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
        labels: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        if not self.enabled:
            return
        gripper = self._gripper(str((attrs or {}).get("gripper_id", "robotiq_2f85")))
        share = (
            None
            if labels is None
            else rl.share_positive(labels, len(robot["poses"]), "robot_index")
        )
        rl.log_robot_grasps(self._at(object_id), robot, gripper, share=share)

    def log_hands(
        self,
        object_id: str,
        hands: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
        labels: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        if not self.enabled:
            return
        share = (
            None
            if labels is None
            else rl.share_positive(labels, len(hands["vertices"]), "hand_index")
        )
        rl.log_hands(self._at(object_id), hands, share=share, attrs=attrs)

    def log_region(
        self, object_id: str, region: Mapping[str, np.ndarray], attrs: Mapping[str, Any],
        obj: ObjectRecord | None = None,
    ) -> None:
        """The predicted region of an object; ``obj`` (its record) defaults to the one this
        sink logged."""
        if not self.enabled:
            return
        obj = obj if obj is not None else self._objects.get(object_id)
        if obj is None:
            raise DataError(f"{object_id}: the predicted region needs the object's record")
        rl.log_region(self._at(object_id), obj, region, attrs)

    def log_labels(
        self,
        object_id: str,
        labels: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        if self.enabled:
            rl.log_labels(self._at(object_id), labels)

    def log_picks(
        self,
        object_id: str,
        method: str,
        picks: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        if not self.enabled:
            return
        import json

        from cograsp.labelers.picks import FAILURE_TYPES

        attrs = attrs or {}
        names = json.loads(attrs["failure_types"]) if "failure_types" in attrs else FAILURE_TYPES
        params = json.loads(attrs.get("params", "{}") or "{}")
        gripper = self._gripper(str(params.get("gripper_id", "robotiq_2f85")))
        rl.log_picks(self._at(object_id), method, picks, gripper, failure_types=names)

    def log_training(self, event: Any) -> None:
        """A :class:`cograsp.training.train.TrainEvent`: each step's loss as ``train/loss``;
        after each epoch its mean loss and every validation metric as ``val/<name>``."""
        if not self.enabled:
            return
        if event.kind == "step":
            self.log_scalar("train/loss", event.loss, event.step)
            return
        self.log_scalar("train/epoch_loss", event.loss, event.step)
        for name, value in (event.metrics or {}).items():
            if name.startswith("val_") and isinstance(value, (int, float)) and np.isfinite(value):
                self.log_scalar(f"val/{name.removeprefix('val_')}", float(value), event.step)

    def log_scalar(self, path: str, value: float, step: int) -> None:
        if self.enabled:
            assert self.recording is not None
            rl.log_scalar(self.recording, path, value, step)

    def log_run_file(self, run: RunFolder, object_id: str, kind: str) -> None:
        """Read one file a stage just wrote and log it (kinds without a view are ignored)."""
        if not self.enabled:
            return
        from cograsp.records import ObjectRecord
        from cograsp.store import read_file

        path = run.path(object_id, kind)
        if kind == "object":
            self.log_object(ObjectRecord.load(path))
            return
        if kind not in ("views", "region", "robot", "hands", "labels", "picks", "picks_baseline"):
            return
        arrays, attrs = read_file(path, kind)
        obj = None
        if kind == "region" and object_id not in self._objects:
            # a resumed pipeline streams the regions of objects it did not rebuild
            obj = ObjectRecord.load(run.path(object_id, "object"))
        labels = None
        if kind in ("robot", "hands") and run.path(object_id, "labels").is_file():
            labels = read_file(run.path(object_id, "labels"), "labels")[0]
        {
            "views": lambda: self.log_views(object_id, arrays, attrs),
            "region": lambda: self.log_region(object_id, arrays, attrs, obj),
            "robot": lambda: self.log_robot_grasps(object_id, arrays, attrs, labels),
            "hands": lambda: self.log_hands(object_id, arrays, attrs, labels),
            "labels": lambda: self.log_labels(object_id, arrays, attrs),
            "picks": lambda: self.log_picks(object_id, "cograsp", arrays, attrs),
            "picks_baseline": lambda: self.log_picks(object_id, "robot-centric", arrays, attrs),
        }[kind]()
