"""The methods an evaluation compares, and the manifest that names the runs of each.

A method is a controller (:data:`exdof.control.CONTROLLERS`: ``envnet`` (the paper's MPC, "Ours
(EnvNet)"), ``full``, ``il``, ``ro``) with the runs of one training-data cell (``gs-``, ``gs+``,
``arm``, ...), or one of two built-in bounds that need no runs:

- ``oracle``: given the true target pose (privileged), it asks the same planner for the whole
  relative pose to the target at every step, through the same receding-horizon loop: an upper
  bound set by the planner, the arm and the simulator;
- ``still``: never moves (every step holds the joints): the lower bound.

The manifest (JSON) maps ``controller -> data -> {role: run folder}``, with optional controller
settings under ``"settings"``::

    {"envnet": {"gs+": {"vunet": "runs/vunet_gsplus", "envnet": "runs/envnet_gsplus"},
                "gs-": {"envnet": "runs/envnet_gsminus"}},
     "full":   {"gs+": {"envnet": "runs/envnet_gsplus", "objnet": "runs/objnet_gsplus"}},
     "settings": {"envnet": {"mask_robot": true}}}

Relative run folders are resolved against the manifest's folder.

A method may name a variant, ``controller+variant[:data]`` (e.g. ``envnet+refine:gs+``): the
same controller and runs, with the settings of ``"settings"`` -> ``"envnet+refine"`` over those
of ``"envnet"``; its rows are reported under ``envnet+refine``, beside the plain method.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from exdof.control import (
    CONTROLLERS,
    Controller,
    ControllerError,
    Decision,
    Plan,
    PrivilegedController,
    Trajectory,
)
from exdof.control.controllers import NEEDS, OPTIONAL, Planners, receding_horizon
from exdof.data.samples import HORIZON
from exdof.errors import EvalError, MissingFileError
from exdof.geometry import pose_to_action

__all__ = [
    "BUILTIN",
    "METHODS",
    "BuiltinController",
    "MethodSpec",
    "OracleController",
    "StillController",
    "load_manifest",
    "resolve",
    "slug",
]

#: Methods that need no runs.
BUILTIN = ("oracle", "still")
METHODS = (*CONTROLLERS, *BUILTIN)


def slug(label: str) -> str:
    """A method or data label as a folder name: ``envnet:gs+`` -> ``envnet_gsplus``."""
    return label.replace(":", "_").replace("+", "plus").replace("-", "minus")


@dataclass(frozen=True)
class MethodSpec:
    """One column of an evaluation: a controller ``name``, the training ``data`` label of its
    runs (``""`` for built-ins), the run folders by role, and controller setting overrides."""

    name: str
    data: str = ""
    runs: dict[str, str] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    variant: str = ""

    @property
    def method(self) -> str:
        """``name`` or ``name+variant``: the method column of the trials."""
        return f"{self.name}+{self.variant}" if self.variant else self.name

    @property
    def label(self) -> str:
        """``method:data`` (or ``method`` alone for a method without data): the method's key."""
        return f"{self.method}:{self.data}" if self.data else self.method

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "data": self.data,
            "runs": dict(self.runs),
            "settings": dict(self.settings),
            "variant": self.variant,
        }

    def build(self, horizon: int = HORIZON, device: str = "cpu") -> Controller:
        """The controller (models loaded from the runs)."""
        if self.name == "oracle":
            return OracleController(horizon=horizon)
        if self.name == "still":
            return StillController(horizon=horizon)
        from exdof.control import make_controller

        return make_controller(self.name, runs=self.runs, device=device, **self.settings)


def load_manifest(path: str | Path) -> dict:
    """Read a manifest (see the module docstring); run folders made absolute."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(
            f"no manifest at {path}: write one (controller -> data -> {{role: run}}, see exdof.eval.methods) "
            "or name the runs with --runs"
        )
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EvalError(f"manifest {path} is not valid JSON ({exc})") from exc
    out: dict = {"settings": dict(doc.get("settings", {}))}
    for name, cells in doc.items():
        if name == "settings":
            continue
        if name not in CONTROLLERS:
            raise ControllerError(f"manifest {path}: unknown controller {name!r}; controllers: {CONTROLLERS}")
        out[name] = {}
        for data, runs in cells.items():
            out[name][data] = {role: str((path.parent / run).resolve()) for role, run in runs.items()}
    return out


def resolve(methods: list[str], manifest: dict | None = None, runs: dict[str, str] | None = None) -> list[MethodSpec]:
    """Method specs from names ``controller[:data]`` (e.g. ``envnet:gs+``, ``ro:arm``,
    ``oracle``): the runs come from the manifest cell ``(controller, data)``; a name without
    data takes ``runs`` (role -> folder) instead."""
    out = []
    for m in methods:
        method, _, data = m.partition(":")
        name, _, variant = method.partition("+")
        if name not in METHODS:
            raise ControllerError(f"unknown method {name!r}; methods: {METHODS}")
        if name in BUILTIN:
            if data or variant:
                raise ControllerError(f"{name} needs no runs and takes no data label or variant (got {m!r})")
            out.append(MethodSpec(name))
            continue
        known = (manifest or {}).get("settings", {})
        settings = dict(known.get(name, {}))
        if variant:
            if method not in known:
                raise ControllerError(
                    f"method {m!r} names the variant {variant!r}, but the manifest's settings have no {method!r}"
                )
            settings.update(known[method])
        if data:
            cells = (manifest or {}).get(name, {})
            if data not in cells:
                have = sorted(cells) if cells else "none"
                raise ControllerError(f"no run for {m!r} in the manifest (its {name} cells: {have}); pass --manifest")
            given = cells[data]
        elif runs:
            given = runs
        else:
            raise ControllerError(
                f"method {m!r} names no data cell: give it as {name}:<data> with --manifest, or pass --runs"
            )
        roles = (*NEEDS[name], *OPTIONAL[name])  # the roles this controller uses; others are left out
        out.append(MethodSpec(name, data, {r: p for r, p in given.items() if r in roles}, settings, variant))
    labels = [s.label for s in out]
    if len(set(labels)) != len(labels):
        raise ControllerError(f"methods repeat: {labels}")
    return out


class BuiltinController(Controller):
    """A controller without networks, over the planner alone (the evaluation's bounds).

    Args:
        horizon: N, the steps of every decision's sequence.
        planner_options: keyword arguments of :class:`~exdof.control.MotionPlanner`.
    """

    def __init__(self, horizon: int = HORIZON, planner_options: dict | None = None) -> None:
        self.horizon = horizon
        self.planner = Planners(planner_options)

    def reset(self, goal_image: np.ndarray, goal_mask: np.ndarray | None = None, seed: int | None = None) -> None:
        """Nothing to keep: the bounds see no images and hold no random state."""


class OracleController(BuiltinController, PrivilegedController):
    """Every step: the true relative pose to the target ``T_camera^-1 T_target`` as each of the
    N steps of the sequence, through the receding horizon (so the planner gets the whole move;
    RRTConnect where the straight joint path collides). Privileged: the loop gives it the
    target pose (:meth:`set_target`)."""

    name = "oracle"

    def __init__(self, horizon: int = HORIZON, planner_options: dict | None = None) -> None:
        super().__init__(horizon, planner_options)
        self._target: np.ndarray | None = None

    def set_target(self, T_world_from_camera: np.ndarray) -> None:
        self._target = np.asarray(T_world_from_camera, dtype=np.float64)

    def act(self, image: np.ndarray, robot) -> Decision:
        if self._target is None:
            raise ControllerError("the oracle needs the target pose: run it through run_episode (set_target)")
        t0 = time.perf_counter()
        T_rel = np.linalg.inv(robot.camera_pose) @ self._target
        a = pose_to_action(torch.as_tensor(T_rel)).numpy()
        seq = np.repeat(a[None], self.horizon, axis=0)
        t1 = time.perf_counter()
        index, plan, attempts = receding_horizon(seq[:1], self.planner(robot))
        t2 = time.perf_counter()
        return Decision(
            actions=seq,
            index=index,
            policy="oracle",
            plan=plan,
            stuck=index is None,
            attempts=attempts,
            proposals={"oracle": seq},
            seconds={"policy": t1 - t0, "plan": t2 - t1, "total": t2 - t0},
        )


class StillController(BuiltinController):
    """Never moves: every step holds the current joints (and is never stuck)."""

    name = "still"

    def act(self, image: np.ndarray, robot) -> Decision:
        q = robot.joints
        plan = Plan(True, trajectory=Trajectory.hold(q), goal=q, method="hold")
        return Decision(
            actions=np.zeros((self.horizon, 6)),
            index=1,
            policy="still",
            plan=plan,
            stuck=False,
            attempts=[(1, "ok")],
            proposals={},
            seconds={"policy": 0.0, "plan": 0.0, "total": 0.0},
        )
