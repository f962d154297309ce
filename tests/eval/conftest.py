"""Shared fixtures of the evaluation tests: tiny untrained runs (16 px) that the runner loads
like real ones, so every controller path (networks, CEM, planner) runs in seconds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.control import SimArm
from exdof.geometry import DualFisheye, kinematics
from exdof.models import Policy, PolicyConfig, VUNetConfig, make_vunet
from exdof.models.io import save_checkpoint
from exdof.sim import make_world


@pytest.fixture(scope="module")
def arm():
    robot = SimArm(make_world("arm/0"), camera=DualFisheye(32))
    robot.reset(np.array(kinematics.READY))
    return robot


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """``{role: folder}`` of tiny untrained VUNet, EnvNet and ObjNet runs (16 px, N = 4)."""
    root = tmp_path_factory.mktemp("runs")
    torch.manual_seed(0)
    save_checkpoint(root / "vunet", make_vunet(VUNetConfig(size=16, horizon=4, widths=(4,) * 5)))
    for kind in ("envnet", "objnet"):
        save_checkpoint(root / kind, Policy(PolicyConfig(kind=kind, size=16, horizon=4, widths=(4,) * 4)))
    return {k: str(root / k) for k in ("vunet", "envnet", "objnet")}
