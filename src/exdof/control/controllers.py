"""The controllers of the control system (paper Sec. IV-B, Fig. "control system") and its
baselines, behind one loop.

Every controller turns the current dual-fisheye image and the goal image into a sequence of N
6-DoF actions (the camera body frame at step i in the current one, metres and radians), then
the receding horizon picks what to execute: the motion planner tries step 1, then steps 2..N
in order when planning fails; when every step fails the system is stuck. ``act`` decides and
never moves the arm: the caller executes ``decision.plan.trajectory``.

They implement :class:`~exdof.control.interface.Controller` beneath one base,
:class:`NetworkController`, which owns the :class:`ControllerConfig`, the models, the
preprocessing, the planner and the refinement; a subclass's ``propose`` returns the step's
:class:`Proposal`, which ``act`` plans.

- ``envnet``: EnvNet's sequence;
- ``full``: EnvNet and ObjNet, with the paper's selector: ObjNet's sequence only when every
  |element| of EnvNet's is under ``eta_p`` (m, positions) and ``eta_r`` (rad, rotations), i.e.
  when EnvNet says the surroundings already match and the object's fine position is left;
- ``il``: the imitation-learning policy's sequence;
- ``ro``: runtime optimisation (Finn & Levine 2017): the cross-entropy method through the frozen
  VUNet, ``M`` sequences a round from a Gaussian whose mean starts at zero, refitted to the
  ``K`` lowest costs ``J_i`` for ``iterations`` rounds; the best sequence seen is executed.

Beyond the paper, ``refine_iters > 0`` refines a proposal's first action by gradient descent on
the same ``J_i`` through the frozen VUNet (:func:`refine`): the policy's proposal is the
starting point of a local search. ``envnet``, ``il`` and ``ro`` refine their sequence; ``full``
refines EnvNet's first action before the selector looks at the sequence (so the selector sees the
refined estimate of the way to the goal, and EnvNet's steps 2..N as proposed), and ObjNet's when
it is chosen. A policy reads rotations well and translations poorly from 64 px views, while the
predictor, given the pose, resolves translations to about a centimetre (docs/control.md,
"Refinement through the predictor"). The default ``0`` is the paper's system.

Images go through the preprocessing of training, taken from each run's saved model config
(lens size and camera model): uint8 ``(H, 2H, 3)`` -> float ``(1, 3, H, 2H)`` in [0, 1],
area-resized when the robot's camera has another pixel count (same lens model required). The
cost ``J_i`` of RO uses the masks of training: inside the image circles, minus the pixels that
show the end-effector (``robot.static_mask()``), with the pooled terms of policy training.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.control.interface import Controller, Decision
from exdof.control.planner import MotionPlanner, Plan
from exdof.control.robot import Robot
from exdof.data.samples import check_roi, roi_mask
from exdof.errors import ConfigError, ControllerError
from exdof.geometry import DualFisheye, action_to_pose
from exdof.models import kernels
from exdof.models.losses import policy_pool_scales
from exdof.models.masks import resize_mask
from exdof.models.policy import Policy, with_run_settings

__all__ = [
    "camera_key",
    "CONTROLLERS",
    "ControllerConfig",
    "ControllerError",
    "Decision",
    "GoalCost",
    "NetworkController",
    "Planners",
    "Proposal",
    "cem",
    "make_controller",
    "receding_horizon",
    "refine",
    "select",
]

CONTROLLERS = ("envnet", "full", "il", "ro")
#: The runs each controller needs (and may use).
NEEDS = {"envnet": ("envnet",), "full": ("envnet", "objnet"), "il": ("il",), "ro": ("vunet",)}
OPTIONAL = {"envnet": ("vunet",), "full": ("vunet",), "il": ("vunet",), "ro": ()}


# The defaults of ControllerConfig, which the functions it configures (select, cem, refine) share.
#: The selector's thresholds (m, rad).
ETA_P, ETA_R = 0.22, 0.17
#: M, K and the rounds of the cross-entropy method.
CEM_SAMPLES, CEM_ELITES, CEM_ITERATIONS = 20, 10, 6
#: CEM's initial standard deviation of each per-step increment and its bound on every element (m, rad).
CEM_STD, CEM_BOUND = (0.03, 0.05), (0.5, 1.0)
#: The refinement's Adam step size and trust region (m, rad).
REFINE_LR, REFINE_RADIUS = 0.01, (0.1, 0.2)
#: The refinement's Adam steps where it is asked for without a count (``exdof eval open-loop
#: --vunet``, a reproduction's ``+refine`` variants); ``ControllerConfig``'s default is 0 (off).
REFINE_ITERS = 40


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the controllers.

    Attributes:
        eta_p, eta_r: the selector's thresholds (m, rad): ObjNet only when every EnvNet element
            is under them.
        cem_samples, cem_elites, cem_iterations: M, K and the rounds of the cross-entropy method.
        cem_std: initial standard deviation of each per-step increment ``(m, rad)``.
        cem_bound: the largest |element| of a sampled sequence ``(m, rad)``.
        pool_scales: pooled terms of RO's cost (``None``: those of policy training at the
            VUNet's size, 2..32 up to H/2).
        mask_robot: give the view the goal's pixels wherever the robot shows in either (its
            links move with the joints; the wheeled robot of the training data never moved in
            its own view). Needs ``robot.self_mask()`` and the goal's mask at ``reset``.
        gain: factors on the translation and rotation elements of the chosen sequence before it
            is planned (1, 1: as proposed), after any refinement. A policy trained in scenes of
            another depth scale misjudges translations in proportion (see docs/control.md).
        refine_iters: Adam steps of :func:`refine` on a proposal's first action (0: off, the
            paper's system; needs a VUNet run).
        refine_lr: the Adam step size of :func:`refine` (m, rad).
        refine_radius: how far (m, rad) each element may move from the proposal.
        hide_links: for policies trained with a self-view mask (which they hide themselves):
            also hide the robot's other links where they show, in the view
            (``robot.self_mask()``) and in the goal (its mask at ``reset``), the way the policy
            learned to read a view with its self-view hidden.
        derotate: the policies' de-rotated looks at the goal (:class:`~exdof.models.PolicyConfig`
            ``derotate``) at run time; ``None``: as each policy was trained.
        rotation_from_looks: whether the looks' rotation estimate corrects the output's
            rotations (:class:`~exdof.models.PolicyConfig` ``rotation_from_looks``); ``None``:
            as each policy was trained.
        ensemble: EnvNet's and IL's turned copies of their inputs, read back and averaged
            (:class:`~exdof.models.PolicyConfig` ``ensemble``) at run time; ``None``: as each
            policy was built (one pass). ObjNet takes none (its RoI is a place in the frame).
        objnet_roi: ``full`` only: the refinement of ObjNet's proposal compares the goal inside
            this RoI of the front lens (``(u0, v0, u1, v1)``, normalised lens coordinates, x
            right, y down; :data:`~exdof.data.samples.DEFAULT_ROI` is ObjNet's training RoI),
            as ObjNet's loss does, so that it aligns the object rather than the scene; ``None``:
            the whole view, as EnvNet's refinement.
        objnet_changed: ``full`` only: the refinement of ObjNet's proposal compares only the
            pixels (of its RoI, with ``objnet_roi``) where the view differs from the goal by more
            than this (mean over channels, images in [0, 1]), grown by 2 px: where the object is
            and where it should be, not the desk around them, which moves with the scene and
            pulls the camera back to where the object was (docs/ablation.md); ``None``: all.
        refine_objnet: ``full`` only: whether the refinement also refines ObjNet's proposal
            (True, the default). False: ObjNet's sequence is planned as it reads, and the
            refinement serves EnvNet's part alone (the scene's alignment): over the whole view it
            pulls the camera back to where the object was (docs/ablation.md).
        other_before_stuck: ``full`` only: when no step of the selected policy's sequence plans,
            try the other policy's sequence (EnvNet's as refined, ObjNet's as proposed) before
            the system is stuck (False: the paper's system, stuck after the selected N steps).
        seed: CEM's sampling seed (set again by every ``reset``).
        device: torch device of the networks.
    """

    eta_p: float = ETA_P
    eta_r: float = ETA_R
    cem_samples: int = CEM_SAMPLES
    cem_elites: int = CEM_ELITES
    cem_iterations: int = CEM_ITERATIONS
    cem_std: tuple[float, float] = CEM_STD
    cem_bound: tuple[float, float] = CEM_BOUND
    pool_scales: tuple[int, ...] | None = None
    mask_robot: bool = False
    gain: tuple[float, float] = (1.0, 1.0)
    refine_iters: int = 0
    refine_lr: float = REFINE_LR
    refine_radius: tuple[float, float] = REFINE_RADIUS
    objnet_roi: tuple[float, float, float, float] | None = None
    objnet_changed: float | None = None
    refine_objnet: bool = True
    other_before_stuck: bool = False
    hide_links: bool = True
    derotate: int | None = None
    rotation_from_looks: bool | None = None
    ensemble: int | None = None
    seed: int = 0
    device: str = "cpu"

    @property
    def cem_options(self) -> dict:
        """The ``cem_*`` settings as keyword arguments of :func:`cem` (``samples``, ``elites``,
        ``iterations``, ``std``, ``bound``)."""
        return {k: getattr(self, f"cem_{k}") for k in ("samples", "elites", "iterations", "std", "bound")}

    def __post_init__(self) -> None:
        if self.eta_p < 0 or self.eta_r < 0:
            raise ControllerError("eta_p and eta_r must be >= 0")
        if not 1 <= self.cem_elites <= self.cem_samples or self.cem_iterations < 1:
            raise ControllerError(
                f"CEM needs 1 <= K <= M and >= 1 iteration, got M={self.cem_samples}, K={self.cem_elites}, "
                f"{self.cem_iterations} iterations"
            )
        try:
            object.__setattr__(self, "gain", tuple(float(g) for g in self.gain))
        except TypeError:
            raise ControllerError(f"gain is (translation, rotation), got {self.gain!r}") from None
        if len(self.gain) != 2 or min(self.gain) <= 0:
            raise ControllerError(f"gain is (translation, rotation), both > 0, got {self.gain}")
        if min(self.cem_std) <= 0 or min(self.cem_bound) <= 0:
            raise ControllerError("cem_std and cem_bound must be > 0")
        try:
            object.__setattr__(self, "refine_radius", tuple(float(v) for v in self.refine_radius))
        except TypeError:
            raise ControllerError(f"refine_radius is (translation, rotation), got {self.refine_radius!r}") from None
        if not isinstance(self.refine_iters, int) or isinstance(self.refine_iters, bool):
            raise ControllerError(f"refine_iters must be an integer, got {self.refine_iters!r}")
        if len(self.refine_radius) != 2 or min(self.refine_radius) <= 0:
            raise ControllerError(f"refine_radius is (translation, rotation), both > 0, got {self.refine_radius}")
        if self.derotate is not None and (
            isinstance(self.derotate, bool) or not isinstance(self.derotate, int) or self.derotate < 0
        ):
            raise ControllerError(f"derotate must be None or an int >= 0, got {self.derotate!r}")
        if self.ensemble is not None and (
            isinstance(self.ensemble, bool) or not isinstance(self.ensemble, int) or self.ensemble < 0
        ):
            raise ControllerError(f"ensemble must be None or an int >= 0, got {self.ensemble!r}")
        if self.objnet_roi is not None:
            try:
                object.__setattr__(self, "objnet_roi", check_roi(self.objnet_roi, "objnet_roi"))
            except ConfigError as e:
                raise ControllerError(str(e)) from None
        if not isinstance(self.refine_objnet, bool):
            raise ControllerError(f"refine_objnet must be a bool, got {self.refine_objnet!r}")
        changed = self.objnet_changed
        if changed is not None and (
            isinstance(changed, bool) or not isinstance(changed, int | float) or not 0 < changed < 1
        ):
            raise ControllerError(f"objnet_changed must be None or a number in (0, 1), got {changed!r}")
        for what in ("objnet_roi", "objnet_changed"):
            if getattr(self, what) is not None and not self.refine_objnet:
                raise ControllerError(
                    f"{what} is a setting of ObjNet's refinement, which refine_objnet=False turns off"
                )
        if self.rotation_from_looks is not None and not isinstance(self.rotation_from_looks, bool):
            raise ControllerError(f"rotation_from_looks must be None or a bool, got {self.rotation_from_looks!r}")
        if self.refine_iters < 0 or self.refine_lr <= 0:
            raise ControllerError(
                f"refine_iters must be >= 0 and refine_lr > 0, got {self.refine_iters} and {self.refine_lr}"
            )


# ---------------------------------------------------------------------- the parts, testable alone
def select(envnet: np.ndarray, objnet: np.ndarray, eta_p: float = ETA_P, eta_r: float = ETA_R) -> str:
    """The paper's selector: ``"objnet"`` when every |position element| of EnvNet's sequence
    ``(N, 6)`` is under ``eta_p`` (m) and every |rotation element| under ``eta_r`` (rad), else
    ``"envnet"``. (``objnet`` is its sequence, unused by the rule; passed for symmetry.)"""
    env = np.asarray(envnet)
    if env.ndim != 2 or env.shape[1] != 6 or np.asarray(objnet).shape != env.shape:
        raise ControllerError(f"select needs two (N, 6) sequences, got {env.shape} and {np.shape(objnet)}")
    near = (np.abs(env[:, :3]) < eta_p).all() and (np.abs(env[:, 3:]) < eta_r).all()
    return "objnet" if near else "envnet"


def receding_horizon(actions: np.ndarray, planner: MotionPlanner) -> tuple[int | None, Plan | None, list]:
    """Plan step 1 of ``actions`` ``(N, 6)``, then steps 2..N in order while planning fails.

    Returns ``(index, plan, attempts)``: the 1-based step planned and its plan, or ``(None,
    None, attempts)`` when every step failed (stuck); ``attempts`` lists ``(i, reason)``.
    """
    poses = action_to_pose(torch.as_tensor(np.asarray(actions), dtype=torch.float64)).numpy()
    attempts = []
    for i, T_rel in enumerate(poses, start=1):
        plan = planner.plan(T_rel)
        attempts.append((i, "ok" if plan.ok else plan.reason))
        if plan.ok:
            return i, plan, attempts
    return None, None, attempts


def cem(
    cost,
    horizon: int,
    samples: int = CEM_SAMPLES,
    elites: int = CEM_ELITES,
    iterations: int = CEM_ITERATIONS,
    std: tuple[float, float] = CEM_STD,
    bound: tuple[float, float] = CEM_BOUND,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, list[float]]:
    """The cross-entropy method over N-step action sequences.

    A sequence is the running sum of N per-step increments ``(N, 6)`` drawn from a diagonal
    Gaussian (mean zero at first, std ``std`` for translation / rotation elements), clamped to
    ``bound``. Each round scores ``samples`` sequences (the first is the current mean) with
    ``cost(actions (M, N, 6)) -> (M,)``, refits mean and std to the ``elites`` lowest, and the
    best sequence of all rounds is returned with the best cost after each round.
    """
    scale = torch.tensor([std[0]] * 3 + [std[1]] * 3, dtype=torch.float32)
    lim = torch.tensor([bound[0]] * 3 + [bound[1]] * 3, dtype=torch.float32)
    mean = torch.zeros(horizon, 6)
    sd = scale.expand(horizon, 6).clone()
    best, best_cost, history = None, float("inf"), []
    for _ in range(iterations):
        eps = torch.randn(samples, horizon, 6, generator=generator)
        inc = mean + sd * eps
        inc[0] = mean  # the mean itself competes too
        seq = torch.maximum(torch.minimum(inc.cumsum(1), lim), -lim)
        with torch.no_grad():
            c = cost(seq).float().cpu()
        order = torch.argsort(c)
        if float(c[order[0]]) < best_cost:
            best_cost, best = float(c[order[0]]), seq[order[0]].clone()
        history.append(best_cost)
        elite = inc[order[:elites]]
        mean, sd = elite.mean(0), elite.std(0, unbiased=False).clamp_min(1e-4)
    return best, history


def refine(
    cost, action: Tensor, iterations: int, lr: float = REFINE_LR, radius: tuple[float, float] = REFINE_RADIUS
) -> tuple[Tensor, Tensor]:
    """Gradient descent (Adam) on a predictor's cost from ``action`` ``(6,)`` or ``(B, 6)``,
    each element kept within ``radius`` (m, rad) of its start (a trust region: far from the
    proposal the predictor's cost has other minima, e.g. where the view leaves the room).

    Args:
        cost: ``actions (B, 1, 6) -> (B,)`` (the first action of a one-step sequence), differentiable.

    Returns:
        ``(best, costs)``: per start, the action of the lowest cost seen (the start included),
        shaped like ``action``; ``costs`` ``(..., 2)``: the cost at the start and the lowest.
        Only the actions are optimised; freeze the networks inside ``cost`` beforehand
        (``requires_grad_(False)``, as :func:`make_controller` does), or their ``.grad`` fills.
    """
    if torch.is_inference_mode_enabled():
        raise ControllerError("refine needs gradients: call it outside torch.inference_mode()")
    lead = action.shape[:-1]
    start = action.detach().clone().float().reshape(-1, 1, 6)
    r = torch.tensor([radius[0]] * 3 + [radius[1]] * 3, dtype=start.dtype, device=start.device)
    lo, hi = start - r, start + r
    a = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([a], lr=lr)
    best, best_cost, first = start.clone(), None, None
    with torch.enable_grad():
        for k in range(iterations + 1):
            c = cost(a)
            value = c.detach().float()
            if first is None:
                first, best_cost = value.clone(), value.clone()
            better = value < best_cost
            best[better] = a.detach()[better]
            best_cost = torch.where(better, value, best_cost)
            if k == iterations:
                break
            opt.zero_grad()
            c.sum().backward()
            opt.step()
            with torch.no_grad():
                a.copy_(torch.maximum(torch.minimum(a, hi), lo))
    return best.reshape(*lead, 6), torch.stack([first, best_cost], -1).reshape(*lead, 2)


class GoalCost:
    """``J_i`` of many predictions against one goal: the training cost (masked L1 plus the
    pooled L1 terms of :func:`exdof.models.losses.image_loss`), per sequence.

    On a CPU (float32 predictions) the compiled kernels of training compute it
    (:func:`exdof.models.kernels.image_terms`; for CEM's 20 x 8 predictions at 64 px on a Zen 3
    core 12 ms against the torch form's 34, on two threads 6 against 34); elsewhere the torch
    form: the goal's masked pyramid built once, the predictions' pooled levels from repeated 2x2
    averages (equal to pooling at each scale directly, five times cheaper). Both are
    differentiable in the predictions.

    Args:
        goal: ``(1, 3, H, 2H)`` in [0, 1]; mask: ``(H, 2H)`` bool; scales: powers of two.
    """

    def __init__(self, goal: Tensor, mask: Tensor, scales: tuple[int, ...]) -> None:
        if any(k & (k - 1) or k < 2 for k in scales):
            raise ControllerError(f"pool scales must be powers of two >= 2, got {scales}")
        self.scales = tuple(sorted(scales))
        m = mask.to(goal.dtype)[None, None]  # (1, 1, H, 2H)
        self.levels = []  # per level: the masked goal, the mask of the level, its pixel count
        g, mm, k = goal * m, m, 1
        top = max(self.scales, default=1)
        while True:
            if k == 1 or k in self.scales:
                keep = (mm > 0).to(goal.dtype)
                self.levels.append((k, g, keep, (keep.sum() * goal.shape[1]).clamp_min(1.0)))
            if k >= top:
                break
            g, mm, k = F.avg_pool2d(g, 2), F.avg_pool2d(mm, 2), 2 * k
        self.m = m
        self.goal, self.mask = goal[:, None], mask.bool()[None, None]  # (1, 1, 3, H, 2H), (1, 1, H, 2H)

    def __call__(self, pred: Tensor) -> Tensor:
        """``pred`` ``(M, N, 3, H, 2H)`` -> ``(M,)``: the mean over the N steps."""
        M, N = pred.shape[:2]
        goal, mask = self.goal.expand(M, -1, -1, -1, -1), self.mask.expand(M, -1, -1, -1)
        if kernels.serves(pred, goal, mask, self.scales) and all(pred.shape[-2] % k == 0 for k in self.scales):
            plain, pooled = kernels.image_terms(pred, goal, mask, self.scales)
            return (plain + pooled).mean(1)
        p = pred.reshape(M * N, *pred.shape[2:]) * self.m
        total, k = 0.0, 1
        for scale, g, keep, den in self.levels:
            while k < scale:
                p, k = F.avg_pool2d(p, 2), 2 * k
            total = total + ((p - g).abs() * keep).sum(dim=(1, 2, 3)) / den
        return total.view(M, N).mean(1)


# ---------------------------------------------------------------------- controllers
class Planners:
    """The motion planner of each robot a controller drives, built on first use with
    ``options`` (keyword arguments of :class:`~exdof.control.MotionPlanner`) and kept: call it
    with the robot, ``planners(robot) -> MotionPlanner``."""

    def __init__(self, options: dict | None = None) -> None:
        self.options = dict(options or {})
        self._by_robot: dict[int, MotionPlanner] = {}

    def __call__(self, robot: Robot) -> MotionPlanner:
        key = id(robot)
        if key not in self._by_robot:
            self._by_robot[key] = MotionPlanner(robot, **self.options)
        return self._by_robot[key]


@dataclass(frozen=True)
class Proposal:
    """What a network controller proposes for one step, before the receding horizon plans it.

    Attributes:
        policy: who proposed ``actions``: ``envnet``, ``objnet``, ``il`` or ``ro``.
        actions: ``(N, 6)`` the chosen sequence (refined where ``refine_iters`` is on), before
            the gain.
        proposals: each policy's sequence ``(N, 6)`` as proposed (for the decision's record).
        costs: the costs of the step (see :attr:`Decision.costs`).
        other: ``full`` only: the policy the selector passed over and its sequence ``(N, 6)``
            (EnvNet's as refined, ObjNet's as proposed), planned when ``actions`` is stuck and
            ``other_before_stuck`` is on; ``None`` for the single-policy controllers.
    """

    policy: str
    actions: Tensor
    proposals: dict[str, np.ndarray]
    costs: list[float]
    other: tuple[str, Tensor] | None = None


class NetworkController(Controller):
    """The controllers behind trained networks: their models, the preprocessing of training,
    the planner and the refinement, under one :meth:`act` that plans what :meth:`propose` returns.

    Built by :func:`make_controller`. ``camera`` is the camera model the networks were trained
    for (render or capture with it; other pixel counts of the same lens are resized).
    """

    name = "base"

    @staticmethod
    def _with_run_settings(model: torch.nn.Module, config: ControllerConfig) -> torch.nn.Module:
        """A policy with the run-time settings of ``config`` (an ObjNet takes no ensemble)."""
        if not isinstance(model, Policy):
            return model
        ensemble = None if model.config.kind == "objnet" else config.ensemble
        return with_run_settings(model, config.derotate, config.rotation_from_looks, ensemble)

    def __init__(self, models: dict[str, torch.nn.Module], config: ControllerConfig, planner_options=None) -> None:
        if any(v is not None for v in (config.derotate, config.rotation_from_looks, config.ensemble)):
            models = {k: self._with_run_settings(m, config) for k, m in models.items()}
        self.models, self.config = models, config
        self.device = torch.device(config.device)
        first = next(iter(models.values()))
        self.size = first.image_size
        self.camera: DualFisheye = first.camera
        self.horizon = _horizon(models)
        self._goal: Tensor | None = None
        self.planner = Planners(planner_options)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.vunet = models.get("vunet")
        if config.refine_iters and self.vunet is None:
            raise ControllerError("refine_iters needs a VUNet run (runs={'vunet': ...})")
        from exdof.models.vunet import DepthVUNet

        self._depth = isinstance(self.vunet, DepthVUNet)
        if config.refine_iters and not self._depth:
            raise ControllerError(
                "refine_iters needs a depth VUNet (arch 'depth'): a flow VUNet predicts whole sequences"
            )
        self.scales = config.pool_scales or policy_pool_scales(self.size)
        self._mask_key = None
        self._goal_mask: Tensor | None = None
        self._links: Tensor | None = None

    @property
    def hides_links(self) -> bool:
        """Whether a policy here hides the robot's moving links (``hide_links``, and a policy
        trained with a self-view mask)."""
        return self.config.hide_links and any(
            getattr(m, "config", None) is not None and getattr(m.config, "self_mask", None) is not None
            for m in self.models.values()
        )

    @property
    def needs_goal_mask(self) -> bool:
        """With ``mask_robot`` or hidden links, the goal's self-mask is needed at :meth:`reset`."""
        return self.config.mask_robot or self.hides_links

    def policy_act(self, role: str, image: Tensor) -> Tensor:
        """``(N, 6)``: the ``role`` policy's sequence from the preprocessed view and the goal,
        with the robot's links hidden where :attr:`hides_links` (see :meth:`act`)."""
        policy = self.models[role]
        hide = hide_goal = None
        if self.hides_links and policy.config.self_mask is not None:
            hide = self._links[None] if self._links is not None else None
            hide_goal = self._goal_mask[None] if self._goal_mask is not None else None
        return policy.act(image, self._goal, hide=hide, hide_goal=hide_goal)[0]

    def readings(self, image: np.ndarray, robot: Robot) -> dict[str, np.ndarray]:
        """Each policy's sequence ``(N, 6)`` float64 for the view ``image`` (uint8 ``(H, 2H,
        3)``) of ``robot``, unrefined, as :meth:`act` reads it (links hidden, ``mask_robot``),
        without planning: open-loop checks of a controller's policies."""
        if self._goal is None:
            raise ControllerError("call reset(goal_image) before readings")
        x = self._view(image, robot)
        with torch.no_grad():
            return {
                role: self.policy_act(role, x).double().cpu().numpy()
                for role, model in self.models.items()
                if isinstance(model, Policy)
            }

    # -------------------------------------------------------------- images
    def _view(self, image: np.ndarray, robot: Robot) -> Tensor:
        """The view ``image`` (uint8 ``(H, 2H, 3)``) as the policies read it, ``(1, 3, S, 2S)``:
        preprocessed, with ``mask_robot`` applied, and the robot's links of this view noted for
        :meth:`policy_act` where :attr:`hides_links`."""
        if self.hides_links:
            self._links = self._mask_tensor(robot.self_mask())
        return self._without_robot(self.preprocess(image), robot)

    def preprocess(self, image: np.ndarray | Tensor) -> Tensor:
        """uint8 ``(H, 2H, 3)`` -> float ``(1, 3, S, 2S)`` in [0, 1] at the models' size S."""
        x = torch.as_tensor(np.asarray(image))
        if x.dim() != 3 or x.shape[2] != 3 or x.shape[1] != 2 * x.shape[0] or x.dtype != torch.uint8:
            raise ControllerError(f"images must be (H, 2H, 3) uint8 dual-fisheye views, got {tuple(x.shape)} {x.dtype}")
        x = x.permute(2, 0, 1)[None].float().div_(255.0).to(self.device)
        H = x.shape[2]
        if H != self.size:
            x = F.interpolate(x, size=(self.size, 2 * self.size), mode="area" if H % self.size == 0 else "bilinear")
        return x

    def reset(self, goal_image: np.ndarray, goal_mask: np.ndarray | None = None, seed: int | None = None) -> None:
        """Start an episode toward ``goal_image`` ``(H, 2H, 3)`` uint8; ``goal_mask`` ``(H, 2H)``
        bool marks the pixels that show the robot in it (used with ``mask_robot``). The random
        generator (CEM's samples) restarts from ``seed`` (default: the config's)."""
        self._goal = self.preprocess(goal_image)
        self._goal_mask = None if goal_mask is None else self._mask_tensor(goal_mask)
        self.generator.manual_seed(self.config.seed if seed is None else seed)

    def _mask_tensor(self, mask: np.ndarray) -> Tensor:
        """A robot mask ``(h, 2h)`` at the models' size, on their device (a pixel hidden where any
        part of it shows the robot: :func:`exdof.models.masks.resize_mask`)."""
        return torch.from_numpy(resize_mask(np.asarray(mask, dtype=bool), self.size)).to(self.device)

    def _without_robot(self, x: Tensor, robot: Robot) -> Tensor:
        """With ``mask_robot``: where the robot shows in the view or in the goal, the view and the
        goal are given the goal's pixels, so the arm's own links (which move with its joints) carry
        no difference between the two."""
        if not self.config.mask_robot:
            return x
        union = self._mask_tensor(robot.self_mask())
        if self._goal_mask is not None:
            union = union | self._goal_mask
        return torch.where(union, self._goal, x)

    @property
    def goal(self) -> Tensor | None:
        """The goal view as the models see it, ``(1, 3, S, 2S)`` in [0, 1] (``None`` before
        :meth:`reset`)."""
        return self._goal

    def loss_mask(self, robot: Robot) -> Tensor:
        """The pixels J_i compares, ``(S, 2S)`` bool at the model's size: inside the image
        circles, minus the end-effector pixels of ``robot`` (its static self-view)."""
        if self._mask_key != id(robot):
            self._m = self.camera.circle_mask(self.device) & ~self._mask_tensor(robot.static_mask())
            self._mask_key = id(robot)
        return self._m

    def roi_loss_mask(self, robot: Robot) -> Tensor:
        """The pixels the refinement of ObjNet's proposal compares, ``(S, 2S)`` bool: ``objnet_roi``
        within :meth:`loss_mask` (all of it without an RoI)."""
        roi = self.config.objnet_roi
        return self.loss_mask(robot) if roi is None else self.loss_mask(robot) & roi_mask(self.camera, roi, self.device)

    def changed_mask(self, image: Tensor, robot: Robot, tau: float, grow: int = 2) -> Tensor:
        """``(S, 2S)`` bool: :meth:`roi_loss_mask` where the preprocessed view ``image`` ``(1, 3,
        S, 2S)`` differs from the goal by more than ``tau`` (mean over channels, images in [0,
        1]), grown by ``grow`` pixels (``ControllerConfig.objnet_changed``)."""
        diff = (image - self._goal).abs().mean(1, keepdim=True) > tau  # (1, 1, S, 2S)
        grown = F.max_pool2d(diff.float(), 2 * grow + 1, 1, grow)[0, 0] > 0
        return self.roi_loss_mask(robot) & grown

    def objnet_loss_mask(self, image: Tensor, robot: Robot) -> Tensor | None:
        """The pixels the refinement of ObjNet's proposal compares (``objnet_roi``,
        ``objnet_changed``); ``None``: the whole view's, as EnvNet's refinement."""
        c = self.config
        if c.objnet_changed is not None:
            return self.changed_mask(image, robot, c.objnet_changed)
        return None if c.objnet_roi is None else self.roi_loss_mask(robot)

    def predictor(self, image: Tensor):
        """``actions (M, N, 6) -> (M, N, 3, S, 2S)``: the VUNet's views after ``actions`` from the
        preprocessed ``image`` ``(1, 3, S, 2S)`` (a depth VUNet's inverse depth of it computed
        here, once, for every call)."""
        if self._depth:
            rho = self.vunet.inverse_depth(image)
            return lambda actions: self.vunet.render(image, rho, actions.to(self.device))
        return lambda actions: self.vunet(image.expand(actions.shape[0], -1, -1, -1), actions.to(self.device))

    def cost_fn(self, image: Tensor, robot: Robot, mask: Tensor | None = None, predict=None):
        """``actions (M, N, 6) -> J_i (M,)`` through the VUNet for the current image against the
        goal (the masked L1 plus the pooled terms of training), over ``mask`` ``(S, 2S)`` bool
        (default :meth:`loss_mask`); ``predict``: this step's :meth:`predictor`, where one view's
        predictions serve several costs."""
        j_i = GoalCost(self._goal, self.loss_mask(robot) if mask is None else mask, self.scales)
        predict = predict if predict is not None else self.predictor(image)
        return lambda actions: j_i(predict(actions))

    def refined(self, actions: Tensor, image: Tensor, robot: Robot, cost=None) -> tuple[Tensor, list[float]]:
        """``actions`` ``(N, 6)`` with the first refined through the VUNet (``refine_iters``),
        and ``[J before, J after]``; unchanged and ``[]`` when the refinement is off. ``cost``:
        this step's :meth:`cost_fn`, when the caller refines more than one proposal."""
        c = self.config
        if not c.refine_iters:
            return actions, []
        cost = cost if cost is not None else self.cost_fn(image, robot)
        first, j = refine(cost, actions[0], c.refine_iters, c.refine_lr, c.refine_radius)
        return torch.cat([first[None].to(actions.dtype), actions[1:]]), [float(v) for v in j]

    # -------------------------------------------------------------- the loop
    def propose(self, image: Tensor, robot: Robot) -> Proposal:
        """This step's :class:`Proposal` for the preprocessed image ``(1, 3, S, 2S)``."""
        raise NotImplementedError

    def act(self, image: np.ndarray, robot: Robot) -> Decision:
        """Decide one control step from the current view ``image`` (uint8 ``(H, 2H, 3)``); does
        not move the arm (execute ``decision.plan.trajectory``)."""
        if self._goal is None:
            raise ControllerError("call reset(goal_image) before act")
        t0 = time.perf_counter()
        x = self._view(image, robot)
        with torch.no_grad():  # not inference mode: the refinement takes gradients inside
            p = self.propose(x, robot)
        gain = np.repeat(np.asarray(self.config.gain, dtype=np.float64), 3)
        policy, seq = p.policy, p.actions.detach().double().cpu().numpy() * gain
        t1 = time.perf_counter()
        index, plan, attempts = receding_horizon(seq, self.planner(robot))
        switched = False
        if index is None and p.other is not None and self.config.other_before_stuck:
            other_policy, other = p.other
            other = other.detach().double().cpu().numpy() * gain
            index, plan, more = receding_horizon(other, self.planner(robot))
            attempts += more
            if index is not None:
                policy, seq, switched = other_policy, other, True
        t2 = time.perf_counter()
        return Decision(
            actions=seq,
            index=index,
            policy=policy,
            plan=plan,
            stuck=index is None,
            attempts=attempts,
            proposals=p.proposals,
            costs=p.costs,
            seconds={"policy": t1 - t0, "plan": t2 - t1, "total": t2 - t0},
            switched=switched,
        )

    def predict(self, image: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """VUNet's predicted views ``(N, H, 2H, 3)`` uint8 of ``actions`` from ``image``, if a
        VUNet run was given (for recordings); else ``None``."""
        vunet = self.models.get("vunet")
        if vunet is None:
            return None
        with torch.inference_mode():
            a = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=self.device)[None]
            pred = vunet(self.preprocess(image), a)[0]
        return (pred.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()


class PolicyController(NetworkController):
    """``envnet`` or ``il``: one policy's sequence."""

    def __init__(self, name: str, models, config, planner_options=None) -> None:
        super().__init__(models, config, planner_options)
        self.name = name

    def propose(self, image: Tensor, robot: Robot) -> Proposal:
        a = self.policy_act(self.name, image)
        refined, costs = self.refined(a, image, robot)
        return Proposal(self.name, refined, {self.name: a.double().cpu().numpy()}, costs)


class FullController(NetworkController):
    """``full``: EnvNet and ObjNet with the selector."""

    name = "full"

    def propose(self, image: Tensor, robot: Robot) -> Proposal:
        env = self.policy_act("envnet", image)
        obj = self.policy_act("objnet", image)
        proposals = {"envnet": env.double().cpu().numpy(), "objnet": obj.double().cpu().numpy()}
        # One inverse depth of the view serves both refinements (ObjNet's with its own pixels, if set).
        predict = self.predictor(image) if self.config.refine_iters else None
        cost = self.cost_fn(image, robot, predict=predict) if predict is not None else None
        env, costs = self.refined(env, image, robot, cost)  # the selector sees the refined first action
        who = select(env.double().cpu().numpy(), proposals["objnet"], self.config.eta_p, self.config.eta_r)
        if who == "objnet":
            if not self.config.refine_objnet:
                return Proposal(who, obj, proposals, [], other=("envnet", env))  # ObjNet's, unrefined
            if cost is not None and (mask := self.objnet_loss_mask(image, robot)) is not None:
                cost = self.cost_fn(image, robot, mask, predict)  # ObjNet's own J_i
            obj, costs = self.refined(obj, image, robot, cost)
            return Proposal(who, obj, proposals, costs, other=("envnet", env))
        return Proposal(who, env, proposals, costs, other=("objnet", obj))


class ROController(NetworkController):
    """``ro``: CEM through the frozen VUNet, cost J_i against the goal image."""

    name = "ro"

    def propose(self, image: Tensor, robot: Robot) -> Proposal:
        options = self.config.cem_options
        best, history = cem(self.cost_fn(image, robot), self.horizon, **options, generator=self.generator)
        refined, j = self.refined(best, image, robot)
        return Proposal("ro", refined, {"ro": best.double().numpy()}, history + j)


# ---------------------------------------------------------------------- construction
def _horizon(models: dict) -> int:
    hs = {k: m.config.horizon for k, m in models.items()}
    if len(set(hs.values())) != 1:
        raise ControllerError(f"the runs predict different horizons N: {hs}")
    return next(iter(hs.values()))


def camera_key(cam: DualFisheye) -> dict:
    """The camera model up to its size (:meth:`DualFisheye.to_dict` without ``size``): runs
    trained at different sizes of one camera may serve one controller."""
    key = cam.to_dict()
    del key["size"]
    return key


def controller_config(config: ControllerConfig | None = None, **overrides) -> ControllerConfig:
    """``config`` (default: the defaults) with ``overrides`` replacing its fields; an unknown
    field or an invalid value is a :class:`ControllerError`."""
    known = {f.name for f in fields(ControllerConfig)}
    bad = set(overrides) - known
    if bad:
        raise ControllerError(f"unknown controller settings {sorted(bad)}; known: {sorted(known)}")
    return ControllerConfig(**{**(config.__dict__ if config else {}), **overrides})


def make_controller(
    name: str,
    runs: dict[str, str | Path] | None = None,
    config: ControllerConfig | None = None,
    models: dict[str, torch.nn.Module] | None = None,
    planner: dict | None = None,
    **overrides,
) -> NetworkController:
    """The controller ``name`` (``envnet``, ``full``, ``il``, ``ro``) from trained runs.

    Args:
        runs: run folders by role: ``vunet``, ``envnet``, ``objnet``, ``il`` (``envnet`` needs
            ``envnet``, a ``vunet`` is optional (predictions in recordings); ``full`` needs
            ``envnet`` and ``objnet``; ``il`` needs ``il``; ``ro`` needs ``vunet``).
        config: :class:`ControllerConfig`; ``overrides`` replace its fields.
        models: already loaded models by role (instead of, or beside, ``runs``).
        planner: keyword arguments of :class:`~exdof.control.MotionPlanner`.
    """
    if name not in CONTROLLERS:
        raise ControllerError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")
    config = controller_config(config, **overrides)
    runs = {k: v for k, v in (runs or {}).items() if v is not None}
    have = dict(models or {})
    missing = [r for r in NEEDS[name] if r not in runs and r not in have]
    objnet_refinement = {  # the settings of the refinement of ObjNet's proposal, when not their defaults
        "objnet_roi is the RoI of": config.objnet_roi is not None,
        "objnet_changed selects the pixels of": config.objnet_changed is not None,
        "refine_objnet=False turns off": not config.refine_objnet,
    }
    for what, set_ in objnet_refinement.items():
        if set_ and (name != "full" or not config.refine_iters):
            raise ControllerError(
                f"{what} the refinement of ObjNet's proposal: it needs controller 'full' with "
                f"refine_iters > 0, got {name!r} with refine_iters={config.refine_iters}"
            )
    if missing:
        raise ControllerError(f"controller {name!r} needs runs for {missing} (given: {sorted({*runs, *have})})")
    unused = set(runs) - set(NEEDS[name]) - set(OPTIONAL[name])
    if unused:
        raise ControllerError(f"controller {name!r} does not use runs {sorted(unused)}")
    from exdof.models import load

    for role, run in runs.items():
        if role in have:
            continue
        model = load(run, expect="vunet" if role == "vunet" else "policy", device=config.device)
        if role != "vunet" and model.config.kind != role:
            raise ControllerError(f"{run} is a {model.config.kind} run, given as the {role} run")
        have[role] = model
    for m in have.values():
        m.eval().requires_grad_(False)
    sizes = {k: m.config.size for k, m in have.items()}
    if len(set(sizes.values())) != 1:
        raise ControllerError(f"the runs use different image sizes: {sizes}")
    cams = {k: camera_key(m.camera) for k, m in have.items()}
    if any(c != next(iter(cams.values())) for c in cams.values()):
        raise ControllerError(f"the runs were trained for different camera models: {cams}")
    order = [r for r in (*NEEDS[name], *OPTIONAL[name]) if r in have]
    have = {r: have[r] for r in order}
    if name in ("envnet", "il"):
        return PolicyController(name, have, config, planner)
    if name == "full":
        return FullController(have, config, planner)
    return ROController(have, config, planner)
