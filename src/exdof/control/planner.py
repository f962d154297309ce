"""The motion planner: a requested relative camera pose -> a safe, timed joint trajectory.

``MotionPlanner(robot).plan(T_rel)``:

1. ``T_rel`` (4x4, the target camera body frame in the current one) -> the target camera pose
   ``T_world_from_camera @ T_rel`` -> the flange pose ``T_base_from_flange = T_world_from_base^-1 T_world_from_camera'
   T_flange_from_camera^-1``;
2. inverse kinematics: every analytic solution (``ur_analytic_ik``) and, per joint, its 2 pi
   equivalent nearest the current angle among those within the joint limits, kept if
   collision-free,
   ordered by joint distance (max-norm) from the current joints;
3. for each solution in order, the straight joint-space path, checked densely (at most
   ``resolution`` rad between checks on any joint); if every straight path collides, OMPL's
   RRTConnect in joint space to the nearest solution within ``rrt_iterations`` iterations
   (``timeout`` s of wall time at most), shortcut by OMPL's path simplifier until no shortcut
   helps;
4. time parametrisation by TOPP-RA (``toppra``) under the robot's velocity and acceleration
   limits times ``speed``, through a cubic spline of the (densified) path; the timed trajectory
   is sampled so that no joint moves more than ``resolution`` between samples, and every
   sample is checked again for limits and collision (the spline may round the path's corners).

Failure returns a :class:`Plan` with ``ok = False`` and a ``reason``: ``"unreachable"`` (no IK
solution), ``"joint limits"`` (solutions exist, none within the limits), ``"collision"`` (the
target configurations collide, or the timed path does), ``"planner timeout"`` (RRTConnect found
no path within its budget). Nothing here knows MuJoCo: collision comes from ``robot.in_collision``.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from exdof.control.robot import Robot, Trajectory
from exdof.errors import ConfigError, ShapeError

__all__ = ["REASONS", "MotionPlanner", "Plan"]

REASONS = ("unreachable", "joint limits", "collision", "planner timeout")


def _problem_seed(seed: int, q0: np.ndarray, q_goal: np.ndarray) -> int:
    """A 31-bit OMPL seed (> 0) from ``seed`` and the problem's start and goal joints."""
    import hashlib

    h = hashlib.sha256(np.asarray([seed], dtype=np.int64).tobytes())
    h.update(np.round(np.asarray(q0, dtype=np.float64), 9).tobytes())
    h.update(np.round(np.asarray(q_goal, dtype=np.float64), 9).tobytes())
    return 1 + int.from_bytes(h.digest()[:4], "little") % (2**31 - 2)


@dataclass
class Plan:
    """A planning result: ``ok``, a ``reason`` when not, the ``trajectory`` (``t`` ``(K,)`` s,
    ``q`` ``(K, 6)`` rad; ``None`` on failure), the joint ``goal`` ``(6,)``, the ``method``
    (``"straight"`` or ``"rrtconnect"``), the target camera pose ``T_world_from_camera`` and the time
    planning took (``seconds``)."""

    ok: bool
    reason: str | None = None
    trajectory: Trajectory | None = None
    goal: np.ndarray | None = None
    method: str | None = None
    target: np.ndarray | None = None
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def _wrap_near(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per joint, the 2 pi-equivalent of ``q`` nearest ``ref``."""
    return ref + (q - ref + math.pi) % (2 * math.pi) - math.pi


def _wrap_within(q: np.ndarray, ref: np.ndarray, limits: np.ndarray) -> np.ndarray | None:
    """Per joint, the 2 pi-equivalent of ``q`` nearest ``ref`` among those within ``limits``
    ``(6, 2)`` (joints with a +-2 pi range have two or three); ``None`` if a joint has none."""
    cand = _wrap_near(q, ref)[None] + 2 * math.pi * np.arange(-2, 3)[:, None]  # (5, 6)
    ok = (cand >= limits[:, 0] - 1e-12) & (cand <= limits[:, 1] + 1e-12)
    if not ok.any(axis=0).all():
        return None
    dist = np.where(ok, np.abs(cand - ref), np.inf)
    return cand[np.argmin(dist, axis=0), np.arange(cand.shape[1])]


class MotionPlanner:
    """Plans collision-free, time-parametrised joint motions of ``robot`` to camera poses.

    Args:
        robot: any :class:`~exdof.control.Robot`.
        resolution: the largest joint step (rad) between collision checks (0.5 deg default).
        speed: fraction of the velocity and acceleration limits used.
        timeout: a safety net on RRTConnect's wall time, s (the search ends after
            ``rrt_iterations`` iterations, which keeps plans independent of the machine's speed).
        rrt_iterations: RRTConnect's budget of iterations (calls of its termination check;
            about 0.3 ms each on the UR3e here, so 1,500 is about 0.5 s; found paths take
            100-800).
        seed: the random seed of RRTConnect. OMPL's generator is global to a process; each RRT
            call reseeds it from ``seed`` and the planning problem (start and goal joints), so
            every plan is reproducible on its own, whatever ran before it in the process (the
            evaluation runner's parallel and serial runs rely on this).
    """

    def __init__(
        self,
        robot: Robot,
        resolution: float = math.radians(0.5),
        speed: float = 0.5,
        timeout: float = 2.0,
        seed: int = 0,
        rrt_iterations: int = 1500,
    ) -> None:
        if not 0 < speed <= 1:
            raise ConfigError(f"speed must be in (0, 1] (a fraction of the joint speed limits), got {speed}")
        if resolution <= 0 or timeout <= 0:
            raise ConfigError(f"resolution and timeout must be > 0, got {resolution} rad and {timeout} s")
        self.robot, self.resolution, self.speed, self.timeout, self.seed = robot, resolution, speed, timeout, seed
        self.rrt_iterations = rrt_iterations

    # ------------------------------------------------------------------ public
    def plan(self, T_rel: np.ndarray, q_start: np.ndarray | None = None) -> Plan:
        """Plan to the camera pose ``T_rel`` ``(4, 4)`` given in the current camera body frame
        (metres); ``q_start`` defaults to the robot's joints."""
        T_rel = np.asarray(T_rel, dtype=np.float64)
        if T_rel.shape != (4, 4) or not np.isfinite(T_rel).all():
            raise ShapeError(f"T_rel must be a finite 4x4 pose, got shape {T_rel.shape}")
        q0 = self.robot.joints if q_start is None else np.asarray(q_start, dtype=np.float64)
        target = self.robot.camera_pose_at(q0) @ T_rel
        return self.plan_to_pose(target, q0)

    def plan_to_pose(self, T_world_from_camera: np.ndarray, q_start: np.ndarray | None = None) -> Plan:
        """Plan to the absolute camera pose ``T_world_from_camera`` ``(4, 4)``."""
        t0 = time.perf_counter()
        q0 = self.robot.joints if q_start is None else np.asarray(q_start, dtype=np.float64)
        plan = self._plan(np.asarray(T_world_from_camera, dtype=np.float64), q0)
        plan.target = np.asarray(T_world_from_camera, dtype=np.float64)
        plan.seconds = time.perf_counter() - t0
        return plan

    def plan_to_joints(self, q_goal: np.ndarray, q_start: np.ndarray | None = None) -> Plan:
        """Plan to joint configuration ``q_goal`` ``(6,)``."""
        t0 = time.perf_counter()
        q0 = self.robot.joints if q_start is None else np.asarray(q_start, dtype=np.float64)
        q_goal = np.asarray(q_goal, dtype=np.float64)
        if not self.robot.within_limits(q_goal):
            plan = Plan(False, "joint limits")
        elif self.robot.in_collision(q_goal):
            plan = Plan(False, "collision")
        else:
            plan = self._connect(q0, [q_goal])
        plan.target = self.robot.camera_pose_at(q_goal)
        plan.seconds = time.perf_counter() - t0
        return plan

    def segment_free(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        """Whether the straight joint path ``qa -> qb`` is collision-free at ``resolution``."""
        n = max(1, math.ceil(float(np.abs(qb - qa).max()) / self.resolution))
        return not any(self.robot.in_collision(qa + (qb - qa) * (k / n)) for k in range(1, n + 1))

    # ------------------------------------------------------------------ steps
    def ik_goals(self, T_world_from_camera: np.ndarray, q0: np.ndarray) -> tuple[list[np.ndarray], str | None]:
        """The joint configurations that put the camera at ``T_world_from_camera``, within the limits
        and collision-free, nearest ``q0`` first (each joint's 2 pi equivalent within the limits
        nearest ``q0``);
        or ``([], reason)`` when there are none."""
        r = self.robot
        T_base_from_flange = (
            np.linalg.inv(r.T_world_from_base) @ T_world_from_camera @ np.linalg.inv(r.T_flange_from_camera)
        )
        sols = r.inverse_kinematics(T_base_from_flange)
        if len(sols) == 0:
            return [], "unreachable"
        near = [_wrap_within(q, q0, r.joint_limits) for q in sols]
        inside = [q for q in near if q is not None and r.within_limits(q)]
        if not inside:
            return [], "joint limits"
        free = [q for q in inside if not r.in_collision(q)]
        if not free:
            return [], "collision"
        free.sort(key=lambda q: float(np.abs(q - q0).max()))
        return free, None

    def _plan(self, T_world_from_camera: np.ndarray, q0: np.ndarray) -> Plan:
        goals, reason = self.ik_goals(T_world_from_camera, q0)
        if reason is not None:
            return Plan(False, reason)
        return self._connect(q0, goals)

    def _connect(self, q0: np.ndarray, goals: list[np.ndarray]) -> Plan:
        failed = None
        for q_goal in goals:
            if self.segment_free(q0, q_goal):
                plan = self._timed([q0, q_goal], q_goal, "straight")
                if plan.ok:
                    return plan
                failed = failed or plan  # a timed sample grazed an obstacle: try the next goal
        path = self._rrt(q0, goals[0])
        if path is None:
            return failed or Plan(False, "planner timeout", goal=goals[0])
        return self._timed(path, goals[0], "rrtconnect")

    def _rrt(self, q0: np.ndarray, q_goal: np.ndarray) -> list[np.ndarray] | None:
        """RRTConnect in joint space (OMPL), shortcut; ``None`` if no path within the budget."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        # OMPL's generator is global; reseeding it (which OMPL reports as an error once its first
        # generator exists, but does) makes the samplers created below start from the same state
        # for the same problem, so the plan does not depend on the process's history.
        ou.setLogLevel(ou.LOG_NONE)
        ou.RNG.setSeed(_problem_seed(self.seed, q0, q_goal))
        ou.setLogLevel(ou.LOG_WARN)
        lo, hi = self.robot.joint_limits[:, 0], self.robot.joint_limits[:, 1]
        space = ob.RealVectorStateSpace(6)
        bounds = ob.RealVectorBounds(6)
        for j in range(6):
            bounds.setLow(j, float(lo[j]))
            bounds.setHigh(j, float(hi[j]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(lambda s: not self.robot.in_collision(np.array([s[j] for j in range(6)])))
        si = setup.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.resolution / space.getMaximumExtent())
        start, goal = space.allocState(), space.allocState()
        for j in range(6):
            start[j], goal[j] = float(q0[j]), float(q_goal[j])
        setup.setStartAndGoalStates(start, goal)
        setup.setPlanner(og.RRTConnect(si))
        # An iteration budget, not a time budget, ends the search: under load a time budget
        # would make the result depend on the machine's speed. The timeout is only a safety net.
        count = [0]

        def spent() -> bool:
            count[0] += 1
            return count[0] > self.rrt_iterations

        ptc = ob.plannerOrTerminationCondition(
            ob.PlannerTerminationCondition(spent), ob.timedPlannerTerminationCondition(self.timeout)
        )
        solved = setup.solve(ptc)
        if not solved or not setup.haveExactSolutionPath():
            return None
        path = setup.getSolutionPath()
        setup.getPathSimplifier().simplifyMax(path)  # shortcuts until none helps (no clock)
        out = [np.array([path.getState(k)[j] for j in range(6)]) for k in range(path.getStateCount())]
        # OMPL checks motions at its own resolution; check each segment at ours as well.
        if not all(self.segment_free(a, b) for a, b in itertools.pairwise(out)):
            return None
        out[0], out[-1] = q0.copy(), q_goal.copy()
        return out

    def _cosine(self, q0: np.ndarray, q_goal: np.ndarray, method: str) -> Plan:
        """A straight move with the cosine profile ``q0 + dq (1 - cos(pi t / T)) / 2``, ``T`` the
        shortest within the velocity and acceleration limits (peak ``pi |dq| / 2T`` and
        ``pi^2 |dq| / 2T^2``), sampled at the resolution and checked."""
        dq = np.abs(q_goal - q0)
        v, a = self._limits()
        T = max(0.01, float(np.max(np.maximum(math.pi * dq / (2 * v), math.pi * np.sqrt(dq / (2 * a))))))
        n = max(2, math.ceil(T / 0.01) + 1, math.ceil(float(dq.max()) / (0.9 * self.resolution)) + 1)
        t = np.linspace(0.0, T, n)
        q = q0 + (q_goal - q0) * ((1.0 - np.cos(math.pi * t / T)) / 2.0)[:, None]
        q[-1] = q_goal
        return self._checked(t, q, q_goal, method)

    def _limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The velocity and acceleration limits ``(6,)`` used: the robot's times ``speed``."""
        v = self.speed * np.asarray(self.robot.velocity_limits, dtype=np.float64)
        a = self.speed * np.asarray(self.robot.acceleration_limits, dtype=np.float64)
        return v, a

    def _checked(self, t: np.ndarray, q: np.ndarray, q_goal: np.ndarray, method: str) -> Plan:
        """The timed samples ``q`` ``(K, 6)`` at ``t`` as a plan, if every one is within the limits
        and collision-free."""
        if not all(self.robot.within_limits(x) for x in q):
            return Plan(False, "joint limits", goal=q_goal, info={"why": "the timed path leaves the limits"})
        if any(self.robot.in_collision(x) for x in q[1:]):
            return Plan(False, "collision", goal=q_goal, info={"why": "the timed path collides"})
        return Plan(True, trajectory=Trajectory(t, q), goal=q_goal, method=method)

    def _timed(self, waypoints: list[np.ndarray], q_goal: np.ndarray, method: str) -> Plan:
        """TOPP-RA through the waypoints, sampled finely and checked again."""
        import toppra as ta
        import toppra.algorithm as algo
        import toppra.constraint as constraint

        # TOPP-RA's warnings on failed parametrisations end in a Plan reason (and its own
        # setup_logging adds a handler per call: not used).
        logging.getLogger("toppra").setLevel(logging.ERROR)
        way = np.stack(waypoints)
        if np.abs(way[-1] - way[0]).max() < 1e-9 and len(way) == 2:
            return Plan(True, trajectory=Trajectory.hold(q_goal), goal=q_goal, method=method)
        # Densify: each segment cut into pieces of at most 0.1 rad, so the spline through the
        # points stays close to the checked polyline (on a straight path it is the line).
        pts = [way[0]]
        for a, b in itertools.pairwise(way):
            n = max(1, math.ceil(float(np.abs(b - a).max()) / 0.1))
            pts += [a + (b - a) * (k / n) for k in range(1, n + 1)]
        pts = np.stack(pts)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        keep = np.concatenate([[True], np.diff(s) > 1e-12])
        pts, s = pts[keep], s[keep]
        path = ta.SplineInterpolator(s / s[-1], pts, bc_type="natural")
        v, a = self._limits()
        cons = [
            constraint.JointVelocityConstraint(np.stack([-v, v], axis=1)),
            constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1)),
        ]
        gridpoints = np.linspace(0.0, 1.0, max(50, 10 * len(pts)))
        traj = algo.TOPPRA(cons, path, gridpoints=gridpoints, parametrizer="ParametrizeConstAccel").compute_trajectory()
        if traj is None and len(way) == 2:
            # TOPP-RA fails on very short paths (its grid cannot resolve them); a straight move
            # is timed in closed form instead.
            return self._cosine(way[0], q_goal, method)
        if traj is None:
            return Plan(False, "planner timeout", goal=q_goal, info={"why": "TOPP-RA found no parametrisation"})
        # Samples: no joint moves more than the resolution between two (speed bound * dt).
        dt = min(0.01, 0.9 * self.resolution / float(v.max()))
        n = max(2, math.ceil(traj.duration / dt) + 1)
        t = np.linspace(0.0, traj.duration, n)
        q = np.asarray(traj(t), dtype=np.float64)
        q[0], q[-1] = way[0], q_goal
        steps = np.abs(np.diff(q, axis=0)).max(axis=1)
        if steps.max() > self.resolution:  # sampling too coarse for the spline's speed: refine
            k = math.ceil(steps.max() / (0.9 * self.resolution))
            t = np.linspace(0.0, traj.duration, (n - 1) * k + 1)
            q = np.asarray(traj(t), dtype=np.float64)
            q[0], q[-1] = way[0], q_goal
        return self._checked(t, q, q_goal, method)
