"""Textured objects for object reaching, placed on the desk at any pose.

Five objects, each a compound of primitives with its own generated texture or colours: a box,
a can, a cup, a bottle and a toy (a little robot figure). Each is a mocap body, so it is placed
kinematically (:meth:`exdof.sim.World.place_object`) and never moves by itself. The body frame's
origin is the centre of the object's footprint on the surface it stands on (z = 0 at its base).
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["CENTRE_HEIGHT", "OBJECTS", "PARK", "TRAY", "TRAY_HALF", "add_objects", "add_tray"]

OBJECTS = ("box", "can", "cup", "bottle", "toy")
#: The height of each object's middle above its base (m): half its height.
CENTRE_HEIGHT = {"box": 0.06, "can": 0.061, "cup": 0.05, "bottle": 0.127, "toy": 0.095}
#: Where objects wait when not in use: far below the floor, out of every view.
PARK = (0.0, 0.0, -20.0)
#: The tray's body name, and its half extents (m): along its heading, across it, thickness.
TRAY = "tray"
TRAY_HALF = (0.15, 0.3, 0.01)


def add_objects(builder, rng: np.random.Generator, prefix: str = "obj_") -> list[str]:
    """Add the five objects (parked) to the spec of ``builder`` (a worlds._Builder); returns
    their body names."""
    spec = builder.spec
    cyl, sph, cap = mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE
    names = []
    for kind in OBJECTS:
        body = spec.worldbody.add_body(name=f"{prefix}{kind}", pos=list(PARK), mocap=True)
        names.append(body.name)
        if kind == "box":  # a printed cardboard box, 14 x 10 x 12 cm
            mat = builder.material("poster", repeat=(1 / 0.14, 1 / 0.12))
            builder.box(body, (0, 0, 0.06), (0.07, 0.05, 0.06), mat)
        elif kind == "can":  # a labelled can, 6.6 cm across, 12 cm tall
            mat = builder.material("wallpaper", repeat=(8.0, 8.0))
            builder.geom(body, cyl, (0, 0, 0.06), (0.033, 0.06), material=mat)
            builder.geom(body, cyl, (0, 0, 0.1215), (0.03, 0.0015), rgba=(0.8, 0.8, 0.82, 1))
        elif kind == "cup":  # a mug with a handle
            colour = (*rng.uniform(0.3, 0.95, 3), 1.0)
            builder.geom(body, cyl, (0, 0, 0.05), (0.04, 0.05), rgba=colour)
            builder.geom(body, cyl, (0, 0, 0.0985), (0.034, 0.0015), rgba=(0.25, 0.15, 0.1, 1))  # coffee
            builder.box(body, (0.05, 0, 0.05), (0.01, 0.008, 0.03), rgba=colour)
        elif kind == "bottle":  # a bottle: body, shoulder, neck and cap
            glass = (*rng.uniform(0.1, 0.6, 3), 1.0)
            builder.geom(body, cyl, (0, 0, 0.08), (0.035, 0.08), rgba=glass)
            builder.geom(body, sph, (0, 0, 0.16), (0.035,), rgba=glass)
            builder.geom(body, cyl, (0, 0, 0.21), (0.013, 0.03), rgba=glass)
            builder.geom(body, cyl, (0, 0, 0.245), (0.015, 0.008), rgba=(0.9, 0.2, 0.15, 1))
            mat = builder.material("poster", repeat=(10.0, 10.0))
            builder.geom(body, cyl, (0, 0, 0.08), (0.0355, 0.035), material=mat)  # the label
        else:  # a toy robot: legs, body, head, eyes, arms
            red, yellow, blue = (0.85, 0.2, 0.15, 1), (0.95, 0.8, 0.2, 1), (0.2, 0.35, 0.8, 1)
            for s in (-1, 1):
                builder.box(body, (0, s * 0.02, 0.025), (0.015, 0.012, 0.025), rgba=blue)
                builder.geom(body, cap, (0, s * 0.045, 0.085), (0.01, 0.025), rgba=red)
                builder.geom(body, sph, (0.03, s * 0.012, 0.145), (0.006,), rgba=(0.05, 0.05, 0.05, 1))
            builder.box(body, (0, 0, 0.085), (0.025, 0.035, 0.035), rgba=red)
            builder.box(body, (0, 0, 0.145), (0.028, 0.028, 0.025), rgba=yellow)
            builder.geom(body, cyl, (0, 0, 0.18), (0.004, 0.012), rgba=(0.2, 0.2, 0.2, 1))
    return names


def add_tray(builder) -> str:
    """Add the tray (parked) to the spec of ``builder``: a wooden board of
    :data:`TRAY_HALF` (a mocap body whose origin is the middle of its top face), on which a
    carried object can stand, so that a near surface under it moves with the scene as a desk
    does (:mod:`exdof.sim.carry`); returns its body name."""
    body = builder.spec.worldbody.add_body(name=TRAY, pos=list(PARK), mocap=True)
    top = builder.material("wood", repeat=(1.0, 1.0))
    builder.box(body, (0, 0, -TRAY_HALF[2]), TRAY_HALF, top)
    return body.name
