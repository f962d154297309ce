"""Shared fixtures of the control tests: one arm world and its SimArm per module (compiling a
world and its collision copy takes about a second)."""

from __future__ import annotations

import numpy as np
import pytest

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.control import SimArm
from exdof.geometry import DualFisheye, kinematics
from exdof.sim import make_world

READY = np.array(kinematics.READY)


@pytest.fixture(scope="module")
def arm():
    robot = SimArm(make_world("arm/0"), camera=DualFisheye(32))
    robot.reset(READY)
    return robot
