"""A real UR e-series arm over RTDE as a :class:`~exdof.control.Robot`: :class:`URArm`.

The controllers, the planner and the episode loop see the same interface as on
:class:`~exdof.control.SimArm`: joints and limits, the camera pose (from the kinematics and the
mount ``T_flange_from_camera``), ``image()`` from a camera (:mod:`exdof.hardware.cameras`), a
collision query and ``execute(trajectory)``.

Safety, whatever the caller passes (:mod:`exdof.hardware.safety`): ``execute`` samples the
trajectory at the servo period and checks every command (joint limits, speed and acceleration
caps, the camera's speed, the workspace box, keep-out planes, self-collision) before the first
one leaves; the planner is given the caps as the robot's limits, so its plans pass. While moving,
each period reads the safety mode and the connection; a protective, safeguard or emergency stop,
a safety fault, the RTDE watchdog (the control script stops when it is not kicked for
``1 / watchdog_hz`` s) or a lost connection stops streaming and raises
:class:`~exdof.errors.RobotStopped` with its reason, which ends the episode; Ctrl-C stops the arm
(``servoStop``) and ends it too. ``dry_run`` checks and records every trajectory and sends none;
``confirm`` is asked before the first motion.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from exdof.control.robot import Execution, Robot, Trajectory
from exdof.errors import RobotError, RobotStopped
from exdof.geometry.kinematics import T_FLANGE_FROM_CAMERA
from exdof.hardware.rtde import MOVING_MODES, SAFETY_MODES, connect
from exdof.hardware.safety import SafetyLimits

__all__ = ["ServoSettings", "URArm", "stop_reason"]


@dataclass(frozen=True)
class ServoSettings:
    """How trajectories are streamed: ``servoJ`` at ``frequency`` Hz with its ``lookahead``
    (s, 0.03-0.2) and ``gain`` (100-2000); the RTDE watchdog's minimum update rate
    ``watchdog_hz``, armed at the first motion (after its confirmation): the control script stops
    the arm when no command or kick arrives for ``1 / watchdog_hz`` s (10 s by default: the
    controller's thinking and planning between two steps must fit in it; while streaming every
    period's ``servoJ`` counts, and a stalled stream ends at its last target anyway); settling
    after a trajectory: until every joint is within ``settle_tol`` rad of the goal, at most
    ``settle_max`` s."""

    frequency: float = 500.0
    lookahead: float = 0.1
    gain: float = 300.0
    watchdog_hz: float = 0.1
    settle_tol: float = 5e-4
    settle_max: float = 1.0

    def __post_init__(self) -> None:
        if not (self.frequency > 0 and 0.03 <= self.lookahead <= 0.2 and 100 <= self.gain <= 2000):
            raise RobotError(
                f"servo settings out of range: frequency {self.frequency} Hz (> 0), lookahead {self.lookahead} s "
                f"(0.03-0.2), gain {self.gain} (100-2000): ur_rtde's servoJ accepts only these"
            )
        if not (self.watchdog_hz > 0 and self.settle_tol > 0 and self.settle_max >= 0):
            raise RobotError("watchdog_hz and settle_tol must be > 0 and settle_max >= 0")


def stop_reason(mode: int) -> str:
    """The :class:`~exdof.errors.RobotStopped` reason of UR safety mode ``mode``."""
    if mode == 3:
        return "protective stop"
    if mode in (5, 12, 13):
        return "safeguard stop"
    if mode in (6, 7):
        return "emergency stop"
    if mode in (8, 9):
        return "safety fault"
    return "not ready"


class URArm(Robot):
    """A UR e-series arm (the UR3e by default) with a 360 camera at its flange, over RTDE.

    Args:
        receive, control: ``ur_rtde``'s ``RTDEReceiveInterface`` and ``RTDEControlInterface``
            on the arm (:meth:`connect` opens them), or a :class:`~exdof.hardware.rtde.FakeUR`'s.
        camera: a :class:`~exdof.hardware.cameras.Camera` (``read()`` -> ``(H, 2H, 3)`` uint8,
            ``camera``: its :class:`~exdof.geometry.DualFisheye` model).
        safety: the limits every command is checked against; its ``model`` is the arm's kinematics.
        T_flange_from_camera: ``(4, 4)`` the camera body frame on the flange (m), as measured
            (docs/real-robot.md).
        T_world_from_base: ``(4, 4)`` where the base is in the world (default: the world is the base).
        servo: streaming settings.
        dry_run: check and record every trajectory (``trajectories``), move nothing.
        confirm: asked ``confirm(description) -> bool`` before the first motion; False ends.
        collision: an extra collision query ``q -> bool`` (a model of the cell, or a simulated
            world standing in for it); the safety limits' checks always apply.
        static_mask: ``(H, 2H)`` bool, the pixels that show parts rigid with the camera.
    """

    def __init__(
        self,
        receive,
        control,
        camera,
        safety: SafetyLimits | None = None,
        T_flange_from_camera: np.ndarray = T_FLANGE_FROM_CAMERA,
        T_world_from_base: np.ndarray | None = None,
        servo: ServoSettings | None = None,
        dry_run: bool = False,
        confirm: Callable[[str], bool] | None = None,
        collision: Callable[[np.ndarray], bool] | None = None,
        static_mask: np.ndarray | None = None,
    ) -> None:
        self._rx, self._ctl = receive, control
        self.source = camera
        self.camera = camera.camera
        self.safety = safety if safety is not None else SafetyLimits()
        self.model = self.safety.model
        self.joint_limits = np.asarray(self.safety.joint_limits)
        self.velocity_limits = np.asarray(self.safety.joint_speed)
        self.acceleration_limits = np.asarray(self.safety.joint_acceleration)
        self.T_flange_from_camera = np.asarray(T_flange_from_camera, dtype=np.float64)
        self.T_world_from_base = np.eye(4) if T_world_from_base is None else np.asarray(T_world_from_base, float)
        self.servo = servo if servo is not None else ServoSettings()
        self.dry_run, self.confirm, self.collision = dry_run, confirm, collision
        self._mask = static_mask
        self.trajectories: list[Trajectory] = []
        self.time = 0.0
        self._confirmed = confirm is None
        self._armed = False  # the watchdog, armed at the first motion
        self._last_q = np.asarray(self._call(self._rx.getActualQ), dtype=np.float64)

    @classmethod
    def connect(cls, host: str, camera, servo: ServoSettings | None = None, **kwargs) -> URArm:
        """A :class:`URArm` on the controller at ``host`` (``ur_rtde``; see
        :func:`~exdof.hardware.rtde.connect` for the errors)."""
        servo = servo if servo is not None else ServoSettings()
        receive, control = connect(host, servo.frequency)
        return cls(receive, control, camera, servo=servo, **kwargs)

    # ------------------------------------------------------------------ RTDE
    def _call(self, fn, *args):
        """One RTDE call; a lost connection ends in :class:`RobotStopped`."""
        try:
            return fn(*args)
        except RuntimeError as exc:
            raise RobotStopped(f"the connection to the arm was lost: {exc}", "connection lost") from exc

    def _check_state(self) -> None:
        """Raise :class:`RobotStopped` unless the arm is connected, in a moving safety mode and
        its control script runs."""
        if not (self._call(self._rx.isConnected) and self._call(self._ctl.isConnected)):
            raise RobotStopped("the connection to the arm was lost", "connection lost")
        mode = int(self._call(self._rx.getSafetyMode))
        if mode not in MOVING_MODES:
            name = SAFETY_MODES.get(mode, f"mode {mode}")
            raise RobotStopped(f"the arm is in {name} (safety mode {mode}): clear it on the pendant", stop_reason(mode))
        if not self._call(self._ctl.isProgramRunning):
            raise RobotStopped(
                "the RTDE control script is not running (the watchdog stopped it, or it was stopped on the pendant)",
                "watchdog",
            )

    def _stop(self) -> None:
        """Stop servoing; never raises (the arm may already be gone)."""
        try:
            self._ctl.servoStop(10.0)
        except RuntimeError:
            pass

    # ------------------------------------------------------------------ Robot
    @property
    def joints(self) -> np.ndarray:
        self._last_q = np.asarray(self._call(self._rx.getActualQ), dtype=np.float64)
        return self._last_q.copy()

    @property
    def last_joints(self) -> np.ndarray:
        """The joints measured last (``(6,)`` rad), without asking the arm (after a lost connection)."""
        return self._last_q.copy()

    @property
    def camera_pose(self) -> np.ndarray:
        return self.camera_pose_at(self.joints)

    def _kick(self) -> None:
        if self._armed:
            self._call(self._ctl.kickWatchdog)

    def image(self) -> np.ndarray:
        self._kick()
        return self.source.read()

    def static_mask(self) -> np.ndarray:
        if self._mask is None:
            return super().static_mask()
        return self._mask

    def in_collision(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=np.float64)
        if self.safety.configuration_reason(q, self.T_flange_from_camera) is not None:
            return True
        return bool(self.collision(q)) if self.collision is not None else False

    def reset(self, q: np.ndarray) -> None:
        """Move to joints ``q`` ``(6,)`` by a planned, checked trajectory (a real arm cannot be
        placed)."""
        from exdof.control.planner import MotionPlanner

        plan = MotionPlanner(self).plan_to_joints(np.asarray(q, dtype=np.float64))
        if not plan.ok:
            raise RobotError(
                f"cannot move to joints {np.round(np.asarray(q), 3).tolist()}: {plan.reason} "
                "(move the arm nearer by hand or pick other joints)"
            )
        self.execute(plan.trajectory)

    def commands(self, trajectory: Trajectory) -> np.ndarray:
        """``(K, 6)``: the joint commands ``trajectory`` is streamed as, one per servo period
        (its samples interpolated; the last is its end)."""
        dt = 1.0 / self.servo.frequency
        n = max(1, math.ceil(trajectory.duration / dt - 1e-9))
        return trajectory.at(np.minimum(np.arange(1, n + 1) * dt, trajectory.duration))

    def execute(self, trajectory: Trajectory) -> Execution:
        """Check every command of ``trajectory``, then stream it and hold its end until settled.

        Raises:
            SafetyViolation: a command breaks the safety limits (nothing was sent).
            RobotStopped: the arm stopped or was lost on the way, or Ctrl-C (the arm is stopped).
        """
        dt = 1.0 / self.servo.frequency
        self._kick()
        q_now = self.joints
        cmds = self.commands(trajectory)
        self.safety.check_commands(cmds, dt, q_now, self.T_flange_from_camera, knots=(trajectory.t, trajectory.q))
        self.trajectories.append(trajectory)
        if self.dry_run:
            self.time += trajectory.duration
            return Execution(trajectory.duration, 0.0, q_now, info={"dry_run": True})
        self._check_state()
        if not self._confirmed:
            text = (
                f"first motion: joints {np.round(q_now, 3).tolist()} -> {np.round(cmds[-1], 3).tolist()} "
                f"in {trajectory.duration:.2f} s (peak {np.abs(np.diff(cmds, axis=0)).max(initial=0) / dt:.2f} rad/s)"
            )
            if not self.confirm(text):
                raise RobotStopped("the first motion was not confirmed", "not confirmed")
            self._confirmed = True
        if not self._armed:
            self._call(self._ctl.setWatchdog, self.servo.watchdog_hz)
            self._armed = True
        try:
            err, periods = self._stream(cmds, dt)
        except KeyboardInterrupt:
            self._stop()
            raise RobotStopped("interrupted (Ctrl-C): the arm was stopped", "interrupted") from None
        except RobotStopped:
            self._stop()
            raise
        self._stop()
        self.time += periods * dt
        return Execution(periods * dt, err, self.joints)

    def _stream(self, cmds: np.ndarray, dt: float) -> tuple[float, int]:
        """Send ``cmds`` one per period, then hold the last until settled; returns the largest
        tracking error (rad) and the periods spent."""
        s, err, k = self.servo, 0.0, 0
        settle = max(0, math.ceil(s.settle_max / dt))
        goal = cmds[-1]
        for k in range(len(cmds) + settle):
            q_cmd = cmds[min(k, len(cmds) - 1)]
            t0 = self._call(self._ctl.initPeriod)
            # servoJ updates the register the watchdog watches: no kick while streaming (a kick
            # in the same cycle could replace the servo command in that register).
            ok = self._call(self._ctl.servoJ, q_cmd.tolist(), 0.0, 0.0, dt, s.lookahead, s.gain)
            if not ok:
                self._check_state()
                raise RobotStopped("the arm refused a servo command", "not ready")
            self._call(self._ctl.waitPeriod, t0)
            self._check_state()
            q = self.joints
            err = max(err, float(np.abs(q - q_cmd).max()))
            if k >= len(cmds) - 1 and float(np.abs(q - goal).max()) < s.settle_tol:
                break
        return err, k + 1

    def wait(self, seconds: float) -> None:
        """Hold still for ``seconds``, kicking the watchdog and watching the safety state."""
        dt = 1.0 / self.servo.frequency
        if self.dry_run:
            self.time += max(0.0, seconds)
            return
        for _ in range(max(0, round(seconds / dt))):
            t0 = self._call(self._ctl.initPeriod)
            self._kick()
            self._call(self._ctl.waitPeriod, t0)
            self._check_state()
        self.time += max(0.0, seconds)

    def close(self) -> None:
        """Stop servoing and disconnect both interfaces."""
        self._stop()
        for iface in (self._ctl, self._rx):
            try:
                iface.disconnect()
            except RuntimeError:
                pass
