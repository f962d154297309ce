"""An object carried in front of the wheeled robot, wandering against the scene: ObjNet's data.

ObjNet has to follow the object in its RoI where the object moved and the rest of the scene did
not (object reaching hands over to it once EnvNet has aligned the scene). In a static wheeled
world the RoI and the rest of the view always ask for the same motion, so a network trained on
them learns to align the scene (docs/ablation.md, "What ObjNet reads"). In this collection one of
the objects rides in front of the robot's camera, 18-32 cm away and below it, as an object
before the arm's gripper is (19-25 cm at the object trials' grasp poses), and wanders on its own
in the floor's plane (a smooth random walk of up to 8 cm and 0.2 rad about its place), while the
robot explores as usual.

The episode's odometry (``base_pose``) is then the robot's base pose *in the object's frame*:
the motion that keeps the object where it was in the view, which is what ObjNet has to output,
while the scene in the images moves with the robot's real motion (``camera_pose`` stays the
camera's pose in the world). Both are planar, so VCR and the action DoF expansion apply as to
any wheeled data. ``focus`` is the object's centre in the camera body frame per frame, so that
training can turn the virtual camera until the object lies in the RoI
(:func:`exdof.data.samples.augment`).

Frames: base frame x forward, y left, z up, on the floor; camera body frame as everywhere
(x forward, y left, z up); planar poses ``(x, y, yaw)`` in metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from exdof.errors import ConfigError
from exdof.geometry import invert_pose, planar_to_pose, pose_to_planar
from exdof.sim.objects import CENTRE_HEIGHT, OBJECTS

__all__ = ["CarriedTrack", "CarryConfig", "carried_track", "paced", "seen_from"]


@dataclass(frozen=True)
class CarryConfig:
    """How the carried object rides and wanders.

    Attributes:
        segment: frames per episode; each segment carries one object (drawn at random) at one
            place in front of the camera, so a window never spans two objects.
        distance: (min, max) of the distance from the camera to the object's centre (m).
        elevation: (min, max) of the angle of the object's centre below the camera's forward
            axis (rad), in the camera's x-z plane before the azimuth.
        azimuth: (min, max) of its angle left of the forward axis (rad).
        radius: the furthest the object wanders from its place, in the floor's plane (m).
        yaw: the most it turns from its heading (rad).
        speed: the standard deviation of each component (x, y) of its wandering velocity
            (m/s), smooth over ``tau`` s; it turns its velocity back where it reaches ``radius``.
        yaw_rate: the same for its turning (rad/s).
        tau: the correlation time of the wandering velocities (s).
        still: the share of segments in which the robot stands still (at the segment's first
            pose) while the object wanders: the scene then matches from frame to frame and
            only the object moves, as where object reaching hands over to ObjNet.
        tray: in the segments where the robot stands still (``still``) or creeps (``pace`` < 1),
            the object stands on a wooden tray laid under its place and fixed in the world
            (:func:`exdof.sim.objects.add_tray`, 5 cm beyond the object along the robot's
            heading): a near surface that moves with the scene while the object wanders on it,
            as the desk does under an object before the arm's gripper.
        pace: in the other segments, the robot's motion scaled to this share of the explored
            one (:func:`paced`): the scene then moves a little while the object wanders, as on
            the way from the handover to a displaced object; 1: as explored.
        still_pace: in the ``still`` segments, the robot creeps at this share of the explored
            motion instead of standing still, while the object stays where it was placed in the
            world (its wander is in the world, not carried; :func:`seen_from`): the scene then
            shifts a little and the object moves against it on its own, as part of the way to a
            displaced object, where the desk has moved a third of the way and the object two
            thirds; 0: the robot stands still.
    """

    segment: int = 60
    distance: tuple[float, float] = (0.18, 0.32)
    elevation: tuple[float, float] = (0.15, 0.7)
    azimuth: tuple[float, float] = (-0.6, 0.6)
    radius: float = 0.08
    yaw: float = 0.2
    speed: float = 0.15
    yaw_rate: float = 0.3
    tau: float = 1.0
    still: float = 0.0
    tray: bool = False
    pace: float = 1.0
    still_pace: float = 0.0

    def __post_init__(self) -> None:
        for name in ("distance", "elevation", "azimuth"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ConfigError(f"carry {name} is (min, max), got {(lo, hi)}")
        if self.segment < 2:
            raise ConfigError(f"carry segment must be >= 2 frames, got {self.segment}")
        if min(self.distance) <= self.radius:
            raise ConfigError(f"the object would reach the camera: distance {self.distance}, radius {self.radius}")
        if not 0.0 <= self.still <= 1.0:
            raise ConfigError(f"carry still is a share in [0, 1], got {self.still}")
        if not 0.0 < self.pace <= 1.0:
            raise ConfigError(f"carry pace is a share of the explored motion in (0, 1], got {self.pace}")
        if not 0.0 <= self.still_pace < 1.0:
            raise ConfigError(f"carry still_pace is a share of the explored motion in [0, 1), got {self.still_pace}")
        if min(self.radius, self.yaw, self.speed, self.yaw_rate) < 0 or self.tau <= 0:
            raise ConfigError("carry radius, yaw, speed and yaw_rate must be >= 0 and tau > 0")


def paced(base: np.ndarray, pace: float) -> np.ndarray:
    """``(T, 3)`` planar poses (x, y, yaw; m, rad) whose motion from the first is ``pace`` times
    that of ``base`` ``(T, 3)``: each frame's translation and heading change in the first
    frame's base frame are scaled by ``pace`` and composed onto the first pose. With a small
    ``pace`` the robot stays within ``pace`` times its path's reach of where it started."""
    B = planar_to_pose(torch.as_tensor(np.asarray(base, dtype=np.float64)))  # (T, 4, 4)
    motion = pose_to_planar(invert_pose(B[:1]) @ B)  # in the first base frame, heading wrapped
    return pose_to_planar(B[:1] @ planar_to_pose(pace * motion)).numpy()


@dataclass
class CarriedTrack:
    """One segment's carried object.

    Attributes:
        object: its name (:data:`~exdof.sim.objects.OBJECTS`).
        world: ``(T, 3)`` its planar pose in the world per frame (x, y, yaw); ``z`` the height of
            its base above the floor (m), constant.
        base_in_object: ``(T, 3)`` the robot's base pose in the object's frame (the odometry).
        focus: ``(T, 3)`` the object's centre in the camera body frame (m).
    """

    object: str
    world: np.ndarray
    z: float
    base_in_object: np.ndarray
    focus: np.ndarray


def _walk(n: int, dt: float, sigma: float, bound: float, tau: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    """``(n, dims)``: a smooth random walk (Ornstein-Uhlenbeck velocity of std ``sigma``,
    correlation time ``tau``) from 0, reflected at ``|x| <= bound`` (the norm over ``dims``)."""
    a = math.exp(-dt / tau)
    v = rng.normal(0.0, sigma, dims)
    x = np.zeros((n, dims))
    for k in range(1, n):
        v = a * v + math.sqrt(1 - a * a) * rng.normal(0.0, sigma, dims)
        p = x[k - 1] + v * dt
        r = float(np.linalg.norm(p))
        if r > bound:  # reflect inward, and turn the velocity back
            p = p * (2 * bound / r - 1) if r < 2 * bound else p * (bound / r)
            v = -v
        x[k] = p
    return x


def carried_track(
    base: np.ndarray, T_c: np.ndarray, rate_hz: float, rng: np.random.Generator, config: CarryConfig | None = None
) -> CarriedTrack:
    """The carried object of one segment of the robot's planar base poses ``base`` ``(T, 3)``
    (world), for a camera mounted at ``T_c`` (``T_base_from_camera``, 4x4) and frames at
    ``rate_hz``."""
    cfg = config or CarryConfig()
    base = np.asarray(base, dtype=np.float64)
    n = base.shape[0]
    name = OBJECTS[int(rng.integers(len(OBJECTS)))]
    d, el, az = (rng.uniform(*r) for r in (cfg.distance, cfg.elevation, cfg.azimuth))
    centre_cam = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el), 1 / d])
    centre_base = np.asarray(T_c, dtype=np.float64) @ centre_cam  # homogeneous (4,)
    dt = 1.0 / rate_hz
    shift = _walk(n, dt, cfg.speed, cfg.radius, cfg.tau, rng, 2)
    turn = _walk(n, dt, cfg.yaw_rate, cfg.yaw, cfg.tau, rng, 1)[:, 0]
    heading = rng.uniform(-math.pi, math.pi)
    in_base = np.stack([centre_base[0] + shift[:, 0], centre_base[1] + shift[:, 1], heading + turn], -1)
    z = float(centre_base[2] - CENTRE_HEIGHT[name])
    centre = np.concatenate([in_base[:, :2], np.full((n, 1), centre_base[2]), np.ones((n, 1))], 1)
    focus = (np.linalg.inv(np.asarray(T_c, dtype=np.float64)) @ centre[..., None])[:, :3, 0]
    B, P = (planar_to_pose(torch.from_numpy(p)) for p in (base, in_base))  # (T, 4, 4) float64
    return CarriedTrack(
        object=name,
        world=pose_to_planar(B @ P).numpy(),
        z=z,
        base_in_object=pose_to_planar(invert_pose(P)).numpy(),
        focus=focus,
    )


def seen_from(track: CarriedTrack, base: np.ndarray, T_c: np.ndarray) -> CarriedTrack:
    """``track``'s object where it is in the world (its ``world`` poses and ``z``), seen by the
    robot along other planar base poses ``base`` ``(T, 3)`` (world) with the camera mounted at
    ``T_c``: the odometry (``base_in_object``) and the ``focus`` for that path."""
    B, W = (planar_to_pose(torch.as_tensor(np.asarray(p, dtype=np.float64))) for p in (base, track.world))
    centre = W[:, :, 3].clone()  # the object's centre in the world, homogeneous (T, 4)
    centre[:, 2] = track.z + CENTRE_HEIGHT[track.object]
    in_camera = invert_pose(torch.as_tensor(np.asarray(T_c, dtype=np.float64))) @ invert_pose(B)
    return CarriedTrack(
        object=track.object,
        world=track.world,
        z=track.z,
        base_in_object=pose_to_planar(invert_pose(W) @ B).numpy(),
        focus=(in_camera @ centre[..., None])[:, :3, 0].numpy(),
    )
