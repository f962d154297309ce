"""Arm data collection: reaches its targets, within the speed limits, never into the world."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from exdof.sim import make_world
from exdof.sim.arm_explorer import _collides, collect_arm
from exdof.sim.ur3e import HOME, JOINT_NAMES, JOINT_VELOCITY_LIMITS, T_FLANGE_FROM_CAMERA, dh_forward


@pytest.fixture(scope="module")
def run_and_world():
    world = make_world("arm/2")
    return collect_arm(world, 450, seed=3), world


def test_reaches_at_least_95_percent_of_reachable_targets(run_and_world):
    run, _ = run_and_world
    assert run.targets_reachable >= 50
    assert run.targets_reached >= 0.95 * run.targets_reachable
    assert run.targets_tried > run.targets_reachable  # some samples are unreachable or blocked


def test_recorded_camera_poses_follow_the_joints_and_speed_limits(run_and_world):
    run, world = run_and_world
    expected = world.arm_base_pose() @ dh_forward(run.joints) @ T_FLANGE_FROM_CAMERA
    np.testing.assert_allclose(run.camera, expected, atol=1e-6)
    dq = np.abs(np.diff(run.joints, axis=0)) * 3.0  # rad/s between frames at 3 Hz
    assert (dq <= np.array(JOINT_VELOCITY_LIMITS) + 1e-6).all()


def test_collision_check_sees_the_desk(run_and_world):
    _, world = run_and_world
    m = world.model
    d = mujoco.MjData(m)
    idx = np.array([m.joint(f"ur3e_{n}").qposadr[0] for n in JOINT_NAMES])
    assert not _collides(world, d, np.array(HOME), idx)
    down = np.array(HOME)
    down[1] = 0.6  # the upper arm pitched down through the desk top
    assert _collides(world, d, down, idx)
