"""Tests of ``exdof.geometry.se3`` against independent references and properties.

The references are written here from scratch (elementary rotation matrices, Rodrigues in
numpy, ``torch.linalg.matrix_exp``/``torch.linalg.inv``, a midpoint-rule integration of the
unicycle ODE, world-frame composition of camera poses), never by calling the function under
test a second way.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from exdof.errors import RotationError, ShapeError
from exdof.geometry.se3 import (
    action_to_pose,
    as_pose,
    axis_angle_to_matrix,
    check_rotation,
    expand_action,
    integrate_unicycle,
    invert_pose,
    make_pose,
    matrix_to_axis_angle,
    matrix_to_rpy,
    mean_rotation,
    planar_to_pose,
    pose_to_action,
    pose_to_planar,
    random_rotation,
    rotation_angle,
    rotation_between,
    rpy_to_matrix,
)

F64 = torch.float64
DTYPES = pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
ATOL = {torch.float32: 2e-6, torch.float64: 1e-12}
HALF_PI = math.pi / 2


# ---------------------------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------------------------


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_reference(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rz(yaw) @ ry(pitch) @ rx(roll)


def skew_np(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues_np(rotvec: np.ndarray) -> np.ndarray:
    """R = I + sin(w) [n]x + (1 - cos w) [n]x^2 with the unit axis n (identity at w = 0)."""
    w = float(np.linalg.norm(rotvec))
    if w == 0.0:
        return np.eye(3)
    K = skew_np(rotvec / w)
    return np.eye(3) + math.sin(w) * K + (1.0 - math.cos(w)) * (K @ K)


def skew_t(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def ks_statistic(samples: np.ndarray, cdf) -> float:
    """Kolmogorov-Smirnov distance between the empirical CDF of ``samples`` and ``cdf``."""
    x = np.sort(np.asarray(samples, dtype=np.float64))
    n = len(x)
    F = cdf(x)
    i = np.arange(1, n + 1)
    return float(max((i / n - F).max(), (F - (i - 1) / n).max()))


def ks_critical(n: int, alpha: float = 1e-3) -> float:
    """Asymptotic one-sample KS critical value at level ``alpha``."""
    return math.sqrt(-0.5 * math.log(alpha / 2)) / math.sqrt(n)


def euler_uniform_rotations(n: int, seed: int) -> torch.Tensor:
    """A *wrong* 'random rotation': roll, yaw ~ U(-pi, pi), pitch ~ U(-pi/2, pi/2) (negative control)."""
    rng = np.random.default_rng(seed)
    r, p, y = rng.uniform(-math.pi, math.pi, n), rng.uniform(-HALF_PI, HALF_PI, n), rng.uniform(-math.pi, math.pi, n)
    return rpy_to_matrix(torch.from_numpy(np.stack([r, p, y], -1)))


def random_rigid(shape: tuple[int, ...], gen: torch.Generator, dtype: torch.dtype = F64) -> torch.Tensor:
    R = random_rotation(shape, generator=gen, dtype=F64)
    t = torch.randn(*shape, 3, generator=gen, dtype=F64)
    T = torch.zeros(*shape, 4, 4, dtype=F64)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T.to(dtype)


def wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
near_lock = [HALF_PI, -HALF_PI, *[s * (HALF_PI - d) for s in (1, -1) for d in (1e-15, 1e-12, 1e-9, 1e-6, 1e-3)]]
pitches = st.one_of(st.floats(-HALF_PI, HALF_PI), st.sampled_from(near_lock))


# ---------------------------------------------------------------------------------------------
# rpy_to_matrix / matrix_to_rpy
# ---------------------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(angles, angles, angles)
def test_rpy_to_matrix_matches_elementary_composition(roll, pitch, yaw):
    R = rpy_to_matrix(torch.tensor([roll, pitch, yaw], dtype=F64))
    np.testing.assert_allclose(R.numpy(), rpy_reference(roll, pitch, yaw), rtol=0, atol=1e-14)


@DTYPES
def test_rpy_to_matrix_batched_and_axis_semantics(dtype):
    gen = torch.Generator().manual_seed(0)
    rpy = (torch.rand(2, 3, 5, 3, generator=gen, dtype=F64) * 8 - 4).to(dtype)
    R = rpy_to_matrix(rpy)
    assert R.shape == (2, 3, 5, 3, 3) and R.dtype == dtype
    ref = np.stack([rpy_reference(*map(float, a)) for a in rpy.double().reshape(-1, 3)]).reshape(R.shape)
    np.testing.assert_allclose(R.double().numpy(), ref, rtol=0, atol=ATOL[dtype])
    # Direction semantics: yaw turns x to y, pitch turns x to -z, roll turns y to z (right-handed).
    e = torch.eye(3, dtype=dtype)
    q = math.pi / 2
    for rpy1, src, dst in [((0, 0, q), 0, e[1]), ((0, q, 0), 0, -e[2]), ((q, 0, 0), 1, e[2])]:
        got = rpy_to_matrix(torch.tensor(rpy1, dtype=dtype)) @ e[src]
        torch.testing.assert_close(got, dst, atol=1e-6, rtol=0)


@settings(max_examples=300, deadline=None)
@given(angles, pitches, angles)
def test_matrix_to_rpy_round_trip_reconstructs_matrix(roll, pitch, yaw):
    R = torch.from_numpy(rpy_reference(roll, pitch, yaw))
    rpy = matrix_to_rpy(R)
    assert torch.isfinite(rpy).all()
    r, p, y = rpy.tolist()
    assert -HALF_PI <= p <= HALF_PI and -math.pi <= r <= math.pi and -math.pi <= y <= math.pi
    np.testing.assert_allclose(rpy_to_matrix(rpy).numpy(), R.numpy(), rtol=0, atol=1e-12)
    if abs(pitch) < HALF_PI - 1e-3:  # away from gimbal lock the angles themselves are unique
        want = torch.tensor([roll, pitch, yaw], dtype=F64)
        torch.testing.assert_close(wrap(rpy - want), torch.zeros(3, dtype=F64), atol=1e-9, rtol=0)


@DTYPES
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_matrix_to_rpy_exact_gimbal_lock(dtype, sign):
    # Ry(+-pi/2) written exactly, so cos(pitch) is exactly 0 in the input matrix.
    Ry = torch.tensor([[0.0, 0.0, sign], [0.0, 1.0, 0.0], [-sign, 0.0, 0.0]], dtype=F64)
    gen = torch.Generator().manual_seed(1)
    r, y = (torch.rand(2, 64, generator=gen, dtype=F64) * 2 * math.pi - math.pi).unbind(0)
    Rz = rpy_to_matrix(torch.stack([0 * y, 0 * y, y], -1))
    Rx = rpy_to_matrix(torch.stack([r, 0 * r, 0 * r], -1))
    R = (Rz @ Ry @ Rx).to(dtype)
    rpy = matrix_to_rpy(R)
    assert torch.isfinite(rpy).all()
    assert (rpy[:, 0] == 0).all(), "documented: roll is set to 0 at gimbal lock"
    torch.testing.assert_close(rpy[:, 1], torch.full_like(rpy[:, 1], sign * HALF_PI), atol=1e-6, rtol=0)
    torch.testing.assert_close(rpy_to_matrix(rpy), R, atol=ATOL[dtype] * 2, rtol=0)
    # Pitch = +-pi/2 as the nearest float (cos(pitch) ~ 1e-17 / 4e-8): still treated as the lock.
    rpy_in = torch.stack([r, torch.full_like(r, sign * HALF_PI), y], -1).to(dtype)
    R2 = rpy_to_matrix(rpy_in)
    rpy2 = matrix_to_rpy(R2)
    assert (rpy2[:, 0] == 0).all()
    torch.testing.assert_close(rpy_to_matrix(rpy2), R2, atol=ATOL[dtype] * 2, rtol=0)


@DTYPES
def test_matrix_to_rpy_near_gimbal_lock_with_roundoff(dtype):
    # The same rotation as rpy_to_matrix gives, but through (R Q) Q^T, i.e. with ordinary round-off.
    gen = torch.Generator().manual_seed(2)
    d = {torch.float64: [1e-12, 1e-10, 1e-8, 1e-6], torch.float32: [2e-6, 1e-5, 1e-4, 1e-3]}[dtype]
    n = 64
    worst = 0.0
    for delta in d:
        for sign in (1.0, -1.0):
            ry_ = torch.rand(2, n, generator=gen, dtype=F64) * 6 - 3
            rpy = torch.stack([ry_[0], torch.full((n,), sign * (HALF_PI - delta), dtype=F64), ry_[1]], -1)
            Q = random_rotation(n, generator=gen, dtype=dtype)
            R = (rpy_to_matrix(rpy.to(dtype)) @ Q) @ Q.transpose(-1, -2)
            worst = max(worst, float((rpy_to_matrix(matrix_to_rpy(R)) - R).abs().max()))
    assert worst < {torch.float64: 1e-12, torch.float32: 2e-6}[dtype], worst


# ---------------------------------------------------------------------------------------------
# Poses and actions
# ---------------------------------------------------------------------------------------------


@DTYPES
@pytest.mark.parametrize("shape", [(), (7,), (2, 3, 4)])
def test_action_pose_round_trips(dtype, shape):
    gen = torch.Generator().manual_seed(3)
    u = torch.rand(*shape, 6, generator=gen, dtype=F64) * 2 - 1
    a = torch.cat([3 * u[..., :3], 3.0 * u[..., 3:4], 1.4 * u[..., 4:5], 3.0 * u[..., 5:]], -1).to(dtype)
    T = action_to_pose(a)
    assert T.shape == (*shape, 4, 4) and T.dtype == dtype
    torch.testing.assert_close(T[..., :3, 3], a[..., :3], atol=0, rtol=0)
    torch.testing.assert_close(T[..., :3, :3], rpy_to_matrix(a[..., 3:]), atol=0, rtol=0)
    torch.testing.assert_close(T[..., 3, :], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(*shape, 4))
    tol = {torch.float32: 1e-5, torch.float64: 1e-12}[dtype]
    torch.testing.assert_close(pose_to_action(T), a, atol=tol, rtol=0)
    # And the other way, from arbitrary rigid poses (any rotation, gimbal-safe reconstruction).
    T2 = random_rigid(shape, gen, dtype)
    a2 = pose_to_action(T2)
    assert a2.shape == (*shape, 6) and a2.dtype == dtype
    torch.testing.assert_close(action_to_pose(a2), T2, atol=tol, rtol=0)


@DTYPES
def test_invert_pose(dtype):
    gen = torch.Generator().manual_seed(4)
    T = random_rigid((3, 5), gen, dtype)
    Ti = invert_pose(T)
    eye = torch.eye(4, dtype=dtype).expand(3, 5, 4, 4)
    tol = {torch.float32: 1e-5, torch.float64: 1e-12}[dtype]
    torch.testing.assert_close(Ti @ T, eye, atol=tol, rtol=0)
    torch.testing.assert_close(T @ Ti, eye, atol=tol, rtol=0)
    torch.testing.assert_close(Ti, torch.linalg.inv(T), atol=tol, rtol=0)


@DTYPES
def test_make_pose_and_as_pose(dtype):
    gen = torch.Generator().manual_seed(5)
    R = random_rotation((), generator=gen, dtype=dtype)
    t = torch.randn(5, 3, generator=gen, dtype=F64).to(dtype)
    T = make_pose(R, t)  # R broadcasts against the batch of t
    assert T.shape == (5, 4, 4) and T.dtype == dtype
    p = torch.randn(5, 3, generator=gen, dtype=F64).to(dtype)
    ph = torch.cat([p, torch.ones(5, 1, dtype=dtype)], -1)
    torch.testing.assert_close((T @ ph[..., None])[..., 0], torch.cat([p @ R.T + t, ph[..., 3:]], -1))
    P = as_pose(R)
    torch.testing.assert_close(P, make_pose(R, torch.zeros(3, dtype=dtype)), atol=0, rtol=0)
    assert as_pose(T) is T


@pytest.mark.parametrize(
    "call",
    [
        lambda: rpy_to_matrix(torch.zeros(4)),
        lambda: rpy_to_matrix(torch.zeros(3, dtype=torch.int64)),
        lambda: rpy_to_matrix(np.zeros(3)),
        lambda: matrix_to_rpy(torch.zeros(3, 4)),
        lambda: action_to_pose(torch.zeros(5)),
        lambda: pose_to_action(torch.eye(3)),
        lambda: invert_pose(torch.zeros(3, 4)),
        lambda: make_pose(torch.eye(3), torch.zeros(4)),
        lambda: make_pose(torch.eye(4), torch.zeros(3)),
        lambda: as_pose(torch.zeros(2, 4)),
        lambda: axis_angle_to_matrix(torch.zeros(2)),
        lambda: rotation_angle(torch.zeros(3)),
        lambda: planar_to_pose(torch.zeros(2)),
        lambda: expand_action(torch.eye(3), torch.eye(3), torch.eye(4)),
        lambda: expand_action(torch.eye(4), torch.eye(3), torch.eye(3)),
        lambda: expand_action(torch.eye(4), torch.zeros(2, 3), torch.eye(4)),
        lambda: check_rotation(torch.eye(4)),
        lambda: integrate_unicycle(torch.tensor(1.0), torch.tensor(0.0), 0.1),
        lambda: integrate_unicycle(torch.ones(3, dtype=torch.int64), torch.ones(3, dtype=torch.int64), 0.1),
        lambda: integrate_unicycle(torch.ones(3), torch.ones(3), 0.1, pose0=torch.zeros(2)),
    ],
)
def test_shape_errors(call):
    with pytest.raises(ShapeError):
        call()
    assert issubclass(ShapeError, ValueError)


# ---------------------------------------------------------------------------------------------
# check_rotation, rotation_angle, axis_angle_to_matrix
# ---------------------------------------------------------------------------------------------


@DTYPES
def test_check_rotation(dtype):
    assert issubclass(RotationError, ValueError)
    gen = torch.Generator().manual_seed(6)
    R = random_rotation((4, 6), generator=gen, dtype=dtype)
    check_rotation(R)  # valid: no error
    check_rotation(torch.eye(3, dtype=dtype))
    reflect = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=dtype))
    shear = torch.eye(3, dtype=dtype)
    shear[0, 1] = 0.05
    bad = {
        "scaled": 1.01 * R,
        "sheared": R @ shear,
        "reflection": R @ reflect,
        "minus identity": -torch.eye(3, dtype=dtype),
        "zero": torch.zeros(3, 3, dtype=dtype),
    }
    for name, M in bad.items():
        with pytest.raises(RotationError):
            check_rotation(M)
        with pytest.raises(ValueError):  # also catchable as the builtin
            check_rotation(M)
        assert name
    one_bad = R.clone()
    one_bad[2, 3] = one_bad[2, 3] @ reflect
    with pytest.raises(RotationError, match="reflection"):
        check_rotation(one_bad)
    one_scaled = R.clone()
    one_scaled[3, 0] *= 1.001
    with pytest.raises(RotationError, match="not a rotation"):
        check_rotation(one_scaled)
    nan = R.clone()
    nan[1, 1, 0, 0] = float("nan")
    with pytest.raises(RotationError):
        check_rotation(nan)
    # dtype-dependent default tolerance, explicit atol honoured.
    near = R.double() * (1 + 1e-6)
    check_rotation(near.float())
    with pytest.raises(RotationError):
        check_rotation(near)
    check_rotation(near, atol=1e-5)
    with pytest.raises(RotationError):
        check_rotation(near.float(), atol=1e-7)


ANGLES = [0.0, 1e-300, 1e-12, 1e-8, 1e-4 * (1 - 1e-9), 1e-4 * (1 + 1e-9), 1e-3, 0.3, 1.0, 2.0, 3.0]
ANGLES += [math.pi - 1e-4, math.pi - 1e-8, math.pi - 1e-12, math.pi]


@pytest.mark.parametrize("angle", ANGLES)
def test_rotation_angle_of_axis_angle(angle):
    gen = torch.Generator().manual_seed(7)
    axis = torch.randn(16, 3, generator=gen, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    got = rotation_angle(axis_angle_to_matrix(axis * angle))
    torch.testing.assert_close(got, torch.full_like(got, angle), atol=1e-9, rtol=1e-6)
    assert ((got >= 0) & (got <= math.pi)).all()
    # Against the independent Rodrigues matrix as well.
    ref = torch.from_numpy(np.stack([rodrigues_np(v.numpy()) for v in axis * angle]))
    torch.testing.assert_close(rotation_angle(ref), torch.full_like(got, angle), atol=1e-9, rtol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, math.pi), st.floats(-1, 1), st.floats(0, 2 * math.pi))
def test_rotation_angle_hypothesis(angle, z, phi):
    s = math.sqrt(1 - z * z)
    rotvec = torch.tensor([s * math.cos(phi), s * math.sin(phi), z], dtype=F64) * angle
    assert abs(float(rotation_angle(axis_angle_to_matrix(rotvec))) - angle) < 1e-9


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: sum(c * c for c in v) > 1e-6),
    st.one_of(st.floats(0, 4 * math.pi), st.floats(0, 1e-3), st.sampled_from([0.0, 1e-4, math.pi])),
)
def test_axis_angle_to_matrix_matches_rodrigues(axis, angle):
    n = np.asarray(axis) / np.linalg.norm(axis)
    v = n * angle
    R = axis_angle_to_matrix(torch.from_numpy(v))
    np.testing.assert_allclose(R.numpy(), rodrigues_np(v), rtol=0, atol=1e-14)


@DTYPES
def test_axis_angle_to_matrix_batched_vs_matrix_exp(dtype):
    gen = torch.Generator().manual_seed(8)
    v = torch.randn(3, 50, 3, generator=gen, dtype=F64) * torch.logspace(-7, 0.5, 50, dtype=F64)[:, None]
    R = axis_angle_to_matrix(v.to(dtype))
    assert R.shape == (3, 50, 3, 3) and R.dtype == dtype
    torch.testing.assert_close(R.double(), torch.linalg.matrix_exp(skew_t(v)), atol=ATOL[dtype] * 2, rtol=0)
    check_rotation(R)


def test_axis_angle_small_angle_branch_is_continuous():
    # Dense sweep straddling the Taylor-branch threshold (angle 1e-4): no jump beyond round-off.
    n = torch.tensor([2.0, -1.0, 0.5], dtype=F64)
    n = n / n.norm()
    w = torch.cat([torch.logspace(-6, -2, 401, dtype=F64), 1e-4 * (1 + torch.linspace(-1e-6, 1e-6, 21, dtype=F64))])
    R = axis_angle_to_matrix(w[:, None] * n)
    ref = torch.linalg.matrix_exp(skew_t(w[:, None] * n))
    assert float((R - ref).abs().max()) < 1e-15
    # Across the boundary itself the matrix changes by about |dR/dw| * dw (~2e-10), not a step.
    below, above = axis_angle_to_matrix(torch.stack([(1e-4 - 1e-14) * n, (1e-4 + 1e-14) * n]))
    assert float((above - below).abs().max()) < 1e-16 + 2e-14


def test_axis_angle_gradient_at_zero():
    zero = torch.zeros(3, dtype=F64, requires_grad=True)
    J = torch.autograd.functional.jacobian(axis_angle_to_matrix, zero)  # (3, 3, 3)
    assert torch.isfinite(J).all()
    gens = skew_t(torch.eye(3, dtype=F64))  # dR/dv_i at 0 is the generator [e_i]x
    torch.testing.assert_close(J.permute(2, 0, 1), gens, atol=1e-12, rtol=0)
    zero32 = torch.zeros(2, 3, requires_grad=True)
    axis_angle_to_matrix(zero32).sum().backward()
    assert torch.isfinite(zero32.grad).all()
    for p in ([1e-5, 0.0, 0.0], [0.0, 1e-4, 1e-6], [0.3, -0.4, 1.2], [0.0, 0.0, 3.0]):
        assert torch.autograd.gradcheck(axis_angle_to_matrix, (torch.tensor(p, dtype=F64, requires_grad=True),))


# ---------------------------------------------------------------------------------------------
# random_rotation
# ---------------------------------------------------------------------------------------------

MODES = [{}, {"max_angle": 0.7}, {"rpy_range": [(-0.1, 0.2), (-0.3, 0.3), (1.0, 2.0)]}]


@pytest.mark.parametrize("kw", MODES)
def test_random_rotation_determinism_shapes_and_validity(kw):
    def draw(seed, shape=(4, 5), dtype=torch.float64):
        return random_rotation(shape, generator=torch.Generator().manual_seed(seed), dtype=dtype, **kw)

    a, b, c = draw(11), draw(11), draw(12)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    assert a.shape == (4, 5, 3, 3) and a.dtype == torch.float64
    check_rotation(a)
    f = draw(11, dtype=torch.float32)
    assert f.dtype == torch.float32
    torch.testing.assert_close(f, a.float())  # same draw, only cast
    check_rotation(f)
    assert draw(0, shape=7).shape == (7, 3, 3)
    assert draw(0, shape=()).shape == (3, 3)
    assert torch.linalg.det(a).sub(1).abs().max() < 1e-12


N_STAT = 50_000


def test_random_rotation_haar_angle_distribution():
    R = random_rotation(N_STAT, generator=torch.Generator().manual_seed(20), dtype=F64)
    haar_cdf = lambda w: (w - np.sin(w)) / np.pi  # noqa: E731  (density (1 - cos w) / pi)
    crit = ks_critical(N_STAT)
    assert ks_statistic(rotation_angle(R).numpy(), haar_cdf) < crit
    # Negative controls: the statistic rejects a uniform angle and uniform-Euler-angle sampling.
    rng = np.random.default_rng(21)
    assert ks_statistic(rng.uniform(0, np.pi, N_STAT), haar_cdf) > 5 * crit
    assert ks_statistic(rotation_angle(euler_uniform_rotations(N_STAT, 22)).numpy(), haar_cdf) > 1.5 * crit


def test_random_rotation_haar_columns_uniform_on_sphere():
    R = random_rotation(N_STAT, generator=torch.Generator().manual_seed(23), dtype=F64)
    crit = ks_critical(N_STAT)
    uniform_cdf = lambda x: (x + 1) / 2  # noqa: E731  (Archimedes: each coordinate is U(-1, 1))
    for col in range(3):
        c = R[:, :, col]
        assert float(c.mean(0).abs().max()) < 4 / math.sqrt(3 * N_STAT)
        for k in range(3):
            assert ks_statistic(c[:, k].numpy(), uniform_cdf) < crit
    # Negative control: Euler sampling puts the first column's z = -sin(pitch) off U(-1, 1).
    E = euler_uniform_rotations(N_STAT, 24)
    assert ks_statistic(E[:, 2, 0].numpy(), uniform_cdf) > 5 * crit


@pytest.mark.parametrize("m", [0.3, 1.5, math.pi])
def test_random_rotation_max_angle_distribution(m):
    n = 20_000
    R = random_rotation(n, generator=torch.Generator().manual_seed(25), max_angle=m, dtype=F64)
    w = rotation_angle(R)
    assert float(w.max()) <= m + 1e-12
    assert len(np.unique(w.numpy())) == n  # a continuous distribution: no ties (no coarse quantisation)
    cdf = lambda x: (x - np.sin(x)) / (m - math.sin(m))  # noqa: E731
    crit = ks_critical(n)
    assert ks_statistic(w.numpy(), cdf) < crit
    assert ks_statistic(np.random.default_rng(26).uniform(0, m, n), cdf) > 5 * crit  # negative control
    # Axis uniform: the rotation axis (from the skew part) has mean ~ 0.
    axis = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    assert float(axis.mean(0).abs().max()) < 4 / math.sqrt(3 * n)
    check_rotation(random_rotation(100, generator=torch.Generator().manual_seed(0), max_angle=m))


def test_random_rotation_rpy_range():
    rng_ = [(-0.1, 0.2), (-1.2, 0.3), (1.0, 2.5)]
    R = random_rotation(5000, generator=torch.Generator().manual_seed(27), rpy_range=rng_, dtype=F64)
    rpy = matrix_to_rpy(R)  # ranges lie inside the principal domain, so the angles are recovered
    lo, hi = torch.tensor(rng_, dtype=F64).unbind(-1)
    assert ((rpy >= lo - 1e-12) & (rpy <= hi + 1e-12)).all()
    width = hi - lo
    assert ((rpy.amin(0) - lo) < 0.01 * width).all() and ((hi - rpy.amax(0)) < 0.01 * width).all()
    torch.testing.assert_close(rpy.mean(0), (lo + hi) / 2, atol=0.02, rtol=0)
    fixed = random_rotation(3, rpy_range=[(0.4, 0.4), (-0.2, -0.2), (2.0, 2.0)], dtype=F64)
    ref = torch.from_numpy(rpy_reference(0.4, -0.2, 2.0)).expand(3, 3, 3)
    torch.testing.assert_close(fixed, ref, atol=1e-14, rtol=0)


@pytest.mark.parametrize(
    "kw",
    [
        {"max_angle": 0.0},
        {"max_angle": -0.5},
        {"max_angle": math.pi + 1e-6},
        {"max_angle": float("nan")},
        {"max_angle": 0.5, "rpy_range": [(0, 1)] * 3},
        {"rpy_range": [(0, 1)] * 2},
        {"rpy_range": [(0, 1, 2)] * 3},
        {"rpy_range": [(0, 1), (0.5, 0.1), (0, 1)]},
    ],
)
def test_random_rotation_bad_arguments(kw):
    with pytest.raises(ValueError):
        random_rotation(3, **kw)


# ---------------------------------------------------------------------------------------------
# integrate_unicycle / planar_to_pose
# ---------------------------------------------------------------------------------------------


def unicycle_reference(v, omega, dt, pose0, substeps):
    """Fine fixed-step integration of x' = v cos(yaw), y' = v sin(yaw), yaw' = omega in numpy.

    Each interval is cut into ``substeps`` steps; each step moves along the heading at its
    mid-time (the midpoint rule, global error O(h^2)), vectorised over the batch.
    """
    v, omega, dt = (np.broadcast_to(np.asarray(a, dtype=np.float64), np.shape(v)) for a in (v, omega, dt))
    x, y, yaw = (np.array(pose0[..., k], dtype=np.float64) for k in range(3))
    out = [np.stack([x, y, yaw], -1)]
    for i in range(v.shape[-1]):
        h = dt[..., i] / substeps
        for _ in range(substeps):
            mid = yaw + 0.5 * omega[..., i] * h
            x = x + v[..., i] * h * np.cos(mid)
            y = y + v[..., i] * h * np.sin(mid)
            yaw = yaw + omega[..., i] * h
        out.append(np.stack([x, y, yaw], -1))
    return np.stack(out, -2)


@DTYPES
def test_integrate_unicycle_straight_line_and_pure_rotation(dtype):
    pose0 = torch.tensor([1.0, -2.0, 0.6], dtype=dtype)
    v = torch.tensor([0.5, 1.0, -0.25, 2.0], dtype=dtype)
    dt = 0.2
    line = integrate_unicycle(v, torch.zeros_like(v), dt, pose0)
    assert line.shape == (5, 3) and line.dtype == dtype
    s = torch.cat([torch.zeros(1, dtype=dtype), torch.cumsum(v * dt, 0)])
    want = torch.stack([1.0 + s * math.cos(0.6), -2.0 + s * math.sin(0.6), torch.full_like(s, 0.6)], -1)
    torch.testing.assert_close(line, want, atol=1e-6, rtol=1e-6)
    omega = torch.tensor([1.0, -3.0, 0.0, 1e-7], dtype=dtype)
    spin = integrate_unicycle(torch.zeros_like(omega), omega, dt, pose0)
    torch.testing.assert_close(spin[:, :2], pose0[:2].expand(5, 2), atol=0, rtol=0)
    yaw = 0.6 + torch.cat([torch.zeros(1, dtype=dtype), torch.cumsum(omega * dt, 0)])
    torch.testing.assert_close(spin[:, 2], yaw, atol=1e-6, rtol=1e-6)


def test_integrate_unicycle_single_arc_closed_form():
    # One interval from the origin: x = v sin(b) / omega, y = 2 v sin^2(b / 2) / omega, b = omega dt,
    # written without cancellation, so accurate to round-off for every b (both branches).
    b = torch.cat([torch.logspace(-9, 0.5, 200, dtype=F64), -torch.logspace(-9, 0.5, 50, dtype=F64)])
    v, dt = 1000.0, 2.0
    omega = b / dt
    got = integrate_unicycle(torch.full_like(b, v)[:, None], omega[:, None], dt)[:, 1]
    want = torch.stack([v * torch.sin(b) / omega, 2 * v * torch.sin(b / 2) ** 2 / omega, b], -1)
    torch.testing.assert_close(got, want, atol=1e-13, rtol=1e-13)


@pytest.mark.parametrize("steps", [1, 7, 100])
def test_integrate_unicycle_full_circle(steps):
    r, dt = 0.75, 0.1
    omega = 2 * math.pi / (steps * dt)
    pose0 = torch.tensor([0.3, 0.4, -1.0], dtype=F64)
    traj = integrate_unicycle(
        torch.full((steps,), r * omega, dtype=F64), torch.full((steps,), omega, dtype=F64), dt, pose0
    )
    torch.testing.assert_close(traj[-1, :2], pose0[:2], atol=1e-12, rtol=0)
    assert abs(float(traj[-1, 2]) - (-1.0 + 2 * math.pi)) < 1e-12
    # Every pose lies on the circle of radius r centred r to the left of the start heading.
    centre = pose0[:2] + r * torch.tensor([-math.sin(-1.0), math.cos(-1.0)], dtype=F64)
    torch.testing.assert_close((traj[:, :2] - centre).norm(dim=-1), torch.full((steps + 1,), r, dtype=F64))


@DTYPES
def test_integrate_unicycle_against_fine_integration(dtype):
    gen = torch.Generator().manual_seed(30)
    B, T = 4, 20
    v = torch.rand(B, T, generator=gen, dtype=F64) * 2 - 1
    omega = torch.rand(B, T, generator=gen, dtype=F64) * 6 - 3
    omega[0, :5] = 0.0  # straight segments
    omega[1, :5] = 1e-6  # inside the small-angle branch
    omega[2, :5] = 2.5e-3  # just outside it (|omega dt| / 2 = 1.25e-4)
    dt = torch.rand(B, T, generator=gen, dtype=F64) * 0.1 + 0.05
    pose0 = torch.randn(B, 3, generator=gen, dtype=F64)
    got = integrate_unicycle(v.to(dtype), omega.to(dtype), dt.to(dtype), pose0.to(dtype))
    assert got.shape == (B, T + 1, 3) and got.dtype == dtype
    ref = unicycle_reference(v.numpy(), omega.numpy(), dt.numpy(), pose0.numpy(), substeps=500)  # 10,000 steps
    np.testing.assert_allclose(
        got.double().numpy(), ref, rtol=0, atol={torch.float32: 2e-5, torch.float64: 1e-6}[dtype]
    )


def test_integrate_unicycle_batching_and_pose0():
    gen = torch.Generator().manual_seed(31)
    v = torch.rand(2, 3, 6, generator=gen, dtype=F64)
    omega = torch.rand(6, generator=gen, dtype=F64) * 2 - 1  # broadcast against v
    pose0 = torch.randn(2, 3, 3, generator=gen, dtype=F64)
    out = integrate_unicycle(v, omega, 0.25, pose0)
    assert out.shape == (2, 3, 7, 3)
    torch.testing.assert_close(out[..., 0, :], pose0, atol=0, rtol=0)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(out[i, j], integrate_unicycle(v[i, j], omega, 0.25, pose0[i, j]))
    # A start offset is a rigid motion of the trajectory from the origin: pose0 composed with it.
    from_origin = integrate_unicycle(v, omega, 0.25)
    assert from_origin.shape == (2, 3, 7, 3)
    torch.testing.assert_close(from_origin[..., 0, :], torch.zeros(2, 3, 3, dtype=F64), atol=0, rtol=0)
    composed = planar_to_pose(pose0)[..., None, :, :] @ planar_to_pose(from_origin)
    torch.testing.assert_close(composed, planar_to_pose(out), atol=1e-12, rtol=0)
    # A single pose0 for the whole batch.
    one = integrate_unicycle(v, omega, 0.25, pose0[0, 0])
    torch.testing.assert_close(one[0, 0], out[0, 0])


@DTYPES
def test_planar_to_pose(dtype):
    gen = torch.Generator().manual_seed(32)
    p = (torch.randn(3, 4, 3, generator=gen, dtype=F64) * 2).to(dtype)
    T = planar_to_pose(p)
    assert T.shape == (3, 4, 4, 4) and T.dtype == dtype
    a = pose_to_action(T)
    torch.testing.assert_close(a[..., [0, 1]], p[..., :2], atol=0, rtol=0)
    assert (a[..., 2] == 0).all() and (a[..., 3:5].abs() < 1e-6).all()
    torch.testing.assert_close(wrap(a[..., 5] - p[..., 2]), torch.zeros_like(p[..., 2]), atol=1e-6, rtol=0)
    ref = np.stack([rz(float(y)) for y in p[..., 2].double().reshape(-1)]).reshape(3, 4, 3, 3)
    np.testing.assert_allclose(T[..., :3, :3].double().numpy(), ref, rtol=0, atol=ATOL[dtype])
    torch.testing.assert_close(T[..., 2, 3], torch.zeros_like(p[..., 0]), atol=0, rtol=0)


# ---------------------------------------------------------------------------------------------
# expand_action (paper Sec. III-B)
# ---------------------------------------------------------------------------------------------


@DTYPES
def test_expand_action_identity_and_translation_only_mount(dtype):
    gen = torch.Generator().manual_seed(40)
    T_ad = planar_to_pose(torch.randn(6, 3, generator=gen, dtype=F64)).to(dtype)
    eye3, eye4 = torch.eye(3, dtype=dtype), torch.eye(4, dtype=dtype)
    tol = {torch.float32: 1e-5, torch.float64: 1e-12}[dtype]
    torch.testing.assert_close(expand_action(T_ad, eye3, eye4), T_ad, atol=tol, rtol=0)
    torch.testing.assert_close(expand_action(T_ad, eye4, eye4), T_ad, atol=tol, rtol=0)
    # A camera mounted at offset p with the base's axes, no virtual rotation: same rotation,
    # translation R_ad p + t_ad - p (the camera swings around the base's origin when it turns).
    p = torch.tensor([0.2, -0.05, 0.6], dtype=dtype)
    T_c = make_pose(eye3, p)
    out = expand_action(T_ad, eye3, T_c)
    torch.testing.assert_close(out[..., :3, :3], T_ad[..., :3, :3], atol=tol, rtol=0)
    want_t = (T_ad[..., :3, :3] @ p) + T_ad[..., :3, 3] - p
    torch.testing.assert_close(out[..., :3, 3], want_t, atol=tol, rtol=0)


@DTYPES
def test_expand_action_worked_example_camera_pitched_up(dtype):
    # Base frame: x forward, y left, z up. The camera sits 0.2 m ahead of and 0.5 m above the
    # base origin, with the base's axes. The virtual camera is pitched *up* by 90 deg:
    # T = Ry(-pi/2), whose columns (the virtual body axes in the original camera frame) are
    # x_v = +z (looking at the ceiling), y_v = +y, z_v = -x.
    T = rpy_to_matrix(torch.tensor([0.0, -HALF_PI, 0.0], dtype=F64))
    torch.testing.assert_close(T, torch.tensor([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=F64), atol=1e-15, rtol=0)
    T = T.to(dtype)
    T_c = make_pose(torch.eye(3, dtype=dtype), torch.tensor([0.2, 0.0, 0.5], dtype=dtype))
    tol = {torch.float32: 1e-6, torch.float64: 1e-12}[dtype]

    # (1) The base drives 0.3 m forward. The camera translates by d = (0.3, 0, 0) in its own
    # frame; in the virtual frame that is T^T d = (x_v.d, y_v.d, z_v.d) = (0, 0, -0.3): the
    # virtual camera moves along its -z ("down" in its image), with no rotation.
    fwd = action_to_pose(torch.tensor([0.3, 0, 0, 0, 0, 0], dtype=dtype))
    for T_ in (T, as_pose(T)):
        a = pose_to_action(expand_action(fwd, T_, T_c))
        torch.testing.assert_close(a, torch.tensor([0, 0, -0.3, 0, 0, 0], dtype=dtype), atol=tol, rtol=0)

    # (2) The base turns 90 deg left in place. Base z = camera z = virtual +x, so the virtual
    # camera rolls by +90 deg. The camera's centre moves from (0.2, 0, 0.5) to (0, 0.2, 0.5):
    # d = (-0.2, 0.2, 0) in camera-0 axes, T^T d = (0, 0.2, 0.2) in virtual-0 axes.
    turn = planar_to_pose(torch.tensor([0.0, 0.0, HALF_PI], dtype=dtype))
    a = pose_to_action(expand_action(turn, T, T_c))
    torch.testing.assert_close(a, torch.tensor([0, 0.2, 0.2, HALF_PI, 0, 0], dtype=dtype), atol=tol, rtol=0)
    # Without the virtual rotation the same turn is a yaw, with the translation in the x-y plane.
    a0 = pose_to_action(expand_action(turn, torch.eye(3, dtype=dtype), T_c))
    torch.testing.assert_close(a0, torch.tensor([-0.2, 0.2, 0, 0, 0, HALF_PI], dtype=dtype), atol=tol, rtol=0)


def test_expand_action_broadcasting():
    gen = torch.Generator().manual_seed(41)
    T_ad = random_rigid((5, 8), gen)
    T = random_rotation((5, 1), generator=gen, dtype=F64)
    T_c = random_rigid((), gen)
    out = expand_action(T_ad, T, T_c)
    assert out.shape == (5, 8, 4, 4)
    for i in range(5):
        for j in range(8):
            torch.testing.assert_close(out[i, j], expand_action(T_ad[i, j], T[i, 0], T_c), atol=1e-13, rtol=0)
    assert expand_action(T_ad[0, 0], T, T_c[None]).shape == (5, 1, 4, 4)


@DTYPES
def test_expand_action_equals_relative_pose_of_virtual_cameras(dtype):
    # World poses of a wheeled base from unicycle commands; camera mount and virtual rotation
    # arbitrary. The virtual camera's world pose is W_base @ T_c @ T, so its relative pose is
    # inv(W_base0 T_c T) @ (W_basei T_c T), computed here with a general matrix inverse.
    gen = torch.Generator().manual_seed(42)
    B, S = 3, 10
    traj = integrate_unicycle(
        torch.rand(B, S, generator=gen, dtype=F64),
        torch.rand(B, S, generator=gen, dtype=F64) * 2 - 1,
        0.2,
        torch.randn(B, 3, generator=gen, dtype=F64),
    )
    W = planar_to_pose(traj)  # (B, S+1, 4, 4) T_world_from_base
    T_c = random_rigid((), gen)
    T = random_rotation((B, 1), generator=gen, dtype=F64)
    V = W @ T_c @ as_pose(T)  # T_world_from_vcam
    want = torch.linalg.inv(V[:, :1]) @ V
    T_ad = torch.linalg.inv(W[:, :1]) @ W  # T_base0_from_basei
    got = expand_action(T_ad.to(dtype), T.to(dtype), T_c.to(dtype))
    tol = {torch.float32: 2e-5, torch.float64: 1e-12}[dtype]
    torch.testing.assert_close(got.double(), want, atol=tol, rtol=0)
    # The result is rigid and conjugation preserves the rotation angle of the base motion.
    check_rotation(got[..., :3, :3])
    torch.testing.assert_close(got[..., 3, :], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(B, S + 1, 4))
    torch.testing.assert_close(
        rotation_angle(got[..., :3, :3]).double(), rotation_angle(T_ad[..., :3, :3]), atol=1e-5, rtol=0
    )


def test_expand_action_expands_planar_motion_to_six_dof():
    # The point of the expansion: 3-DoF base motions seen through random virtual rotations span
    # all 6 action dimensions; without a rotation they stay in (x, y, yaw) (a negative control).
    gen = torch.Generator().manual_seed(43)
    T_ad = planar_to_pose(torch.randn(40, 3, generator=gen, dtype=F64) * 0.3)
    T_c = make_pose(torch.eye(3, dtype=F64), torch.tensor([0.1, 0.0, 0.4], dtype=F64))
    a = pose_to_action(expand_action(T_ad, random_rotation(40, generator=gen, dtype=F64), T_c))
    assert int(torch.linalg.matrix_rank(a)) == 6
    a0 = pose_to_action(expand_action(T_ad, torch.eye(3, dtype=F64), T_c))
    assert int(torch.linalg.matrix_rank(a0, atol=1e-9)) == 3
    assert float(a0[:, 2:5].abs().max()) < 1e-12


@pytest.mark.parametrize("angle", ANGLES)
def test_matrix_to_axis_angle_inverts_rodrigues(angle):
    """Against the independent Rodrigues matrix: the vector comes back (at pi, up to its sign)
    and maps to the same rotation, at every angle including the series and near-pi branches."""
    gen = torch.Generator().manual_seed(3)
    axis = torch.randn(16, 3, generator=gen, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    ref = torch.from_numpy(np.stack([rodrigues_np(v.numpy()) for v in axis * angle]))
    got = matrix_to_axis_angle(ref)
    if angle < math.pi - 1e-6:
        torch.testing.assert_close(got, axis * angle, atol=1e-7, rtol=1e-6)
    else:  # v and -v are the same rotation at pi
        err = torch.minimum((got - axis * angle).norm(dim=-1), (got + axis * angle).norm(dim=-1))
        assert (err < 1e-6).all(), err
    torch.testing.assert_close(axis_angle_to_matrix(got), ref, atol=1e-9, rtol=0)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_matrix_to_axis_angle_round_trips_random_rotations(seed):
    R = random_rotation(8, generator=torch.Generator().manual_seed(seed), dtype=F64)
    v = matrix_to_axis_angle(R)
    assert (v.norm(dim=-1) <= math.pi + 1e-12).all()
    torch.testing.assert_close(axis_angle_to_matrix(v), R, atol=1e-9, rtol=0)
    torch.testing.assert_close(v.norm(dim=-1), rotation_angle(R), atol=1e-9, rtol=0)


# ---------------------------------------------------------------------- mean_rotation
@pytest.mark.parametrize("spread", [0.1, 1.0, 2.5])
def test_mean_rotation_matches_scipy_and_is_equivariant(spread):
    """Against scipy's ``Rotation.mean`` (the chordal L2 mean, by quaternions), over batches;
    and ``mean(Q R_i P) = Q mean(R_i) P``."""
    from scipy.spatial.transform import Rotation

    g = torch.Generator().manual_seed(7)
    centre = random_rotation(5, generator=g, dtype=torch.float64)
    R = centre @ random_rotation((6, 5), generator=g, max_angle=spread, dtype=torch.float64)  # (6, 5, 3, 3)
    got = mean_rotation(R, 0)
    assert got.shape == (5, 3, 3)
    for b in range(5):
        want = Rotation.from_matrix(R[:, b].numpy()).mean().as_matrix()
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-9)
    check_rotation(got)
    Q, P = random_rotation(2, generator=g, dtype=torch.float64)
    torch.testing.assert_close(mean_rotation(Q @ R @ P, 0), Q @ got @ P)
    torch.testing.assert_close(mean_rotation(R.transpose(0, 1), 1), got)
    torch.testing.assert_close(mean_rotation(centre[None].expand(4, 5, 3, 3), 0), centre)


def test_mean_rotation_errors():
    with pytest.raises(ShapeError, match="batch dimension"):
        mean_rotation(torch.eye(3, dtype=torch.float64), 0)
    with pytest.raises(ShapeError, match="batch dimension"):
        mean_rotation(torch.eye(3, dtype=torch.float64).expand(2, 3, 3), 1)
    with pytest.raises(ShapeError):
        mean_rotation(torch.zeros(2, 3, 4), 0)


_VEC = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: sum(c * c for c in v) > 1e-4)


@settings(max_examples=200, deadline=None)
@given(_VEC, _VEC, st.booleans())
def test_rotation_between_turns_a_onto_b_by_their_angle(a, b, opposite):
    a = torch.tensor(a, dtype=F64)
    b = -2.5 * a if opposite else torch.tensor(b, dtype=F64)
    R = rotation_between(a, b)
    check_rotation(R)
    torch.testing.assert_close(R @ (a / a.norm()), b / b.norm(), atol=1e-9, rtol=0)
    # The smallest such rotation: its angle is the angle between the two directions.
    between = math.acos(max(-1.0, min(1.0, float(a @ b / (a.norm() * b.norm())))))
    assert abs(float(rotation_angle(R)) - between) < 1e-6


def test_rotation_between_in_float32_nearly_opposite_and_refuses_zero():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(5000, 3, generator=g)
    b = -2.5 * a + 1e-6 * torch.randn(5000, 3, generator=g)
    R = rotation_between(a, b)
    assert R.dtype == torch.float32 and R.shape == (5000, 3, 3)
    err = (R @ (a / a.norm(dim=-1, keepdim=True))[..., None])[..., 0] - b / b.norm(dim=-1, keepdim=True)
    assert float(err.abs().max()) < 1e-5
    assert rotation_between(torch.tensor([1.0, 0, 0]), torch.zeros(7, 3) + torch.tensor([0, 1.0, 0])).shape == (7, 3, 3)
    with pytest.raises(RotationError):
        rotation_between(torch.zeros(3), torch.ones(3))


def test_pose_to_planar_inverts_planar_to_pose():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(100, 3, generator=g, dtype=F64) * torch.tensor([4.0, 4.0, 2 * math.pi], dtype=F64) - 2.0
    p[:, 2] = torch.remainder(p[:, 2] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(pose_to_planar(planar_to_pose(p)), p, atol=1e-12, rtol=0)
