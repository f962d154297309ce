"""Chooses MuJoCo's headless OpenGL backend before MuJoCo is first imported.

``MUJOCO_GL`` defaults to ``egl``, or to ``osmesa`` on machines without the EGL library; a
user's own ``MUJOCO_GL`` wins. MuJoCo reads the variable once, at import: ``exdof.sim`` imports
this module first, so it takes effect unless MuJoCo was imported before exdof.sim.
"""

from __future__ import annotations

import ctypes.util
import os
import sys


def default_gl_backend() -> str:
    """EGL when its library is on the machine, else OSMesa when that is, else EGL (whose
    failure then raises the simulator's clear ``RenderError``)."""
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
        return "osmesa"
    return "egl"


#: True when MuJoCo was imported before exdof.sim with no MUJOCO_GL set: it then chose a
#: windowed backend, and headless rendering cannot work in this process.
MUJOCO_CHOSE_FIRST = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ

os.environ.setdefault("MUJOCO_GL", default_gl_backend())
