"""The motion planner on the simulated UR3e: property tests over random targets, reachable and
not; collision-free, limit-respecting trajectories checked densely; accuracy after execution."""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np
import pytest
import torch

from exdof.control import REASONS, MotionPlanner, Trajectory
from exdof.control.episode import pose_errors
from exdof.geometry import action_to_pose, kinematics
from exdof.geometry.kinematics import dh_forward

READY = np.array(kinematics.READY)

HALF_DEG = math.radians(0.5)


_PROBES: dict[int, tuple] = {}


def _environment_contacts(world, q: np.ndarray) -> int:
    """An independent check: contacts of the arm with the world in the world's own model (no
    clearance, no self-collision copy)."""
    m = world.model
    if id(world) not in _PROBES:
        names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
        _PROBES[id(world)] = (mujoco.MjData(m), [m.joint(f"ur3e_{n}").qposadr[0] for n in names])
    d, idx = _PROBES[id(world)]
    d.qpos[:] = world.data.qpos
    d.mocap_pos[:], d.mocap_quat[:] = world.data.mocap_pos, world.data.mocap_quat
    d.qpos[idx] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    return int(d.ncon)


def _check_trajectory(robot, traj: Trajectory, q0: np.ndarray) -> None:
    """Within the limits and collision-free everywhere: at every sample and, between samples,
    at <= 0.5 deg joint spacing."""
    q = traj.q
    np.testing.assert_allclose(q[0], q0, atol=1e-9)
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    assert ((q >= lo) & (q <= hi)).all()
    for a, b in itertools.pairwise(q):
        n = max(1, math.ceil(float(np.abs(b - a).max()) / HALF_DEG))
        for k in range(1, n + 1):
            x = a + (b - a) * (k / n)
            assert not robot.in_collision(x)
            assert _environment_contacts(robot.world, x) == 0
    assert (np.diff(traj.t) > 0).all()
    # The time parametrisation keeps the (scaled) speed limits.
    v = np.abs(np.diff(q, axis=0)) / np.diff(traj.t)[:, None]
    assert (v <= robot.velocity_limits * 1.05).all()


def test_kinematics_match_the_simulated_camera(arm):
    arm.reset(READY)
    np.testing.assert_allclose(arm.camera_pose, arm.camera_pose_at(READY), atol=1e-9)
    np.testing.assert_allclose(arm.forward_kinematics(READY), dh_forward(READY), atol=1e-12)
    for q in arm.inverse_kinematics(dh_forward(READY)):
        np.testing.assert_allclose(dh_forward(q), dh_forward(READY), atol=1e-9)


def test_planner_property_over_random_targets(arm):
    """>= 200 targets: 150 camera poses of random collision-free configurations near the start
    (reachable: IK + straight path or RRTConnect), 50 out of reach or inside the desk and walls.
    Every returned trajectory stays within the limits and collision-free everywhere; reachable
    targets succeed >= 95%; executed, the camera ends within 2 mm and 0.01 rad of the target;
    unreachable targets fail with a reason."""
    rng = np.random.default_rng(0)
    planner = MotionPlanner(arm, seed=1)
    reachable, ok, errors, executed = 0, 0, [], 0
    while reachable < 150:
        q_t = READY + rng.uniform(-0.8, 0.8, 6)
        if not arm.within_limits(q_t) or arm.in_collision(q_t):
            continue
        reachable += 1
        arm.reset(READY)
        plan = planner.plan_to_pose(arm.camera_pose_at(q_t))
        if not plan.ok:
            assert plan.reason in REASONS
            continue
        ok += 1
        _check_trajectory(arm, plan.trajectory, READY)
        if executed < 40:  # execution: 40 of them (simulated physics, ~0.05 s wall each)
            executed += 1
            arm.execute(plan.trajectory)
            errors.append(pose_errors(arm.camera_pose, plan.target))
    assert ok / reachable >= 0.95, f"{ok}/{reachable} reachable targets planned"
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.002 and errors[:, 1].max() < 0.01, errors.max(0)

    # 50 unreachable: 25 far out of reach, 25 with the camera inside the desk or below it.
    arm.reset(READY)
    here = arm.camera_pose
    reasons = []
    for k in range(50):
        T = here.copy()
        if k < 25:
            u = rng.normal(size=3)
            T[:3, 3] = arm.T_world_from_base[:3, 3] + (0.9 + rng.uniform(0, 1)) * u / np.linalg.norm(u)
        else:
            T[:3, 3] = arm.T_world_from_base[:3, 3] + np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.4, -0.2), -0.1])
        plan = planner.plan_to_pose(T)
        assert not plan.ok and plan.trajectory is None
        assert plan.reason in REASONS
        reasons.append(plan.reason)
    assert reasons[:25] == ["unreachable"] * 25
    assert set(reasons[25:]) <= {"collision", "unreachable", "joint limits"}


def test_rrtconnect_when_the_straight_path_collides(arm):
    """Start and goal configurations whose straight joint path collides: RRTConnect finds a path
    (shortcut), and the timed trajectory is collision-free everywhere. Each RRT plan is
    reproducible on its own: replanning the first problem after the second, and in a new
    planner, gives the same trajectory."""
    rng = np.random.default_rng(3)
    planner = MotionPlanner(arm, seed=2, timeout=2.0)
    found, problems = 0, []
    for _ in range(3000):
        q0, q1 = READY + rng.uniform(-1.5, 1.5, 6), READY + rng.uniform(-1.5, 1.5, 6)
        if arm.in_collision(q0) or arm.in_collision(q1) or planner.segment_free(q0, q1):
            continue
        plan = planner.plan_to_joints(q1, q0)
        if not plan.ok:
            assert plan.reason in REASONS
            continue
        assert plan.method == "rrtconnect"
        np.testing.assert_allclose(plan.trajectory.q[-1], q1, atol=1e-9)
        _check_trajectory(arm, plan.trajectory, q0)
        problems.append((q0, q1, plan.trajectory))
        found += 1
        if found == 2:
            break
    assert found == 2
    q0, q1, first = problems[0]
    for again in (planner.plan_to_joints(q1, q0), MotionPlanner(arm, seed=2, timeout=2.0).plan_to_joints(q1, q0)):
        assert again.method == "rrtconnect"
        np.testing.assert_array_equal(again.trajectory.q, first.q)
        np.testing.assert_array_equal(again.trajectory.t, first.t)
    other = MotionPlanner(arm, seed=3, timeout=2.0).plan_to_joints(q1, q0)
    assert other.trajectory.q.shape != first.q.shape or not np.array_equal(other.trajectory.q, first.q)


def test_relative_targets_are_in_the_camera_frame(arm):
    """plan(T_rel) targets camera_pose @ T_rel: 5 cm forward is along the camera's x axis."""
    arm.reset(READY)
    plan = MotionPlanner(arm).plan(action_to_pose(torch.tensor([0.05, 0, 0, 0, 0, 0.1], dtype=torch.float64)).numpy())
    assert plan.ok
    C = arm.camera_pose
    np.testing.assert_allclose(plan.target[:3, 3], C[:3, 3] + 0.05 * C[:3, 0], atol=1e-9)
    arm.execute(plan.trajectory)
    e_p, e_r = pose_errors(arm.camera_pose, plan.target)
    assert e_p < 0.002 and e_r < 0.01


def test_bad_input_is_refused(arm):
    planner = MotionPlanner(arm)
    with pytest.raises(ValueError, match="4x4"):
        planner.plan(np.eye(3))
    with pytest.raises(ValueError, match="speed"):
        MotionPlanner(arm, speed=2.0)
    arm.reset(READY)
    with pytest.raises(ValueError, match="starts"):
        arm.execute(Trajectory(np.array([0.0, 1.0]), np.stack([READY + 0.5, READY + 0.6])))
    with pytest.raises(ValueError, match="limits"):
        arm.reset(np.full(6, 7.0))


def test_very_short_moves_are_timed(arm):
    """Moves TOPP-RA cannot resolve (hundredths of a degree) get the closed-form cosine timing:
    the plan succeeds, ends exactly at the goal, and stays within the speed limits."""
    planner = MotionPlanner(arm)
    q0 = READY.copy()
    for dq in (1e-6, 1e-4, 1e-3):
        q1 = q0 + dq * np.array([1.0, -1.0, 0.5, 0.0, 1.0, -0.5])
        plan = planner.plan_to_joints(q1, q0)
        assert plan.ok, (dq, plan.reason)
        traj = plan.trajectory
        np.testing.assert_allclose(traj.q[-1], q1, atol=1e-12)
        np.testing.assert_allclose(traj.q[0], q0, atol=1e-12)
        if len(traj.t) > 1:
            v = np.abs(np.diff(traj.q, axis=0) / np.diff(traj.t)[:, None])
            assert (v <= planner.speed * np.asarray(arm.velocity_limits) * 1.01).all()


def test_ik_wraps_are_chosen_within_the_limits():
    """A joint whose nearest 2 pi equivalent is outside the limits takes the next one inside;
    the UR3e's +-2 pi joints have two or three candidates."""
    from exdof.control.planner import _wrap_within

    limits = np.array([[-2 * np.pi, 2 * np.pi]] * 6)
    ref = np.array([-6.0, 0.0, 0.0, 0.0, 0.0, 6.0])
    q = np.array([0.5, 0.1, -0.1, 3.0, -3.0, -0.5])
    out = _wrap_within(q, ref, limits)
    # Joint 0: nearest to -6.0 is 0.5 - 2 pi = -5.78 (inside); joint 5: 6 - ... 5.78 (inside).
    np.testing.assert_allclose(out, [0.5 - 2 * np.pi, 0.1, -0.1, 3.0, -3.0, -0.5 + 2 * np.pi])
    ref = np.array([-6.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    q = np.array([-0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # nearest: -0.3 - 2 pi = -6.58, outside: take -0.3
    np.testing.assert_allclose(_wrap_within(q, ref, limits)[0], -0.3)
    tight = limits.copy()
    tight[0] = (-0.1, 0.1)
    assert _wrap_within(q + 3.0, ref, tight) is None  # no equivalent of 2.7 rad within +-0.1


@pytest.mark.parametrize("name", ["ur3e", "ur5e", "ur10e", "ur16e"])
def test_ur_models_match_ur_analytic_ik(name):
    """Each DH table against ur_analytic_ik's own forward kinematics, and IK round trips."""
    import ur_analytic_ik

    from exdof.geometry.kinematics import ur_model

    model = ur_model(name)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-3.0, 3.0, (20, 6)):
        ref = np.asarray(getattr(ur_analytic_ik, name).forward_kinematics(*q))
        assert np.abs(model.forward(q) - ref).max() < 1e-12
        sols = model.inverse(model.forward(q))
        assert len(sols) and min(np.abs(model.forward(s) - model.forward(q)).max() for s in sols) < 1e-9
    q = rng.uniform(-3, 3, (4, 6))
    F = model.frames(q)
    assert F.shape == (4, 7, 4, 4) and np.allclose(F[:, -1], model.forward(q))
    assert np.allclose(model.link_points(q)[:, -1], F[:, -1, :3, 3])
