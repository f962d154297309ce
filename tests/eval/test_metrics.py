"""The trial metrics: the composed-error rule on constructed error sequences and on a
constructed closed-loop trajectory (a scripted controller that passes the target and leaves)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from exdof.control import MotionPlanner
from exdof.control.controllers import Decision
from exdof.control.episode import best_step, composed_error, pose_errors, run_episode
from exdof.eval.methods import BuiltinController
from exdof.geometry import action_to_pose, axis_angle_to_matrix, kinematics

READY = np.array(kinematics.READY)


def test_rotation_error_is_the_angle_of_the_relative_rotation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi - 1e-3)
        a, b = np.eye(4), np.eye(4)
        R0 = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=3))).numpy()
        a[:3, :3] = R0
        b[:3, :3] = R0 @ axis_angle_to_matrix(torch.as_tensor(axis * angle)).numpy()
        t = rng.normal(size=3)
        a[:3, 3], b[:3, 3] = t, t + 0.1 * axis
        e_p, e_r = pose_errors(a, b)
        assert e_p == pytest.approx(0.1) and e_r == pytest.approx(angle, abs=1e-6)


def test_best_step_takes_the_smallest_composed_error():
    e_p = np.array([0.20, 0.06, 0.04, 0.05, 0.30])
    e_r = np.array([0.50, 0.00, 0.30, 0.05, 0.00])
    # composed: 0.25, 0.06, 0.07, 0.055, 0.30 -> step 3, though step 2 has the smaller e_p
    assert best_step(e_p, e_r) == 3
    np.testing.assert_allclose(composed_error(e_p, e_r), [0.25, 0.06, 0.07, 0.055, 0.30])
    assert best_step(e_p, e_r, weight=0.0) == 2  # position alone
    assert best_step(np.array([0.1, 0.1]), np.array([0.0, 0.0])) == 0  # ties: the earliest
    with pytest.raises(ValueError, match="non-empty"):
        best_step(np.array([]), np.array([]))


@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 3.1)), min_size=1, max_size=40))
def test_best_step_is_a_minimum(pairs):
    e_p, e_r = np.array(pairs).T
    k = best_step(e_p, e_r)
    c = e_p + 0.1 * e_r
    assert c[k] == c.min() and (c[:k] > c[k]).all()


class _Scripted(BuiltinController):
    """Moves the camera by the given relative poses, one per step (then holds)."""

    name = "scripted"

    def __init__(self, moves):
        super().__init__(horizon=1)
        self.moves, self.k = moves, 0

    def act(self, image, robot):
        T_rel = self.moves[self.k] if self.k < len(self.moves) else np.eye(4)
        self.k += 1
        plan = self.planner(robot).plan(T_rel)
        assert plan.ok, plan.reason
        return Decision(actions=np.zeros((1, 6)), index=1, policy="scripted", plan=plan, stuck=False)


def _rel(x, y, z, r=0.0, p=0.0, yaw=0.0):
    return action_to_pose(torch.tensor([x, y, z, r, p, yaw], dtype=torch.float64)).numpy()


def test_the_trial_error_is_where_the_trajectory_passed_closest(arm):
    """A constructed trajectory: start 12 cm behind the goal, step to 1 cm short of it with a
    0.2 rad twist, then onto it exactly, then 8 cm away. The trial's error is the on-goal step's
    (composed minimum), not the final one; every recorded error matches the true poses."""
    G = arm.camera_pose_at(READY)
    start = G @ _rel(-0.12, 0.0, 0.0)
    q0 = MotionPlanner(arm).ik_goals(start, READY)[0][0]
    moves = [_rel(0.11, 0.0, 0.0, yaw=0.2), _rel(0.0, 0.0, 0.0, yaw=-0.2) @ _rel(0.01, 0, 0), _rel(0.0, 0.08, 0.0)]
    moves[1] = np.linalg.inv(G @ _rel(-0.12, 0, 0) @ moves[0]) @ G  # exactly onto the goal
    ep = run_episode(arm, _Scripted(moves), READY, q0, steps=4)
    e = np.array([[r["e_p"], r["e_r"]] for r in ep.records])
    for r in ep.records:
        np.testing.assert_allclose(pose_errors(np.array(r["camera_pose"]), G), [r["e_p"], r["e_r"]])
    assert e[0, 0] == pytest.approx(0.12, abs=1e-3)
    assert e[1, 0] == pytest.approx(0.01, abs=2e-3) and e[1, 1] == pytest.approx(0.2, abs=5e-3)
    assert e[2, 0] < 2e-3 and e[3, 0] == pytest.approx(0.08, abs=2e-3)
    s = ep.summary
    assert s["best_step"] == 2 and s["best_e_p"] == e[2, 0] and s["final_e_p"] == e[-1, 0]


def test_the_bounds_implement_the_interface_without_a_network_base(arm):
    """``oracle`` and ``still`` are loop controllers with no network base and no controller
    config; only the oracle is privileged, and the loop gives the target to it alone."""
    from exdof.control import Controller, ControllerError, NetworkController, PrivilegedController
    from exdof.eval.methods import MethodSpec, OracleController, StillController

    oracle, still = MethodSpec("oracle").build(horizon=4), MethodSpec("still").build(horizon=4)
    assert isinstance(oracle, OracleController) and isinstance(still, StillController)
    for c in (oracle, still):
        assert isinstance(c, Controller) and not isinstance(c, NetworkController)
        assert not hasattr(c, "config") and c.camera is None and not c.needs_goal_mask and c.horizon == 4
    assert isinstance(oracle, PrivilegedController) and not isinstance(still, PrivilegedController)
    G = arm.camera_pose_at(READY)
    q0 = MotionPlanner(arm).ik_goals(G @ _rel(-0.05, 0.0, 0.0), READY)[0][0]
    arm.reset(q0)
    with pytest.raises(ControllerError, match="set_target"):
        oracle.act(arm.image(), arm)  # no target yet
    ep = run_episode(arm, oracle, READY, q0, steps=2)  # the loop gives it the target
    assert ep.summary["final_e_p"] < 2e-3 and ep.records[0]["policy"] == "oracle"
    ep = run_episode(arm, still, READY, q0, steps=2)
    assert ep.summary["final_e_p"] == pytest.approx(0.05, abs=1e-3)


def test_success_is_judged_in_one_place():
    """A trial succeeds by its best step's e_p (the runner); ``final_success`` reads the last
    step's (the demo's verdict); both under SUCCESS_E_P, strictly."""
    from exdof.eval.metrics import SUCCESS_E_P, final_success, is_success, trial_success

    assert is_success(SUCCESS_E_P - 1e-9) and not is_success(SUCCESS_E_P)
    passed_and_left = {"best_e_p": 0.01, "final_e_p": 0.20}
    assert trial_success(passed_and_left) and not final_success(passed_and_left)
