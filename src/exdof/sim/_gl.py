"""Chooses MuJoCo's headless OpenGL backend before MuJoCo is first imported.

``MUJOCO_GL`` defaults to ``egl``, or to ``osmesa`` on machines without the EGL library; a
user's own ``MUJOCO_GL`` wins. MuJoCo reads the variable once, at import: ``exdof.sim`` imports
this module first, so it takes effect unless MuJoCo was imported before exdof.sim.
"""

from __future__ import annotations

import ctypes.util
import os


def default_gl_backend() -> str:
    """EGL when its library is on the machine, else OSMesa when that is, else EGL (whose
    failure then raises the simulator's clear ``RenderError``)."""
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
        return "osmesa"
    return "egl"


os.environ.setdefault("MUJOCO_GL", default_gl_backend())
