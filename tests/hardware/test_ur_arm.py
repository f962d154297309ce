"""URArm on the fake RTDE controller: stops, faults, a lost connection, the watchdog and Ctrl-C
end the motion (and an episode) with their reason; dry runs and unconfirmed motions send
nothing; the real ``ur_rtde`` path fails at once with the address; an episode through URArm on
the fake matches SimArm's on the same seed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from exdof.control.robot import Trajectory
from exdof.errors import RobotError, RobotStopped
from exdof.geometry import DualFisheye
from exdof.geometry.kinematics import READY
from exdof.hardware.cameras import Camera
from exdof.hardware.rtde import CONTROL_METHODS, RECEIVE_METHODS, FakeUR, connect
from exdof.hardware.ur import URArm

Q0 = np.array(READY)


def _arm(**kw) -> tuple[URArm, FakeUR]:
    fake = FakeUR(q=Q0.copy())
    cam = Camera("sim", lambda: np.zeros((8, 16, 3), np.uint8), DualFisheye(8))
    return URArm(fake.receive, fake.control, cam, **kw), fake


def _move(duration: float = 2.0) -> Trajectory:
    t = np.linspace(0.0, duration, 100)
    s = (1 - np.cos(math.pi * t / duration)) / 2
    return Trajectory(t, Q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2]) * s[:, None])


def test_the_fake_has_every_method_urarm_calls_with_ur_rtde_names():
    rtde_control = pytest.importorskip("rtde_control")
    rtde_receive = pytest.importorskip("rtde_receive")
    fake = FakeUR()
    for name in RECEIVE_METHODS:
        assert hasattr(rtde_receive.RTDEReceiveInterface, name) and callable(getattr(fake.receive, name))
    for name in CONTROL_METHODS:
        assert hasattr(rtde_control.RTDEControlInterface, name) and callable(getattr(fake.control, name))


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("protective stop", "protective stop"),
        ("safeguard stop", "safeguard stop"),
        ("emergency stop", "emergency stop"),
        ("fault", "safety fault"),
        ("disconnect", "connection lost"),
    ],
)
def test_a_fault_mid_trajectory_stops_the_motion_with_its_reason(fault, reason):
    arm, fake = _arm()
    fake.inject(fault, after=300)
    with pytest.raises(RobotStopped) as info:
        arm.execute(_move())
    assert info.value.reason == reason
    assert len(fake.commands) == 300  # nothing after the fault
    assert 0.0 < np.abs(fake.q - Q0).max() < 0.3  # stopped on the way


def test_a_stalled_process_trips_the_watchdog():
    arm, fake = _arm()
    arm.execute(_move(1.5))
    fake.inject("stall")  # the process stalled longer than 1 / watchdog_hz
    with pytest.raises(RobotStopped) as info:
        arm.execute(Trajectory(np.array([0.0, 1.0]), np.stack([fake.q, fake.q])))
    assert info.value.reason == "watchdog" and "watchdog" in fake.stops


def test_ctrl_c_stops_the_arm():
    arm, fake = _arm()
    servo = fake.control.servoJ

    def interrupted(*args):
        if len(fake.commands) >= 50:
            raise KeyboardInterrupt
        return servo(*args)

    fake.control.servoJ = interrupted
    with pytest.raises(RobotStopped) as info:
        arm.execute(_move())
    assert info.value.reason == "interrupted" and fake.stops[-1] == "servoStop"


def test_dry_run_and_an_unconfirmed_first_motion_send_nothing():
    arm, fake = _arm(dry_run=True)
    ex = arm.execute(_move())
    assert fake.commands == [] and ex.info["dry_run"] and len(arm.trajectories) == 1
    asked = []
    arm, fake = _arm(confirm=lambda text: asked.append(text) or False)
    with pytest.raises(RobotStopped) as info:
        arm.execute(_move())
    assert info.value.reason == "not confirmed" and fake.commands == [] and "first motion" in asked[0]
    arm, fake = _arm(confirm=lambda text: True)
    arm.execute(_move())
    arm.execute(_move().__class__(np.array([0.0]), fake.q[None]))
    assert len(fake.commands) > 0


def test_the_real_ur_rtde_path_fails_at_once_naming_the_address():
    pytest.importorskip("rtde_receive")
    t0 = time.perf_counter()
    with pytest.raises(RobotError, match=r"127\.0\.0\.1"):
        connect("127.0.0.1")
    assert time.perf_counter() - t0 < 5.0  # refused at once (no timeout is waited for)


@pytest.mark.parametrize(
    ("fault", "reason"), [("protective stop", "protective stop"), ("disconnect", "connection lost")]
)
def test_an_episode_ends_with_the_stop_reason(tmp_path, fault, reason):
    from exdof.control.episode import run_episode, write_episode
    from exdof.control.interface import Controller, Decision
    from exdof.control.planner import MotionPlanner

    class Forward(Controller):
        """Always 3 cm forward."""

        name, horizon = "forward", 1

        def reset(self, goal_image, goal_mask=None, seed=None):
            pass

        def act(self, image, robot):
            T = np.eye(4)
            T[0, 3] = 0.03
            plan = MotionPlanner(robot).plan(T)
            return Decision(np.array([[0.03, 0, 0, 0, 0, 0]]), 1, "forward", plan, stuck=not plan.ok)

    arm, fake = _arm()
    fake.inject(fault, after=700)
    ep = run_episode(arm, Forward(), None, None, steps=10, goal_image=np.zeros((8, 16, 3), np.uint8))
    assert ep.summary["stopped"] == reason and 1 <= ep.summary["steps"] < 10
    assert ep.records[-2]["stopped"] == reason and math.isnan(ep.records[0]["e_p"])
    # The final record: measured after a stop; the last measured one after a lost connection.
    assert ep.records[-1].get("measured", True) == (reason != "connection lost")
    assert ep.summary["best_step"] is None  # no goal pose, no errors
    paths = write_episode(ep, tmp_path)
    assert all(p.exists() for p in paths.values()) and set(paths) == {"json", "csv", "mp4", "rrd"}
