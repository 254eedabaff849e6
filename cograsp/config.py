"""Typed, frozen configuration: one section per stage, presets, TOML files and overrides.

A config is a :class:`Config` of frozen sections (``run``, ``objects``, ``render``, ...). Each
field is declared with :func:`opt`, whose ``help`` text doubles as the CLI's help and the
comment written into ``<run>/config.toml``; ``low``/``high``/``choices`` are checked once, at
entry, and every problem is reported in one :class:`~cograsp.errors.ConfigError`.

Layering, later wins: built-in defaults < preset < TOML file < ``--set section.key=value`` <
explicit command-line options.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

import tomli_w

from cograsp.errors import ConfigError


def opt(default: Any, help: str, *, low: float | None = None, high: float | None = None,
        choices: tuple[Any, ...] | None = None, digest: bool = True) -> Any:
    """A config field: its default, a one-line help text and its valid range or choices.

    ``digest=False`` leaves the field out of :meth:`Config.hash_of`: for a field that only some
    methods of a section read, whose stages add it to their own fingerprint where it matters (so
    adding the field keeps every existing run's files up to date)."""
    meta = {"help": help, "low": low, "high": high, "choices": choices, "digest": digest}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults (configs are frozen)")
    return field(default=default, metadata=meta)


# The embedded default object set: one instance of every built-in family.
BUILTIN_FAMILIES = (
    "mug", "hammer", "screwdriver", "knife", "scissors", "spoon", "fork",
    "bowl", "can", "box", "bottle", "banana", "drill",
)
DEFAULT_BUILTIN = tuple(f"builtin/{family}-0" for family in BUILTIN_FAMILIES)


@dataclass(frozen=True)
class RunConfig:
    seed: int = opt(0, "run seed; every random draw derives from it, the object id and the stage", low=0)
    objects: str = opt("builtin/*", "object selector used when a command gets no --objects")
    executor: str = opt("process", "how objects are distributed: serial, a local process pool, or Ray (the ray extra)",
                        choices=("serial", "process", "ray"))
    workers: int = opt(0, "worker processes for the process executor (0: all cores)", low=0)
    address: str = opt("", "Ray cluster to connect to with executor ray (e.g. ray://head:10001 or auto); empty: a local Ray node")
    fail_fast: bool = opt(False, "stop at the first failing object instead of finishing the rest")


@dataclass(frozen=True)
class ObjectsConfig:
    builtin: tuple[str, ...] = opt(DEFAULT_BUILTIN, "ids of the embedded default set, `builtin/*`")
    units: str = opt("m", "units of imported mesh files", choices=("m", "cm", "mm"))
    decompose: bool = opt(True, "convex decomposition (V-HACD) for physics when no collision.obj is shipped")
    decompose_budget_s: float = opt(20.0, "time budget of one decomposition before falling back to the convex hull", low=0.1)
    density: float = opt(500.0, "density (kg/m^3) for objects without a published mass", low=1.0)


@dataclass(frozen=True)
class RenderConfig:
    n_views: int = opt(8, "partial views rendered per object", low=1, high=512)
    width: int = opt(640, "image width in pixels (RealSense D435 depth stream: 640 or 848)", low=16, high=4096)
    height: int = opt(480, "image height in pixels", low=16, high=4096)
    renderer: str = opt("auto", "auto: EGL when it loads, else TinyRenderer", choices=("auto", "egl", "tiny"))
    radius_min: float = opt(0.45, "closest camera distance to the object (m)", low=0.05, high=10.0)
    radius_max: float = opt(0.70, "farthest camera distance to the object (m)", low=0.05, high=10.0)
    elevation_min_deg: float = opt(20.0, "lowest camera elevation above the table (degrees)", low=-89.0, high=89.0)
    elevation_max_deg: float = opt(70.0, "highest camera elevation above the table (degrees)", low=-89.0, high=89.0)
    noise: bool = opt(False, "apply the documented depth-noise model (docs/rendering.md)")
    occlusion_threshold: float = opt(0.05, "visible fraction below which a view flags the object occluded", low=0.0, high=1.0)
    scenes: int = opt(0, "cluttered scenes rendered per run (objects dropped on a table)", low=0)
    objects_per_scene: int = opt(4, "objects dropped into each cluttered scene", low=1, high=32)
    scene_views: int = opt(4, "views rendered per cluttered scene", low=1, high=512)


@dataclass(frozen=True)
class CompleteConfig:
    method: str = opt("oracle", "completion method: oracle samples the mesh surface; partial (the view as "
                                "is), symmetry (the view and its mirror image) and learned (the completion "
                                "net) start from one partial view (docs/perception.md)",
                      choices=("oracle", "partial", "symmetry", "learned"))
    n_points: int = opt(1024, "points in the completed cloud PC^c", low=16, high=1_000_000)
    view: int = opt(0, "view of views.h5 that partial, symmetry and learned complete from", low=0)
    model: str = opt("", "completion-net checkpoint for method learned (empty: the one shipped in the "
                         "package; `cograsp train-completion` makes another)")
    merge_view: bool = opt(True, "learned: pool the net's points with the view's own and thin back to "
                                 "n_points, so seen parts keep the camera's measurements (chosen on "
                                 "validation objects, docs/perception.md)")
    view_normals: bool = opt(False, "learned, symmetry: completed points on the seen surface (within 3 mm of a "
                                    "view point) take the view's own normal there (PCA over the camera's "
                                    "points, facing the camera) instead of one fitted to the completed "
                                    "cloud, which the net's points blur; off by default: truer normals, not better picks "
                                    "on held-out scenes (docs/perception.md)",
                             digest=False)


@dataclass(frozen=True)
class RegionConfig:
    model: str = opt("", "human-grasp region predictor checkpoint, for every cloud (empty: the ones shipped "
                         "in the package, trained on procedural instances only: region_net.pt, on mesh "
                         "clouds; `cograsp infer` on a learned completion loads region_net_camera.pt, "
                         "trained on such completions too; `cograsp regions train` makes another)")
    threshold: float = opt(0.0, "probability at or above which a face is in the predicted region "
                                "(0: the checkpoint's, chosen on its validation objects)", low=0.0, high=0.99)


@dataclass(frozen=True)
class RobotConfig:
    gripper: str = opt("robotiq_2f85", "gripper description id (datagen/gripper.py registry)")
    num: int = opt(200, "robot grasps kept per object (m)", low=1, high=100_000)
    source: str = opt("mesh", "what the grasps see: mesh (contacts and collisions on the repaired mesh), complete "
                              "(contacts and collisions on the completed cloud PC^c of completion.h5, no mesh: "
                              "perception-fed) or partial (both on the raw cloud of views.h5 view complete.view "
                              "with camera-facing PCA normals, as complete.method=partial makes it); the table "
                              "is the object's resting pose either way", choices=("mesh", "complete", "partial"))
    friction: float = opt(0.5, "friction coefficient of the antipodal cone test (half-angle atan(mu))", low=0.01, high=2.0)
    cloud_tolerance_mm: float = opt(2.0, "complete/partial sources: a cloud point collides only deeper than this inside "
                                         "a gripper link (a completion is noisy; docs/gripper.md)", low=0.0, high=20.0)
    max_candidates: int = opt(200_000, "candidate poses built at most per object before giving up", low=10)
    n_points: int = opt(256, "points in the gripper cloud PC^g", low=7, high=100_000)


@dataclass(frozen=True)
class HandsConfig:
    num: int = opt(20, "hand grasps delivered per object (n)", low=1, high=10_000)
    prior: bool = opt(True, "human-preference prior: hands grasp the object's human grasp region when it has one")
    region: str = opt("auto", "region the hands are steered to: auto (the object's annotation where it has one, "
                              "nothing where it is annotated 'anywhere', else the predicted region), annotated, "
                              "predicted (region.h5, for every object) or none", choices=("auto", "annotated", "predicted", "none"))
    source: str = opt("mesh", "what the hands are made on: the repaired mesh, or the completed cloud PC^c alone "
                              "(perception-fed; the region as cloud points: region.h5's point_prob >= threshold, or "
                              "the annotated faces carried to the cloud, an oracle)", choices=("mesh", "complete"))
    max_penetration_mm: float = opt(5.0, "acceptance: deepest hand vertex inside the object (mm)", low=0.0)
    max_object_in_hand_mm: float = opt(5.0, "acceptance: deepest object surface point inside the hand (mm); "
                                       "catches thin parts passing between hand vertices", low=0.0)
    object_in_hand_check: str = opt("samples", "how that depth is bounded: samples (object surface samples 2 mm "
                                    "apart; a thin rim between two can reach ~1 mm deeper) or dense (hands that "
                                    "pass are accepted only when a branch and bound over the object's triangles "
                                    "proves no object point deeper than the limit; 1.4x the synthesis time at 80 "
                                    "steps, 1.8-2.7x at 60; mesh source only)", choices=("samples", "dense"))
    betas_scale: float = opt(1.0, "hand shape variety: betas = scale x N(0, I) clipped to +-2 per hand "
                             "(0: every hand the model's mean shape)", low=0.0, high=10.0)
    min_contacts: int = opt(3, "acceptance: hand vertices within the contact distance of the surface", low=0)
    off_region: str = opt("near", "with the prior, what the energy pushes off the region: near (palmar contacts "
                                  "more than 10 mm from it) or strict (any hand vertex touching the object more "
                                  "than 5 mm from it: contacts where people hold, ~0.7 of them on a mug's handle "
                                  "against ~0.3, at a lower accept rate; docs/hand_grasps.md)",
                          choices=("near", "strict"), digest=False)
    force_closure: float = opt(0.0, "weight of DexGraspNet's force-closure energy on the digit groups' contacts "
                                    "(their inward normals balance in force and torque, so a squeeze holds "
                                    "instead of pushing the object out; 0: off; 100 raises the YCB mirror's hold "
                                    "rate from 32 to 43 % at a lower accept rate, docs/hand_grasps.md)", low=0.0, high=1e4, digest=False)
    steps: int = opt(150, "optimisation steps per batch of hands", low=1, high=100_000)
    batch: int = opt(64, "hands optimised together (several rounds until n are accepted)", low=1, high=4096)
    rounds: int = opt(4, "optimisation rounds before reporting a shortfall", low=1, high=100)
    n_points: int = opt(256, "points in the hand cloud PC^h (a fixed subset of the hand vertices)", low=16, high=100_000)
    hold_test: bool = opt(False, "PyBullet hold test of every delivered hand (hands.h5 held): the hand fixed, gravity "
                                 "along +-x, +-y, +-z for 1 s each; held if the object's centre stays within 2 cm")
    keep_held: bool = opt(False, "deliver only hands that pass the hold test: it runs inside the synthesis on the "
                                 "accepted hands, lowest energy first, and rounds go on until num hold (fewer "
                                 "within hands.rounds is a shortfall; 1 in 2 to 13 accepted hands holds)")
    hold_friction: float = opt(1.0, "hold test: the hand's lateral friction (times the object's 1.0; human skin "
                                    "on most objects 0.5-1; DexGraspNet's validator uses 3.0)",
                               low=0.0, high=10.0, digest=False)


@dataclass(frozen=True)
class LabelConfig:
    angle: str = opt("signed", "S_a = -(a_g.a_h) (signed, the paper) or the released code's absolute value",
                     choices=("signed", "absolute"))
    gripper_points: str = opt("surface", "PC^g: the gripper surface (paper) or 7 Panda control points (released code)",
                              choices=("surface", "panda7"))
    hull_test: bool = opt(True, "S_n = 0 where the convex hulls of PC^g and PC^h intersect")
    device: str = opt("cpu", "torch device for the pair scores", choices=("cpu", "cuda"))
    batch_pairs: int = opt(4096, "pairs scored per batch", low=1)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = opt(10, "training epochs", low=1, high=10_000)
    batch_size: int = opt(32, "pairs per optimiser step", low=1, high=65_536)
    lr: float = opt(1e-3, "AdamW learning rate", low=0.0)
    split: str = opt("object", "validation split: by object (unseen objects, the reported numbers) or by pair",
                     choices=("object", "pair"))
    val_fraction: float = opt(0.2, "share of objects (or pairs) held out for validation (checkpoint choice)", low=0.0, high=0.9)
    test_fraction: float = opt(0.2, "share of objects held out as test objects: never trained on, never used "
                                    "to choose the checkpoint; the tables report them", low=0.0, high=0.9)
    max_pairs: int = opt(20_000, "training pairs: a balanced random subset of this size", low=2)
    max_val_pairs: int = opt(5_000, "validation pairs at most (random subset)", low=1)
    sa1_centres: int = opt(128, "centres of the first set-abstraction level", low=4)
    sa2_centres: int = opt(32, "centres of the second set-abstraction level", low=2)
    augment: str = opt("none", "each training pair rotated as a whole before the step: none, yaw (about the "
                               "object frame's z) or rotation (uniform); labels are rotation-invariant, and "
                               "cograsp infer scores clouds in a table-aligned frame, not the canonical one",
                       choices=("none", "yaw", "rotation"))
    labels: str = opt("computed", "labels to train on: computed, or annotators' reviewed / majority verdicts",
                      choices=("computed", "reviewed", "majority"))


@dataclass(frozen=True)
class SelectConfig:
    checkpoint: str = opt("", "pruning net: empty for the shipped pretrained net (docs/pretrained.md), a .pt, a "
                              "folds.json, or a run folder for its own training")
    top: int = opt(5, "robot grasps kept per object (g_f)", low=1)
    aggregate: str = opt("mean", "aggregate of a candidate's scores over the hands: mean or worst case (min)",
                         choices=("mean", "min"))
    quality_share: float = opt(0.25, "share of the candidates, best robot-only quality first, that the net ranks "
                                     "(the paper prunes a grasp detector's stable grasps; 0.25 was chosen on the YCB "
                                     "mirror's cross-validation, docs/evaluation.md; 1: all)", low=0.01, high=1.0)
    hands: str = opt("predicted", "hands the net selects against: predicted (made from the predicted region, "
                                  "region.h5: the object's annotation is ground truth for scoring only), none (made "
                                  "with no region) or run (the run's hands.h5, made from the annotation where there is "
                                  "one: the oracle-region upper bound)", choices=("predicted", "none", "run"))


@dataclass(frozen=True)
class CheckConfig:
    trials: int = opt(10, "pick trials per grasp (object yaw and position, robot placement and hand vary)", low=1, high=1000)
    execution_noise: tuple[float, ...] = opt(
        (0.002, 0.03), "execution noise of every pick: metres, radians, uniform +- per axis on the grasp "
        "pose; every (grasp, trial) is then its own simulation (0, 0: a grasp's trials share one)")
    candidates: int = opt(8, "robot candidates per object checked for Table 2's random, candidates and oracle "
                             "rows (a seeded random subset; all when fewer; at least select.top)", low=1, high=10_000)


@dataclass(frozen=True)
class SceneCheckConfig:
    completions: tuple[str, ...] = opt(
        ("learned", "partial"), "completions `cograsp evaluate scenes` runs `cograsp infer` with on every scene "
        "view (learned: the completion net; partial: the view as is; symmetry), one row each")
    views: int = opt(0, "views of each scene to infer on, the first ones (0: all)", low=0)
    scenes: tuple[str, ...] = opt((), "scene ids to evaluate, e.g. [\"scene-008\"] (empty: every rendered scene); "
                                      "a second set of scenes checks a choice made on the first")
    min_points: int = opt(300, "an object needs this many visible points in a view to be inferred on", low=1)
    hands: int = opt(4, "predicted hands per inference (cograsp infer --hands)", low=1, high=64)
    checkpoint: str = opt("", "pruning net that ranks the camera-fed grasps (cograsp infer --checkpoint): empty "
                              "for the run's select.checkpoint, so the camera-fed and oracle-fed rows use one net; "
                              "a .pt, folds.json or run folder to try another net from the camera")


@dataclass(frozen=True)
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    complete: CompleteConfig = field(default_factory=CompleteConfig)
    region: RegionConfig = field(default_factory=RegionConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    hands: HandsConfig = field(default_factory=HandsConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    select: SelectConfig = field(default_factory=SelectConfig)
    check: CheckConfig = field(default_factory=CheckConfig)
    scene_check: SceneCheckConfig = field(default_factory=SceneCheckConfig)

    def section(self, name: str) -> Any:
        return getattr(self, name)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: _section_dict(getattr(self, f.name)) for f in fields(self)}

    def section_json(self, name: str) -> str:
        """The section as canonical JSON (stored in every file the stage writes)."""
        return json.dumps(_section_dict(getattr(self, name)), sort_keys=True)

    def hash_of(self, *sections: str) -> str:
        """A short digest of the named sections, used to decide whether a file is up to date."""
        blob = json.dumps({s: _section_dict(getattr(self, s), digest_only=True) for s in sections},
                          sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # under a minute on 2 cores: for tests and a first look
    "tiny": {
        "objects": {"builtin": ("builtin/mug-0", "builtin/screwdriver-0", "builtin/box-0"),
                    "decompose": False},
        "render": {"n_views": 2, "width": 160, "height": 120, "scenes": 1,
                   "objects_per_scene": 3, "scene_views": 2},
        "complete": {"n_points": 512},
        "robot": {"num": 24, "max_candidates": 4000},
        "hands": {"num": 6, "steps": 60, "batch": 16, "rounds": 2},
        "train": {"epochs": 1, "max_pairs": 64, "max_val_pairs": 64, "batch_size": 16,
                  "sa1_centres": 32, "sa2_centres": 8, "val_fraction": 0.34, "test_fraction": 0.34},
        "select": {"top": 3},
        "check": {"trials": 2, "candidates": 4},
        # 160 x 120 views see an object with 50-300 points; one view, learned completion only
        "scene_check": {"min_points": 40, "views": 1, "completions": ("learned",)},
    },
    # the main job: about 17 minutes on 2 cores (half of it selecting and checking all 13
    # built-ins with the shipped net)
    "default": {
        "render": {"scenes": 2},
        "train": {"epochs": 2, "max_pairs": 3000, "max_val_pairs": 1000},
        # pick checks cost ~0.5 s per grasp and trial on 2 cores: 2 grasps per method and
        # object, 10 trials each, keep the checks of 13 objects within about 5 minutes
        "select": {"top": 2},
        # with execution noise every pick is a simulation (~0.3 s CPU on a 30-hull builtin,
        # measured 2026-12-17): 4 random candidates, not 8, keep the three checks at
        # 8 grasps x 10 trials per object
        "check": {"candidates": 4},
    },
    # the paper's scale (CoGrasp, ICRA 2023: the YCB objects)
    "paper": {
        "run": {"objects": "ycb/*"},
        "render": {"n_views": 16, "scenes": 10, "objects_per_scene": 5, "scene_views": 8},
    },
}


def _section_dict(section: Any, digest_only: bool = False) -> dict[str, Any]:
    out = {}
    for f in fields(section):
        if digest_only and not f.metadata.get("digest", True):
            continue
        value = getattr(section, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def _coerce(section_cls: type, key: str, value: Any, where: str, problems: list[str]) -> Any:
    hint = get_type_hints(section_cls)[key]
    name = f"{where}.{key}"
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        problems.append(f"{name}: expected true/false, got {value!r}")
        return None
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            problems.append(f"{name}: expected an integer, got {value!r}")
            return None
        try:
            return int(value)
        except ValueError:
            problems.append(f"{name}: expected an integer, got {value!r}")
            return None
    if hint is float:
        if isinstance(value, bool):
            problems.append(f"{name}: expected a number, got {value!r}")
            return None
        try:
            return float(value)
        except (TypeError, ValueError):
            problems.append(f"{name}: expected a number, got {value!r}")
            return None
    if hint is str:
        if not isinstance(value, str):
            problems.append(f"{name}: expected a string, got {value!r}")
            return None
        return value
    if hint == tuple[float, ...]:
        if isinstance(value, str):
            value = [v.strip() for v in value.strip("()[] ").split(",") if v.strip()]
        try:
            if isinstance(value, (str, bool)) or any(isinstance(v, bool) for v in value):
                raise TypeError
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            problems.append(f"{name}: expected a list of numbers, got {value!r}")
            return None
    if hint == tuple[str, ...]:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            problems.append(f"{name}: expected a list of strings, got {value!r}")
            return None
        return tuple(value)
    return value


def _check(section_name: str, section: Any, problems: list[str]) -> None:
    for f in fields(section):
        value = getattr(section, f.name)
        meta = f.metadata
        name = f"{section_name}.{f.name}"
        if meta.get("choices") and value not in meta["choices"]:
            problems.append(f"{name}: {value!r} is not one of {', '.join(map(str, meta['choices']))}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if meta.get("low") is not None and value < meta["low"]:
                problems.append(f"{name}: {value} is below the minimum {meta['low']}")
            if meta.get("high") is not None and value > meta["high"]:
                problems.append(f"{name}: {value} is above the maximum {meta['high']}")


def _cross_checks(cfg: Config, problems: list[str]) -> None:
    r = cfg.render
    if r.radius_min > r.radius_max:
        problems.append(f"render.radius_min ({r.radius_min}) exceeds render.radius_max ({r.radius_max})")
    if r.elevation_min_deg > r.elevation_max_deg:
        problems.append("render.elevation_min_deg exceeds render.elevation_max_deg")
    c = cfg.check
    if len(c.execution_noise) != 2 or min(c.execution_noise, default=0.0) < 0:
        problems.append(f"check.execution_noise: two values >= 0 (metres, radians), got {list(c.execution_noise)}")
    bad = [m for m in cfg.scene_check.completions if m not in ("learned", "partial", "symmetry")]
    if bad or not cfg.scene_check.completions:
        problems.append(f"scene_check.completions: one or more of learned, partial, symmetry, got "
                        f"{list(cfg.scene_check.completions)}")
    if c.candidates < cfg.select.top:
        problems.append(f"check.candidates ({c.candidates}) is below select.top ({cfg.select.top}): the "
                        "random row of Table 2 draws as many candidates as the selection keeps")


def merge(cfg: Config, overrides: dict[str, dict[str, Any]], source: str) -> Config:
    """``cfg`` with ``overrides`` ({section: {key: value}}) applied; every unknown key, wrong
    type or out-of-range value is reported at once, naming ``source``."""
    problems: list[str] = []
    sections = {f.name: f for f in fields(cfg)}
    new_sections = {}
    for sname, values in overrides.items():
        if sname not in sections:
            problems.append(f"unknown section [{sname}] (known: {', '.join(sections)})")
            continue
        if not isinstance(values, dict):
            problems.append(f"[{sname}] must be a table of keys, got {values!r}")
            continue
        current = new_sections.get(sname, getattr(cfg, sname))
        known = {f.name for f in fields(current)}
        changes = {}
        for key, value in values.items():
            if key not in known:
                problems.append(f"unknown key {sname}.{key} (known: {', '.join(sorted(known))})")
                continue
            coerced = _coerce(type(current), key, value, sname, problems)
            if coerced is not None:
                changes[key] = coerced
        new_sections[sname] = dataclasses.replace(current, **changes)
    out = dataclasses.replace(cfg, **new_sections)
    for f in fields(out):
        _check(f.name, getattr(out, f.name), problems)
    _cross_checks(out, problems)
    if problems:
        raise ConfigError(f"{source}: " + "; ".join(problems))
    return out


def load_toml(path: Path) -> dict[str, dict[str, Any]]:
    """The raw tables of a TOML config file (validated by :func:`merge`)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def parse_sets(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """``["render.n_views=4", "run.seed=3"]`` -> ``{"render": {"n_views": 4}, "run": {"seed": 3}}``.
    Values are read as TOML values when they parse (numbers, booleans, lists), else as strings."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: expected section.key=value, e.g. render.n_views=4")
        key, raw = item.split("=", 1)
        section, name = key.strip().split(".", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out.setdefault(section, {})[name] = value
    return out


def build_config(*, base: Config | None = None, preset: str | None = None, file: Path | None = None,
                 sets: list[str] | None = None, explicit: dict[str, dict[str, Any]] | None = None) -> Config:
    """Apply the layers of the module docstring to ``base`` (default: built-in defaults)."""
    cfg = base or Config()
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
        cfg = merge(cfg, PRESETS[preset], f"preset {preset}")
    if file is not None:
        cfg = merge(cfg, load_toml(file), str(file))
    if sets:
        cfg = merge(cfg, parse_sets(sets), "--set")
    if explicit:
        cleaned = {s: {k: v for k, v in kv.items() if v is not None} for s, kv in explicit.items()}
        cfg = merge(cfg, {s: kv for s, kv in cleaned.items() if kv}, "command line")
    return cfg


def to_toml(cfg: Config) -> str:
    """The config as TOML, each key preceded by its help text as a comment."""
    lines = ["# cograsp effective configuration (written by the toolkit; edit and pass with --config)"]
    for f in fields(cfg):
        section = getattr(cfg, f.name)
        lines.append(f"\n[{f.name}]")
        for sf in fields(section):
            value = getattr(section, sf.name)
            value = list(value) if isinstance(value, tuple) else value
            lines.append(f"# {sf.metadata.get('help', '')}")
            lines.append(tomli_w.dumps({sf.name: value}).strip())
    return "\n".join(lines) + "\n"


def from_toml_text(text: str, source: str) -> Config:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return merge(Config(), data, source)
