"""The simulator: procedural MuJoCo indoor worlds and the dual-fisheye camera in them.

    world = exdof.sim.make_world("arm/0")
    img = world.render(T_world_from_camera, exdof.DualFisheye(128))   # (128, 256, 3) uint8

Imports MuJoCo (headless: ``MUJOCO_GL`` defaults to ``egl``); nothing else in exdof needs it.
"""

from exdof.sim import _gl  # noqa: F401  (first: sets MUJOCO_GL before MuJoCo is imported)
from exdof.sim.world import RenderError, RenderOptions, World, make_world

__all__ = ["RenderError", "RenderOptions", "World", "make_world"]
