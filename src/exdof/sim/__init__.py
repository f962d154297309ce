"""The simulator: procedural MuJoCo indoor worlds and the dual-fisheye camera in them.

    world = exdof.sim.make_world("arm/0")
    img = world.render(T_world_from_camera, exdof.DualFisheye(128))   # (128, 256, 3) uint8

MuJoCo (headless: ``MUJOCO_GL`` defaults to ``egl``) is imported by the modules that render or
build worlds, and by this package's names on first use (``exdof.sim.make_world``), so reading a
constant of ``exdof.sim`` (the CLI's defaults) does not start it; nothing else in exdof needs it.
Every ``exdof.sim`` module passes through this file first, which sets ``MUJOCO_GL`` before any
of them imports MuJoCo.
"""

from typing import Any

from exdof.sim import _gl  # noqa: F401  (first: sets MUJOCO_GL before MuJoCo is imported)

__all__ = ["RenderError", "RenderOptions", "World", "make_world"]


def __getattr__(name: str) -> Any:
    """The world API on first use (PEP 562): it imports MuJoCo."""
    if name in __all__:
        from exdof.sim import world

        return getattr(world, name)
    raise AttributeError(f"module 'exdof.sim' has no attribute {name!r}")
