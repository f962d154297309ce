"""The generated UR3e: kinematics against ur_analytic_ik and the DH table, the camera mount,
and position control in MuJoCo."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import ur_analytic_ik

from exdof.sim import make_world
from exdof.sim.ur3e import HOME, JOINT_LIMITS, JOINT_NAMES, T_FLANGE_FROM_CAMERA, dh_forward


@pytest.fixture(scope="module")
def arm():
    return make_world("arm/1")


def _base(world) -> np.ndarray:
    """The mount from the layout, independently of World.arm_base_pose."""
    x, y, z, yaw = world.layout.arm_base
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1.0]])


def test_dh_forward_matches_ur_analytic_ik():
    q = np.random.default_rng(0).uniform(-2 * math.pi, 2 * math.pi, (200, 6))
    ref = np.stack([ur_analytic_ik.ur3e.forward_kinematics(*qi) for qi in q])
    np.testing.assert_allclose(dh_forward(q), ref, atol=1e-12)
    # The DH table by hand at q = 0: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    np.testing.assert_allclose(dh_forward(np.zeros(6))[:3, 3], [-0.45675, -0.22315, 0.0665], atol=1e-12)


def test_mujoco_flange_and_camera_follow_the_joints(arm):
    base = _base(arm)
    np.testing.assert_allclose(arm.arm_base_pose(), base)
    for q in np.random.default_rng(1).uniform(-3.0, 3.0, (20, 6)):
        arm.set_arm_joints(q)
        flange = arm.data.body("ur3e_flange")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = flange.xmat.reshape(3, 3), flange.xpos
        np.testing.assert_allclose(T, base @ dh_forward(q), atol=1e-6)  # within 1e-6 m (and rad)
        np.testing.assert_allclose(arm.arm_camera_pose(), base @ dh_forward(q) @ T_FLANGE_FROM_CAMERA, atol=1e-6)
    arm.set_arm_joints(HOME)


def test_camera_looks_along_the_tool_axis_and_home_is_above_the_desk(arm):
    arm.set_arm_joints(HOME)
    T = arm.arm_camera_pose()
    flange = arm.data.body("ur3e_flange")
    np.testing.assert_allclose(T[:3, 0], flange.xmat.reshape(3, 3)[:, 2], atol=1e-9)  # x_cam = tool z
    _, h = arm.layout.desk
    assert T[2, 3] > h + 0.3  # above the desk
    assert abs(T[2, 0]) < 0.05 and T[1, 0] > 0.95  # looking horizontally into the room (+y)
    np.testing.assert_allclose(arm.default_camera_position, T[:3, 3])


def test_joint_limits_and_position_control(arm):
    m = arm.model
    for name, (lo, hi) in zip(JOINT_NAMES, JOINT_LIMITS, strict=True):
        np.testing.assert_allclose(m.joint(f"ur3e_{name}").range, [lo, hi])
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    target = np.array(HOME) + np.array([0.3, 0.2, -0.25, 0.2, -0.3, 0.4])  # clear of the desk and wall
    d.ctrl[:6] = target
    for _ in range(int(2.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    q = np.array([d.joint(f"ur3e_{n}").qpos[0] for n in JOINT_NAMES])
    np.testing.assert_allclose(q, target, atol=0.02)
    assert d.ncon == 0  # nothing touched on the way


def test_worlds_without_arm_say_so():
    w = make_world("wheeled/0")
    with pytest.raises(ValueError, match="no arm"):
        w.arm_camera_pose()
