"""The RTDE connection to a UR controller (``ur_rtde``), and a fake one for tests and dry runs.

:func:`connect` opens ``ur_rtde``'s pair, ``RTDEReceiveInterface`` and ``RTDEControlInterface``,
on the controller at ``host`` (the ``[robot]`` extra). :class:`URArm <exdof.hardware.ur.URArm>`
calls only the methods listed in :data:`RECEIVE_METHODS` and :data:`CONTROL_METHODS`, with
``ur_rtde``'s names and signatures, so :class:`FakeUR` (its :attr:`~FakeUR.receive` and
:attr:`~FakeUR.control`) stands in for the pair exactly: the joints follow each ``servoJ``
command (at most at the arm's joint speed), time is virtual (``initPeriod``/``waitPeriod``
advance it by one period, nothing sleeps), and a protective stop, emergency stop, safety fault,
watchdog timeout or lost connection can be injected after a given number of commands. Every
command that reaches the fake is kept in :attr:`FakeUR.commands`.

Safety modes (``getSafetyMode``, UR's numbering): :data:`SAFETY_MODES`; 1 and 2 are the modes an
arm may move in.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from exdof.errors import ConfigError, RobotError
from exdof.geometry.kinematics import HOME, UR3E, URModel

__all__ = [
    "CONTROL_METHODS",
    "MOVING_MODES",
    "RECEIVE_METHODS",
    "SAFETY_MODES",
    "FakeUR",
    "RTDELost",
    "connect",
]

#: UR's safety modes (``getSafetyMode``) by number.
SAFETY_MODES = {
    1: "normal",
    2: "reduced",
    3: "protective stop",
    4: "recovery",
    5: "safeguard stop",
    6: "system emergency stop",
    7: "robot emergency stop",
    8: "violation",
    9: "fault",
    10: "validate joint id",
    11: "undefined safety mode",
    12: "automatic mode safeguard stop",
    13: "system three position enabling stop",
}
#: The safety modes in which the arm may be commanded.
MOVING_MODES = (1, 2)
#: The ``ur_rtde`` methods :class:`~exdof.hardware.ur.URArm` calls (and the fake implements).
RECEIVE_METHODS = (
    "getActualQ",
    "getSafetyMode",
    "isProtectiveStopped",
    "isEmergencyStopped",
    "isConnected",
    "disconnect",
)
CONTROL_METHODS = (
    "servoJ",
    "servoStop",
    "stopJ",
    "initPeriod",
    "waitPeriod",
    "setWatchdog",
    "kickWatchdog",
    "isProgramRunning",
    "isConnected",
    "disconnect",
)
#: The faults :meth:`FakeUR.inject` can cause, and the safety mode each leaves.
FAULTS = {"protective stop": 3, "safeguard stop": 5, "emergency stop": 7, "fault": 9, "disconnect": None, "stall": None}


def connect(host: str, frequency: float = 500.0):
    """``(receive, control)``: ``ur_rtde``'s interfaces on the UR controller at ``host``, at
    ``frequency`` Hz (500 on the e-series).

    Raises:
        RobotError: ``ur_rtde`` is not installed, or nothing answers at ``host`` (the message
            names the address; with no controller there this takes well under a second).
    """
    try:
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        raise RobotError("the UR arm needs ur_rtde: pip install 'exdof[robot]'") from exc
    try:
        receive = rtde_receive.RTDEReceiveInterface(host, frequency)
    except RuntimeError as exc:
        raise RobotError(
            f"no UR controller answers at {host} (RTDE port 30004): {' '.join(str(exc).split())}. "
            "Check the address, the network and that the arm is powered on and in remote control."
        ) from exc
    try:
        control = rtde_control.RTDEControlInterface(host, frequency)
    except RuntimeError as exc:
        receive.disconnect()
        raise RobotError(
            f"the UR controller at {host} refused RTDE control: {' '.join(str(exc).split())}. "
            "Put the arm in remote control mode (e-series: the teach pendant's mode switch)."
        ) from exc
    return receive, control


class RTDELost(RuntimeError):
    """What ``ur_rtde``'s interfaces raise on a lost connection (a ``RuntimeError``); the fake
    raises it the same way, and :class:`~exdof.hardware.ur.URArm` turns it into
    :class:`~exdof.errors.RobotStopped`."""


@dataclass
class _Fault:
    kind: str
    after: int


@dataclass
class FakeUR:
    """A fake UR controller behind ``ur_rtde``'s two interfaces, for tests and dry runs.

    Attributes:
        q: the joints ``(6,)`` (rad); they follow each ``servoJ`` target within one period, at
            most at ``model``'s joint speeds.
        frequency: the control rate, Hz (one period per ``initPeriod``/``waitPeriod``).
        t: the virtual time, s.
        real_time: also let the wall-clock time between calls pass on the virtual clock (so the
            watchdog sees the caller's thinking time, as a real controller does).
        commands: every ``servoJ`` target that reached the fake, ``(t, q)``.
    """

    q: np.ndarray = field(default_factory=lambda: np.array(HOME, dtype=np.float64))
    frequency: float = 500.0
    model: URModel = UR3E
    t: float = 0.0
    commands: list[tuple[float, np.ndarray]] = field(default_factory=list)
    safety_mode: int = 1
    connected: bool = True
    running: bool = True
    watchdog_hz: float | None = None
    last_kick: float = 0.0
    stops: list[str] = field(default_factory=list)
    real_time: bool = False
    _faults: list[_Fault] = field(default_factory=list)
    _wall: float | None = None

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=np.float64).copy()
        if self.q.shape != (6,) or self.frequency <= 0:
            raise ConfigError(f"FakeUR needs 6 joints and a positive frequency, got {self.q.shape}, {self.frequency}")
        self.receive = _Receive(self)
        self.control = _Control(self)

    @property
    def dt(self) -> float:
        return 1.0 / self.frequency

    def inject(self, kind: str, after: int = 0) -> None:
        """Cause ``kind`` (one of :data:`FAULTS`) once ``after`` more ``servoJ`` commands have
        arrived: the arm stops where it is (a ``stall`` instead lets the virtual clock run past
        the watchdog, as a stalled controller would)."""
        if kind not in FAULTS:
            raise ConfigError(f"unknown fault {kind!r}: one of {sorted(FAULTS)}")
        self._faults.append(_Fault(kind, len(self.commands) + int(after)))
        self._trigger()

    def _trigger(self) -> None:
        for f in [f for f in self._faults if len(self.commands) >= f.after]:
            self._faults.remove(f)
            if f.kind == "disconnect":
                self.connected = False
            elif f.kind == "stall":
                self.t += 2.0 / (self.watchdog_hz or 1.0)
                self._check_watchdog()
            else:
                self.safety_mode = FAULTS[f.kind]
                self.running = False

    def _check_watchdog(self) -> None:
        if self.watchdog_hz and self.running and self.t - self.last_kick > 1.0 / self.watchdog_hz:
            self.running = False
            self.stops.append("watchdog")

    def _tick(self) -> None:
        """With ``real_time``, let the wall-clock time since the last call pass."""
        if self.real_time:
            now = time.perf_counter()
            if self._wall is not None:
                self.t += now - self._wall
            self._wall = now
            self._check_watchdog()

    def _alive(self) -> None:
        self._tick()
        if not self.connected:
            raise RTDELost("RTDE: the connection to the fake controller was lost")

    # what ur_rtde's servoJ does, for the fake
    def _servo(self, q: Sequence[float], time_s: float) -> bool:
        self._alive()
        if not self.running or self.safety_mode not in MOVING_MODES:
            return False
        target = np.asarray(q, dtype=np.float64)
        if target.shape != (6,) or not np.isfinite(target).all():
            return False
        self.commands.append((self.t, target.copy()))
        self.last_kick = self.t  # a command updates the watched input register, as a kick does
        step = np.asarray(self.model.velocity_limits) * max(time_s, self.dt)
        self.q = self.q + np.clip(target - self.q, -step, step)
        self._trigger()
        return True


class _Receive:
    """``RTDEReceiveInterface``'s methods that exdof uses, on a :class:`FakeUR`."""

    def __init__(self, arm: FakeUR) -> None:
        self._arm = arm

    def getActualQ(self) -> list[float]:
        self._arm._alive()
        return self._arm.q.tolist()

    def getSafetyMode(self) -> int:
        self._arm._alive()
        return self._arm.safety_mode

    def isProtectiveStopped(self) -> bool:
        return self._arm.safety_mode == 3

    def isEmergencyStopped(self) -> bool:
        return self._arm.safety_mode in (6, 7)

    def isConnected(self) -> bool:
        return self._arm.connected

    def disconnect(self) -> None:
        self._arm.connected = False


class _Control:
    """``RTDEControlInterface``'s methods that exdof uses, on a :class:`FakeUR`."""

    def __init__(self, arm: FakeUR) -> None:
        self._arm = arm

    def servoJ(self, q, speed, acceleration, time, lookahead_time, gain) -> bool:
        return self._arm._servo(q, time)

    def servoStop(self, a: float = 10.0) -> bool:
        self._arm._alive()
        self._arm.stops.append("servoStop")
        return True

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:
        self._arm._alive()
        self._arm.stops.append("stopJ")

    def initPeriod(self) -> datetime.timedelta:
        self._arm._tick()
        return datetime.timedelta(seconds=self._arm.t)

    def waitPeriod(self, t_cycle_start: datetime.timedelta) -> None:
        arm = self._arm
        arm.t = max(arm.t, t_cycle_start.total_seconds() + arm.dt)
        arm._check_watchdog()

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        self._arm._alive()
        self._arm.watchdog_hz, self._arm.last_kick = float(min_frequency), self._arm.t
        return True

    def kickWatchdog(self) -> bool:
        self._arm._alive()
        self._arm._check_watchdog()
        self._arm.last_kick = self._arm.t
        return True

    def isProgramRunning(self) -> bool:
        self._arm._tick()
        return self._arm.connected and self._arm.running

    def isConnected(self) -> bool:
        return self._arm.connected

    def disconnect(self) -> None:
        self._arm.connected = False
