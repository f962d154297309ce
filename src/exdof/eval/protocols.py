"""The paper's two evaluation protocols (Sec. V-D) as lists of independent, seeded trials.

**Random pose reaching** (:class:`PoseReaching`). Before evaluation the arm of each world moves
toward random reachable 6-D camera poses and its joints and camera poses are recorded
(:func:`exdof.sim.arm_explorer.collect_arm`, seeded from ``10_000 + seed``: the evaluation
sequences are never the training sequences, which ``exdof sim collect`` records with seeds
below 10,000). A trial takes two frames of the sequence, the start and the target, whose camera
poses lie ``distance`` m apart (default 5-40 cm: every trial needs a move) and at most
``max_angle`` rad (0.8); the goal image is the view at the target. Both configurations are
collision-free for the control system's own check (self-collision and 1 cm clearance).

**Object reaching** (:class:`ObjectReaching`). On the desk of each world, an object origin in
front of the arm, and a grasp pose (the camera ``back`` m behind and ``height`` m above the
origin, pitched down by ``pitch`` rad, "holding the hands in front of the object") where the goal
image is taken with the object at the origin. Each trial then places the object uniformly in
``range_x`` (along the desk) by ``range_y`` (across it, into the room) m around the origin, and
the target pose moves with it; the arm starts from one of several predetermined start poses
(offsets in the grasp camera frame). The five objects (:data:`exdof.sim.objects.OBJECTS`) take
turns. The origin is placed so that the whole displacement range is reachable.

Each trial's numbers come from its own random generator (seeded by ``(seed, world, index)``), so
trial ``k`` is the same whatever the number of trials asked for. Poses are ``T_world_from_camera``
``(4, 4)`` (the camera body frame: x forward, y left, z up), joints ``(6,)`` rad.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from exdof.errors import ConfigError, EvalError, RobotError
from exdof.geometry import action_to_pose, kinematics

__all__ = [
    "PROTOCOLS",
    "SIM_WORLDS",
    "TRIALS",
    "ObjectReaching",
    "PoseReaching",
    "Trial",
    "make_protocol",
    "protocol_from_dict",
]

#: Seeds of evaluation sequences start here; training collections use smaller seeds.
EVAL_SEED_BASE = 10_000
#: The Sim test worlds (the arm's, as in the paper): an evaluation's worlds by default.
SIM_WORLDS = ("arm/0", "arm/1", "arm/2")
#: Trials per world of an evaluation by default.
TRIALS = 10


@dataclass(frozen=True)
class Trial:
    """One trial: where the arm starts, where the goal image is taken, and the pose to reach.

    Attributes:
        protocol: ``"pose-reaching"`` or ``"object-reaching"``.
        world: the world's name (``arm/0``, ``heldout/3``).
        index: the trial's number within the world.
        seed: the trial's own seed (the controller's random seed too).
        start_joints, goal_joints: ``(6,)`` rad; the goal image is the view at ``goal_joints``.
        target_pose: ``(16,)`` row-major ``T_world_from_camera`` to reach (for pose reaching the
            camera pose at ``goal_joints``; for object reaching the grasp pose moved with the
            object).
        object: the object's name (object reaching), else ``""``.
        origin: ``(x, y)`` of the object's origin on the desk, world m (object reaching).
        displacement: ``(dx, dy)`` of the object from the origin, world m (object reaching).
    """

    protocol: str
    world: str
    index: int
    seed: int
    start_joints: tuple[float, ...]
    goal_joints: tuple[float, ...]
    target_pose: tuple[float, ...]
    object: str = ""
    origin: tuple[float, float] = (math.nan, math.nan)
    displacement: tuple[float, float] = (math.nan, math.nan)

    @property
    def key(self) -> str:
        """A unique, sortable id: ``protocol/world/index``."""
        return f"{self.protocol}/{self.world}/{self.index:05d}"

    @property
    def target(self) -> np.ndarray:
        return np.asarray(self.target_pose, dtype=np.float64).reshape(4, 4)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def planned(
        cls,
        protocol: str,
        world: str,
        index: int,
        seed: int,
        start_joints: np.ndarray,
        goal_joints: np.ndarray,
        target: np.ndarray,
        **extra,
    ) -> Trial:
        """A trial from arrays: ``(6,)`` start and goal joints in rad, the ``(4, 4)``
        ``T_world_from_camera`` to reach; ``extra``: the object-reaching fields."""
        start, goal = (tuple(float(v) for v in q) for q in (start_joints, goal_joints))
        return cls(protocol, world, index, seed, start, goal, _flat(target), **extra)

    @classmethod
    def from_dict(cls, d: dict) -> Trial:
        tup = ("start_joints", "goal_joints", "target_pose", "origin", "displacement")
        return cls(**{k: tuple(v) if k in tup else v for k, v in d.items()})


def _trial_seed(seed: int, world: str, index: int) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(world.encode()), index]).generate_state(1)[0])


def _pose(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return action_to_pose(torch.tensor([x, y, z, roll, pitch, yaw], dtype=torch.float64)).numpy()


@functools.lru_cache(maxsize=16)
def shared_world(name: str):
    """The compiled world ``name``, one per process (planning trials and running them share it)."""
    from exdof.sim import make_world

    return make_world(name)


@functools.lru_cache(maxsize=8)
def _robot(world_name: str):
    """A SimArm of the world (no rendering; the collision copy and kinematics), cached."""
    from exdof.control import SimArm

    return SimArm(shared_world(world_name))


def _flat(T: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(T, dtype=np.float64).reshape(16))


@dataclass(frozen=True)
class PoseReaching:
    """Random pose reaching (paper Sec. V-D1); see the module docstring.

    Args:
        distance: the range of start-to-target distances, m.
        max_angle: the largest start-to-target rotation angle, rad.
        frames: frames of each world's evaluation sequence (at ``rate_hz``).
        rate_hz: the sequence's recording rate.
    """

    distance: tuple[float, float] = (0.05, 0.40)
    max_angle: float = 0.8
    frames: int = 600
    rate_hz: float = 3.0
    name: str = field(default="pose-reaching", init=False)

    def __post_init__(self) -> None:
        lo, hi = self.distance
        if not 0 <= lo < hi:
            raise ConfigError(f"distance must be a range 0 <= lo < hi (m), got {self.distance}")
        if not 0 < self.max_angle <= math.pi:
            raise ConfigError(f"max_angle must be in (0, pi], got {self.max_angle}")
        if self.frames < 2:
            raise ConfigError(f"frames must be >= 2, got {self.frames}")

    def to_dict(self) -> dict:
        return {"name": self.name, **{k: v for k, v in asdict(self).items() if k != "name"}}

    @functools.cache  # noqa: B019  (the protocol is frozen and few exist)
    def sequence(self, world: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The world's evaluation sequence: joints ``(F, 6)`` and camera poses ``(F, 4, 4)`` of
        the frames whose configuration is collision-free for the control system."""
        from exdof.sim.arm_explorer import collect_arm

        robot = _robot(world)
        run = collect_arm(robot.world, self.frames, seed=EVAL_SEED_BASE + seed, rate_hz=self.rate_hz)
        keep = np.array([robot.within_limits(q) and not robot.in_collision(q) for q in run.joints])
        return run.joints[keep], run.camera[keep]

    def trials(self, world: str, n: int, seed: int = 0, start: int = 0) -> list[Trial]:
        """Trials ``start .. start + n - 1`` of ``world``."""
        joints, cams = self.sequence(world, seed)
        p = cams[:, :3, 3]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        c = (np.einsum("iab,jab->ij", cams[:, :3, :3], cams[:, :3, :3]) - 1.0) / 2.0
        ang = np.arccos(np.clip(c, -1.0, 1.0))
        ok = (d >= self.distance[0]) & (d <= self.distance[1]) & (ang <= self.max_angle)
        pairs = np.argwhere(ok)
        if len(pairs) == 0:
            raise EvalError(
                f"{world}: no pair of sequence frames is {self.distance} m and <= {self.max_angle} rad apart; "
                "widen the ranges or record more frames"
            )
        out = []
        for k in range(start, start + n):
            s = _trial_seed(seed, world, k)
            i, j = pairs[np.random.default_rng(s).integers(len(pairs))]
            out.append(Trial.planned(self.name, world, k, s, joints[i], joints[j], cams[j]))
        return out

    def setup(self, trial: Trial, world) -> None:
        """Prepare the world for the trial (pose reaching: nothing; objects stay parked)."""


#: Predetermined start poses of object reaching: offsets (x, y, z, roll, pitch, yaw) of the
#: start camera in the grasp camera's frame (m, rad): back and up, to either side, turned.
OBJECT_STARTS = (
    (-0.12, 0.00, 0.12, 0.0, -0.35, 0.0),
    (-0.08, 0.15, 0.08, 0.0, -0.2, 0.35),
    (-0.08, -0.15, 0.08, 0.0, -0.2, -0.35),
    (-0.15, 0.08, 0.15, 0.1, -0.3, 0.2),
)


@dataclass(frozen=True)
class ObjectReaching:
    """Object reaching (paper Sec. V-D2); see the module docstring.

    Args:
        range_x, range_y: the object's displacement ranges (m), uniform and centred on the origin:
            ``x`` along the desk, ``y`` across it (into the room).
        out, lateral: the origin in the arm's base frame: ``out`` m in front of the base (the
            direction the arm reaches, into the room), ``lateral`` m along the desk.
        back, height, pitch: the grasp pose: the camera ``back`` m behind and ``height`` m above
            the origin's desk point, looking into the room pitched down by ``pitch`` rad.
        starts: start poses, offsets in the grasp camera frame (see :data:`OBJECT_STARTS`).
        objects: the objects that take turns.
    """

    range_x: float = 0.35
    range_y: float = 0.20
    out: float = 0.30
    lateral: float = -0.33
    back: float = 0.15
    height: float = 0.25
    pitch: float = 0.6
    starts: tuple[tuple[float, ...], ...] = OBJECT_STARTS
    objects: tuple[str, ...] = ("box", "can", "cup", "bottle", "toy")
    name: str = field(default="object-reaching", init=False)

    def __post_init__(self) -> None:
        from exdof.sim.objects import OBJECTS

        if self.range_x < 0 or self.range_y < 0:
            raise ConfigError(f"object ranges must be >= 0, got range_x={self.range_x}, range_y={self.range_y}")
        bad = set(self.objects) - set(OBJECTS)
        if bad or not self.objects:
            raise ConfigError(f"unknown objects {sorted(bad)}; the objects are {OBJECTS}")
        if not self.starts or any(len(s) != 6 for s in self.starts):
            raise ConfigError(
                f"starts must be one or more 6-element offsets (x, y, z, roll, pitch, yaw), got {self.starts}"
            )

    def to_dict(self) -> dict:
        return {"name": self.name, **{k: v for k, v in asdict(self).items() if k != "name"}}

    def frames(self, world: str) -> tuple[np.ndarray, np.ndarray]:
        """``(origin (3,), T_world_from_grasp (4, 4))``: the object origin on the desk (world m) and
        the grasp camera pose."""
        robot = _robot(world)
        Tb = robot.T_world_from_base
        origin = Tb @ np.array([-self.out, self.lateral, 0.0, 1.0])
        # The camera body frame looking along base -x (into the room), z up, then pitched down.
        toward_room = np.diag([-1.0, -1.0, 1.0, 1.0])
        at = _pose(-self.out + self.back, self.lateral, self.height)
        G = Tb @ at @ toward_room @ _pose(0, 0, 0, 0, self.pitch, 0)
        return origin[:3], G

    def grasp(self, world: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(origin (3,), T_world_from_grasp (4, 4), q_grasp (6,))``: :meth:`frames` and the joints of
        the grasp pose (:class:`~exdof.errors.RobotError` if it is out of reach)."""
        origin, G = self.frames(world)
        return origin, G, self._ik(world, G, "grasp pose")

    def _ik(self, world: str, T: np.ndarray, what: str) -> np.ndarray:
        from exdof.control import MotionPlanner

        goals, reason = MotionPlanner(_robot(world)).ik_goals(T, np.asarray(kinematics.READY))
        if not goals:
            raise RobotError(f"{world}: the object-reaching {what} is not reachable ({reason})")
        return goals[0]

    def trials(self, world: str, n: int, seed: int = 0, start: int = 0) -> list[Trial]:
        """Trials ``start .. start + n - 1`` of ``world``: object ``k mod 5``, start pose
        ``(k div 5) mod len(starts)``, a uniform displacement."""
        origin, G, q_goal = self.grasp(world)
        q_starts = [self._ik(world, G @ _pose(*s), f"start pose {s}") for s in self.starts]
        Tb = _robot(world).T_world_from_base
        along, across = Tb[:3, 1], -Tb[:3, 0]  # base +y runs along the desk; base -x into the room
        out = []
        for k in range(start, start + n):
            s = _trial_seed(seed, world, k)
            rng = np.random.default_rng(s)
            dx, dy = rng.uniform(-0.5, 0.5) * self.range_x, rng.uniform(-0.5, 0.5) * self.range_y
            shift = dx * along + dy * across
            T = G.copy()
            T[:3, 3] += shift
            q_start = q_starts[(k // len(self.objects)) % len(self.starts)]
            out.append(
                Trial.planned(
                    self.name,
                    world,
                    k,
                    s,
                    q_start,
                    q_goal,
                    T,
                    object=self.objects[k % len(self.objects)],
                    origin=(float(origin[0]), float(origin[1])),
                    displacement=(float(shift[0]), float(shift[1])),
                )
            )
        return out

    def setup(self, trial: Trial, world) -> None:
        """Put the trial's object at the origin (the others parked); :meth:`displace` moves it."""
        from exdof.sim.objects import OBJECTS

        for name in OBJECTS:
            world.park_object(name)
        world.place_object(trial.object, *trial.origin)

    def displace(self, trial: Trial, world) -> None:
        """Move the object by the trial's displacement (after the goal image is taken)."""
        x, y = trial.origin
        dx, dy = trial.displacement
        world.place_object(trial.object, x + dx, y + dy)


PROTOCOLS = {"pose-reaching": PoseReaching, "object-reaching": ObjectReaching}


def make_protocol(name: str, **options) -> PoseReaching | ObjectReaching:
    """The protocol ``name`` (``pose-reaching`` or ``object-reaching``) with ``options``."""
    if name not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {name!r}; protocols: {sorted(PROTOCOLS)}")
    cls = PROTOCOLS[name]
    known = {f for f in cls.__dataclass_fields__ if f != "name"}
    bad = set(options) - known
    if bad:
        raise ConfigError(f"{name} has no options {sorted(bad)}; its options: {sorted(known)}")
    return cls(**{k: _tuples(v) for k, v in options.items()})


def protocol_from_dict(d: dict) -> PoseReaching | ObjectReaching:
    """The protocol of ``{"name": ..., **options}`` (an evaluation config's, or a JSON one)."""
    return make_protocol(d["name"], **{k: v for k, v in d.items() if k != "name"})


def _tuples(v):
    """Lists (from JSON) as tuples, nested: protocol options stay hashable."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list | tuple) else v
