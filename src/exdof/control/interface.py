"""What the closed loop asks of every controller, and the decision it gets back.

:class:`Controller` is the interface of :func:`~exdof.control.episode.run_episode` and the
evaluation: ``reset(goal_image)`` once per episode, then ``act(image, robot) -> Decision`` every
control step. A decision never moves the arm: the loop executes ``decision.plan.trajectory``.

The network-backed controllers (``envnet``, ``full``, ``il``, ``ro``:
:class:`~exdof.control.controllers.NetworkController`) implement it beneath one base that owns
their models, preprocessing, planner and refinement; the evaluation's bounds (``oracle``,
``still``: :mod:`exdof.eval.methods`) implement it directly. A controller given privileged
information (the true target pose) says so by being a :class:`PrivilegedController`: the loop
hands the target to those, and to no other.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from exdof.control.planner import Plan
from exdof.control.robot import Robot

if TYPE_CHECKING:
    from exdof.geometry import DualFisheye

__all__ = ["Controller", "Decision", "PrivilegedController"]


@dataclass
class Decision:
    """One control step's decision.

    Attributes:
        actions: ``(N, 6)`` the chosen sequence (x, y, z, roll, pitch, yaw per step).
        index: the step i (1..N) whose pose the plan reaches; ``None`` when stuck.
        policy: who proposed the sequence: ``envnet``, ``objnet``, ``il`` or ``ro``.
        plan: the successful plan (``None`` when stuck).
        stuck: every step of the sequence failed to plan.
        attempts: ``(i, reason)`` of every planning attempt, in order (with
            ``other_before_stuck``, the other policy's attempts follow the selected one's).
        switched: the selected policy's sequence did not plan and the other's did
            (``other_before_stuck``); ``policy`` and ``actions`` are then the other's.
        proposals: each policy's sequence ``(N, 6)`` this step (both for ``full``).
        costs: for ``ro``, the best cost J_i after each CEM round (the mean over the N steps);
            with ``refine_iters``, then J_i of the chosen first action alone (a one-step
            sequence) before and after its refinement.
        seconds: wall time of ``policy`` (networks, CEM), ``plan`` (planner) and ``total``.
    """

    actions: np.ndarray
    index: int | None
    policy: str
    plan: Plan | None
    stuck: bool
    attempts: list[tuple[int, str]] = field(default_factory=list)
    proposals: dict[str, np.ndarray] = field(default_factory=dict)
    costs: list[float] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    switched: bool = False


class Controller(ABC):
    """The loop's interface: ``reset(goal_image)``, then ``act(image, robot) -> Decision``.

    Attributes:
        name: the controller's label in the episode's records and summary.
        horizon: N, the steps of every decision's ``actions`` ``(N, 6)``.
        camera: the camera model the controller's views must come from (render or capture with
            it), or ``None`` when any will do (the caller then picks one).
        needs_goal_mask: the loop passes ``robot.self_mask()`` of the goal view to ``reset``
            (``mask_robot``); otherwise ``goal_mask`` is ``None``.
    """

    name: str = "controller"
    horizon: int
    camera: DualFisheye | None = None

    @property
    def needs_goal_mask(self) -> bool:
        return False

    @abstractmethod
    def reset(self, goal_image: np.ndarray, goal_mask: np.ndarray | None = None, seed: int | None = None) -> None:
        """Start an episode toward ``goal_image`` ``(H, 2H, 3)`` uint8; ``goal_mask`` ``(H, 2H)``
        bool marks the pixels that show the robot in it; ``seed`` restarts any random generator
        (``None``: the controller's own default)."""

    @abstractmethod
    def act(self, image: np.ndarray, robot: Robot) -> Decision:
        """Decide one control step from the current view ``image`` (uint8 ``(H, 2H, 3)``); does
        not move the arm (the caller executes ``decision.plan.trajectory``)."""

    def predict(self, image: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """The predicted views ``(N, H, 2H, 3)`` uint8 of ``actions`` ``(N, 6)`` from ``image``,
        for recordings, where the controller has a predictor; else ``None`` (the default)."""
        return None


class PrivilegedController(Controller):
    """A controller that is also given the episode's true target camera pose (the evaluation's
    ``oracle``): :func:`~exdof.control.episode.run_episode` calls ``set_target`` after ``reset``.
    Controllers that see only images are not privileged and never get the target."""

    @abstractmethod
    def set_target(self, T_world_from_camera: np.ndarray) -> None:
        """The target camera pose ``(4, 4)`` of the episode (world frame, metres)."""
