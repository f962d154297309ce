"""Controllers on constructed cases: the selector, the receding-horizon fallback, stuck
detection, CEM's falling cost, and the checks of make_controller."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from exdof.control import (
    Controller,
    ControllerConfig,
    ControllerError,
    MotionPlanner,
    NetworkController,
    PrivilegedController,
    Proposal,
    cem,
    make_controller,
    receding_horizon,
    refine,
    select,
)
from exdof.control.controllers import GoalCost
from exdof.geometry import DualFisheye, kinematics
from exdof.models import Policy, PolicyConfig, VUNetConfig, make_vunet
from exdof.models.io import save_checkpoint
from exdof.models.losses import masked_l1, pooled_l1

READY = np.array(kinematics.READY)
SIZE = 32
WIDTHS = (8, 8, 8, 8, 8)  # log2(32) entries: first conv and each block down to 2x2


def constant_policy(kind: str, actions: np.ndarray) -> Policy:
    """A real policy network whose output is ``actions`` ``(N, 6)`` for any input: zero weights
    into the output conv and its bias at atanh(a / scale)."""
    N = len(actions)
    pol = Policy(PolicyConfig(kind=kind, size=SIZE, horizon=N, widths=WIDTHS, max_translation=1.0, max_rotation=1.0))
    with torch.no_grad():
        pol.out.weight.zero_()
        pol.out.bias.copy_(torch.atanh(torch.as_tensor(actions, dtype=torch.float32).reshape(-1)))
    return pol.eval().requires_grad_(False)


def test_constant_policy_is_constant():
    a = np.random.default_rng(0).uniform(-0.3, 0.3, (8, 6))
    pol = constant_policy("envnet", a)
    x = torch.rand(2, 3, SIZE, 2 * SIZE)
    np.testing.assert_allclose(pol.act(x, x.flip(0)).numpy(), np.stack([a, a]), atol=1e-6)


# ---------------------------------------------------------------------- selector
@pytest.mark.parametrize(
    ("change", "who"),
    [
        (None, "objnet"),  # every element under both thresholds
        ((3, 0, 0.25), "envnet"),  # one position element over eta_p
        ((7, 5, -0.2), "envnet"),  # one rotation element over eta_r (negative)
        ((0, 2, 0.22), "envnet"),  # the thresholds are strict
        ((0, 3, 0.169), "objnet"),
    ],
)
def test_selector(change, who):
    env = np.full((8, 6), 0.01)
    if change is not None:
        i, j, v = change
        env[i, j] = v
    obj = np.full((8, 6), 0.5)
    assert select(env, obj, eta_p=0.22, eta_r=0.17) == who


def test_selector_thresholds_are_configurable():
    env = np.full((8, 6), 0.1)
    assert select(env, env, eta_p=0.05, eta_r=0.17) == "envnet"
    assert select(env, env, eta_p=0.2, eta_r=0.2) == "objnet"
    with pytest.raises(ControllerError):
        select(env[:, :5], env)


def test_full_controller_uses_objnet_only_when_envnet_is_small(arm, tmp_path):
    near = np.tile([0.02, 0.0, 0.0, 0.0, 0.0, 0.05], (8, 1))
    far = np.tile([0.02, 0.0, 0.0, 0.0, 0.0, 0.25], (8, 1))  # yaw over eta_r
    obj = np.tile([0.0, 0.03, 0.0, 0.0, 0.0, 0.0], (8, 1))
    arm.reset(READY)
    view = arm.image()
    for env, who in ((near, "objnet"), (far, "envnet")):
        ctrl = make_controller(
            "full", models={"envnet": constant_policy("envnet", env), "objnet": constant_policy("objnet", obj)}
        )
        ctrl.reset(view)
        d = ctrl.act(view, arm)
        assert d.policy == who and not d.stuck and d.index == 1
        np.testing.assert_allclose(d.actions, obj if who == "objnet" else env, atol=1e-6)
        np.testing.assert_allclose(d.proposals["envnet"], env, atol=1e-6)
        np.testing.assert_allclose(d.plan.target, arm.camera_pose_at(arm.joints) @ _pose(d.actions[0]), atol=1e-6)


def _pose(a) -> np.ndarray:
    from exdof.geometry import action_to_pose

    return action_to_pose(torch.as_tensor(a, dtype=torch.float64)).numpy()


# ---------------------------------------------------------------------- receding horizon, stuck
def test_receding_horizon_falls_back_in_order(arm):
    arm.reset(READY)
    planner = MotionPlanner(arm)
    seq = np.zeros((8, 6))
    seq[:, 0] = 2.0  # 2 m forward: out of reach
    seq[2] = [0.03, 0.0, 0.0, 0.0, 0.0, 0.0]  # step 3 is reachable
    seq[3] = [0.02, 0.0, 0.0, 0.0, 0.0, 0.0]  # so is step 4, but 3 comes first
    index, plan, attempts = receding_horizon(seq, planner)
    assert index == 3 and plan.ok
    assert attempts == [(1, "unreachable"), (2, "unreachable"), (3, "ok")]


def test_stuck_when_every_step_fails(arm):
    arm.reset(READY)
    seq = np.zeros((8, 6))
    seq[:, 0] = np.linspace(1.5, 2.5, 8)  # all beyond reach
    index, plan, attempts = receding_horizon(seq, MotionPlanner(arm))
    assert index is None and plan is None and [a[0] for a in attempts] == list(range(1, 9))
    # Through a controller: a policy that asks only for unreachable poses is stuck, and act
    # never moved the arm.
    far = np.zeros((8, 6))
    far[:, 2] = -0.99  # 1 m down, through the desk: in collision or unreachable at every step
    ctrl = make_controller("envnet", models={"envnet": constant_policy("envnet", far)})
    view = arm.image()
    ctrl.reset(view)
    q = arm.joints
    d = ctrl.act(view, arm)
    assert d.stuck and d.index is None and d.plan is None and len(d.attempts) == 8
    assert all(reason != "ok" for _, reason in d.attempts)
    np.testing.assert_array_equal(arm.joints, q)


def test_full_tries_the_other_policy_before_it_is_stuck(arm):
    """``other_before_stuck``: when no step of the selected sequence plans, the other policy's
    sequence is planned before the system is stuck (off: the paper's system, stuck)."""
    far = np.zeros((8, 6))
    far[:, 0] = np.linspace(0.9, 0.99, 8)  # ~1 m forward, beyond reach: EnvNet's sequence fails
    near = np.tile([0.0, 0.03, 0.0, 0.0, 0.0, 0.0], (8, 1))  # ObjNet's plans at step 1
    arm.reset(READY)
    view = arm.image()

    def decide(env: np.ndarray, obj: np.ndarray, **settings):
        models = {"envnet": constant_policy("envnet", env), "objnet": constant_policy("objnet", obj)}
        ctrl = make_controller("full", models=models, **settings)
        ctrl.reset(view)
        return ctrl.act(view, arm)

    d = decide(far, near)  # the paper's system
    assert d.policy == "envnet" and d.stuck and len(d.attempts) == 8 and not d.switched
    d = decide(far, near, other_before_stuck=True)
    assert d.policy == "objnet" and d.switched and not d.stuck and d.index == 1
    assert [r for _, r in d.attempts] == ["unreachable"] * 8 + ["ok"]
    np.testing.assert_allclose(d.actions, near, atol=1e-6)
    np.testing.assert_allclose(d.plan.target, arm.camera_pose_at(arm.joints) @ _pose(near[0]), atol=1e-6)
    # Both fail: stuck after 2N attempts. And the other way round (ObjNet selected, EnvNet's
    # sequence used).
    d = decide(far, far, other_before_stuck=True)
    assert d.stuck and len(d.attempts) == 16 and not d.switched
    small = np.tile([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], (8, 1))  # under the thresholds: ObjNet
    d = decide(small, far, other_before_stuck=True)
    assert d.policy == "envnet" and d.switched and d.index == 1
    np.testing.assert_allclose(d.actions, small, atol=1e-6)


def test_full_proposes_a_value_with_the_other_policy(arm):
    """``propose`` returns the step's :class:`Proposal` (the chosen policy, its sequence, both
    proposals and the one passed over); the controller keeps no per-step state of it."""
    near = np.tile([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], (8, 1))
    far = np.tile([0.02, 0.0, 0.0, 0.0, 0.0, 0.25], (8, 1))
    obj = np.tile([0.0, 0.03, 0.0, 0.0, 0.0, 0.0], (8, 1))
    arm.reset(READY)
    view = arm.image()
    for env, who, other in ((near, "objnet", "envnet"), (far, "envnet", "objnet")):
        models = {"envnet": constant_policy("envnet", env), "objnet": constant_policy("objnet", obj)}
        ctrl = make_controller("full", models=models)
        ctrl.reset(view)
        p = ctrl.propose(ctrl.preprocess(view), arm)
        assert isinstance(p, Proposal) and p.policy == who and p.costs == []
        np.testing.assert_allclose(p.actions.numpy(), obj if who == "objnet" else env, atol=1e-6)
        assert sorted(p.proposals) == ["envnet", "objnet"] and p.other[0] == other
        np.testing.assert_allclose(p.other[1].numpy(), env if other == "envnet" else obj, atol=1e-6)
        assert not hasattr(ctrl, "_other")
    single = make_controller("envnet", models={"envnet": constant_policy("envnet", near)})
    single.reset(view)
    p = single.propose(single.preprocess(view), arm)
    assert p.policy == "envnet" and p.other is None


def test_network_controllers_implement_the_loop_interface():
    ctrl = make_controller("envnet", models={"envnet": constant_policy("envnet", np.zeros((8, 6)))})
    assert isinstance(ctrl, Controller) and isinstance(ctrl, NetworkController)
    assert not isinstance(ctrl, PrivilegedController)  # sees images only: never given the target
    assert not ctrl.needs_goal_mask and ctrl.horizon == 8 and ctrl.camera.size == SIZE
    masked = make_controller("envnet", models=ctrl.models, mask_robot=True)
    assert masked.needs_goal_mask
    with pytest.raises(TypeError):
        Controller()  # the interface alone is abstract


# ---------------------------------------------------------------------- CEM
def test_goal_cost_equals_the_training_cost():
    cam = DualFisheye(SIZE)
    g = torch.rand(1, 3, SIZE, 2 * SIZE)
    pred = torch.rand(5, 8, 3, SIZE, 2 * SIZE) * cam.circle_mask()
    m = cam.circle_mask().clone()
    m[10:14, 3:9] = False
    G, M = g[:, None].expand_as(pred), m.expand(5, 8, SIZE, 2 * SIZE)
    scales = (2, 4, 8, 16)
    ref = (masked_l1(pred, G, M) + pooled_l1(pred, G, M, scales)).mean(1)
    torch.testing.assert_close(GoalCost(g, m, scales)(pred), ref, atol=1e-5, rtol=1e-5)  # compiled kernels
    ref64 = (masked_l1(pred.double(), G.double(), M) + pooled_l1(pred.double(), G.double(), M, scales)).mean(1)
    torch.testing.assert_close(GoalCost(g.double(), m, scales)(pred.double()), ref64)  # the torch form


def test_goal_cost_gradients_match_in_both_forms():
    cam = DualFisheye(SIZE)
    g, m = torch.rand(1, 3, SIZE, 2 * SIZE), cam.circle_mask()
    pred = (torch.rand(3, 8, 3, SIZE, 2 * SIZE) * m).requires_grad_(True)
    GoalCost(g, m, (2, 4))(pred).sum().backward()  # float32 on a CPU: the compiled kernels
    fast = pred.grad.clone()
    p64 = pred.detach().double().requires_grad_(True)
    GoalCost(g.double(), m, (2, 4))(p64).sum().backward()  # float64: the torch form
    torch.testing.assert_close(fast, p64.grad.float(), atol=1e-7, rtol=1e-4)
    assert fast.abs().sum() > 0


def test_cem_minimises_a_known_quadratic():
    target = torch.tensor([0.1, -0.05, 0.02, 0.0, 0.1, -0.2])

    def cost(a):
        return (a - target).pow(2).sum(-1).mean(-1)

    best, hist = cem(cost, 8, iterations=12, generator=torch.Generator().manual_seed(0))
    assert all(b <= a for a, b in itertools.pairwise(hist)) and hist[-1] < 0.3 * hist[0]
    assert float((best.mean(0) - target).abs().max()) < 0.08


def test_cem_cost_falls_on_a_goal_rendered_from_a_known_displacement(arm, tmp_path):
    """RO through a real (untrained) depth VUNet: the goal is the view after a known 0.2 rad
    yaw (a pure rotation, which the depth VUNet renders exactly whatever its depth). Over the
    CEM rounds the best J_i falls, and the best first action turns the right way."""
    torch.manual_seed(0)
    vunet = make_vunet(VUNetConfig(arch="depth", size=SIZE, horizon=8, widths=(8,) * 6)).eval()
    save_checkpoint(tmp_path / "vunet", vunet)
    ctrl = make_controller("ro", runs={"vunet": tmp_path / "vunet"}, seed=0, cem_std=(0.01, 0.06))
    arm.reset(READY)
    view = arm.image()
    yaw = 0.2
    Rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0, 0], [math.sin(yaw), math.cos(yaw), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    )
    goal = arm.world.render(arm.camera_pose @ Rz, arm.camera)
    ctrl.reset(goal)
    d = ctrl.act(view, arm)
    assert d.policy == "ro" and len(d.costs) == 6
    assert d.costs[-1] < 0.85 * d.costs[0], d.costs
    assert d.actions[:, 5].mean() > 0.05  # yaw toward the goal


# ---------------------------------------------------------------------- construction
def test_make_controller_checks_its_runs(tmp_path):
    env = Policy(PolicyConfig(kind="envnet", size=SIZE, horizon=8, widths=WIDTHS))
    obj = Policy(PolicyConfig(kind="objnet", size=SIZE, horizon=8, widths=WIDTHS))
    save_checkpoint(tmp_path / "env", env)
    save_checkpoint(tmp_path / "obj", obj)
    with pytest.raises(ControllerError, match="needs runs"):
        make_controller("full", runs={"envnet": tmp_path / "env"})
    with pytest.raises(ControllerError, match="objnet run, given as the envnet"):
        make_controller("envnet", runs={"envnet": tmp_path / "obj"})
    with pytest.raises(ControllerError, match="unknown controller"):
        make_controller("mpc", runs={})
    with pytest.raises(ControllerError, match="does not use"):
        make_controller("il", runs={"il": tmp_path / "env", "objnet": tmp_path / "obj"})
    with pytest.raises(ControllerError, match="unknown controller settings"):
        make_controller("envnet", runs={"envnet": tmp_path / "env"}, eta=0.1)
    with pytest.raises(ControllerError, match="K <= M"):
        make_controller("envnet", runs={"envnet": tmp_path / "env"}, cem_elites=30)
    short = Policy(PolicyConfig(kind="objnet", size=SIZE, horizon=4, widths=WIDTHS))
    save_checkpoint(tmp_path / "short", short)
    with pytest.raises(ControllerError, match="horizons"):
        make_controller("full", runs={"envnet": tmp_path / "env", "objnet": tmp_path / "short"})
    ctrl = make_controller("envnet", runs={"envnet": tmp_path / "env"})
    assert ctrl.camera.size == SIZE and ctrl.horizon == 8
    with pytest.raises(ControllerError, match="reset"):
        ctrl.act(np.zeros((SIZE, 2 * SIZE, 3), np.uint8), None)
    with pytest.raises(ControllerError, match="uint8"):
        ctrl.reset(np.zeros((SIZE, SIZE, 3), np.uint8))


def test_images_of_another_pixel_count_are_resized(arm):
    """A 64 px view of the same lens is area-averaged to the model's 32 px, as a 32 px render."""
    ctrl = make_controller("envnet", models={"envnet": constant_policy("envnet", np.zeros((8, 6)))})
    arm.reset(READY)
    big = arm.world.render(arm.camera_pose, DualFisheye(2 * SIZE))
    x = ctrl.preprocess(big)
    assert x.shape == (1, 3, SIZE, 2 * SIZE)
    ref = ctrl.preprocess(arm.image())
    inside = DualFisheye(SIZE).circle_mask()
    assert float((x - ref).abs()[..., inside].mean()) < 0.05


def test_mask_robot_gives_the_view_the_goals_pixels_where_the_arm_shows(arm):
    ctrl = make_controller("envnet", models={"envnet": constant_policy("envnet", np.zeros((8, 6)))}, mask_robot=True)
    arm.reset(READY)
    goal, goal_mask = arm.image(), arm.self_mask()
    arm.reset(READY + np.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.0]))
    view, view_mask = arm.image(), arm.self_mask()
    assert goal_mask.any() and view_mask.any()  # the arm's links show in the back lens
    ctrl.reset(goal, goal_mask)
    x = ctrl._without_robot(ctrl.preprocess(view), arm)
    union = torch.as_tensor(goal_mask | view_mask)
    g, v = ctrl.preprocess(goal), ctrl.preprocess(view)
    torch.testing.assert_close(x[..., union], g[..., union])
    torch.testing.assert_close(x[..., ~union], v[..., ~union])


def test_gain_scales_the_chosen_sequence(arm):
    a = np.tile([0.04, -0.02, 0.02, 0.05, 0.0, -0.1], (8, 1))
    ctrl = make_controller("envnet", models={"envnet": constant_policy("envnet", a)}, gain=(0.5, 2.0))
    arm.reset(READY)
    view = arm.image()
    ctrl.reset(view)
    d = ctrl.act(view, arm)
    np.testing.assert_allclose(d.actions, a * np.array([0.5] * 3 + [2.0] * 3), atol=1e-6)
    np.testing.assert_allclose(d.proposals["envnet"], a, atol=1e-6)  # proposals stay as proposed
    with pytest.raises(ControllerError, match="gain"):
        make_controller("envnet", models={"envnet": constant_policy("envnet", a)}, gain=(0.0, 1.0))


# ---------------------------------------------------------------------- refinement through the VUNet
def test_refine_minimises_a_known_quadratic_within_its_radius():
    start = torch.zeros(6)
    near = torch.tensor([0.05, -0.03, 0.02, 0.1, -0.05, 0.15])

    def cost_to(target):
        return lambda a: ((a.view(-1, 6) - target) ** 2).sum(-1)

    best, (before, after) = refine(cost_to(near), start, iterations=200, lr=0.01)
    assert after < 1e-4 * before
    torch.testing.assert_close(best, near, atol=2e-3, rtol=0)
    # A batch of starts is refined each on its own cost.
    targets = torch.stack([near, -near, torch.zeros(6)])
    best, costs = refine(lambda a: ((a.view(-1, 6) - targets) ** 2).sum(-1), torch.zeros(3, 6), 200)
    assert best.shape == (3, 6) and costs.shape == (3, 2)
    torch.testing.assert_close(best, targets, atol=2e-3, rtol=0)
    # A target beyond the trust region: each element stops at start +- radius.
    far = torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, -0.6])
    best, _ = refine(cost_to(far), start, iterations=300, lr=0.01, radius=(0.1, 0.2))
    torch.testing.assert_close(best, torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, -0.2]), atol=2e-3, rtol=0)
    # No iterations: the start itself, its cost twice.
    best, costs = refine(cost_to(near), start, iterations=0)
    assert torch.equal(best, start) and costs[0] == costs[1]


def test_refinement_turns_a_still_proposal_toward_a_rendered_goal(arm, tmp_path):
    """EnvNet proposes not to move; the goal is the view after a known 0.15 rad yaw (which the
    depth VUNet renders exactly whatever its depth). The refined first action turns by it, the
    rest of the sequence is the policy's, and J_i falls."""
    torch.manual_seed(0)
    vunet = make_vunet(VUNetConfig(arch="depth", size=SIZE, horizon=8, widths=(8,) * 6)).eval()
    save_checkpoint(tmp_path / "vunet", vunet)
    still = np.zeros((8, 6))
    save_checkpoint(tmp_path / "envnet", constant_policy("envnet", still))
    runs = {"envnet": tmp_path / "envnet", "vunet": tmp_path / "vunet"}
    ctrl = make_controller("envnet", runs=runs, refine_iters=60, refine_lr=0.01)
    arm.reset(READY)
    yaw = 0.15
    Rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0, 0], [math.sin(yaw), math.cos(yaw), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    )
    ctrl.reset(arm.world.render(arm.camera_pose @ Rz, arm.camera))
    d = ctrl.act(arm.image(), arm)
    assert d.costs[1] < 0.5 * d.costs[0], d.costs
    assert abs(d.actions[0, 5] - yaw) < 0.03, d.actions[0]
    assert np.abs(d.actions[0, 3:5]).max() < 0.03 and np.abs(d.actions[0, :3]).max() < 0.05
    np.testing.assert_allclose(d.actions[1:], still[1:], atol=1e-6)
    # The paper's system (no refinement) executes the proposal as it is.
    plain = make_controller("envnet", runs=runs)
    plain.reset(arm.world.render(arm.camera_pose @ Rz, arm.camera))
    np.testing.assert_allclose(plain.act(arm.image(), arm).actions, still, atol=1e-6)


def test_full_refines_envnet_before_the_selector_and_objnet_when_chosen(arm, tmp_path):
    """The goal is the current view. EnvNet's first action turns 0.25 rad (over eta_r), its
    other steps barely move: unrefined, the selector keeps EnvNet; refined, the first action
    comes back under eta_r, the selector hands over to ObjNet, and ObjNet's 0.12 rad turn is
    refined toward not moving too."""
    torch.manual_seed(0)
    vunet = make_vunet(VUNetConfig(arch="depth", size=SIZE, horizon=8, widths=(8,) * 6)).eval()
    save_checkpoint(tmp_path / "vunet", vunet)
    env = np.zeros((8, 6))
    env[0, 5] = 0.25
    obj = np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.12], (8, 1))
    save_checkpoint(tmp_path / "envnet", constant_policy("envnet", env))
    save_checkpoint(tmp_path / "objnet", constant_policy("objnet", obj))
    runs = {k: tmp_path / k for k in ("envnet", "objnet", "vunet")}
    arm.reset(READY)
    view = arm.image()
    plain = make_controller("full", runs=runs)
    plain.reset(view)
    assert plain.act(view, arm).policy == "envnet"
    ctrl = make_controller("full", runs=runs, refine_iters=60, refine_lr=0.01)
    ctrl.reset(view)
    d = ctrl.act(view, arm)
    assert d.policy == "objnet", d.actions[0]
    assert abs(d.actions[0, 5]) < 0.04 and d.costs[1] < d.costs[0]
    np.testing.assert_allclose(d.actions[1:], obj[1:], atol=1e-6)  # ObjNet's fallbacks as proposed
    np.testing.assert_allclose(d.proposals["envnet"], env, atol=1e-6)  # proposals stay raw


def test_objnet_refines_on_its_roi_with_objnet_roi(arm, tmp_path):
    """The goal is the current view except inside ObjNet's RoI, which shows the view after a
    0.12 rad yaw (a displaced object, as far as the RoI tells). EnvNet and ObjNet propose not
    to move, so the selector hands over; ObjNet's refinement with ``objnet_roi`` turns toward
    the RoI's yaw, and over the whole view (the default) it stays near still; with
    ``refine_objnet=False`` ObjNet's sequence is planned as it reads."""
    from exdof.data.samples import DEFAULT_ROI, roi_mask

    torch.manual_seed(0)
    vunet = make_vunet(VUNetConfig(arch="depth", size=SIZE, horizon=8, widths=(8,) * 6)).eval()
    save_checkpoint(tmp_path / "vunet", vunet)
    for role in ("envnet", "objnet"):
        save_checkpoint(tmp_path / role, constant_policy(role, np.zeros((8, 6))))
    runs = {k: tmp_path / k for k in ("envnet", "objnet", "vunet")}
    arm.reset(READY)
    view, yaw = arm.image(), 0.12
    Rz = np.eye(4)
    Rz[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    turned = arm.world.render(arm.camera_pose @ Rz, arm.camera)
    roi = roi_mask(DualFisheye(view.shape[0]), DEFAULT_ROI).numpy()
    goal = np.where(roi[..., None], turned, view)
    turns, costs = {}, {}
    cases = (
        ("whole", {}),
        ("roi", {"objnet_roi": DEFAULT_ROI}),
        ("changed", {"objnet_roi": DEFAULT_ROI, "objnet_changed": 0.05}),
        ("off", {"refine_objnet": False}),
    )
    for name, extra in cases:
        ctrl = make_controller("full", runs=runs, refine_iters=60, refine_lr=0.01, **extra)
        ctrl.reset(goal)
        d = ctrl.act(view, arm)
        assert d.policy == "objnet"
        turns[name], costs[name] = d.actions[0, 5], d.costs
    assert 0.5 * yaw < turns["roi"] < 1.5 * yaw, turns  # (0.078 measured: the RoI's edges pull back)
    assert abs(turns["whole"]) < 0.25 * turns["roi"], turns
    assert 0.5 * yaw < turns["changed"] < 1.5 * yaw, turns  # the RoI's pixels that the turn changed
    # refine_objnet=False: ObjNet's sequence as read (zero), no refinement's costs
    assert turns["off"] == 0.0 and costs["off"] == [] and len(costs["roi"]) == 2, (turns, costs)
    with pytest.raises(ControllerError, match="refine_objnet"):
        ControllerConfig(objnet_roi=DEFAULT_ROI, refine_objnet=False)
    with pytest.raises(ControllerError, match="refine_objnet"):
        make_controller("full", runs=runs, refine_objnet=False)  # no refinement to leave it out of
    with pytest.raises(ControllerError, match="objnet_roi"):
        ControllerConfig(objnet_roi=(0.5, 0.0, 0.2, 0.5))
    for bad in (0.0, 1.0, -0.1, "0.1", True):
        with pytest.raises(ControllerError, match="objnet_changed"):
            ControllerConfig(objnet_changed=bad)
    with pytest.raises(ControllerError, match="refine_objnet"):
        ControllerConfig(objnet_changed=0.1, refine_objnet=False)
    with pytest.raises(ControllerError, match="objnet_changed"):
        make_controller("full", runs=runs, objnet_changed=0.1)  # without the refinement it would do nothing
    for name, extra in (("full", {}), ("envnet", {"refine_iters": 10})):  # it would do nothing there
        with pytest.raises(ControllerError, match="objnet_roi"):
            make_controller(name, runs=runs if name == "full" else {"envnet": runs["envnet"], "vunet": runs["vunet"]},
                            objnet_roi=DEFAULT_ROI, **extra)  # fmt: skip


def test_the_changed_mask_is_the_rois_pixels_that_differ_from_the_goal_grown(arm, tmp_path):
    from exdof.data.samples import DEFAULT_ROI, roi_mask

    for role in ("envnet", "objnet"):
        save_checkpoint(tmp_path / role, constant_policy(role, np.zeros((8, 6))))
    ctrl = make_controller("full", runs={k: tmp_path / k for k in ("envnet", "objnet")}, objnet_roi=None)
    arm.reset(READY)
    view = arm.image()
    ctrl.reset(view)
    x = ctrl.preprocess(view)
    roi = roi_mask(ctrl.camera, DEFAULT_ROI) & ctrl.loss_mask(arm)
    assert not ctrl.changed_mask(x, arm, 0.1).any()  # the goal itself: nothing changed
    ys, xs = torch.nonzero(roi, as_tuple=True)
    r, c = int(ys.float().median()), int(xs.float().median())  # a pixel well inside the RoI
    changed = x.clone()
    changed[0, :, r, c] = 1.0 - changed[0, :, r, c]  # a strong change of one pixel
    ctrl.config = dataclasses.replace(ctrl.config, objnet_roi=DEFAULT_ROI)  # its RoI (no refinement here)
    m = ctrl.changed_mask(changed, arm, 0.1)
    want = torch.zeros_like(roi)
    want[r - 2 : r + 3, c - 2 : c + 3] = True  # grown by 2 px, within the RoI
    assert torch.equal(m, want & roi) and m.sum() == 25
    far = x.clone()
    far[0, :, 2, 2] = 1.0 - far[0, :, 2, 2]  # a change outside the RoI is not ObjNet's
    assert not ctrl.changed_mask(far, arm, 0.1).any()


def test_readings_are_each_policys_sequence_without_planning(arm, tmp_path):
    """``readings``: every policy's raw sequence for the view (no VUNet, no planner), and a
    clear error before ``reset``."""
    env, obj = np.full((8, 6), 0.01), np.tile([0.02, 0.0, 0.0, 0.0, 0.0, -0.05], (8, 1))
    save_checkpoint(tmp_path / "envnet", constant_policy("envnet", env))
    save_checkpoint(tmp_path / "objnet", constant_policy("objnet", obj))
    ctrl = make_controller("full", runs={k: tmp_path / k for k in ("envnet", "objnet")})
    arm.reset(READY)
    with pytest.raises(ControllerError, match="reset"):
        ctrl.readings(arm.image(), arm)
    ctrl.reset(arm.image())
    reads = ctrl.readings(arm.image(), arm)
    assert sorted(reads) == ["envnet", "objnet"]
    np.testing.assert_allclose(reads["envnet"], env, atol=1e-6)
    np.testing.assert_allclose(reads["objnet"], obj, atol=1e-6)


def test_refinement_settings_are_checked(tmp_path):
    save_checkpoint(tmp_path / "envnet", constant_policy("envnet", np.zeros((8, 6))))
    with pytest.raises(ControllerError, match="VUNet"):
        make_controller("envnet", runs={"envnet": tmp_path / "envnet"}, refine_iters=10)
    bad_settings = (
        {"refine_iters": -1},
        {"refine_iters": 2.5},
        {"refine_lr": 0.0},
        {"refine_radius": (0.1, 0.0)},
        {"refine_radius": (0.1,)},
        {"refine_radius": 0.1},
    )
    for bad in bad_settings:
        with pytest.raises(ControllerError):
            ControllerConfig(**bad)
    flow = make_vunet(VUNetConfig(arch="flow", size=SIZE, horizon=8, widths=(8,) * 6))
    save_checkpoint(tmp_path / "flow", flow)
    with pytest.raises(ControllerError, match="depth VUNet"):
        make_controller("envnet", runs={"envnet": tmp_path / "envnet", "vunet": tmp_path / "flow"}, refine_iters=10)


def test_a_policy_with_a_self_view_gets_the_arms_links_hidden_too(arm):
    """A policy trained with the self-view mask hides it itself; the controller adds the moving
    links of the view (robot.self_mask()) and of the goal (its mask at reset), and the episode
    loop asks for the goal's mask. Its actions equal the policy's own on those hidden inputs."""
    from exdof.control.episode import run_episode
    from exdof.models.masks import encode_mask

    torch.manual_seed(0)
    static = arm.static_mask()
    cfg = PolicyConfig(size=SIZE, widths=WIDTHS, self_mask=encode_mask(static), step_bound=(0.05, 0.1))
    policy = Policy(cfg).eval().requires_grad_(False)
    ctrl = make_controller("envnet", models={"envnet": policy})
    assert ctrl.needs_goal_mask and ctrl.hides_links
    arm.reset(READY)
    goal, goal_mask = arm.image(), arm.self_mask()
    arm.reset(READY + np.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.0]))
    view, view_mask = arm.image(), arm.self_mask()
    assert (view_mask & ~static).any()  # moving links beyond the static self-view show
    ctrl.reset(goal, goal_mask)
    d = ctrl.act(view, arm)
    hide, hide_goal = (torch.as_tensor(m)[None] for m in (view_mask, goal_mask))
    with torch.no_grad():
        want = policy.act(ctrl.preprocess(view), ctrl.preprocess(goal), hide=hide, hide_goal=hide_goal)[0]
        plain = policy.act(ctrl.preprocess(view), ctrl.preprocess(goal))[0]
    np.testing.assert_allclose(d.proposals["envnet"], want.double().numpy(), atol=1e-6)
    assert not np.allclose(d.proposals["envnet"], plain.double().numpy(), atol=1e-6)
    # hide_links off: the policy's own self-view only.
    off = make_controller("envnet", models={"envnet": policy}, hide_links=False)
    assert not off.needs_goal_mask
    off.reset(goal)
    np.testing.assert_allclose(off.act(view, arm).proposals["envnet"], plain.double().numpy(), atol=1e-6)
    # Through the episode loop: the goal's mask is taken at the goal.
    ep = run_episode(arm, ctrl, goal_joints=READY, start_joints=READY, steps=1)
    assert len(ep.records) == 2  # the start and one step


def test_derotate_at_run_time_uses_the_same_weights_with_more_looks(arm):
    """ControllerConfig.derotate runs the policies with that many de-rotated looks; their
    proposals are those of the policy built with it (hidden links rotated with the goal)."""
    from exdof.models.masks import encode_mask
    from exdof.models.policy import with_run_settings

    torch.manual_seed(0)
    cfg = PolicyConfig(size=SIZE, widths=WIDTHS, self_mask=encode_mask(arm.static_mask()), step_bound=(0.05, 0.1))
    policy = Policy(cfg).eval().requires_grad_(False)
    with torch.no_grad():
        policy.out.weight.mul_(300.0)  # outputs near the bounds: rotations of ~0.5 rad to take back
    arm.reset(READY)
    goal, goal_mask = arm.image(), arm.self_mask()
    arm.reset(READY + np.array([0.2, -0.1, 0.1, 0.3, 0.1, -0.2]))
    view = arm.image()
    proposals = {}
    for k in (None, 0, 2):
        ctrl = make_controller("envnet", models={"envnet": policy}, derotate=k)
        assert ctrl.models["envnet"].config.derotate == (k or 0)
        ctrl.reset(goal, goal_mask)
        proposals[k] = ctrl.act(view, arm).proposals["envnet"]
    np.testing.assert_allclose(proposals[None], proposals[0])
    twice = with_run_settings(policy, 2)
    assert twice.config.derotate == 2 and policy.config.derotate == 0 and with_run_settings(policy, 0) is policy
    ctrl = make_controller("envnet", models={"envnet": twice})
    ctrl.reset(goal, goal_mask)
    np.testing.assert_allclose(ctrl.act(view, arm).proposals["envnet"], proposals[2], atol=1e-6)
    assert not np.allclose(proposals[2][:, :3], proposals[0][:, :3], atol=1e-4)
    np.testing.assert_allclose(proposals[2][:, 3:], proposals[0][:, 3:], atol=1e-6)  # the first look's rotations
    for bad in (-1, 1.5, True):
        with pytest.raises(ControllerError, match="derotate"):
            ControllerConfig(derotate=bad)
    # rotation_from_looks: the same translations, the rotations corrected by the looks
    ctrl = make_controller("envnet", models={"envnet": policy}, derotate=2, rotation_from_looks=True)
    assert ctrl.models["envnet"].config.rotation_from_looks and not policy.config.rotation_from_looks
    ctrl.reset(goal, goal_mask)
    spread = ctrl.act(view, arm).proposals["envnet"]
    np.testing.assert_allclose(spread[:, :3], proposals[2][:, :3], atol=1e-6)
    assert not np.allclose(spread[:, 3:], proposals[2][:, 3:], atol=1e-4)
    with pytest.raises(ControllerError, match="rotation_from_looks"):
        ControllerConfig(rotation_from_looks="yes")
    # ensemble: the policy with turned copies, on the same weights, and its proposals
    ctrl = make_controller("envnet", models={"envnet": policy}, ensemble=3)
    turned = ctrl.models["envnet"]
    assert turned.config.ensemble == 3 and policy.config.ensemble == 0 and turned.config.derotate == 0
    ctrl.reset(goal, goal_mask)
    got = ctrl.act(view, arm).proposals["envnet"]
    ctrl = make_controller("envnet", models={"envnet": with_run_settings(policy, ensemble=3)})
    ctrl.reset(goal, goal_mask)
    np.testing.assert_allclose(ctrl.act(view, arm).proposals["envnet"], got, atol=1e-6)
    assert not np.allclose(got, proposals[0], atol=1e-4)
    for bad in (-1, 1.5, True):
        with pytest.raises(ControllerError, match="ensemble"):
            ControllerConfig(ensemble=bad)
    # The full system: EnvNet takes the ensemble, ObjNet (its RoI a place in the frame) none.
    objnet = Policy(dataclasses.replace(cfg, kind="objnet")).eval()
    full = make_controller("full", models={"envnet": policy, "objnet": objnet}, ensemble=3)
    assert full.models["envnet"].config.ensemble == 3 and full.models["objnet"] is objnet
