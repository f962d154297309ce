"""Rotations, rigid poses, actions and the action DoF expansion (paper Sec. III-B).

Conventions (the one place they are defined; see ``docs/conventions.md``):

- An action or pose vector is ``(x, y, z, roll, pitch, yaw)``: metres and radians.
- ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (intrinsic z-y'-x'', i.e. extrinsic x, then y,
  then z).
- A pose ``T_a_from_b`` is a ``(..., 4, 4)`` homogeneous matrix mapping coordinates in frame
  ``b`` to frame ``a``: the pose of ``b`` expressed in ``a``.
- A 6-DoF action at step i is the pose of the camera body frame at step i in its frame at
  step 0, ``T_cam0_from_cami``.
- A planar base pose is ``(x, y, yaw)`` in metres and radians on the floor plane.

Every function broadcasts over leading dimensions and works in float32 and float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from exdof.errors import ConfigError, RotationError, ShapeError

__all__ = [
    "action_to_pose",
    "as_pose",
    "axis_angle_to_matrix",
    "check_rotation",
    "expand_action",
    "integrate_unicycle",
    "invert_pose",
    "make_pose",
    "matrix_to_axis_angle",
    "matrix_to_rpy",
    "mean_rotation",
    "planar_to_pose",
    "pose_to_planar",
    "pose_to_action",
    "random_rotation",
    "rotation_angle",
    "rotation_between",
    "rpy_to_matrix",
]


def _check_last(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    if not isinstance(x, Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if tuple(x.shape[-len(shape) :]) != shape or x.dim() < len(shape):
        want = "(..., " + ", ".join(map(str, shape)) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor, got {x.dtype}")


def rpy_to_matrix(rpy: Tensor) -> Tensor:
    """Roll, pitch, yaw (radians) ``(..., 3)`` -> rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` ``(..., 3, 3)``.

    Example:
        >>> R = rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
        >>> torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
        True
    """
    _check_last(rpy, (3,), "rpy")
    cr, cp, cy = torch.cos(rpy).unbind(-1)
    sr, sp, sy = torch.sin(rpy).unbind(-1)
    rows = (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def matrix_to_rpy(R: Tensor) -> Tensor:
    """Rotation ``(..., 3, 3)`` -> roll, pitch, yaw ``(..., 3)`` with pitch in [-pi/2, pi/2].

    Safe at gimbal lock (|pitch| = pi/2, where only roll -/+ yaw is defined): there roll is set
    to 0 and yaw carries the whole rotation about the vertical, so ``rpy_to_matrix`` of the
    result always reproduces ``R``.
    """
    _check_last(R, (3, 3), "R")
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    cos_pitch = torch.sqrt(r00 * r00 + r10 * r10)
    pitch = torch.atan2(-r20, cos_pitch)
    # Below this cos(pitch), roll is set to 0 (the error that makes is ~eps, not visible).
    eps = 1e-6 if R.dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-14
    regular = cos_pitch > eps
    roll = torch.where(regular, torch.atan2(R[..., 2, 1], R[..., 2, 2]), torch.zeros_like(r20))
    # Yaw from the roll just chosen: sr R02 - cr R01 = sin(yaw), cr R11 - sr R12 = cos(yaw) at any
    # pitch. Near gimbal lock roll is ill-conditioned, but this yaw stays consistent with it, so
    # rpy_to_matrix reproduces R (two independent atan2s would amplify round-off by 1/cos(pitch)).
    cr, sr = torch.cos(roll), torch.sin(roll)
    yaw = torch.atan2(sr * R[..., 0, 2] - cr * R[..., 0, 1], cr * R[..., 1, 1] - sr * R[..., 1, 2])
    # atan2 gives -pi for (-0, -1): keep the documented range (-pi, pi].
    roll = torch.where(roll <= -math.pi, roll + 2 * math.pi, roll)
    yaw = torch.where(yaw <= -math.pi, yaw + 2 * math.pi, yaw)
    return torch.stack([roll, pitch, yaw], dim=-1)


def make_pose(R: Tensor, t: Tensor) -> Tensor:
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` (metres) -> pose ``(..., 4, 4)``."""
    _check_last(R, (3, 3), "R")
    _check_last(t, (3,), "t")
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: Tensor) -> Tensor:
    """Inverse of a rigid pose ``(..., 4, 4)``: ``T_b_from_a`` from ``T_a_from_b``."""
    _check_last(T, (4, 4), "T")
    R_inv = T[..., :3, :3].transpose(-1, -2)
    return make_pose(R_inv, -(R_inv @ T[..., :3, 3:]).squeeze(-1))


def as_pose(T: Tensor) -> Tensor:
    """A rotation ``(..., 3, 3)`` as a pose with zero translation, or a ``(..., 4, 4)`` pose as is."""
    if isinstance(T, Tensor) and T.dim() >= 2 and tuple(T.shape[-2:]) == (3, 3):
        return make_pose(T, T.new_zeros((*T.shape[:-2], 3)))
    _check_last(T, (4, 4), "T")
    return T


def action_to_pose(a: Tensor) -> Tensor:
    """Action ``(..., 6)`` = (x, y, z, roll, pitch, yaw) (metres, radians) -> pose ``(..., 4, 4)``.

    Example:
        >>> action_to_pose(torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]))[:3, 3]
        tensor([1., 2., 3.])
    """
    _check_last(a, (6,), "action")
    return make_pose(rpy_to_matrix(a[..., 3:]), a[..., :3])


def pose_to_action(T: Tensor) -> Tensor:
    """Pose ``(..., 4, 4)`` -> action ``(..., 6)`` = (x, y, z, roll, pitch, yaw); inverse of
    :func:`action_to_pose` (angles returned with pitch in [-pi/2, pi/2], roll and yaw in
    (-pi, pi]; gimbal-safe, see :func:`matrix_to_rpy`)."""
    _check_last(T, (4, 4), "T")
    return torch.cat([T[..., :3, 3], matrix_to_rpy(T[..., :3, :3])], dim=-1)


def check_rotation(R: Tensor, atol: float | None = None, name: str = "R") -> None:
    """Raise :class:`RotationError` unless ``R`` ``(..., 3, 3)`` is orthonormal with det +1."""
    _check_last(R, (3, 3), name)
    if atol is None:
        atol = 1e-4 if R.dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-8
    # In numpy on the host: a few small matrices, where torch's per-operation cost dominates.
    Rd = R.detach().to("cpu", torch.float64).numpy().reshape(-1, 3, 3)
    if not np.isfinite(Rd).all():
        raise RotationError(f"{name} contains non-finite values")
    ortho_err = np.abs(Rd @ Rd.transpose(0, 2, 1) - np.eye(3)).max(initial=0.0)
    if ortho_err > atol:
        raise RotationError(
            f"{name} is not a rotation: |R R^T - I| reaches {ortho_err:.3g} (tolerance "
            f"{atol:g}); pass an orthonormal matrix (e.g. from rpy_to_matrix)"
        )
    if Rd.shape[0] and bool((np.linalg.det(Rd) < 0).any()):
        raise RotationError(f"{name} is a reflection (det = -1), not a rotation")


def rotation_angle(R: Tensor) -> Tensor:
    """Rotation angle (radians, in [0, pi]) of rotations ``(..., 3, 3)``; accurate near 0 and pi."""
    _check_last(R, (3, 3), "R")
    # atan2(|axis * sin|, cos) is accurate at every angle, unlike acos of the trace.
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return torch.atan2(0.5 * torch.linalg.vector_norm(skew, dim=-1), 0.5 * (trace - 1.0))


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation vector (axis times angle, radians) ``(..., 3)`` -> rotation ``(..., 3, 3)``
    by Rodrigues' formula, with a Taylor branch near zero angle."""
    _check_last(rotvec, (3,), "rotvec")
    angle2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    small = angle2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(angle2), angle2)
    angle = torch.sqrt(safe2)
    a = torch.where(small, 1.0 - angle2 / 6.0, torch.sin(angle) / angle)
    b = torch.where(small, 0.5 - angle2 / 24.0, (1.0 - torch.cos(angle)) / safe2)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)],
        dim=-2,
    )
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Rotation ``(..., 3, 3)`` -> rotation vector ``(..., 3)`` (axis times angle, the angle in
    [0, pi]): the inverse of :func:`axis_angle_to_matrix`. Accurate near 0 (a series for
    ``angle / sin``) and near pi, where the axis comes from the symmetric part (at exactly pi
    either of the two opposite vectors is returned)."""
    _check_last(R, (3, 3), "R")
    angle = rotation_angle(R)[..., None]
    skew = 0.5 * torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )  # axis * sin(angle)
    small = angle < 1e-3
    sin = torch.where(small, torch.ones_like(angle), torch.sin(angle))
    ratio = torch.where(small, 1.0 + angle * angle / 6.0, angle / sin)
    near_pi = angle > math.pi - 1e-2
    # n n^T = (R + R^T - 2 cos I) / (2 (1 - cos)): the column with the largest diagonal, normalised.
    cos = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    nn = (R + R.transpose(-1, -2) - 2.0 * cos * eye) / (2.0 * (1.0 - cos)).clamp_min(1e-12)
    k = torch.diagonal(nn, dim1=-2, dim2=-1).argmax(-1)
    col = torch.take_along_dim(nn, k[..., None, None].expand(*k.shape, 3, 1), dim=-1)[..., 0]
    axis = col / torch.linalg.vector_norm(col, dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((axis * skew).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    return torch.where(near_pi, sign * axis * angle, skew * ratio)


def rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """The smallest rotation ``R`` ``(..., 3, 3)`` with ``R @ a/|a| = b/|b|``, for directions
    ``a``, ``b`` ``(..., 3)`` (broadcast). Opposite directions turn by pi about an axis normal
    to ``a``. Computed in float64 (float32 cannot tell nearly opposite directions apart), returned
    in the inputs' dtype."""
    _check_last(a, (3,), "a")
    _check_last(b, (3,), "b")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = torch.broadcast_tensors(a.double(), b.double())
    na, nb = torch.linalg.vector_norm(a, dim=-1, keepdim=True), torch.linalg.vector_norm(b, dim=-1, keepdim=True)
    if bool((na == 0).any() or (nb == 0).any()):
        raise RotationError("rotation_between needs two non-zero directions")
    a, b = a / na, b / nb
    axis = torch.linalg.cross(a, b)
    sin, cos = torch.linalg.vector_norm(axis, dim=-1), (a * b).sum(-1).clamp(-1.0, 1.0)
    # Where a and b (nearly) oppose, any axis normal to a: a x e for the basis vector e least
    # aligned with a.
    e = torch.nn.functional.one_hot(a.abs().argmin(-1), 3).to(a.dtype)
    normal = torch.linalg.cross(a, e)
    opposite = (sin < 1e-9)[..., None] & (cos < 0)[..., None]
    axis = torch.where(opposite, normal, axis)
    unit = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-30)
    return axis_angle_to_matrix(unit * torch.atan2(sin, cos)[..., None].where(~opposite, torch.pi)).to(dtype)


def _w_minus_sin(w: Tensor) -> Tensor:
    """w - sin(w), with a series below 1e-2 rad where the difference cancels."""
    w2 = w * w
    series = w * w2 / 6.0 * (1.0 - w2 / 20.0 * (1.0 - w2 / 42.0))
    return torch.where(w.abs() < 1e-2, series, w - torch.sin(w))


def mean_rotation(R: Tensor, dim: int = 0) -> Tensor:
    """The chordal L2 mean of rotations ``R`` ``(..., 3, 3)`` over the batch dimension ``dim``:
    the rotation nearest (in the Frobenius norm) to their arithmetic mean, by an SVD with the
    determinant's sign fixed. It is what ``scipy.spatial.transform.Rotation.mean`` computes, and
    equivariant: ``mean(Q R_i P) = Q mean(R_i) P``. Undefined (an arbitrary rotation) where the
    mean matrix is rank-deficient, e.g. two rotations pi apart."""
    _check_last(R, (3, 3), "R")
    if not 0 <= dim < R.dim() - 2:
        raise ShapeError(f"dim {dim} is not a batch dimension (0 .. R.dim() - 3) of R {tuple(R.shape)}")
    U, _, Vh = torch.linalg.svd(R.mean(dim))
    d = torch.det(U @ Vh)
    fix = torch.ones(*d.shape, 3, dtype=R.dtype, device=R.device)
    fix[..., 2] = d.sign()
    return U @ torch.diag_embed(fix) @ Vh


def random_rotation(
    shape: int | Sequence[int] = (),
    *,
    generator: torch.Generator | None = None,
    max_angle: float | None = None,
    rpy_range: Sequence[tuple[float, float]] | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Random rotations ``(*shape, 3, 3)``.

    Three distributions:

    - default: uniform (Haar) on SO(3), the paper's "random 3D rotation";
    - ``max_angle`` (radians, in (0, pi]): Haar measure restricted to rotation angles
      <= max_angle (uniform axis; angle density proportional to 1 - cos(angle));
    - ``rpy_range``: ``((roll_lo, roll_hi), (pitch_lo, pitch_hi), (yaw_lo, yaw_hi))`` radians,
      each angle uniform in its range, composed as ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Pass an explicit ``generator`` (on ``device``) for reproducible draws.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    if max_angle is not None and rpy_range is not None:
        raise ConfigError(f"give max_angle or rpy_range, not both (got {max_angle} and {rpy_range})")
    kw = dict(generator=generator, dtype=torch.float64, device=device)
    if rpy_range is not None:
        ranges = torch.as_tensor(rpy_range, dtype=torch.float64, device=device)
        if ranges.shape != (3, 2) or not bool(torch.isfinite(ranges).all() and (ranges[:, 1] >= ranges[:, 0]).all()):
            raise ConfigError(f"rpy_range must be three finite (low, high) pairs with low <= high, got {rpy_range}")
        u = torch.rand(*shape, 3, **kw)
        return rpy_to_matrix(ranges[:, 0] + u * (ranges[:, 1] - ranges[:, 0])).to(dtype)
    if max_angle is None:
        # A normalised 4-D Gaussian is a uniform unit quaternion, i.e. a Haar rotation.
        q = torch.randn(*shape, 4, **kw)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        w, x, y, z = q.unbind(-1)
        R = torch.stack(
            [
                torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
            ],
            dim=-2,
        )
        return R.to(dtype)
    if not (0.0 < max_angle <= math.pi):
        raise ConfigError(f"max_angle must be in (0, pi] radians, got {max_angle}")
    axis = torch.randn(*shape, 3, **kw)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    # Inverse CDF of the Haar angle density restricted to [0, max_angle]:
    # F(w) = (w - sin w) / (m - sin m); solve by bisection (F is increasing).
    u = torch.rand(*shape, 1, **kw) * _w_minus_sin(torch.tensor(max_angle, dtype=torch.float64))
    lo, hi = torch.zeros_like(u), torch.full_like(u, max_angle)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _w_minus_sin(mid) < u
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return axis_angle_to_matrix(axis * 0.5 * (lo + hi)).to(dtype)


def integrate_unicycle(v: Tensor, omega: Tensor, dt: Tensor | float, pose0: Tensor | None = None) -> Tensor:
    """Integrate differential-drive commands exactly (constant-curvature arcs) to planar poses.

    Args:
        v: forward speeds ``(..., T)`` in m/s, one per interval.
        omega: yaw rates ``(..., T)`` in rad/s, counter-clockwise positive.
        dt: interval lengths in seconds, a float or ``(..., T)``.
        pose0: start pose ``(..., 3)`` = (x, y, yaw) in metres/radians; default the origin.

    Returns:
        Planar poses ``(..., T + 1, 3)``, the first being ``pose0``.
    """
    if not (isinstance(v, Tensor) and isinstance(omega, Tensor) and v.is_floating_point() and v.dim() >= 1):
        raise ShapeError("v and omega must be float tensors of shape (..., T)")
    dt = torch.as_tensor(dt, dtype=v.dtype, device=v.device)
    try:
        v, omega, dt = torch.broadcast_tensors(v, omega, dt)
    except RuntimeError as exc:
        raise ShapeError(
            f"v {tuple(v.shape)}, omega {tuple(omega.shape)} and dt {tuple(dt.shape)} do not broadcast"
        ) from exc
    if pose0 is None:
        pose0 = v.new_zeros((*v.shape[:-1], 3))
    _check_last(pose0, (3,), "pose0")
    dyaw = omega * dt
    yaw = pose0[..., 2:3] + torch.cat([torch.zeros_like(dyaw[..., :1]), torch.cumsum(dyaw, -1)], -1)
    # Chord of the arc: length v dt sinc(dyaw / 2), heading at the arc's mid-angle.
    half = 0.5 * dyaw
    small = half.abs() < 1e-4
    safe = torch.where(small, torch.ones_like(half), half)
    sinc = torch.where(small, 1.0 - half * half / 6.0, torch.sin(safe) / safe)
    chord = v * dt * sinc
    heading = yaw[..., :-1] + half
    dx, dy = chord * torch.cos(heading), chord * torch.sin(heading)
    x = pose0[..., 0:1] + torch.cat([torch.zeros_like(dx[..., :1]), torch.cumsum(dx, -1)], -1)
    y = pose0[..., 1:2] + torch.cat([torch.zeros_like(dy[..., :1]), torch.cumsum(dy, -1)], -1)
    return torch.stack([x, y, yaw], dim=-1)


def planar_to_pose(xy_yaw: Tensor) -> Tensor:
    """Planar poses ``(..., 3)`` = (x, y, yaw) -> 3-D poses ``(..., 4, 4)`` on the plane z = 0."""
    _check_last(xy_yaw, (3,), "xy_yaw")
    zero = torch.zeros_like(xy_yaw[..., :1])
    return action_to_pose(torch.cat([xy_yaw[..., :2], zero, zero, zero, xy_yaw[..., 2:]], dim=-1))


def pose_to_planar(T: Tensor) -> Tensor:
    """3-D poses ``(..., 4, 4)`` -> planar poses ``(..., 3)`` = (x, y, yaw): the inverse of
    :func:`planar_to_pose` for poses on the plane (the yaw of the rotation's x axis otherwise)."""
    _check_last(T, (4, 4), "T")
    return torch.stack([T[..., 0, 3], T[..., 1, 3], torch.atan2(T[..., 1, 0], T[..., 0, 0])], -1)


def expand_action(T_ad: Tensor, T: Tensor, T_c: Tensor) -> Tensor:
    """The action DoF expansion ``T_a = T^-1 T_c^-1 T_ad T_c T`` (paper Sec. III-B).

    Args:
        T_ad: the recorded relative pose of the robot base, ``T_base0_from_basei``
            ``(..., 4, 4)`` (for a wheeled robot z, roll and pitch are zero).
        T: the virtual camera rotation, ``(..., 3, 3)`` or ``(..., 4, 4)``: the orientation of
            the virtual camera body frame in the original camera body frame, the ``R`` passed
            to :meth:`DualFisheye.rotate`.
        T_c: the camera pose in the robot base frame, ``T_base_from_camera`` ``(..., 4, 4)``.

    Returns:
        ``T_vcam0_from_vcami`` ``(..., 4, 4)``: the relative pose of the virtual camera, a 6-DoF
        action once passed through :func:`pose_to_action`. All inputs broadcast over leading
        dimensions.
    """
    T = as_pose(T)
    _check_last(T_ad, (4, 4), "T_ad")
    _check_last(T_c, (4, 4), "T_c")
    return invert_pose(T) @ invert_pose(T_c) @ T_ad @ T_c @ T
