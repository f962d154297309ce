"""Safety limits of a real arm, enforced on every command before it leaves.

:class:`SafetyLimits` holds what a motion may do: joint limits (the arm's, or tighter), joint
speed and acceleration caps, a cap on the camera's speed, a workspace box and keep-out planes
(the desk) that every part of the arm stays inside by a margin, and no self-collision.
:meth:`SafetyLimits.check_commands` checks the exact joint commands a trajectory is streamed as
(one per servo period) and raises :class:`~exdof.errors.SafetyViolation` on the first that breaks
one; :meth:`SafetyLimits.configuration_reason` checks one configuration (the planner's collision
query on a real arm).

The arm's geometry is a capsule per link (:meth:`~exdof.geometry.kinematics.URModel.link_capsules`:
the DH chain with the upper arm's and forearm's sideways offsets, the model's radii) and the tool
(flange to camera) as a capsule of ``tool_radius``. Frames: everything is in the arm's base frame
(DH frame {0}: z up, on the mounting surface), metres, radians, seconds. The base column (frame
{0} up to the shoulder) cannot move: it is exempt from the box and planes and checked for
self-collision.

A box and planes are convex, so a capsule is inside them exactly when both ends of its segment
are inside by its radius: checking the segment ends at every command is exact, and the commands
are at most one servo period apart (under the speed cap, ~2 mm of motion at 500 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from exdof.errors import ConfigError, SafetyViolation, ShapeError
from exdof.geometry.kinematics import HOME, READY, UR3E, URModel

__all__ = [
    "ACCEL_WINDOW",
    "VIOLATIONS",
    "Plane",
    "SafetyLimits",
    "accel_window_periods",
    "segment_distances",
    "streamed_accelerations",
]

#: The highest camera speed a safety file may allow (m/s): a UR e-series' TCP speed limit range
#: tops out at 5 m/s, its collaborative defaults are 0.25-1.5.
MAX_TOOL_SPEED = 1.5
#: The reasons a :class:`~exdof.errors.SafetyViolation` gives.
VIOLATIONS = (
    "not finite",
    "start",
    "joint limits",
    "joint speed",
    "joint acceleration",
    "tool speed",
    "workspace",
    "keep-out",
    "self-collision",
)


@dataclass(frozen=True)
class Plane:
    """A keep-out half-space: every part of the arm keeps ``normal . p >= offset`` (base frame, m)
    plus its radius and the margin. ``normal`` is normalised. The desk the arm stands on is
    ``Plane((0, 0, 1), 0.0)``; a wall 0.4 m in front of the base (the arm reaches along the base's
    -x) is ``Plane((1, 0, 0), -0.4)``."""

    normal: tuple[float, float, float]
    offset: float
    name: str = "plane"

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=np.float64)
        if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
            raise ConfigError(f"a keep-out plane needs a finite non-zero normal (3,), got {self.normal}")
        object.__setattr__(self, "normal", tuple(float(v) for v in n / np.linalg.norm(n)))
        if not math.isfinite(self.offset):
            raise ConfigError(f"a keep-out plane's offset must be finite (m), got {self.offset}")


def _default_planes() -> tuple[Plane, ...]:
    return (Plane((0.0, 0.0, 1.0), 0.0, "desk"),)


@dataclass(frozen=True)
class SafetyLimits:
    """What a real arm's motion may do; the defaults are conservative for a UR3e on a desk.

    Attributes:
        model: the arm's kinematics (the UR3e by default).
        joint_limits: ``(6, 2)`` rad, within the model's; default: the model's.
        joint_speed: ``(6,)`` rad/s caps (default 1.0 rad/s each, about URScript's ``movej``
            default; the UR3e's maxima are 3.1-6.3).
        joint_acceleration: ``(6,)`` rad/s^2 caps (default 1.4, URScript's ``movej`` default).
        tool_speed: m/s cap on the camera's speed (default 0.25 m/s, UR's collaborative
            default for reduced mode).
        workspace: ``((x, y, z) low, (x, y, z) high)`` base-frame box every moving part stays in
            (default: 0.75 m around the base, 0.9 m up, which holds the UR3e's reach).
        planes: keep-out half-spaces (default: the desk, z >= 0).
        margin: m, the clearance kept from the box, the planes, and between links.
        tool_radius: m, the radius of the tool capsule (flange to camera: camera, holder,
            gripper; default 0.06).
        start_tolerance: rad, how far the first command may be from the measured joints.
        rate_tolerance: relative slack on the speed and acceleration caps for sampling noise
            (default 2%).
    """

    model: URModel = UR3E
    joint_limits: tuple[tuple[float, float], ...] | None = None
    joint_speed: tuple[float, ...] = (1.0,) * 6
    joint_acceleration: tuple[float, ...] = (1.4,) * 6
    tool_speed: float = 0.25
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (-0.75, -0.75, -0.05),
        (0.75, 0.75, 0.9),
    )
    planes: tuple[Plane, ...] = field(default_factory=_default_planes)
    margin: float = 0.01
    tool_radius: float = 0.06
    start_tolerance: float = 0.01
    rate_tolerance: float = 0.02
    #: The self-collision pairs per camera mount (filled on first use; not a setting).
    _pairs_cache: dict[bytes, np.ndarray] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        model_limits = np.asarray(self.model.joint_limits, dtype=np.float64)
        lim = model_limits if self.joint_limits is None else np.asarray(self.joint_limits, dtype=np.float64)
        if lim.shape != (6, 2) or not np.isfinite(lim).all() or (lim[:, 0] >= lim[:, 1]).any():
            raise ConfigError(f"joint_limits must be (6, 2) finite (low < high) rad, got {self.joint_limits}")
        if (lim[:, 0] < model_limits[:, 0] - 1e-9).any() or (lim[:, 1] > model_limits[:, 1] + 1e-9).any():
            raise ConfigError(
                f"joint_limits {np.round(lim, 3).tolist()} reach beyond the {self.model.name}'s "
                f"{np.round(model_limits, 3).tolist()}: only tighter limits are allowed"
            )
        object.__setattr__(self, "joint_limits", tuple(map(tuple, lim.tolist())))
        for name, caps, top in (
            ("joint_speed", self.joint_speed, self.model.velocity_limits),
            ("joint_acceleration", self.joint_acceleration, (math.inf,) * 6),
        ):
            c = np.asarray(caps, dtype=np.float64)
            if c.shape != (6,) or not np.isfinite(c).all() or (c <= 0).any():
                raise ConfigError(f"{name} must be 6 positive finite caps, got {caps}")
            if (c > np.asarray(top) + 1e-9).any():
                raise ConfigError(f"{name} {c.tolist()} exceeds the {self.model.name}'s maxima {list(top)}")
            object.__setattr__(self, name, tuple(c.tolist()))
        lo, hi = (np.asarray(b, dtype=np.float64) for b in self.workspace)
        if lo.shape != (3,) or hi.shape != (3,) or not (lo < hi).all():
            raise ConfigError(
                f"workspace must be ((x, y, z) low, (x, y, z) high) with low < high, got {self.workspace}"
            )
        for name in ("tool_speed", "tool_radius", "start_tolerance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (self.margin >= 0 and 0 <= self.rate_tolerance <= 0.1):
            raise ConfigError(
                f"margin must be >= 0 and rate_tolerance in [0, 0.1], got {self.margin}, {self.rate_tolerance}"
            )
        if self.tool_speed > MAX_TOOL_SPEED:
            raise ConfigError(f"tool_speed {self.tool_speed} m/s exceeds {MAX_TOOL_SPEED} m/s (a UR's TCP speed limit)")

    # ------------------------------------------------------------------ geometry
    def capsules(self, q: np.ndarray, T_flange_from_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arm's capsules at joints ``q`` ``(K, 6)``: segment ends ``a``, ``b`` ``(K, 9, 3)``
        in the base frame (m) and radii ``(9,)``: the links
        (:meth:`~exdof.geometry.kinematics.URModel.link_capsules`, the fixed base column first)
        and the tool (flange to camera) last."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        a, b, radii = self.model.link_capsules(q)
        F = self.model.forward(q)
        cam = (F @ np.asarray(T_flange_from_camera, dtype=np.float64))[:, :3, 3]
        a = np.concatenate([a, F[:, None, :3, 3]], axis=1)
        b = np.concatenate([b, cam[:, None]], axis=1)
        return a, b, np.array([*radii, self.tool_radius])

    def _self_pairs(self, T_flange_from_camera: np.ndarray) -> np.ndarray:
        """``(P, 2)`` capsule pairs checked for self-collision: all but neighbours and those that
        touch in the home and ready configurations by construction (as an SRDF's disabled pairs)."""
        a, b, r = self.capsules(np.array([HOME, READY]), T_flange_from_camera)
        S = len(r)
        pairs = np.array([(i, j) for i in range(S) for j in range(i + 2, S)])
        d = segment_distances(a[:, pairs[:, 0]], b[:, pairs[:, 0]], a[:, pairs[:, 1]], b[:, pairs[:, 1]])
        # 2 cm of slack: pairs that sit at the threshold by construction (the wrist segments are
        # perpendicular to the link between them) would flip on rounding.
        touching = (d < (r[pairs[:, 0]] + r[pairs[:, 1]] + self.margin + 0.02)[None]).any(axis=0)
        return pairs[~touching]

    # ------------------------------------------------------------------ checks
    def configuration_reasons(self, q: np.ndarray, T_flange_from_camera: np.ndarray) -> list[tuple[int, str]]:
        """``(k, reason)`` of every configuration ``q`` ``(K, 6)`` that breaks a limit, the box,
        a plane or collides with itself (the first reason each; ``[]`` when all are safe)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        bad: dict[int, str] = {int(k): "not finite" for k in np.flatnonzero(~np.isfinite(q).all(axis=1))}
        q = np.where(np.isfinite(q), q, 0.0)
        lim = np.asarray(self.joint_limits)
        out = ((q < lim[:, 0]) | (q > lim[:, 1])).any(axis=1)
        for k in np.flatnonzero(out):
            bad.setdefault(int(k), "joint limits")
        a, b, r = self.capsules(q, T_flange_from_camera)
        # The box and the planes: every capsule but the base column (it stands on the desk).
        ends = np.concatenate([a[:, 1:], b[:, 1:]], axis=1)  # (K, 2 (S - 1), 3)
        rr = np.concatenate([r[1:], r[1:]]) + self.margin
        lo, hi = (np.asarray(v) for v in self.workspace)
        outside = ((ends - rr[None, :, None] < lo) | (ends + rr[None, :, None] > hi)).any(axis=(1, 2))
        for k in np.flatnonzero(outside):
            bad.setdefault(int(k), "workspace")
        for plane in self.planes:
            below = ((ends @ np.asarray(plane.normal)) < plane.offset + rr[None]).any(axis=1)
            for k in np.flatnonzero(below):
                bad.setdefault(int(k), "keep-out")
        pairs = self._self_pairs_cached(T_flange_from_camera)
        if len(pairs):
            d = segment_distances(a[:, pairs[:, 0]], b[:, pairs[:, 0]], a[:, pairs[:, 1]], b[:, pairs[:, 1]])
            hit = (d < (r[pairs[:, 0]] + r[pairs[:, 1]] + self.margin)[None]).any(axis=1)
            for k in np.flatnonzero(hit):
                bad.setdefault(int(k), "self-collision")
        return sorted(bad.items())

    def _self_pairs_cached(self, T_flange_from_camera: np.ndarray) -> np.ndarray:
        key = np.asarray(T_flange_from_camera, dtype=np.float64).round(9).tobytes()
        if key not in self._pairs_cache:
            self._pairs_cache[key] = self._self_pairs(T_flange_from_camera)
        return self._pairs_cache[key]

    def configuration_reason(self, q: np.ndarray, T_flange_from_camera: np.ndarray) -> str | None:
        """Why configuration ``q`` ``(6,)`` is unsafe, or ``None`` when it is safe."""
        bad = self.configuration_reasons(np.asarray(q, dtype=np.float64)[None], T_flange_from_camera)
        return bad[0][1] if bad else None

    def check_commands(
        self,
        q: np.ndarray,
        dt: float,
        q_now: np.ndarray,
        T_flange_from_camera: np.ndarray,
        knots: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Check joint commands ``q`` ``(K, 6)`` (rad) to be sent one every ``dt`` s from the
        measured joints ``q_now`` ``(6,)``, the arm at rest before and after.

        Speeds are checked per period (the step from ``q_now`` to the first command included),
        accelerations over :data:`ACCEL_WINDOW` on the same path (:func:`streamed_accelerations`),
        the camera's speed per period. ``knots`` ``(t (M,), q (M, 6))``, the trajectory the
        commands were sampled from, must be finite and start within ``start_tolerance`` of
        ``q_now``.

        Raises:
            SafetyViolation: on the first command (in the order of :data:`VIOLATIONS`) that
                breaks a limit; its ``reason`` and ``index`` say which and where.
        """
        q = np.asarray(q, dtype=np.float64)
        q_now = np.asarray(q_now, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 6 or q.shape[0] < 1 or q_now.shape != (6,):
            raise ShapeError(f"commands must be (K, 6) and q_now (6,), got {q.shape} and {q_now.shape}")
        if not (np.isfinite(q).all() and np.isfinite(q_now).all() and math.isfinite(dt) and dt > 0):
            raise SafetyViolation("commands, joints and period must be finite (period > 0)", "not finite")
        if knots is not None:
            t_k, q_k = (np.asarray(v, dtype=np.float64) for v in knots)
            if not (np.isfinite(t_k).all() and np.isfinite(q_k).all()) or len(t_k) != len(q_k) or len(t_k) < 1:
                raise SafetyViolation("the trajectory's samples must be finite, one time per sample", "not finite")
            jump = float(np.abs(q_k[0] - q_now).max())
            if jump > self.start_tolerance:
                raise SafetyViolation(
                    f"the trajectory starts {jump:.4f} rad from the measured joints (at most "
                    f"{self.start_tolerance}): the arm would jump",
                    "start",
                    0,
                )
        bad = self.configuration_reasons(q, T_flange_from_camera)
        firsts = {reason: k for k, reason in reversed(bad)}
        if "joint limits" in firsts:
            k = firsts["joint limits"]
            raise SafetyViolation(
                f"command {k} {np.round(q[k], 4).tolist()} leaves the joint limits "
                f"{np.round(np.asarray(self.joint_limits), 3).tolist()}",
                "joint limits",
                k,
            )
        self._check_rates(q, dt, q_now, T_flange_from_camera)
        for reason in ("workspace", "keep-out", "self-collision"):
            if reason in firsts:
                k = firsts[reason]
                raise SafetyViolation(f"command {k} {np.round(q[k], 4).tolist()}: {_WHAT[reason]}", reason, k)

    def _check_rates(self, q: np.ndarray, dt: float, q_now: np.ndarray, T_flange_from_camera: np.ndarray) -> None:
        """Speed and acceleration caps on the streamed path ``q_now, q...`` (at rest before and
        after), and the camera's speed."""
        v_cap = np.asarray(self.joint_speed) * (1 + self.rate_tolerance)
        a_cap = np.asarray(self.joint_acceleration) * (1 + self.rate_tolerance)
        path = np.concatenate([q_now[None], q])
        v = np.diff(path, axis=0) / dt
        over = (np.abs(v) > v_cap).any(axis=1)
        if over.any():
            k = int(np.argmax(over))
            raise SafetyViolation(
                f"command {k} moves the joints at {np.round(np.abs(v[k]), 3).tolist()} rad/s, over the caps "
                f"{list(self.joint_speed)}",
                "joint speed",
                k,
            )
        acc = streamed_accelerations(path, dt)
        over = (np.abs(acc) > a_cap).any(axis=1)
        if over.any():
            j = int(np.argmax(over))
            k = min(max(j - accel_window_periods(dt), 0), len(q) - 1)
            raise SafetyViolation(
                f"the motion accelerates the joints at {np.round(np.abs(acc[j]), 3).tolist()} rad/s^2 near command "
                f"{k}, over the caps {list(self.joint_acceleration)}",
                "joint acceleration",
                k,
            )
        F = self.model.forward(path) @ np.asarray(T_flange_from_camera, dtype=np.float64)
        speed = np.linalg.norm(np.diff(F[:, :3, 3], axis=0), axis=1) / dt
        over = speed > self.tool_speed * (1 + self.rate_tolerance)
        if over.any():
            k = int(np.argmax(over))
            raise SafetyViolation(
                f"command {k} moves the camera at {speed[k]:.3f} m/s, over the cap {self.tool_speed} m/s",
                "tool speed",
                k,
            )


#: The window (s) over which accelerations of a streamed path are measured: a velocity change
#: within it counts in full (the arm is commanded by linear interpolation, so a trajectory's
#: velocity jumps happen within one servo period; averaging over 20 ms keeps a finely sampled
#: smooth plan's estimate at its true value).
ACCEL_WINDOW = 0.02


def accel_window_periods(dt: float) -> int:
    """The acceleration window in servo periods of ``dt`` s (at least 1)."""
    return max(1, round(ACCEL_WINDOW / dt))


def streamed_accelerations(path: np.ndarray, dt: float) -> np.ndarray:
    """``(K + 2m - 1, 6)``: the accelerations (rad/s^2) of the joint path ``path`` ``(K, 6)`` (one
    command every ``dt`` s), at rest before and after: the second difference at a step of ``m =``
    :func:`accel_window_periods` periods, ``(q[j + 2m] - 2 q[j + m] + q[j]) / (m dt)^2``, at every
    offset ``j`` (so a velocity jump anywhere is seen at its full size over the window)."""
    m = accel_window_periods(dt)
    p = np.concatenate([np.repeat(path[:1], m, axis=0), path, np.repeat(path[-1:], m, axis=0)])
    return (p[2 * m :] - 2 * p[m:-m] + p[: -2 * m]) / (m * dt) ** 2


_WHAT = {
    "workspace": "a part of the arm leaves the workspace box (with its radius and the margin)",
    "keep-out": "a part of the arm enters a keep-out plane (the desk?) with its radius and the margin",
    "self-collision": "the arm would touch itself",
}


def segment_distances(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """The distance (m) between segments ``p1 q1`` and ``p2 q2``, batched over ``(..., 3)`` ends
    -> ``(...)``; degenerate segments (points) included (the closest-point method of Ericson,
    Real-Time Collision Detection, Sec. 5.1.9)."""
    eps = 1e-12
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    denom = a * e - b * b
    safe_a, safe_e = np.where(a > eps, a, 1.0), np.where(e > eps, e, 1.0)
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.where(denom > eps, denom, 1.0), 0.0, 1.0), 0.0)
    t = np.where(e > eps, (b * s + f) / safe_e, 0.0)
    # t outside [0, 1]: clamp it and recompute s for the clamped t.
    s = np.where(t < 0.0, np.clip(-c / safe_a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / safe_a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # Degenerate second segment (a point): t = 0, s from projecting it onto the first.
    s = np.where(e > eps, s, np.clip(-c / safe_a, 0.0, 1.0))
    # Degenerate first segment (a point): s = 0, t from projecting it onto the second.
    t = np.where(a > eps, t, np.where(e > eps, np.clip(f / safe_e, 0.0, 1.0), 0.0))
    s = np.where(a > eps, s, 0.0)
    c1 = p1 + d1 * s[..., None]
    c2 = p2 + d2 * t[..., None]
    return np.linalg.norm(c1 - c2, axis=-1)
