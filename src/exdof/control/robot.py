"""The robot the control system drives: the :class:`Robot` interface and :class:`SimArm`, the
simulated UR3e with the dual-fisheye camera at its end-effector.

Everything above this module (planner, controllers, evaluation) sees only :class:`Robot`: joint
angles and limits, the camera's pose and image, a collision query and ``execute(trajectory)``.
A real arm (a UR3e over RTDE) implements the same methods; only :class:`SimArm` knows MuJoCo.

Frames: ``T_world_from_base`` is the arm's DH frame {0} in the world, ``forward_kinematics(q)`` the
flange {6} in the base frame, ``T_flange_from_camera`` the camera body frame (x forward along the
tool axis, y left, z up) on the flange. Joint angles in radians, lengths in metres, time in s.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field

import numpy as np

from exdof.errors import RobotError, ShapeError
from exdof.geometry import DualFisheye
from exdof.geometry import kinematics as ur3e
from exdof.models.nets import LENS_SIZE

__all__ = ["Execution", "Robot", "SimArm", "Trajectory"]


@dataclass(frozen=True)
class Trajectory:
    """A timed joint path: samples ``q`` ``(K, 6)`` (rad) at times ``t`` ``(K,)`` (s, from 0,
    increasing), to be followed by linear interpolation between samples."""

    t: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        t, q = np.asarray(self.t, dtype=np.float64), np.asarray(self.q, dtype=np.float64)
        if t.ndim != 1 or q.shape != (t.shape[0], 6) or t.shape[0] < 1:
            raise ShapeError(f"a trajectory needs t (K,) and q (K, 6) with K >= 1, got {t.shape} and {q.shape}")
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise RobotError("trajectory times and joints must be finite")
        if t[0] != 0.0 or (np.diff(t) <= 0).any():
            raise RobotError(
                f"trajectory times must start at 0 and increase, got t[0] = {t[0]} and "
                f"{int((np.diff(t) <= 0).sum())} steps that do not increase"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, s: float | np.ndarray) -> np.ndarray:
        """Joints at time(s) ``s`` (clamped to the trajectory): ``(6,)`` or ``(len(s), 6)``."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.duration)
        out = np.stack([np.interp(s, self.t, self.q[:, j]) for j in range(6)], axis=-1)
        return out

    def velocity(self) -> np.ndarray:
        """Joint velocities ``(K, 6)`` (rad/s) at the samples (finite differences; zero for a
        single sample)."""
        if len(self.t) < 2:
            return np.zeros_like(self.q)
        return np.gradient(self.q, self.t, axis=0)

    @classmethod
    def hold(cls, q: np.ndarray) -> Trajectory:
        """Stay at ``q``."""
        return cls(np.zeros(1), np.asarray(q, dtype=np.float64)[None])


@dataclass(frozen=True)
class Execution:
    """What ``execute`` did: simulated (or wall) time spent ``duration`` (s, settling included),
    the largest joint tracking error on the way ``tracking_error`` (rad), the final joints, and
    whether the arm touched anything (``contact``)."""

    duration: float
    tracking_error: float
    joints: np.ndarray
    contact: bool = False
    info: dict = field(default_factory=dict)


class Robot(abc.ABC):
    """A 6-joint arm with a dual-fisheye camera at its end-effector.

    Subclasses set ``camera`` (the :class:`~exdof.geometry.DualFisheye` model of the camera),
    ``T_world_from_base`` ``(4, 4)``, ``T_flange_from_camera`` ``(4, 4)``, ``joint_limits`` ``(6, 2)`` rad,
    ``velocity_limits`` and ``acceleration_limits`` ``(6,)`` (rad/s, rad/s^2), and implement the
    abstract methods. The kinematics are ``model``'s (a :class:`~exdof.geometry.kinematics.URModel`,
    the UR3e by default).
    """

    camera: DualFisheye
    model: ur3e.URModel = ur3e.UR3E
    T_world_from_base: np.ndarray
    T_flange_from_camera: np.ndarray = ur3e.T_FLANGE_FROM_CAMERA
    joint_limits: np.ndarray = np.array(ur3e.JOINT_LIMITS)
    velocity_limits: np.ndarray = np.array(ur3e.JOINT_VELOCITY_LIMITS)
    acceleration_limits: np.ndarray = np.array(ur3e.JOINT_ACCELERATION_LIMITS)

    # ------------------------------------------------------------------ state and sensing
    @property
    @abc.abstractmethod
    def joints(self) -> np.ndarray:
        """The measured joint angles ``(6,)``, rad."""

    @property
    @abc.abstractmethod
    def camera_pose(self) -> np.ndarray:
        """``T_world_from_camera`` ``(4, 4)``: the camera body frame in the world, as measured."""

    @abc.abstractmethod
    def reset(self, q: np.ndarray) -> None:
        """Put the arm at rest at joints ``q`` ``(6,)`` (a simulator places it; a real arm moves
        there, e.g. by a planned trajectory)."""

    def wait(self, seconds: float) -> None:
        """Hold the current setpoint for ``seconds`` (the rest of a control period)."""
        time.sleep(seconds)

    @abc.abstractmethod
    def image(self) -> np.ndarray:
        """The current dual-fisheye view ``(H, 2H, 3)`` uint8 (front lens left)."""

    @abc.abstractmethod
    def in_collision(self, q: np.ndarray) -> bool:
        """Whether joint configuration ``q`` ``(6,)`` touches the environment or the arm itself."""

    @abc.abstractmethod
    def execute(self, trajectory: Trajectory) -> Execution:
        """Follow ``trajectory`` (from the current joints) and return when the arm has settled."""

    def static_mask(self) -> np.ndarray:
        """``(H, 2H)`` bool: pixels that show parts rigid with the camera (gripper, flange), which
        every loss and cost leaves out. Default: none."""
        H = self.camera.size
        return np.zeros((H, 2 * H), dtype=bool)

    def self_mask(self) -> np.ndarray:
        """``(H, 2H)`` bool: pixels of the current view that show the robot itself (any link).
        Default: the static mask."""
        return self.static_mask()

    # ------------------------------------------------------------------ kinematics
    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """``T_base_from_flange`` ``(..., 4, 4)`` of joints ``(..., 6)``."""
        return self.model.forward(q)

    def inverse_kinematics(self, T_base_from_flange: np.ndarray) -> np.ndarray:
        """Every analytic solution ``(n, 6)`` of flange pose ``T_base_from_flange`` (each joint in
        (-pi, pi]; the planner chooses among their 2 pi equivalents)."""
        return self.model.inverse(T_base_from_flange)

    def camera_pose_at(self, q: np.ndarray) -> np.ndarray:
        """``T_world_from_camera`` ``(..., 4, 4)`` that joints ``q`` ``(..., 6)`` put the camera at."""
        return self.T_world_from_base @ self.forward_kinematics(q) @ self.T_flange_from_camera

    def within_limits(self, q: np.ndarray) -> bool:
        q = np.asarray(q)
        return bool(((q >= self.joint_limits[:, 0]) & (q <= self.joint_limits[:, 1])).all())


class SimArm(Robot):
    """The UR3e of a simulated world (``arm/*``, ``heldout/*``), camera at the end-effector.

    ``execute`` runs the arm's position actuators through the trajectory in simulated time (the
    physics steps at the model's timestep, the setpoint interpolated between trajectory
    samples), then holds the last setpoint until the joints settle (within ``settle_tol`` rad
    and ``settle_tol`` rad/s, at most ``settle_max`` s). Collision queries use a copy of the
    world in which the arm's links also collide with each other (parent-child pairs excluded,
    as are the pairs that touch in the arm's home configuration by construction), padded by
    ``clearance`` metres.

    Args:
        world: a :class:`~exdof.sim.World` with an arm.
        camera: the camera model to render with (default: equidistant 180 deg,
            :data:`~exdof.models.nets.LENS_SIZE` px per lens: 64, the ``cpu`` preset's).
        clearance: the minimum distance (m) between the arm and anything a query accepts.
    """

    def __init__(
        self,
        world,
        camera: DualFisheye | None = None,
        clearance: float = 0.01,
        settle_tol: float = 5e-4,
        settle_max: float = 1.0,
    ) -> None:
        import mujoco

        world.check_arm()
        self._mj = mujoco
        self.world = world
        self.camera = camera if camera is not None else DualFisheye(LENS_SIZE)
        self.T_world_from_base = world.arm_base_pose()
        self.clearance, self.settle_tol, self.settle_max = clearance, settle_tol, settle_max
        m = world.model
        self._qadr = np.array([m.joint(f"ur3e_{n}").qposadr[0] for n in ur3e.JOINT_NAMES])
        self._dadr = np.array([m.joint(f"ur3e_{n}").dofadr[0] for n in ur3e.JOINT_NAMES])
        self._act = np.array([m.actuator(f"ur3e_{n}_act").id for n in ur3e.JOINT_NAMES])
        self._site = m.site("ur3e_camera").id
        self._arm_geoms = np.flatnonzero(m.geom_contype == 2)
        # Velocity feed-forward for the position servos: force = kp (ctrl - q) - kv qd - b qd, so
        # a setpoint led by (kv + b) / kp times the desired velocity tracks without lag.
        kp = m.actuator_gainprm[self._act, 0]
        self._lead = (-m.actuator_biasprm[self._act, 2] + m.dof_damping[self._dadr]) / kp
        self._build_collision_model()
        self._mask: np.ndarray | None = None
        # The rest state of everything that is not an arm joint (the gripper's fingers).
        key = m.key("home").id if m.nkey and "home" in [m.key(i).name for i in range(m.nkey)] else None
        self._rest_qpos = m.key_qpos[key].copy() if key is not None else m.qpos0.copy()
        self._rest_ctrl = m.key_ctrl[key].copy() if key is not None else np.zeros(m.nu)

    def _build_collision_model(self) -> None:
        """A copy of the world's model in which arm links collide with each other too."""
        mujoco = self._mj
        spec = self.world.spec.copy()
        arm = set()
        for g in spec.geoms:
            if g.contype == 2:  # the arm's geoms (see exdof.sim.ur3e.add_ur3e)
                g.contype, g.conaffinity = 2 | 4, 1 | 4
                g.margin = self.clearance
                arm.add(g.parent.name)
        model = spec.compile()
        data = mujoco.MjData(model)
        qadr = np.array([model.joint(f"ur3e_{n}").qposadr[0] for n in ur3e.JOINT_NAMES])
        # Pairs of links that touch at home touch everywhere near it by construction (joint
        # housings): exclude them, as an SRDF's "adjacent" pairs are.
        data.qpos[qadr] = ur3e.HOME
        mujoco.mj_forward(model, data)
        pairs = set()
        for c in data.contact[: data.ncon]:
            b1, b2 = model.body(model.geom_bodyid[c.geom1]).name, model.body(model.geom_bodyid[c.geom2]).name
            if b1 in arm and b2 in arm:
                pairs.add(tuple(sorted((b1, b2))))
        for b1, b2 in sorted(pairs):
            spec.add_exclude(bodyname1=b1, bodyname2=b2)
        self._cmodel = spec.compile()
        self._cdata = mujoco.MjData(self._cmodel)
        self._cqadr = qadr
        self.excluded_pairs = sorted(pairs)

    # ------------------------------------------------------------------ Robot
    @property
    def joints(self) -> np.ndarray:
        return self.world.data.qpos[self._qadr].copy()

    @property
    def camera_pose(self) -> np.ndarray:
        d = self.world.data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self._site].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self._site]
        return T

    def reset(self, q: np.ndarray) -> None:
        """Put the arm at rest at joints ``q`` ``(6,)`` (rad), setpoints included; what happens
        next depends on ``q`` only (not on earlier motion)."""
        q = self._check_q(q)
        if not self.within_limits(q):
            raise RobotError(f"joints {np.round(q, 3).tolist()} are outside the limits")
        m, d = self.world.model, self.world.data
        # Everything else (the fingers) back at rest, and the solver's warm start cleared (it
        # carries the previous motion into the next steps): a reset state evolves the same
        # whatever ran before it.
        d.qpos[:] = self._rest_qpos
        d.ctrl[:] = self._rest_ctrl
        d.qpos[self._qadr] = q
        d.qvel[:] = 0.0
        d.ctrl[self._act] = q
        d.qacc_warmstart[:] = 0.0
        self._mj.mj_forward(m, d)

    def image(self) -> np.ndarray:
        return self.world.render(self.camera_pose, self.camera)

    def static_mask(self) -> np.ndarray:
        if self._mask is None:  # rigid with the camera: the same in every configuration
            self._mask = self.world.robot_mask(self.camera_pose, self.camera, end_effector=True)
        return self._mask

    def self_mask(self) -> np.ndarray:
        return self.world.robot_mask(self.camera_pose, self.camera)

    def in_collision(self, q: np.ndarray) -> bool:
        q = self._check_q(q)
        m, d = self._cmodel, self._cdata
        d.qpos[self._cqadr] = q
        d.mocap_pos[:] = self.world.data.mocap_pos  # objects where the world has them
        d.mocap_quat[:] = self.world.data.mocap_quat
        self._mj.mj_kinematics(m, d)
        self._mj.mj_collision(m, d)
        return bool(d.ncon > 0)

    def execute(self, trajectory: Trajectory) -> Execution:
        mujoco = self._mj
        m, d = self.world.model, self.world.data
        q0 = self.joints
        if np.abs(trajectory.q[0] - q0).max() > 0.01:
            raise RobotError(
                f"the trajectory starts {np.abs(trajectory.q[0] - q0).max():.3f} rad away from the current joints"
            )
        if not all(self.within_limits(q) for q in trajectory.q):
            raise RobotError("the trajectory leaves the joint limits")
        dt = m.opt.timestep
        n_track = int(np.ceil(trajectory.duration / dt))
        n_settle = int(np.ceil(self.settle_max / dt))
        err, contact, steps = 0.0, False, 0
        goal = trajectory.q[-1]
        # The setpoints of the tracking phase at once: the reference and its velocity lead.
        s = (np.arange(n_track) + 1) * dt
        refs = trajectory.at(s)
        v_ref = trajectory.velocity()
        setpoints = refs + np.stack([np.interp(s, trajectory.t, v_ref[:, j]) for j in range(6)], -1) * self._lead
        for k in range(n_track + n_settle):
            ref = refs[k] if k < n_track else goal
            d.ctrl[self._act] = setpoints[k] if k < n_track else goal
            mujoco.mj_step(m, d)
            steps += 1
            q, qd = d.qpos[self._qadr], d.qvel[self._dadr]
            err = max(err, float(np.abs(q - ref).max()))
            contact = contact or any(
                d.contact[i].geom1 in self._arm_geoms or d.contact[i].geom2 in self._arm_geoms for i in range(d.ncon)
            )
            if k >= n_track and np.abs(q - goal).max() < self.settle_tol and np.abs(qd).max() < self.settle_tol:
                break
        mujoco.mj_kinematics(m, d)  # poses of the state reached (mj_step leaves the previous ones)
        mujoco.mj_comPos(m, d)
        return Execution(duration=steps * dt, tracking_error=err, joints=self.joints, contact=contact)

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass holding the current setpoints (a control
        period's remainder)."""
        m, d = self.world.model, self.world.data
        for _ in range(round(seconds / m.opt.timestep)):
            self._mj.mj_step(m, d)
        self._mj.mj_kinematics(m, d)

    @staticmethod
    def _check_q(q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise ShapeError(f"joints must be 6 finite angles (rad), got {q.shape}")
        return q

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.world.data.time)
