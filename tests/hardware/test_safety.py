"""The real arm's safety limits: the segment distance against brute force, the configuration
checks, and the property that no trajectory breaking a limit, the box, a plane or a cap ever
reaches the (fake) arm, while a safe one does."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exdof.control.robot import Trajectory
from exdof.errors import ConfigError, SafetyViolation
from exdof.geometry import DualFisheye
from exdof.geometry.kinematics import HOME, READY, T_FLANGE_FROM_CAMERA, UR3E
from exdof.hardware.cameras import Camera
from exdof.hardware.rtde import FakeUR
from exdof.hardware.safety import Plane, SafetyLimits, segment_distances
from exdof.hardware.ur import URArm

Q0 = np.array(READY)
#: 5 kinds x 200 = 1,000 unsafe trajectories (the issue asks >= 1,000), none of which may reach the arm.
CASES = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _arm(safety: SafetyLimits | None = None, q=Q0) -> tuple[URArm, FakeUR]:
    fake = FakeUR(q=np.asarray(q, dtype=np.float64))
    cam = Camera("sim", lambda: np.zeros((8, 16, 3), np.uint8), DualFisheye(8))
    return URArm(fake.receive, fake.control, cam, safety=safety), fake


def _line(q0: np.ndarray, q1: np.ndarray, duration: float, n: int = 50) -> Trajectory:
    """A cosine-profiled joint move (at rest at both ends)."""
    t = np.linspace(0.0, duration, n)
    s = (1 - np.cos(math.pi * t / duration)) / 2
    return Trajectory(t, q0 + (q1 - q0) * s[:, None])


def _refused(arm: URArm, fake: FakeUR, traj: Trajectory) -> str:
    with pytest.raises(SafetyViolation) as info:
        arm.execute(traj)
    assert fake.commands == [], "a command of an unsafe trajectory reached the arm"
    return info.value.reason


# ---------------------------------------------------------------------- geometry
@given(st.lists(st.floats(-1, 1), min_size=12, max_size=12), st.booleans(), st.booleans())
@settings(max_examples=300, deadline=None)
def test_segment_distance_matches_brute_force(xs, point_a, point_b):
    P = np.array(xs).reshape(4, 3)
    if point_a:
        P[1] = P[0]
    if point_b:
        P[3] = P[2]
    d = float(segment_distances(*P))
    n = 201
    s = np.linspace(0, 1, n)[:, None]
    A, B = P[0] + (P[1] - P[0]) * s, P[2] + (P[3] - P[2]) * s
    brute = float(np.linalg.norm(A[:, None] - B[None], axis=-1).min())
    half_steps = (np.linalg.norm(P[1] - P[0]) + np.linalg.norm(P[3] - P[2])) / (2 * (n - 1))
    assert d <= brute + 1e-6  # the exact minimum is never above a sampled one (segments under 1 um are points)
    assert d >= brute - half_steps - 1e-9  # and within the samples' spacing of it


def test_home_and_ready_are_safe_and_the_checks_find_each_kind():
    safe = SafetyLimits()
    assert safe.configuration_reasons(np.array([HOME, READY]), T_FLANGE_FROM_CAMERA) == []
    # The tool under the desk: joint 2 (shoulder lift) down.
    down = np.array(READY) + np.array([0, 0.9, 0, 0, 0, 0])
    assert safe.configuration_reason(down, T_FLANGE_FROM_CAMERA) in ("keep-out", "workspace")
    small = SafetyLimits(workspace=((-0.3, -0.3, 0.0), (0.3, 0.3, 0.6)))
    assert small.configuration_reason(np.array([0, -1.57, 0, -1.57, 0, 0]), T_FLANGE_FROM_CAMERA) == "workspace"
    folded = np.array([0.0, -1.2, 3.1, -1.5, -1.57, 0.0])  # the elbow folded flat: the wrist on the upper arm
    assert safe.configuration_reason(folded, T_FLANGE_FROM_CAMERA) == "self-collision"
    wall = SafetyLimits(planes=(Plane((0, 0, 1), 0.0, "desk"), Plane((1, 0, 0), -0.2, "wall")))
    assert wall.configuration_reason(np.array(READY), T_FLANGE_FROM_CAMERA) == "keep-out"


def test_limits_may_only_tighten():
    with pytest.raises(ConfigError, match="tighter"):
        SafetyLimits(joint_limits=[(-7.0, 7.0)] * 6)
    with pytest.raises(ConfigError, match="maxima"):
        SafetyLimits(joint_speed=(4.0,) * 6)
    with pytest.raises(ConfigError):
        Plane((0, 0, 0), 0.0)


# ---------------------------------------------------------------------- nothing unsafe is sent
@given(joint=st.integers(0, 5), over=st.floats(0.01, 0.5))
@CASES
def test_joint_limits_refused(joint, over):
    lim = [(q - 0.3, q + 0.3) for q in Q0]
    arm, fake = _arm(SafetyLimits(joint_limits=lim))
    q1 = Q0.copy()
    q1[joint] += 0.3 + over
    assert _refused(arm, fake, _line(Q0, q1, duration=2.5)) == "joint limits"  # under every cap


@given(dq=st.lists(st.floats(-0.4, 0.4), min_size=6, max_size=6), factor=st.floats(1.2, 20.0))
@CASES
def test_speed_caps_refused(dq, factor):
    dq = np.array(dq)
    if np.abs(dq).max() < 0.05:
        dq[0] = 0.1
    # A cosine move's peak speed is pi |dq| / 2T: T makes it `factor` times the 1 rad/s cap.
    T = math.pi * float(np.abs(dq).max()) / (2 * factor)
    arm, fake = _arm()
    reason = _refused(arm, fake, _line(Q0, Q0 + dq, duration=T, n=200))
    assert reason in ("joint speed", "joint acceleration", "tool speed")  # the first sent step is a speed


@given(dq=st.floats(0.02, 0.2), joint=st.integers(0, 5))
@CASES
def test_acceleration_caps_refused(dq, joint):
    # Two samples: a jump to a speed under the cap, from rest, in one sample.
    q1 = Q0.copy()
    q1[joint] += dq
    T = dq / 0.9  # 0.9 rad/s, under the 1 rad/s cap; the start from rest needs 1.8 / T rad/s^2
    arm, fake = _arm(SafetyLimits(tool_speed=1.5))
    assert _refused(arm, fake, Trajectory(np.array([0.0, T]), np.stack([Q0, q1]))) == "joint acceleration"


@given(dq=st.floats(0.3, 3.0), T=st.floats(0.5, 3.0), joint=st.integers(0, 5))
@settings(max_examples=50, deadline=None)
def test_a_coarse_trajectory_cannot_hide_its_acceleration(dq, T, joint):
    """Two samples far apart: each knot's estimate is small, but the streamed commands (linear
    interpolation) jump from rest to dq / T within one servo period."""
    q1 = Q0.copy()
    step = min(dq, 0.95 * T)  # under the 1 rad/s cap throughout
    q1[joint] += step if Q0[joint] + step < UR3E.joint_limits[joint][1] else -step
    arm, fake = _arm(SafetyLimits(tool_speed=1.5))
    assert _refused(arm, fake, Trajectory(np.array([0.0, T]), np.stack([Q0, q1]))) == "joint acceleration"


def test_the_base_column_and_the_link_offsets_are_in_the_model():
    safe = SafetyLimits()
    # The tool beside the base column: its axis 0.111 m from the column's, radii 0.06 + 0.06.
    q = np.array([-5.544, 5.515, 2.254, 1.116, -4.85, -2.161])
    assert safe.configuration_reason(q, T_FLANGE_FROM_CAMERA) == "self-collision"
    # The upper arm runs 0.12 m off the DH line (UR3e's shoulder offset): a side wall 0.1 m from
    # the base's axis on that side is crossed by the upper arm though the DH line is clear of it.
    a = safe.capsules(np.array([READY]), T_FLANGE_FROM_CAMERA)[0]
    assert abs(a[0, 2, 1] - (-0.1198)) < 1e-3 and abs(a[0, 4, 1] - (-0.0273)) < 1e-3
    wall = SafetyLimits(planes=(Plane((0, 0, 1), 0.0, "desk"), Plane((0, 1, 0), -0.15, "side")))
    assert wall.configuration_reason(np.array(READY), T_FLANGE_FROM_CAMERA) == "keep-out"
    assert safe.configuration_reason(np.full(6, np.nan), T_FLANGE_FROM_CAMERA) == "not finite"


@given(dq=st.lists(st.floats(-1.2, 1.2), min_size=6, max_size=6))
@CASES
def test_box_and_planes_refused(dq):
    safety = SafetyLimits(
        workspace=((-0.5, -0.5, -0.05), (0.2, 0.5, 0.7)),
        planes=(Plane((0, 0, 1), 0.0, "desk"), Plane((0, -1, 0), -0.25, "side")),
        joint_speed=(3.0, 3.0, 3.0, 3.0, 3.0, 3.0),
        joint_acceleration=(100.0,) * 6,
        tool_speed=1.5,
    )
    q1 = Q0 + np.array(dq)
    reasons = safety.configuration_reasons(np.array([q1]), T_FLANGE_FROM_CAMERA)
    if not reasons or reasons[0][1] not in ("workspace", "keep-out"):
        q1 = Q0 + np.array([0, 0.9, 0, 0, 0, 0])  # the tool into the desk
    arm, fake = _arm(safety)
    # slow enough that no speed cap comes first (the camera under 1.5 m/s)
    assert _refused(arm, fake, _line(Q0, q1, duration=4.0, n=200)) in ("workspace", "keep-out", "self-collision")


@given(dq=st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6))
@CASES
def test_start_elsewhere_refused(dq):
    arm, fake = _arm()
    # at least 0.05 rad off on the first joint, whatever the rest: beyond the 0.01 rad tolerance
    off = np.array(dq)
    off[0] = np.copysign(0.05 + abs(off[0]), off[0])
    q_start = Q0 + off
    assert _refused(arm, fake, _line(q_start, q_start + 0.01, duration=5.0)) == "start"


def test_a_safe_trajectory_reaches_the_arm_within_every_cap():
    arm, fake = _arm()
    q1 = Q0 + np.array([0.2, -0.1, 0.1, 0.2, -0.2, 0.3])
    ex = arm.execute(_line(Q0, q1, duration=3.0, n=300))
    q = np.array([c for _, c in fake.commands])
    assert len(q) >= 3.0 * 500 and np.abs(q[-1] - q1).max() < 1e-9
    assert np.abs(np.diff(q, axis=0)).max() * 500 <= 1.0 * 1.02
    assert np.abs(ex.joints - q1).max() < 1e-6
    assert "servoStop" in fake.stops
    # The caps are the planner's limits: what it plans passes.
    assert np.allclose(arm.velocity_limits, 1.0) and np.allclose(arm.acceleration_limits, 1.4)
    assert arm.model is UR3E
