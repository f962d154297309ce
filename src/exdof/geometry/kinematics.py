"""UR kinematics without a simulator: the DH tables of the UR e-series (:data:`UR_MODELS`, the UR3e
the default everywhere), joint limits, the camera mount, forward kinematics (the standard DH
product) and all analytic inverse solutions (``ur_analytic_ik``).

The simulator (:mod:`exdof.sim.ur3e`) builds its model from these numbers, and the control
system (:mod:`exdof.control`) plans with them, so a real UR3e and the simulated one share one
definition. Frames: ``base`` is the DH frame {0} (z up, on the mounting surface), ``flange`` is
frame {6} (z along the tool axis); the camera body frame (x forward along the tool axis, y left,
z up) sits at :data:`T_FLANGE_FROM_CAMERA` in the flange frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from exdof.errors import ConfigError, ShapeError

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "HOME",
    "JOINT_ACCELERATION_LIMITS",
    "JOINT_LIMITS",
    "JOINT_NAMES",
    "JOINT_VELOCITY_LIMITS",
    "READY",
    "T_FLANGE_FROM_CAMERA",
    "UR3E",
    "UR_MODELS",
    "URModel",
    "dh_forward",
    "dh_frames",
    "dh_transform",
    "inverse_kinematics",
    "ur_model",
]

# UR3e standard DH parameters (metres, radians).
DH_D = (0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921)
DH_A = (0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
#: Joint limits (rad): +-360 deg, the elbow +-180 deg as on the real arm.
JOINT_LIMITS = tuple((-math.pi, math.pi) if i == 2 else (-2 * math.pi, 2 * math.pi) for i in range(6))
#: Maximum joint speeds (rad/s): 180 deg/s for the base, shoulder and elbow, 360 deg/s for the wrists.
JOINT_VELOCITY_LIMITS = (math.pi, math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
#: Joint accelerations (rad/s^2) the planner may use: a conservative bound well under the real
#: arm's (URScript's movej default is 1.4 rad/s^2; the controller allows far more).
JOINT_ACCELERATION_LIMITS = (2 * math.pi, 2 * math.pi, 2 * math.pi, 4 * math.pi, 4 * math.pi, 4 * math.pi)
#: A home configuration: the tool axis horizontal along the base's -x axis (UR arms reach out
#: along -x), the camera 0.25 m out from the base axis and 0.61 m above the mounting surface,
#: clear of the wall behind the desk.
HOME = (0.0, -1.9, 1.5, -math.pi + 0.4, -math.pi / 2, 0.0)
#: A well-conditioned working configuration: the camera 0.35 m out from the base axis and 0.35 m
#: above the mounting surface, looking horizontally along the base's -x axis; every direction
#: of a 15-25 cm move is within reach (HOME is near the edge of the workspace). The default goal
#: of ``exdof control`` and of the demos.
READY = (0.0, -1.25, 2.25, -math.pi - 1.0, -math.pi / 2, 0.0)

#: The camera body frame in the flange frame: 4 cm out along the tool axis and 6 cm to the side
#: (flange -y), camera x = flange z (the tool axis), camera z (up) = flange -y.
T_FLANGE_FROM_CAMERA = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.06], [1.0, 0.0, 0.0, 0.04], [0.0, 0.0, 0.0, 1.0]]
)


def dh_transform(theta: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """One standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha) (m, rad), batched over
    ``theta`` ``(...)`` -> ``(..., 4, 4)``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    T = np.zeros((*np.shape(theta), 4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def _check_q(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (6,):
        raise ShapeError(f"q must have shape (..., 6) (six joint angles, rad), got {q.shape}")
    return q


@dataclass(frozen=True)
class URModel:
    """One UR arm's kinematics: its standard DH table (m, rad) and joint limits.

    Attributes:
        name: the model's name, as ``ur_analytic_ik`` spells it (``ur3e``, ``ur5e``, ...).
        d, a, alpha: the DH table, six entries each (metres, radians).
        joint_limits: ``(6, 2)`` rad; velocity_limits: ``(6,)`` rad/s, the arm's maxima (UR's data
            sheets).
        link_radii: ``(6,)`` m, a capsule radius per link for self-collision and workspace checks
            (the simulated UR3e's geometry for the UR3e, scaled with the arm for the others).
        shoulder_offset, elbow_offset: m, how far the real upper arm and forearm tubes sit off the
            DH line along the (parallel) axes of joints 2-4 (ur_description's
            ``physical_parameters.yaml``; the DH table's ``d4`` is their sum plus wrist 1's offset).
    """

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    velocity_limits: tuple[float, ...]
    link_radii: tuple[float, ...]
    shoulder_offset: float = 0.0
    elbow_offset: float = 0.0
    alpha: tuple[float, ...] = DH_ALPHA
    joint_limits: tuple[tuple[float, float], ...] = JOINT_LIMITS

    def __post_init__(self) -> None:
        for field_name in ("d", "a", "alpha", "velocity_limits", "link_radii"):
            if len(getattr(self, field_name)) != 6:
                raise ConfigError(f"URModel {self.name}: {field_name} needs 6 entries, got {getattr(self, field_name)}")
        if np.asarray(self.joint_limits).shape != (6, 2):
            raise ConfigError(f"URModel {self.name}: joint_limits must be (6, 2) rad, got {self.joint_limits}")

    def frames(self, q: np.ndarray) -> np.ndarray:
        """The DH frames {0}..{6} of joints ``q`` ``(..., 6)`` in the base frame: ``(..., 7, 4, 4)``
        (their origins are the joint centres; {6} is the flange)."""
        q = _check_q(q)
        T = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4)).copy()
        out = [T]
        for i in range(6):
            T = T @ dh_transform(q[..., i], self.d[i], self.a[i], self.alpha[i])
            out.append(T)
        return np.stack(out, axis=-3)

    def forward(self, q: np.ndarray) -> np.ndarray:
        """Joint angles ``(..., 6)`` (rad) -> flange pose in the base frame ``(..., 4, 4)`` (m)."""
        q = _check_q(q)
        T = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4)).copy()
        for i in range(6):
            T = T @ dh_transform(q[..., i], self.d[i], self.a[i], self.alpha[i])
        return T

    def link_points(self, q: np.ndarray) -> np.ndarray:
        """``(..., 13, 3)``: the arm's DH skeleton in the base frame (m): the origin of each frame
        {i-1}, the point ``d_i`` along its z axis (where the link's offset ``a_i`` starts), ...,
        and the flange; consecutive points bound link segments (a DH link is a ``Tz(d) Tx(a)``
        polyline)."""
        F = self.frames(q)
        pts = []
        for i in range(6):
            o, z = F[..., i, :3, 3], F[..., i, :3, 2]
            pts += [o, o + self.d[i] * z]
        pts.append(F[..., 6, :3, 3])
        return np.stack(pts, axis=-2)

    def link_capsules(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The links as capsules at joints ``q`` ``(..., 6)``: segment ends ``a``, ``b``
        ``(..., 8, 3)`` in the base frame (m) and radii ``(8,)``: the base column, the shoulder
        housing, the upper arm, the elbow housing, the forearm, wrist 1, wrist 2, wrist 3 (to the
        flange). The upper arm and forearm sit ``shoulder_offset`` and ``shoulder_offset +
        elbow_offset`` off the DH line along the joint axes, as the real links do."""
        F = self.frames(q)
        o = [F[..., i, :3, 3] for i in range(7)]
        z = [F[..., i, :3, 2] for i in range(7)]
        so, se = self.shoulder_offset, self.shoulder_offset + self.elbow_offset
        a = [o[0], o[1], o[1] + so * z[1], o[2] + so * z[2], o[2] + se * z[2], o[3] + se * z[3], o[4], o[5]]
        b = [o[1], o[1] + so * z[1], o[2] + so * z[2], o[2] + se * z[2], o[3] + se * z[3], o[4], o[5], o[6]]
        r = self.link_radii
        radii = np.array([r[0], r[1], r[1], r[2], r[2], r[3], r[4], r[5]])
        return np.stack(a, axis=-2), np.stack(b, axis=-2), radii

    def inverse(self, T_base_from_flange: np.ndarray) -> np.ndarray:
        """All analytic inverse solutions ``(n, 6)`` (rad, each joint in (-pi, pi]; ``n`` <= 8, 0
        when the flange pose ``(4, 4)`` in the base frame is out of reach)."""
        import ur_analytic_ik

        T = np.asarray(T_base_from_flange, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            got = f"shape {T.shape}" if T.shape != (4, 4) else f"non-finite entries {T.tolist()}"
            raise ShapeError(f"T_base_from_flange must be a finite 4x4 pose (m), got {got}")
        solver = getattr(ur_analytic_ik, self.name)
        sols = [np.asarray(q, dtype=np.float64) for q in solver.inverse_kinematics(T)]
        sols = [q for q in sols if np.isfinite(q).all()]
        return np.stack(sols) if sols else np.zeros((0, 6))


_DEG = math.pi / 180.0
#: The UR3e: the simulated arm's, the paper's.
UR3E = URModel(
    "ur3e",
    d=DH_D,
    a=DH_A,
    velocity_limits=JOINT_VELOCITY_LIMITS,
    link_radii=(0.06, 0.054, 0.045, 0.04, 0.04, 0.035),
    shoulder_offset=0.1198,
    elbow_offset=-0.0925,
)
#: The UR e-series by name (DH tables from Universal Robots' published parameters, checked against
#: ``ur_analytic_ik``'s forward kinematics in the tests; speed limits from the data sheets).
UR_MODELS: dict[str, URModel] = {
    "ur3e": UR3E,
    "ur5e": URModel(
        "ur5e",
        d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
        a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
        velocity_limits=(180 * _DEG,) * 6,
        link_radii=(0.075, 0.068, 0.056, 0.045, 0.045, 0.04),
        shoulder_offset=0.138,
        elbow_offset=-0.131,
    ),
    "ur10e": URModel(
        "ur10e",
        d=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
        a=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0),
        velocity_limits=(120 * _DEG, 120 * _DEG, 180 * _DEG, 180 * _DEG, 180 * _DEG, 180 * _DEG),
        link_radii=(0.09, 0.085, 0.07, 0.056, 0.056, 0.05),
        shoulder_offset=0.176,
        elbow_offset=-0.137,
    ),
}


#: The UR16e: the UR10e's base, wrist and offsets, shorter arms.
UR_MODELS["ur16e"] = replace(UR_MODELS["ur10e"], name="ur16e", a=(0.0, -0.4784, -0.36, 0.0, 0.0, 0.0))


def ur_model(name: str) -> URModel:
    """The :class:`URModel` called ``name`` (one of :data:`UR_MODELS`)."""
    try:
        return UR_MODELS[name.lower()]
    except KeyError:
        raise ConfigError(f"unknown UR model {name!r}: one of {sorted(UR_MODELS)}") from None


def dh_forward(q: np.ndarray) -> np.ndarray:
    """UR3e joint angles ``(..., 6)`` (rad) -> flange pose in the base frame ``(..., 4, 4)`` (m)."""
    return UR3E.forward(q)


def dh_frames(q: np.ndarray) -> np.ndarray:
    """The UR3e's frames {0}..{6} of joints ``q`` ``(6,)`` in the base frame: ``(7, 4, 4)`` (for
    drawing the arm: their origins are the joint centres)."""
    return UR3E.frames(q)


def inverse_kinematics(T_base_from_flange: np.ndarray) -> np.ndarray:
    """All analytic UR3e inverse solutions ``(n, 6)`` (rad, each joint in (-pi, pi]; ``n`` <= 8, 0
    when the flange pose ``(4, 4)`` in the base frame is out of reach)."""
    return UR3E.inverse(T_base_from_flange)
