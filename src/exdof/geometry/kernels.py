"""Compiled CPU kernels of VCR: a rotation's sampling grid and the padded source buffer, each in
one pass over memory.

:mod:`exdof.geometry.vcr` computes its warps with torch operations (any device, autograd). On a
CPU, without autograd, two steps of it are many small elementwise operations, each of which
streams through memory and waits at a thread barrier: the sampling grid (rotate the pixel rays,
choose the lens, project) and the padded source buffer (copy, pad, fill the rim band). On
shared cores every barrier waits for a thread that is not running, so a warp made of twenty
operations loses 20x where one kernel loses 2-3x (docs/benchmarks.md). These kernels do each
step in one vectorised pass (numba, compiled once per machine and cached on disk), on a pool of
``torch.get_num_threads()`` threads that take chunks of work as they come free, so a thread
descheduled by another process holds up only its own chunk.

The lens model enters the grid kernel through a Chebyshev series: for every lens,

    q(t) = r(2 atan t) / (t r(fov / 2)),   t = tan(theta / 2) = s / (|d| + z),

so a ray ``d = (x, y, z)`` in the lens' optical frame (``s = |(x, y)|``) lands at normalised
lens coordinates ``(u, v) = q(t) (x, y) / (|d| + z)``: no ``atan2``, no singularity on the
axis, and one polynomial for any invertible lens model (:class:`LensSeries` fits it and checks
the fit; a lens it cannot fit to float32 precision keeps the torch path).

Use :func:`available` to know whether the kernels run; ``EXDOF_VCR_KERNELS=0`` in the
environment turns them off (the torch path then runs everywhere, as on a GPU).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "DEGREE",
    "ENV",
    "LensSeries",
    "available",
    "fill_grid",
    "fill_source_buffer",
    "parallel",
    "grid_backward",
    "reproject",
    "reproject_backward",
    "rotate",
]

#: Environment variable that turns the kernels off when set to ``0``.
ENV = "EXDOF_VCR_KERNELS"
#: Degree of the Chebyshev series of q in t^2 (q is even in t for every lens whose r(theta) is
#: odd; fixed, so the kernel's loop over it is unrolled).
DEGREE = 10
#: Largest error of the fitted q(t), relative to max |q|, accepted for the kernel (float32's
#: precision is 6e-8; at H = 512 this is 1e-4 px at the rim).
FIT_TOLERANCE = 4e-7
#: Pixels (grid) or image planes (buffer) per chunk at least: below it a thread costs more than
#: it saves.
_MIN_GRID_CHUNK = 1 << 16
_MIN_BUFFER_CHUNK = 2
#: Chunks per thread: idle threads take the chunks of a descheduled one.
_CHUNKS_PER_THREAD = 4
#: Pixels per block of the reprojection and rotation kernels: their per-pixel intermediates stay
#: in cache.
_BLOCK = 2048

try:  # numba is a dependency; without it (an unsupported Python, say) the torch path runs.
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None


def available() -> bool:
    """Whether the compiled kernels run: numba imports and ``EXDOF_VCR_KERNELS`` is not ``0``."""
    return numba is not None and os.environ.get(ENV, "1") != "0"


# ---------------------------------------------------------------------------------- the lens
@dataclass(frozen=True)
class LensSeries:
    """The lens of a camera as the grid kernel needs it: q(t) on ``[0, t_max]`` as a Chebyshev
    series in ``tau = 2 (t / t_max)^2 - 1``.

    Attributes:
        coefficients: ``(DEGREE + 1,)`` float32 Chebyshev coefficients of q.
        t_max: ``tan(fov / 4)``: t of a ray on the image circle; rays with larger t are outside.
        error: the fit's largest error relative to max |q|, measured in float64 on 4,097 points.
        derivative: ``(DEGREE + 1,)`` float32 Chebyshev coefficients of dq/dtau (the last 0).
    """

    coefficients: np.ndarray
    t_max: float
    error: float
    derivative: np.ndarray

    @classmethod
    def fit(cls, lens, fov: float) -> LensSeries | None:
        """Fit q(t) of ``lens`` (a :class:`~exdof.geometry.lenses.LensModel`) for ``fov``
        (radians); ``None`` where the series misses :data:`FIT_TOLERANCE` (e.g. a field of view
        beyond about 220 deg, where t_max grows fast, or a lens whose r(theta) is not odd)."""
        half = 0.5 * fov
        if not (0.0 < half < 0.5 * math.pi * 1.98):  # t_max = tan(fov / 4) stays moderate
            return None
        t_max = math.tan(0.5 * half)
        r_max = float(lens.radius(torch.tensor(half, dtype=torch.float64)))

        def q(t: np.ndarray) -> np.ndarray:
            theta = torch.from_numpy(2.0 * np.arctan(t))
            r = lens.radius(theta).numpy()
            with np.errstate(divide="ignore", invalid="ignore"):
                out = r / (t * r_max)
            return np.where(t > 0, out, 2.0 * lens.radius_derivative_at_zero() / r_max)

        # Chebyshev interpolation at the points of the first kind (never t = 0 exactly).
        c = np.polynomial.chebyshev.chebinterpolate(lambda tau: q(t_max * np.sqrt(0.5 * (tau + 1.0))), DEGREE)
        t = np.linspace(0.0, t_max, 4097)
        exact = q(t)
        if not np.all(np.isfinite(exact)):
            return None
        fitted = np.polynomial.chebyshev.chebval(2.0 * (t / t_max) ** 2 - 1.0, c.astype(np.float32).astype(np.float64))
        error = float(np.max(np.abs(fitted - exact)) / np.max(np.abs(exact)))
        if not error <= FIT_TOLERANCE:
            return None
        dc = np.zeros(DEGREE + 1)
        dc[:DEGREE] = np.polynomial.chebyshev.chebder(c)
        return cls(coefficients=c.astype(np.float32), t_max=t_max, error=error, derivative=dc.astype(np.float32))


# ---------------------------------------------------------------------------------- threads
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def _reset_pool() -> None:
    global _pool, _pool_size
    _pool, _pool_size = None, 0


os.register_at_fork(after_in_child=_reset_pool)  # a forked child has none of the parent's threads


def _workers(n: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < n:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool, _pool_size = ThreadPoolExecutor(max_workers=n, thread_name_prefix="exdof-vcr"), n
        return _pool


def parallel(kernel, total: int, min_chunk: int, *args) -> list[int]:
    """Run ``kernel(*args, start, stop)`` over ``[0, total)`` in chunks on
    ``torch.get_num_threads()`` threads (the caller's among them), each taking the next chunk
    when it is done with one. Returns the chunk boundaries."""
    threads = max(1, torch.get_num_threads())
    chunks = max(1, min(threads * _CHUNKS_PER_THREAD, total // min_chunk))
    if threads == 1 or chunks == 1:
        kernel(*args, 0, total)
        return [0, total]
    cuts = [total * i // chunks for i in range(chunks + 1)]
    order = itertools.count()  # next() is atomic under the GIL

    def drain() -> None:
        while (i := next(order)) < chunks:
            kernel(*args, cuts[i], cuts[i + 1])

    futures = [_workers(threads - 1).submit(drain) for _ in range(min(threads, chunks) - 1)]
    try:
        drain()
    finally:
        for f in futures:
            f.result()
    return cuts


# ---------------------------------------------------------------------------------- kernels
def _jit(fn):
    return numba.njit(nogil=True, cache=True, boundscheck=False, error_model="numpy", fastmath={"contract"})(fn)


def _span(b, N, start, stop):
    """The pixels ``[p0, p1)`` of batch item ``b`` (``N`` pixels each) within the flat range
    ``[start, stop)`` of a chunk: every kernel walks its chunk item by item."""
    return max(start - b * N, 0), min(stop - b * N, N)


def _entries(M):
    """The nine entries of a ``(3, 3)`` matrix, row by row, as scalars (kept in registers
    through the pixel loop)."""
    return M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], M[2, 2]


def _grid_kernel(grid, valid, rim, rim_c, M, rays, unit, limit, cheb, t_max, scale, Q, mirror, start, stop):
    """Planar grid ``(B, 2, N)``, validity ``(B, N)`` (uint8) and rim candidates ``(B, N)`` (for
    ``rim_c = H / 2``; 0: none) of the flat pixels ``[start, stop)`` of ``B x N``: see
    :func:`fill_grid` and :func:`rotate` (this is their loop, compiled; numba does not
    trace coverage). Planar, because interleaved stores keep the loop from vectorising."""
    rim_from = np.float32(1.0) - (np.float32(1.5) / rim_c if rim_c > np.float32(0.0) else np.float32(0.0))
    rim_from2 = rim_from * rim_from
    N = grid.shape[2]
    inv_t2 = np.float32(1.0 / (t_max * t_max))
    # Q's entries as scalars, not loads in the loop: LLVM cannot prove they do not alias the
    # outputs, and on AVX2 (no masked stores) its cost model then refuses to vectorise the loop
    # at all, even with mirror set (benchmarks/vcr.py on a Zen 3: 6x slower).
    q00, q01, q02, q10, q11, q12, q20, q21, q22 = _entries_jit(Q)
    for b in range(start // N, (stop - 1) // N + 1):
        p0, p1 = _span_jit(b, N, start, stop)
        r = rays[b if rays.shape[0] > 1 else 0]
        lim = limit[b if limit.shape[0] > 1 else 0]
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = _entries_jit(M[b if M.shape[0] > 1 else 0])
        g = grid[b]
        ok_out = valid[b]
        rim_out = rim[b if rim.shape[0] > 1 else 0]
        for j in range(p1 - p0):  # not range(p0, p1): numba's lowering of that keeps LLVM from vectorising
            p = p0 + j
            dx, dy, dz = r[0, p], r[1, p], r[2, p]
            x = m00 * dx + m01 * dy + m02 * dz
            y = m10 * dx + m11 * dy + m12 * dz
            z = m20 * dx + m21 * dy + m22 * dz
            # The lens where the ray lies farthest inside its circle: the larger optical z.
            if mirror:  # the default T_l: the back optical frame is (-x, y, -z) of the front one
                front = z >= np.float32(0.0)
                z = abs(z)
            else:
                xb = q00 * x + q01 * y + q02 * z
                yb = q10 * x + q11 * y + q12 * z
                zb = q20 * x + q21 * y + q22 * z
                front = z >= zb
                x = x if front else -xb  # the source lens' x, times +-1 as in the torch path
                y = y if front else yb
                z = z if front else zb
            half_sign = np.float32(0.5) if front else np.float32(-0.5)
            s2 = x * x + y * y
            # |d| + z, and t^2 = tan^2(theta / 2) = s^2 / (|d| + z)^2: no atan2, one division.
            den = (np.float32(1.0) if unit else math.sqrt(s2 + z * z)) + z
            inv = np.float32(1.0) / den
            t2 = s2 * inv * inv
            ok = t2 <= lim[p]
            # q by Clenshaw's recurrence in tau = 2 (t / t_max)^2 - 1, in [-1, 1].
            tau = np.float32(2.0) * min(t2 * inv_t2, np.float32(1.0)) - np.float32(1.0)
            b1 = np.float32(0.0)
            b2 = np.float32(0.0)
            for k in range(DEGREE, 0, -1):
                b1, b2 = cheb[k] + np.float32(2.0) * tau * b1 - b2, b1
            q = cheb[0] + tau * b1 - b2
            k_ = scale * q * inv
            gx = k_ * x - np.float32(1.0)
            g[0, p] = (gx if ok else np.float32(-8.0)) * half_sign
            g[1, p] = k_ * y if ok else np.float32(0.0)
            ok_out[p] = ok
            # Might a bilinear tap of the source point leave the source circle? Taps lie within
            # sqrt(2) px of it, and the circle's radius is c = H / 2 px: candidates have a
            # normalised radius q t > 1 - sqrt(2) / c (about 3% of the pixels at H = 128;
            # _rim_taps tests them exactly).
            rho2 = q * q * t2
            rim_out[p] = (np.uint8(1) if front else np.uint8(2)) if ok and rho2 > rim_from2 else np.uint8(0)


def _grid_grad_kernel(grad_rays, grad_grid, valid, M, rays, cheb, dcheb, t_max, scale, start, stop):
    """Rays' gradient ``(B, 3, N)`` of the flat pixels ``[start, stop)`` from the planar grid's
    ``(B, 2, N)``: see :func:`grid_backward` (the chain rule through :func:`_grid_kernel`'s
    formula, :func:`_project_vjp` in the lens frame, mirror lens layout, rays of any length)."""
    N = grad_grid.shape[2]
    inv_t2 = np.float32(1.0 / (t_max * t_max))
    c = _coeffs_jit(cheb)
    dc = _coeffs_jit(dcheb)
    for b in range(start // N, (stop - 1) // N + 1):
        p0, p1 = _span_jit(b, N, start, stop)
        r = rays[b if rays.shape[0] > 1 else 0]
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = _entries_jit(M[b if M.shape[0] > 1 else 0])
        g = grad_grid[b]
        ok_in = valid[b]
        out = grad_rays[b]
        for j in range(p1 - p0):
            p = p0 + j
            dx, dy, dz = r[0, p], r[1, p], r[2, p]
            x = m00 * dx + m01 * dy + m02 * dz
            y = m10 * dx + m11 * dy + m12 * dz
            z = m20 * dx + m21 * dy + m22 * dz
            ok = ok_in[p] != 0
            Gx = g[0, p] if ok else np.float32(0.0)
            Gy = g[1, p] if ok else np.float32(0.0)
            gx_, gy_, gz_ = _project_vjp_jit(x, y, z, Gx, Gy, c, dc, inv_t2, scale)
            out[0, p] = m00 * gx_ + m10 * gy_ + m20 * gz_  # M^T
            out[1, p] = m01 * gx_ + m11 * gy_ + m21 * gz_
            out[2, p] = m02 * gx_ + m12 * gy_ + m22 * gz_


def _buffer_kernel(src, buf, scale, dst, near, pad, start, stop):
    """Planes ``[start, stop)`` of the ``P x C`` planes of the padded buffer: see
    :func:`fill_source_buffer`."""
    C, H = src.shape[1], src.shape[2]
    side = H + 2 * pad
    for k in range(start, stop):
        s_plane = src[k // C, k % C]
        plane = buf[k // C, k % C]
        for i in range(side):
            row = plane[i]
            if i < pad or i >= pad + H:
                for j in range(2 * side):
                    row[j] = 0.0
                continue
            s = s_plane[i - pad]
            for lens in range(2):
                x0 = lens * side
                for j in range(pad):
                    row[x0 + j] = 0.0
                    row[x0 + pad + H + j] = 0.0
                for j in range(H):
                    row[x0 + pad + j] = s[lens * H + j] * scale
        flat = plane.reshape(side * 2 * side)
        for m in range(dst.shape[0]):
            flat[dst[m]] = flat[near[m]]


def _rim_taps(code, gx, gy, H, pad, pixmap):
    """A rim candidate's taps (``code`` 1: front lens, 2: back; planar grid ``(gx, gy)`` straight
    into the ``(H, 2H)`` images): ``(outside, i00, i01, i10, i11, w00, w01, w10, w11)``. Whether a
    bilinear tap's centre lies outside the source circle (the rim band's definition; then
    ``grid_sample`` straight from the images would be wrong), and if so the four taps' flat image
    indices (0 where the padded buffer holds a zero) and weights (0 there), as the padded buffer
    of :meth:`exdof.geometry.VCR.source_buffer` gives them: taps outside the circle read the rim
    band's nearest in-circle pixel or 0, never the other lens."""
    side_h, side_w = pixmap.shape[0], pixmap.shape[1]
    centre = 0.5 * H
    inside2 = centre * centre - 1e-3 * centre
    # grid_sample's pixel coordinates (align_corners=False) in the image, then in the padded
    # buffer, where the lens' square starts pad (front) or 3 pad (back) further.
    ix = (gx + np.float32(1.0)) * np.float32(H) - np.float32(0.5) + np.float32(pad * (2 * code - 1))
    iy = (gy + np.float32(1.0)) * np.float32(0.5 * H) - np.float32(0.5) + np.float32(pad)
    x0 = int(ix)
    x0 -= 1 if ix < x0 else 0  # floor
    y0 = int(iy)
    y0 -= 1 if iy < y0 else 0
    # Exactly: is a tap's centre outside the circle (farther than c from the lens centre; the
    # margin takes ties, which float32 may round either way)?
    ox = x0 - pad - (side_w // 2 if code == 2 else 0) + 0.5 - centre
    oy = y0 - pad + 0.5 - centre
    far = max(ox * ox, (ox + 1.0) ** 2) + max(oy * oy, (oy + 1.0) ** 2)
    zero = np.float32(0.0)
    if far <= inside2:
        return False, 0, 0, 0, 0, zero, zero, zero, zero
    wx = ix - np.float32(x0)
    wy = iy - np.float32(y0)
    # The four taps' image indices (-1: zero) and weights.
    i00 = pixmap[y0, x0] if 0 <= y0 < side_h and 0 <= x0 < side_w else -1
    i01 = pixmap[y0, x0 + 1] if 0 <= y0 < side_h and 0 <= x0 + 1 < side_w else -1
    i10 = pixmap[y0 + 1, x0] if 0 <= y0 + 1 < side_h and 0 <= x0 < side_w else -1
    i11 = pixmap[y0 + 1, x0 + 1] if 0 <= y0 + 1 < side_h and 0 <= x0 + 1 < side_w else -1
    w00 = (np.float32(1.0) - wx) * (np.float32(1.0) - wy) if i00 >= 0 else zero
    w01 = wx * (np.float32(1.0) - wy) if i01 >= 0 else zero
    w10 = (np.float32(1.0) - wx) * wy if i10 >= 0 else zero
    w11 = wx * wy if i11 >= 0 else zero
    return True, max(i00, 0), max(i01, 0), max(i10, 0), max(i11, 0), w00, w01, w10, w11


def _rotate_kernel(out, valid, grid, rim, M, rays, limit, cheb, t_max, Q, mirror, images, pixmap, pad, start, stop):
    """The flat pixels ``[start, stop)`` of ``B x N`` of :func:`rotate`, in blocks that stay in
    cache: the grid (:func:`_grid_kernel`), the taps and weights of every pixel in a loop that
    vectorises (weights 0 where a ray has no source), the bilinear gathers per channel in a loop
    that vectorises too (AVX2 / AVX-512 gathers), then the block's rim pixels overwritten with the
    padded buffer's values (:func:`_rim_taps`, about 1% of them)."""
    C, N = images.shape[1], images.shape[2]
    H = pixmap.shape[0] - 2 * pad
    W = 2 * H
    f32 = np.float32
    one = f32(1.0)
    at = np.empty(_BLOCK, np.int64)
    w00, w01 = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    w10, w11 = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    for b in range(start // N, (stop - 1) // N + 1):
        p0, p1 = _span_jit(b, N, start, stop)
        gxs, gys, ok, codes = grid[b, 0], grid[b, 1], valid[b], rim[b]
        for q0 in range(p0, p1, _BLOCK):
            n = min(_BLOCK, p1 - q0)
            _grid_jit(grid, valid, rim, f32(0.5 * H), M, rays, True, limit, cheb, t_max, one, Q, mirror,
                      b * N + q0, b * N + q0 + n)  # fmt: skip
            for j in range(n):  # grid_sample's taps (align_corners=False)
                ix = ((gxs[q0 + j] + one) * f32(W) - one) * f32(0.5)
                iy = ((gys[q0 + j] + one) * f32(H) - one) * f32(0.5)
                fx = np.floor(ix)  # float32 (math.floor gives an int, and the weights then float64)
                fy = np.floor(iy)
                wx = ix - fx
                wy = iy - fy
                k = one if ok[q0 + j] != 0 else f32(0.0)
                at[j] = min(max(int(fy), 0), H - 2) * W + min(max(int(fx), 0), W - 2)  # the clamp: memory safety only
                w00[j] = k * (one - wx) * (one - wy)
                w01[j] = k * wx * (one - wy)
                w10[j] = k * (one - wx) * wy
                w11[j] = k * wx * wy
            for c in range(C):
                src = images[b, c]
                dst = out[b, c]
                for j in range(n):
                    a = at[j]
                    dst[q0 + j] = w00[j] * src[a] + w01[j] * src[a + 1] + w10[j] * src[a + W] + w11[j] * src[a + W + 1]
            for j in range(n):  # the rim: taps that leave the source circle read as the padded buffer
                code = codes[q0 + j]
                if code == 0:
                    continue
                hit, i00, i01, i10, i11, v00, v01, v10, v11 = _rim_taps_jit(
                    code, gxs[q0 + j], gys[q0 + j], H, pad, pixmap
                )
                if hit:
                    for c in range(C):
                        out[b, c, q0 + j] = (
                            v00 * images[b, c, i00]
                            + v01 * images[b, c, i01]
                            + v10 * images[b, c, i10]
                            + v11 * images[b, c, i11]
                        )


# ---------------------------------------------------------------------- depth reprojection
def _coeffs(cheb):
    """The series' ``DEGREE + 1`` coefficients as a tuple of scalars: the per-pixel helpers take
    no arrays (numba counts references to an array argument, and those calls in a loop keep it
    from vectorising)."""
    return (
        cheb[0], cheb[1], cheb[2], cheb[3], cheb[4], cheb[5], cheb[6], cheb[7], cheb[8], cheb[9], cheb[10],
    )  # fmt: skip


def _project(x, y, z, cheb, inv_t2, lim2, scale):
    """:func:`_grid_kernel`'s formula for one ray ``(x, y, z)`` in the front lens' optical frame
    (mirror lens layout, any length; ``cheb`` the :func:`_coeffs` tuple): the planar grid
    position ``(gx, gy)`` and whether the ray has a source (``t^2 <= lim2``)."""
    front = z >= np.float32(0.0)
    zz = abs(z)
    half_sign = np.float32(0.5) if front else np.float32(-0.5)
    s2 = x * x + y * y
    inv = np.float32(1.0) / (math.sqrt(s2 + zz * zz) + zz)
    t2 = s2 * inv * inv
    tau = np.float32(2.0) * min(t2 * inv_t2, np.float32(1.0)) - np.float32(1.0)
    b1 = np.float32(0.0)
    b2 = np.float32(0.0)
    for k in range(DEGREE, 0, -1):
        b1, b2 = cheb[k] + np.float32(2.0) * tau * b1 - b2, b1
    k_ = scale * (cheb[0] + tau * b1 - b2) * inv
    return (k_ * x - np.float32(1.0)) * half_sign, k_ * y, t2 <= lim2


def _project_vjp(x, y, z, Gx, Gy, cheb, dcheb, inv_t2, scale):
    """The ray's gradient from its grid position's ``(Gx, Gy)`` through :func:`_project`
    (``cheb``, ``dcheb``: :func:`_coeffs` tuples of q's series and of its derivative): reverse
    mode through ``gx = half_sign (k x - 1)``, ``gy = k y``, ``k = scale q(tau) / (|d| + |z|)``;
    beyond the circle q is evaluated at the clamp, so no gradient flows through t there."""
    front = z >= np.float32(0.0)
    sz = np.float32(1.0) if front else np.float32(-1.0)
    zz = abs(z)
    half_sign = np.float32(0.5) if front else np.float32(-0.5)
    s2 = x * x + y * y
    n = math.sqrt(s2 + zz * zz)
    inv = np.float32(1.0) / (n + zz)
    t2 = s2 * inv * inv
    w = t2 * inv_t2
    tau = np.float32(2.0) * min(w, np.float32(1.0)) - np.float32(1.0)
    b1 = np.float32(0.0)
    b2 = np.float32(0.0)
    d1 = np.float32(0.0)
    d2 = np.float32(0.0)
    for k in range(DEGREE, 0, -1):
        b1, b2 = cheb[k] + np.float32(2.0) * tau * b1 - b2, b1
        d1, d2 = dcheb[k] + np.float32(2.0) * tau * d1 - d2, d1
    q = cheb[0] + tau * b1 - b2
    dq_dtau = dcheb[0] + tau * d1 - d2
    k_ = scale * q * inv
    dk = Gx * half_sign * x + Gy * y
    gx_ = Gx * half_sign * k_
    gy_ = Gy * k_
    dq = dk * scale * inv
    dinv = dk * scale * q
    dt2 = dq * dq_dtau * np.float32(2.0) * inv_t2 if w < np.float32(1.0) else np.float32(0.0)
    ds2 = dt2 * inv * inv
    dinv += dt2 * np.float32(2.0) * s2 * inv
    dden = -dinv * inv * inv
    ds2 += dden * np.float32(0.5) / n
    dzz = dden + dden * zz / n
    return gx_ + ds2 * np.float32(2.0) * x, gy_ + ds2 * np.float32(2.0) * y, dzz * sz


def _taps(gx, gy, Hb, Wb):
    """``grid_sample``'s bilinear taps (``align_corners=False``) of grid position ``(gx, gy)`` in
    an ``Hb x Wb`` plane: the top-left tap ``(y0, x0)`` and the weights ``(wx, wy)``. A ray with
    a source lies inside its circle, whose taps lie inside the padded buffer: the clamp only
    keeps memory safe."""
    ix = ((gx + np.float32(1.0)) * np.float32(Wb) - np.float32(1.0)) * np.float32(0.5)
    iy = ((gy + np.float32(1.0)) * np.float32(Hb) - np.float32(1.0)) * np.float32(0.5)
    x0 = int(ix)
    x0 -= 1 if ix < x0 else 0  # floor
    y0 = int(iy)
    y0 -= 1 if iy < y0 else 0
    wx = ix - np.float32(x0)
    wy = iy - np.float32(y0)
    return min(max(y0, 0), Hb - 2), min(max(x0, 0), Wb - 2), wx, wy


def _project_block(gx, gy, ok, ox, oy, oz, n, cheb, inv_t2, lim2, scale):
    """:func:`_project` of the ``n`` rays ``(ox, oy, oz)`` of a block into planar ``gx``, ``gy``
    and ``ok`` (uint8), ``cheb`` an array: one loop that vectorises."""
    c = _coeffs_jit(cheb)
    for p in range(n):
        a, b, inside = _project_jit(ox[p], oy[p], oz[p], c, inv_t2, lim2, scale)
        gx[p] = a
        gy[p] = b
        ok[p] = np.uint8(1) if inside else np.uint8(0)


def _rotate_block(ox, oy, oz, rays, p0, n, A):
    """``o = A d`` for the ``n`` pixel rays from ``p0`` (vectorised)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = _entries_jit(A)
    for j in range(n):
        dx, dy, dz = rays[0, p0 + j], rays[1, p0 + j], rays[2, p0 + j]
        ox[j] = a00 * dx + a01 * dy + a02 * dz
        oy[j] = a10 * dx + a11 * dy + a12 * dz
        oz[j] = a20 * dx + a21 * dy + a22 * dz


def _reproject_kernel(out, images, rho, A, mt, rays, circle, steps, cheb, t_max, scale, start, stop):
    """Items ``[start, stop)`` of :func:`reproject` (item ``i`` reads source ``i // steps``), in
    blocks of pixels that stay in cache: the projections in loops that vectorise, the bilinear
    gathers in scalar loops between them."""
    C, Hb, Wb = images.shape[1], images.shape[2], images.shape[3]
    P = rays.shape[1]
    lim2 = np.float32(t_max * t_max)
    inv_t2 = np.float32(1.0) / lim2
    f32 = np.float32
    one = f32(1.0)
    ox, oy, oz = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    gx, gy, ok = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, np.uint8)
    for i in range(start, stop):
        ip = images[i // steps if images.shape[0] > 1 else 0]
        rp = rho[i // steps if rho.shape[0] > 1 else 0]
        m0, m1, m2 = mt[i, 0], mt[i, 1], mt[i, 2]
        o = out[i]
        for p0 in range(0, P, _BLOCK):
            n = min(_BLOCK, P - p0)
            _rotate_block_jit(ox, oy, oz, rays, p0, n, A[i])
            _project_block_jit(gx, gy, ok, ox, oy, oz, n, cheb, inv_t2, lim2, scale)
            for j in range(n):  # the inverse depth at o, and the ray o + rho mt
                if ok[j] != 0 and circle[p0 + j] != 0:
                    y0, x0, wx, wy = _taps_jit(gx[j], gy[j], Hb, Wb)
                    r = (one - wy) * ((one - wx) * rp[y0, x0] + wx * rp[y0, x0 + 1]) + wy * (
                        (one - wx) * rp[y0 + 1, x0] + wx * rp[y0 + 1, x0 + 1]
                    )
                    ox[j] += r * m0
                    oy[j] += r * m1
                    oz[j] += r * m2
            _project_block_jit(gx, gy, ok, ox, oy, oz, n, cheb, inv_t2, lim2, scale)
            for j in range(n):
                p = p0 + j
                if ok[j] != 0 and circle[p] != 0:
                    y0, x0, wx, wy = _taps_jit(gx[j], gy[j], Hb, Wb)
                    w00, w01 = (one - wx) * (one - wy), wx * (one - wy)
                    w10, w11 = (one - wx) * wy, wx * wy
                    for c in range(C):
                        o[c, p] = (
                            w00 * ip[c, y0, x0]
                            + w01 * ip[c, y0, x0 + 1]
                            + w10 * ip[c, y0 + 1, x0]
                            + w11 * ip[c, y0 + 1, x0 + 1]
                        )
                else:
                    for c in range(C):
                        o[c, p] = f32(0.0)


def _pose_sums(ex, ey, ez, qx, qy, qz, r, rays, p0, n):
    """A block's share of the gradients of ``A`` (the first ray's gradient ``e`` times the pixel
    ray, 9 sums) and of ``mt`` (the second ray's gradient ``q`` times the inverse depth, 3)."""
    s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = np.float32(0.0)
    t0 = t1 = t2 = np.float32(0.0)
    for j in range(n):
        dx, dy, dz = rays[0, p0 + j], rays[1, p0 + j], rays[2, p0 + j]
        t0 += r[j] * qx[j]
        t1 += r[j] * qy[j]
        t2 += r[j] * qz[j]
        s00 += ex[j] * dx
        s01 += ex[j] * dy
        s02 += ex[j] * dz
        s10 += ey[j] * dx
        s11 += ey[j] * dy
        s12 += ey[j] * dz
        s20 += ez[j] * dx
        s21 += ez[j] * dy
        s22 += ez[j] * dz
    return s00, s01, s02, s10, s11, s12, s20, s21, s22, t0, t1, t2


def _scatter_rho(grp, gr, gx, gy, ok, circle, p0, n):
    """Add a block's inverse-depth gradients ``gr`` into the buffer ``grp`` at their bilinear taps."""
    one = np.float32(1.0)
    Hb, Wb = grp.shape[0], grp.shape[1]
    for j in range(n):
        g = gr[j]
        if ok[j] == 0 or circle[p0 + j] == 0 or g == np.float32(0.0):
            continue
        y0, x0, wx, wy = _taps_jit(gx[j], gy[j], Hb, Wb)
        grp[y0, x0] += g * (one - wx) * (one - wy)
        grp[y0, x0 + 1] += g * wx * (one - wy)
        grp[y0 + 1, x0] += g * (one - wx) * wy
        grp[y0 + 1, x0 + 1] += g * wx * wy


def _image_grad(Gx, Gy, ip, go, gx, gy, ok, circle, p0, n):
    """The gradient of a block's image samples (``go`` ``(C, P)`` at pixels ``p0 + j``) to their
    grid positions ``(gx, gy)`` in the ``(C, Hb, Wb)`` buffer ``ip``, into ``Gx``, ``Gy``."""
    one = np.float32(1.0)
    C, Hb, Wb = ip.shape[0], ip.shape[1], ip.shape[2]
    half_w, half_h = np.float32(0.5 * Wb), np.float32(0.5 * Hb)
    for j in range(n):
        p = p0 + j
        a, b = np.float32(0.0), np.float32(0.0)
        if ok[j] != 0 and circle[p] != 0:
            y0, x0, wx, wy = _taps_jit(gx[j], gy[j], Hb, Wb)
            for c in range(C):
                v00, v01 = ip[c, y0, x0], ip[c, y0, x0 + 1]
                v10, v11 = ip[c, y0 + 1, x0], ip[c, y0 + 1, x0 + 1]
                G = go[c, p]
                a += G * ((one - wy) * (v01 - v00) + wy * (v11 - v10))
                b += G * ((one - wx) * (v10 - v00) + wx * (v11 - v01))
        Gx[j], Gy[j] = a * half_w, b * half_h


def _reproject_grad_kernel(
    g_A, g_mt, g_rho, grad_out, images, rho, A, mt, rays, circle, steps, cheb, dcheb, t_max, scale,
    want_rho, want_pose, start, stop,
):  # fmt: skip
    """Items ``[start, stop)`` of :func:`reproject_backward`: the forward recomputed block by
    block, then reverse mode through it (vectorised projections and their chain rule, scalar
    gathers and scatters)."""
    Hb, Wb = images.shape[2], images.shape[3]
    P = rays.shape[1]
    lim2 = np.float32(t_max * t_max)
    inv_t2 = np.float32(1.0) / lim2
    f32 = np.float32
    one = f32(1.0)
    half_w, half_h = f32(0.5 * Wb), f32(0.5 * Hb)
    ox, oy, oz = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    qx, qy, qz = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    g1x, g1y, ok1 = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, np.uint8)
    g2x, g2y, ok2 = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, np.uint8)
    r, drx, dry = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    Gx, Gy, gr = np.empty(_BLOCK, f32), np.empty(_BLOCK, f32), np.empty(_BLOCK, f32)
    c_ = _coeffs_jit(cheb)
    dc_ = _coeffs_jit(dcheb)
    for i in range(start, stop):
        ip = images[i // steps if images.shape[0] > 1 else 0]
        rp = rho[i // steps if rho.shape[0] > 1 else 0]
        grp = g_rho[i if want_rho else 0]
        m0, m1, m2 = mt[i, 0], mt[i, 1], mt[i, 2]
        go = grad_out[i]
        s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = f32(0.0)
        t0 = t1 = t2 = f32(0.0)
        for p0 in range(0, P, _BLOCK):
            n = min(_BLOCK, P - p0)
            _rotate_block_jit(ox, oy, oz, rays, p0, n, A[i])
            _project_block_jit(g1x, g1y, ok1, ox, oy, oz, n, cheb, inv_t2, lim2, scale)
            for j in range(n):  # forward: the inverse depth at o, its slopes, the ray o + rho mt
                v, a, b = f32(0.0), f32(0.0), f32(0.0)
                if ok1[j] != 0 and circle[p0 + j] != 0:
                    y0, x0, wx, wy = _taps_jit(g1x[j], g1y[j], Hb, Wb)
                    v00, v01, v10, v11 = rp[y0, x0], rp[y0, x0 + 1], rp[y0 + 1, x0], rp[y0 + 1, x0 + 1]
                    v = (one - wy) * ((one - wx) * v00 + wx * v01) + wy * ((one - wx) * v10 + wx * v11)
                    a = (one - wy) * (v01 - v00) + wy * (v11 - v10)
                    b = (one - wx) * (v10 - v00) + wx * (v11 - v01)
                r[j], drx[j], dry[j] = v, a * half_w, b * half_h
                qx[j] = ox[j] + v * m0
                qy[j] = oy[j] + v * m1
                qz[j] = oz[j] + v * m2
            _project_block_jit(g2x, g2y, ok2, qx, qy, qz, n, cheb, inv_t2, lim2, scale)
            _image_grad_jit(Gx, Gy, ip, go, g2x, g2y, ok2, circle, p0, n)  # reverse: to the second grid
            if not want_pose:  # ... to the second ray q = o + rho mt, then to rho
                for j in range(n):
                    ex, ey, ez = _project_vjp_jit(qx[j], qy[j], qz[j], Gx[j], Gy[j], c_, dc_, inv_t2, scale)
                    gr[j] = ex * m0 + ey * m1 + ez * m2
            else:  # ... and to the first ray o, through the inverse depth's slopes
                for j in range(n):
                    ex, ey, ez = _project_vjp_jit(qx[j], qy[j], qz[j], Gx[j], Gy[j], c_, dc_, inv_t2, scale)
                    g = ex * m0 + ey * m1 + ez * m2
                    fx, fy, fz = _project_vjp_jit(ox[j], oy[j], oz[j], g * drx[j], g * dry[j], c_, dc_, inv_t2, scale)
                    qx[j], qy[j], qz[j] = ex, ey, ez
                    ox[j], oy[j], oz[j] = ex + fx, ey + fy, ez + fz
                    gr[j] = g
            if want_pose:
                u = _pose_sums_jit(ox, oy, oz, qx, qy, qz, r, rays, p0, n)
                s00, s01, s02, s10, s11, s12 = s00 + u[0], s01 + u[1], s02 + u[2], s10 + u[3], s11 + u[4], s12 + u[5]
                s20, s21, s22, t0, t1, t2 = s20 + u[6], s21 + u[7], s22 + u[8], t0 + u[9], t1 + u[10], t2 + u[11]
            if want_rho:
                _scatter_rho_jit(grp, gr, g1x, g1y, ok1, circle, p0, n)
        if want_pose:
            gA = g_A[i]
            gA[0, 0], gA[0, 1], gA[0, 2] = s00, s01, s02
            gA[1, 0], gA[1, 1], gA[1, 2] = s10, s11, s12
            gA[2, 0], gA[2, 1], gA[2, 2] = s20, s21, s22
            g_mt[i, 0], g_mt[i, 1], g_mt[i, 2] = t0, t1, t2


if numba is not None:  # compiled on first call, then cached on disk
    # Helpers, inlined into the kernels at numba's IR level (no call in the compiled loops).
    _span_jit = numba.njit(inline="always")(_span)
    _entries_jit = numba.njit(inline="always")(_entries)
    _grid_jit = _jit(_grid_kernel)
    _grid_grad_jit = _jit(_grid_grad_kernel)
    _rim_taps_jit = numba.njit(inline="always")(_rim_taps)
    _rotate_jit = _jit(_rotate_kernel)
    _buffer_jit = _jit(_buffer_kernel)
    _project_jit = numba.njit(inline="always")(_project)
    _project_vjp_jit = numba.njit(inline="always")(_project_vjp)
    _taps_jit = numba.njit(inline="always")(_taps)
    _coeffs_jit = numba.njit(inline="always")(_coeffs)
    _project_block_jit = numba.njit(inline="always")(_project_block)
    _rotate_block_jit = numba.njit(inline="always")(_rotate_block)
    _pose_sums_jit = numba.njit(inline="always")(_pose_sums)
    _scatter_rho_jit = numba.njit(inline="always")(_scatter_rho)
    _image_grad_jit = numba.njit(inline="always")(_image_grad)
    _reproject_jit = _jit(_reproject_kernel)
    _reproject_grad_jit = _jit(_reproject_grad_kernel)


# ---------------------------------------------------------------------------------- entry points
def fill_grid(
    grid: Tensor,
    valid: Tensor,
    M: Tensor,
    rays: Tensor,
    limit: Tensor,
    lens: LensSeries,
    unit: bool,
    scale: float,
    Q_back_from_front: Tensor,
    mirror: bool,
    rim: Tensor,
) -> None:
    """The sampling grid of rays seen through ``M``, written into ``grid`` and ``valid``.

    Args:
        grid: ``(B, 2, N)`` float32 contiguous output, planar (``grid.transpose(1, 2)`` is the
            ``(B, N, 2)`` grid): ``grid_sample`` coordinates (``align_corners=False``) into the
            padded source buffer of :meth:`exdof.geometry.VCR.source_buffer`; rays without a
            source get ``x = +-4``, far outside (and y = 0).
        valid: ``(B, N)`` bool contiguous output.
        M: ``(B or 1, 3, 3)`` float32: the front lens' optical frame from the rays' frame.
        rays: ``(B or 1, 3, N)`` float32 directions (any non-zero length), component-major.
        limit: ``(B or 1, N)`` float32: the largest t^2 = tan^2(theta / 2) accepted per position
            (``lens.t_max ** 2``, or -1 where no output is wanted).
        lens: the camera's :class:`LensSeries`.
        unit: whether ``M @ rays`` are unit vectors (the rotated pixel rays): saves a sqrt.
        scale: ``H / (H + 2 pad)``, the lens' circle in the buffer's normalised coordinates.
        Q_back_from_front: ``(3, 3)``: the back lens' optical frame from the front one's.
        mirror: whether ``Q_back_from_front`` is ``diag(-1, 1, -1)`` (the default T_l).
        rim: ``(B, N)`` uint8 scratch (the kernel writes rim codes, see :func:`rotate`,
            meaningful only for ``scale = 1``: one kernel, so that it stays vectorised).
    """
    B, N = grid.shape[0], grid.shape[2]
    args = (
        grid.numpy(),
        valid.numpy().view(np.uint8),
        rim.numpy(),
        np.float32(0.0),
        M.numpy(),
        rays.numpy(),
        bool(unit),
        limit.numpy(),
        lens.coefficients,
        np.float32(lens.t_max),
        np.float32(scale),
        Q_back_from_front.to(torch.float32).numpy(),
        bool(mirror),
    )
    parallel(_grid_jit, B * N, _MIN_GRID_CHUNK, *args)


def grid_backward(
    grad_rays: Tensor, grad_grid: Tensor, valid: Tensor, M: Tensor, rays: Tensor, lens: LensSeries, scale: float
) -> None:
    """The gradient of :func:`fill_grid`'s grid with respect to its rays (mirror lens layout,
    ``unit = False``), written into ``grad_rays``.

    Args:
        grad_rays: ``(B, 3, N)`` float32 contiguous output.
        grad_grid: ``(B, 2, N)`` float32 contiguous: the gradient of the planar grid.
        valid: ``(B, N)`` bool: the forward's validity (invalid rays get zero gradient).
        M, rays, lens, scale: as given to :func:`fill_grid`.
    """
    B, N = grad_grid.shape[0], grad_grid.shape[2]
    args = (
        grad_rays.numpy(),
        grad_grid.numpy(),
        valid.numpy().view(np.uint8),
        M.numpy(),
        rays.numpy(),
        lens.coefficients,
        lens.derivative,
        np.float32(lens.t_max),
        np.float32(scale),
    )
    parallel(_grid_grad_jit, B * N, _MIN_GRID_CHUNK, *args)


def fill_source_buffer(images: Tensor, buf: Tensor, scale: float, dst: Tensor, near: Tensor, pad: int) -> None:
    """The padded sampling buffer of :meth:`exdof.geometry.VCR.source_buffer`, written into
    ``buf`` in one pass: ``images`` ``(P, C, H, 2H)`` (any real dtype and strides) -> ``buf``
    ``(P, C, H + 2 pad, 2 (H + 2 pad))`` float32 contiguous, times ``scale``; ``dst`` and
    ``near`` ``(K,)`` int64 are the rim band's flat indices into one plane and those of their
    in-circle neighbours."""
    P, C = images.shape[:2]
    args = (images.numpy(), buf.numpy(), np.float32(scale), dst.numpy(), near.numpy(), pad)
    parallel(_buffer_jit, P * C, _MIN_BUFFER_CHUNK, *args)


def rotate(
    out: Tensor,
    valid: Tensor,
    grid: Tensor,
    rim: Tensor,
    M: Tensor,
    rays: Tensor,
    limit: Tensor,
    lens: LensSeries,
    Q_back_from_front: Tensor,
    mirror: bool,
    images: Tensor,
    pixmap: Tensor,
    pad: int,
) -> None:
    """A rotation of ``images`` in one pass over them, block by block: the grid (as
    :func:`fill_grid`'s, straight into the images: no padded buffer) and the bilinear samples,
    written into ``out``. Equal to ``grid_sample`` of the padded source buffer with that grid: where all
    four taps lie inside the source circle the images give the same values, and where they do
    not (about 1% of the pixels at H = 128) :func:`_rim_taps` gives the buffer's.

    Args:
        out: ``(B, C, N)`` float32 contiguous output (0 where a ray has no source).
        valid: ``(B, N)`` bool contiguous output.
        grid, rim: ``(B, 2, N)`` float32 and ``(B, N)`` uint8 contiguous scratch (each block's
            grid and rim codes, read back while in cache). A rim code is 1 (front lens) or 2
            (back lens) where a bilinear tap of the valid source point may lie outside the
            source circle (a candidate: :func:`_rim_taps` decides), else 0.
        M, rays, limit, lens, Q_back_from_front, mirror: as for :func:`fill_grid` (unit rays;
            ``M`` of the images' batch B or one).
        images: ``(B, C, N)`` float32 contiguous: the source images, flattened.
        pixmap: ``(H + 2 pad, 2 (H + 2 pad))`` int32: for each pixel of the padded buffer the
            flat image index it holds, or -1 (zero).
    """
    B, N = images.shape[0], images.shape[2]
    args = (
        out.numpy(), valid.numpy().view(np.uint8), grid.numpy(), rim.numpy(), M.numpy(), rays.numpy(), limit.numpy(),
        lens.coefficients, np.float32(lens.t_max), Q_back_from_front.to(torch.float32).numpy(), bool(mirror),
        images.numpy(), pixmap.numpy(), pad,
    )  # fmt: skip
    parallel(_rotate_jit, B * N, _MIN_GRID_CHUNK, *args)


def reproject(
    out: Tensor, images: Tensor, rho: Tensor, A: Tensor, mt: Tensor, rays: Tensor, circle: Tensor,
    steps: int, lens: LensSeries, scale: float,
) -> None:  # fmt: skip
    """Images of moved cameras from images and their inverse depth, in one pass per pixel
    (the depth VUNet's render, :meth:`exdof.geometry.VCR.reproject`): for each item ``i`` and
    pixel ray ``d``, the ray ``o = A_i d`` (the front lens' optical frame of the source camera)
    is looked up in the inverse depth ``rho`` (bilinear), and the image is sampled along
    ``o + rho(o) mt_i``. Mirror lens layout.

    Args:
        out: ``(I, C, P)`` float32 contiguous output (0 outside the circle and where a ray has
            no source).
        images: ``(S or 1, C, Hb, Wb)`` float32 contiguous padded source buffers (see
            :meth:`exdof.geometry.VCR.source_buffer`); item ``i`` reads ``i // steps``.
        rho: ``(S or 1, Hb, Wb)`` float32 contiguous: the inverse depths' padded buffers.
        A: ``(I, 3, 3)`` float32: the source camera's front optical frame from the moved
            camera's body frame (``M R_i``).
        mt: ``(I, 3)`` float32: the moved camera's position in the source front optical frame.
        rays: ``(3, P)`` float32: the pixel rays (body frame), component-major.
        circle: ``(P,)`` uint8: 1 inside the image circles.
        steps: items per source image.
        lens, scale: as for :func:`fill_grid`.
    """
    args = (
        out.numpy(), images.numpy(), rho.numpy(), A.numpy(), mt.numpy(), rays.numpy(), circle.numpy(),
        int(steps), lens.coefficients, np.float32(lens.t_max), np.float32(scale),
    )  # fmt: skip
    parallel(_reproject_jit, out.shape[0], 1, *args)


def reproject_backward(
    g_A: Tensor | None, g_mt: Tensor | None, g_rho: Tensor | None, grad_out: Tensor, images: Tensor, rho: Tensor,
    A: Tensor, mt: Tensor, rays: Tensor, circle: Tensor, steps: int, lens: LensSeries, scale: float,
) -> None:  # fmt: skip
    """The gradients of :func:`reproject`'s output ``grad_out`` ``(I, C, P)`` with respect to
    ``A`` (into ``g_A`` ``(I, 3, 3)``), ``mt`` (``g_mt`` ``(I, 3)``) and the inverse depth
    buffers, per item (``g_rho`` ``(I, Hb, Wb)``, zeroed by the caller; sum over the items of
    one source). ``None``: not wanted (``g_A`` and ``g_mt`` both or neither). The images get
    none."""
    want_pose, want_rho = g_A is not None, g_rho is not None
    dummy = np.zeros((1, 1, 1), np.float32)
    args = (
        g_A.numpy() if want_pose else dummy, g_mt.numpy() if want_pose else dummy[0],
        g_rho.numpy() if want_rho else dummy, grad_out.numpy(), images.numpy(), rho.numpy(), A.numpy(),
        mt.numpy(), rays.numpy(), circle.numpy(), int(steps), lens.coefficients, lens.derivative,
        np.float32(lens.t_max), np.float32(scale), want_rho, want_pose,
    )  # fmt: skip
    parallel(_reproject_grad_jit, grad_out.shape[0], 1, *args)
