"""The control system (paper Sec. IV-B): the robot interface and the simulated UR3e, the
motion planner, and the controllers (EnvNet, EnvNet + ObjNet with the selector, IL, and RO by
the cross-entropy method through VUNet) in one receding-horizon loop."""

from exdof.control.controllers import (
    CONTROLLERS,
    ControllerConfig,
    NetworkController,
    Proposal,
    cem,
    make_controller,
    receding_horizon,
    refine,
    select,
)
from exdof.control.interface import Controller, Decision, PrivilegedController
from exdof.control.planner import REASONS, MotionPlanner, Plan
from exdof.control.robot import Execution, Robot, SimArm, Trajectory
from exdof.errors import ControllerError

__all__ = [
    "CONTROLLERS",
    "REASONS",
    "Controller",
    "ControllerConfig",
    "ControllerError",
    "Decision",
    "Execution",
    "MotionPlanner",
    "NetworkController",
    "Plan",
    "PrivilegedController",
    "Proposal",
    "Robot",
    "SimArm",
    "Trajectory",
    "cem",
    "make_controller",
    "receding_horizon",
    "refine",
    "select",
]
