"""URArm on the fake RTDE controller: stops, faults, a lost connection, the watchdog and Ctrl-C
end the motion (and an episode) with their reason; dry runs and unconfirmed motions send
nothing; the watchdog is armed only at the first motion; the fake has ``ur_rtde``'s signatures;
the real ``ur_rtde`` path fails at once with the address. (An episode through URArm on the fake
against SimArm's: tests/hardware/test_real_arm_cli.py.)"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from exdof.control.interface import Controller, Decision
from exdof.control.planner import MotionPlanner
from exdof.control.robot import Trajectory
from exdof.errors import RobotError, RobotStopped
from exdof.geometry import DualFisheye
from exdof.geometry.kinematics import READY
from exdof.hardware.cameras import Camera
from exdof.hardware.rtde import CONTROL_METHODS, RECEIVE_METHODS, FakeUR, connect
from exdof.hardware.ur import ServoSettings, URArm

Q0 = np.array(READY)


def _arm(**kw) -> tuple[URArm, FakeUR]:
    fake = FakeUR(q=Q0.copy())
    cam = Camera("sim", lambda: np.zeros((8, 16, 3), np.uint8), DualFisheye(8))
    return URArm(fake.receive, fake.control, cam, **kw), fake


def _move(duration: float = 2.0) -> Trajectory:
    t = np.linspace(0.0, duration, 100)
    s = (1 - np.cos(math.pi * t / duration)) / 2
    return Trajectory(t, Q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2]) * s[:, None])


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


def test_the_fake_has_ur_rtde_s_methods_and_signatures_and_urarm_calls_no_other():
    import ast
    import inspect
    import re

    rtde_control = pytest.importorskip("rtde_control")
    rtde_receive = pytest.importorskip("rtde_receive")
    fake = FakeUR()
    for iface, names, ours in (
        (rtde_receive.RTDEReceiveInterface, RECEIVE_METHODS, fake.receive),
        (rtde_control.RTDEControlInterface, CONTROL_METHODS, fake.control),
    ):
        for name in names:
            doc = getattr(iface, name).__doc__.strip().splitlines()[0]  # pybind11: name(self: T, a: x, ...) -> R
            params = [p for p in re.match(r"\w+\((.*)\) -> (.*)$", doc).group(1).split(", ")[1:] if p]
            sig = inspect.signature(getattr(ours, name))
            assert len(sig.parameters) == len(params), (name, doc, sig)
            returns = doc.rsplit(" -> ", 1)[1]
            assert str(sig.return_annotation) == returns, (name, returns, sig.return_annotation)
    # URArm calls only those methods on the interfaces.
    tree = ast.parse(inspect.getsource(URArm))
    called = {
        n.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute) and n.value.attr in ("_rx", "_ctl")
    }
    assert called <= set(RECEIVE_METHODS) | set(CONTROL_METHODS), called - set(RECEIVE_METHODS) - set(CONTROL_METHODS)


def test_the_watchdog_is_armed_at_the_first_motion_not_before():
    """Loading the networks and the operator's answer take real time before the first motion:
    the watchdog (here 20 ms) must not run during them."""
    fake = FakeUR(q=Q0.copy(), real_time=True)
    cam = Camera("sim", lambda: np.zeros((8, 16, 3), np.uint8), DualFisheye(8))
    arm = URArm(
        fake.receive,
        fake.control,
        cam,
        servo=ServoSettings(watchdog_hz=50.0),
        confirm=lambda _: time.sleep(0.1) or True,
    )
    time.sleep(0.1)
    arm.image()
    arm.execute(_move(1.5))
    assert fake.watchdog_hz == 50.0 and fake.running and len(fake.commands) >= 750
    time.sleep(0.1)  # now armed: a stall longer than 20 ms stops the script
    with pytest.raises(RobotStopped) as info:
        arm.execute(Trajectory.hold(fake.q))
    assert info.value.reason == "watchdog"


def test_lost_before_the_first_step_is_an_error_not_an_empty_episode():
    from exdof.control.episode import run_episode

    arm, fake = _arm()
    fake.inject("disconnect")
    with pytest.raises(RobotStopped, match="lost"):
        run_episode(arm, Forward(), None, None, steps=3, goal_image=np.zeros((8, 16, 3), np.uint8))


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

    arm, fake = _arm()
    fake.inject(fault, after=700)
    ep = run_episode(arm, Forward(), None, None, steps=10, goal_image=np.zeros((8, 16, 3), np.uint8))
    assert ep.summary["stopped"] == reason and 1 <= ep.summary["steps"] < 10
    assert ep.records[-2]["stopped"] == reason and math.isnan(ep.records[0]["e_p"])
    # The final record: measured after a stop; the last measured one after a lost connection.
    assert ep.records[-1].get("measured", True) == (reason != "connection lost")
    assert ep.summary["best_step"] is None  # no goal pose, no errors
    paths = write_episode(ep, tmp_path)
    assert all(p.exists() for p in paths.values()) and set(paths) == {"json", "csv", "views", "mp4", "rrd"}
