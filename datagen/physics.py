"""Rigid objects in PyBullet, shared by the pick checks (:mod:`cograsp.labelers.picks`) and
the hand-grasp hold test (:mod:`cograsp.datagen.hand_hold`): an object record's convex
collision parts, mass, centre of mass and inertia as one dynamic body, and the physics settings
both use (DESIGN.md, "A pick check that earned trust"; ``docs/picks.md`` gives the reasons).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cograsp.errors import ConfigError, DataError
from cograsp.extras import require, silence_native_output
from cograsp.records import ObjectRecord

TIME_STEP_S = 1.0 / 240.0  # 1/120 s dropped good holds to 79%
SOLVER_ITERATIONS = 100  # 50 dropped good holds to 83%
GRAVITY = 9.81  # m/s^2
LATERAL_FRICTION = 1.0  # gripper links, hand and object; Bullet multiplies the two coefficients
CYLINDER_SIDES = 32  # sides of the convex prism that stands for a primitive cylinder


class BulletSession:
    """Owns one PyBullet client (``self.client``, set by the subclass): ``close()`` disconnects
    it once, and the object is a context manager that closes it on exit."""

    client = None

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class SimObject:
    """A rigid object for the dynamics, in its object frame (metres, kilograms).

    shape : "hulls" | "box" | "cylinder" | "sphere"
    size : (3,) box extents; (radius, height, 0) for a cylinder along z; (radius, 0, 0) sphere
    hulls : convex parts [(h, 3) vertices, (g, 3) faces] when ``shape == "hulls"``
    mass_kg : float
    center_of_mass : (3,) object frame
    inertia : (3, 3) about the centre of mass, object-frame axes, kg m^2 (None: PyBullet's
        own from the primitive shape)
    """

    shape: str
    mass_kg: float
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hulls: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    center_of_mass: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray | None = None

    @classmethod
    def from_record(cls, record: ObjectRecord) -> SimObject:
        """The record's collision decomposition, mass, centre of mass and inertia."""
        if not record.collision_hulls:
            raise DataError(f"{record.object_id}: no collision hulls; cannot simulate it")
        if not record.mass_kg > 0:
            raise DataError(f"{record.object_id}: mass {record.mass_kg} kg; must be > 0")
        return cls(
            shape="hulls",
            mass_kg=float(record.mass_kg),
            hulls=record.collision_hulls,
            center_of_mass=np.asarray(record.center_of_mass, np.float64),
            inertia=np.asarray(record.inertia, np.float64),
        )

    @classmethod
    def primitive(cls, shape: str, size: Sequence[float], mass_kg: float) -> SimObject:
        """A box (extents), cylinder (radius, height; axis z; simulated as a CYLINDER_SIDES-sided
        convex prism) or sphere (radius), object frame at its centre."""
        if shape not in ("box", "cylinder", "sphere"):
            raise ConfigError(f"primitive shape must be box, cylinder or sphere, got {shape!r}")
        s = tuple(float(v) for v in size) + (0.0,) * (3 - len(size))
        need = {"box": 3, "cylinder": 2, "sphere": 1}[shape]
        if any(v <= 0 for v in s[:need]) or not mass_kg > 0:
            raise ConfigError(f"{shape}: sizes and mass must be > 0, got {size}, {mass_kg}")
        return cls(shape=shape, mass_kg=float(mass_kg), size=s)

    def lowest_point(self, world_from_object: np.ndarray) -> float:
        """Lowest world z of the object at a pose (4, 4), metres."""
        r, t = world_from_object[:3, :3], world_from_object[:3, 3]
        if self.shape == "hulls":
            v = np.concatenate([h for h, _ in self.hulls])
            return float((v @ r.T + t)[:, 2].min())
        if self.shape == "sphere":
            return float(t[2] - self.size[0])
        if self.shape == "box":
            corners = np.array(np.meshgrid(*[[-e / 2, e / 2] for e in self.size])).reshape(3, -1).T
            return float((corners @ r.T + t)[:, 2].min())
        radius, height = self.size[0], self.size[1]
        axis = r[:, 2]
        # lowest point of a cylinder: an end-cap centre minus the radius along the cap plane
        return float(
            t[2] - abs(axis[2]) * height / 2 - radius * math.sqrt(max(0.0, 1 - axis[2] ** 2))
        )


def write_hulls_obj(hulls, path: Path) -> None:
    lines, offset = [], 1
    for i, (v, f) in enumerate(hulls):
        lines.append(f"o hull{i}")
        lines.extend(f"v {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in np.asarray(v, np.float64))
        lines.extend(f"f {t[0]} {t[1]} {t[2]}" for t in np.asarray(f, np.int64) + offset)
        offset += len(v)
    path.write_text("\n".join(lines) + "\n")


def create_object_body(
    client, obj: SimObject, world_from_object: np.ndarray
) -> tuple[int, np.ndarray]:
    """A dynamic PyBullet body of ``obj`` at ``world_from_object`` (4, 4) in ``client`` (a
    ``BulletClient``): its convex parts (or primitive), mass, centre of mass and principal
    inertia, lateral friction LATERAL_FRICTION and no spinning or rolling friction, no
    friction anchors. Returns the body id and ``object_from_com`` (4, 4): the pose of the
    body's inertial frame (PyBullet's base frame) in the object frame."""
    pybullet = require("pybullet", extra="sim")
    c, p = client, pybullet
    if obj.shape == "hulls":
        with tempfile.TemporaryDirectory(prefix="cograsp_hulls_") as tmp:
            path = Path(tmp) / "hulls.obj"
            write_hulls_obj(obj.hulls, path)
            with silence_native_output():
                shape = c.createCollisionShape(p.GEOM_MESH, fileName=str(path))
    elif obj.shape == "box":
        shape = c.createCollisionShape(p.GEOM_BOX, halfExtents=[v / 2 for v in obj.size])
    elif obj.shape == "cylinder":
        # A convex prism of CYLINDER_SIDES sides, like the hulls of real objects: Bullet's
        # implicit cylinder meets a flat pad in a single contact point, which lets side
        # grasps pivot about the closing axis and walk out of the pads.
        r, h = obj.size[0], obj.size[1]
        ang = np.linspace(0.0, 2.0 * math.pi, CYLINDER_SIDES, endpoint=False)
        ring = np.c_[r * np.cos(ang), r * np.sin(ang)]
        verts = np.r_[np.c_[ring, np.full(len(ang), -h / 2)], np.c_[ring, np.full(len(ang), h / 2)]]
        shape = c.createCollisionShape(p.GEOM_MESH, vertices=verts.tolist())
    else:
        shape = c.createCollisionShape(p.GEOM_SPHERE, radius=obj.size[0])
    if shape < 0:
        raise DataError(f"PyBullet could not build the collision shape of a {obj.shape}")
    object_from_com = np.eye(4)
    object_from_com[:3, 3] = obj.center_of_mass
    principal = None
    if obj.inertia is not None:
        inertia = 0.5 * (obj.inertia + obj.inertia.T)
        principal, axes = np.linalg.eigh(inertia)
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        object_from_com[:3, :3] = axes
    world_from_object = np.asarray(world_from_object, np.float64)
    quat_com = Rotation.from_matrix(object_from_com[:3, :3]).as_quat().tolist()
    body = c.createMultiBody(
        obj.mass_kg,
        shape,
        basePosition=world_from_object[:3, 3].tolist(),
        baseOrientation=Rotation.from_matrix(world_from_object[:3, :3]).as_quat().tolist(),
        baseInertialFramePosition=obj.center_of_mass.tolist(),
        baseInertialFrameOrientation=quat_com,
    )
    extra = {}
    if obj.shape == "cylinder":  # a convex mesh gets an AABB inertia; use the solid's
        r, h = obj.size[0], obj.size[1]
        side = obj.mass_kg * (3 * r * r + h * h) / 12.0
        principal = np.array([side, side, obj.mass_kg * r * r / 2.0])
    if principal is not None:
        extra["localInertiaDiagonal"] = np.maximum(principal, 1e-9).tolist()
    c.changeDynamics(
        body,
        -1,
        lateralFriction=LATERAL_FRICTION,
        spinningFriction=0.0,
        rollingFriction=0.0,
        frictionAnchor=0,
        **extra,
    )
    return body, object_from_com
