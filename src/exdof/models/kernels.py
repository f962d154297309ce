"""Compiled CPU kernels of the image losses: ``J_v`` / ``J_i`` with their pooled terms
(:func:`exdof.models.losses.image_loss`) in a few passes over each image, forward and backward.

On a CPU the torch form of the loss is some fifteen elementwise passes and poolings over the
predictions ``(B, N, 3, H, 2H)``, each streaming them through memory (about 10% of a training
step at the ``cpu`` preset, docs/benchmarks.md). Here each image is read once per term, in the
cache: the masked difference, its plain mean and, per pooling scale, the block sums. The
backward recomputes them and writes the gradient in one pass per term. Same values as the torch
form up to float32 rounding (the sums run in another order); it serves float32 tensors on a CPU
with a bool mask where :func:`exdof.geometry.kernels.available`, the torch form everything else.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import Tensor

from exdof.geometry import kernels

__all__ = ["chained", "image_terms", "serves"]

try:  # numba is a dependency; without it the torch form runs
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None


def serves(pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...] = ()) -> bool:
    """Whether :func:`image_terms` serves these tensors and scales (else the torch form runs)."""
    return (
        numba is not None
        and chained(tuple(scales))
        and kernels.available()
        and all(x.device.type == "cpu" for x in (pred, target, mask))
        and pred.dtype == torch.float32
        and target.dtype == torch.float32
        and mask.dtype == torch.bool
        and not target.requires_grad
    )


def image_terms(pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """The plain and the pooled terms of :func:`exdof.models.losses.image_loss`, per image.

    Args:
        pred: ``(B, N, C, H, W)`` float32 predictions (may need gradients).
        target: ``(B, N or 1, C, H, W)`` float32 (no gradient).
        mask: ``(B, N or 1, H, W)`` bool.
        scales: pooling scales, each dividing H (checked by the caller); sorted, each a multiple
            of the one before (else the torch form serves: see :func:`serves`).

    Returns:
        ``(plain, pooled)``, each ``(B, N)``: the masked mean |pred - target| and the sum over
        ``scales`` of the pooled terms; differentiable with respect to ``pred``.
    """
    plain, pooled = _ImageTerms.apply(pred, target, mask, tuple(scales))
    return plain.view(pred.shape[:2]), pooled.view(pred.shape[:2])


def chained(scales: tuple[int, ...]) -> bool:
    """Whether ``scales`` are increasing, each a multiple of the one before (the kernels pool
    each level from the one before)."""
    return all(b > a and b % a == 0 for a, b in itertools.pairwise(scales))


def _items(x: Tensor, per_item: int) -> tuple[Tensor, Tensor]:
    """``(B, N, ...)`` -> a flat view of its storage and the ``(B, N)`` int64 offset of each
    item's ``per_item`` values in it (no copy where each item is contiguous, as in a slice
    ``images[:, 1:]``)."""
    B, N = x.shape[:2]
    if x[0, 0].numel() != per_item or not all(x[b, n].is_contiguous() for b in (0, B - 1) for n in (0, N - 1)):
        x = x.contiguous()
    s0, s1 = x.stride(0), x.stride(1)
    span = (B - 1) * s0 + (N - 1) * s1 + per_item
    flat = x.as_strided((span,), (1,), x.storage_offset())
    offsets = torch.arange(B)[:, None] * s0 + torch.arange(N)[None] * s1
    return flat, offsets


class _ImageTerms(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...]):
        B, N, C, H, W = pred.shape
        p = pred.detach().contiguous().view(-1)
        t, t_at = _items(target.detach(), C * H * W)
        m, m_at = _items(mask.view(torch.uint8), H * W)
        ks = np.asarray(scales, dtype=np.int64)
        plain, pooled = torch.empty(B * N), torch.empty(B * N)
        arrays = (p.numpy(), t.numpy(), t_at.numpy(), m.numpy(), m_at.numpy())
        kernels.parallel(_forward_jit, B * N, 1, plain.numpy(), pooled.numpy(), *arrays, N, C, H, W, ks)
        ctx.save_for_backward(p, t, t_at, m, m_at)
        ctx.shape, ctx.ks = (B, N, C, H, W), ks
        return plain, pooled

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_plain: Tensor, g_pooled: Tensor):
        B, N, C, H, W = ctx.shape
        grad = torch.empty(B * N * C * H * W)
        gp = g_plain.to(torch.float32).contiguous().numpy()
        gq = g_pooled.to(torch.float32).contiguous().numpy()
        arrays = tuple(x.numpy() for x in ctx.saved_tensors)
        kernels.parallel(_backward_jit, B * N, 1, grad.numpy(), gp, gq, *arrays, N, C, H, W, ctx.ks)
        return grad.view(B, N, C, H, W), None, None, None


def _item(i, N, t_at, m_at, mask, HW):
    """Image ``i``'s target and mask offsets (a goal or mask of one step serves all N), and its
    number of masked pixels."""
    b, n = i // N, i % N
    to = t_at[b, n if t_at.shape[1] > 1 else 0]
    mo = m_at[b, n if m_at.shape[1] > 1 else 0]
    count = 0
    for j in range(HW):
        count += np.int64(mask[mo + j])
    return to, mo, count


def _difference(d, pred, target, mask, po, to, mo, C, HW):
    """The masked difference ``d = (pred - target) m`` of one image ``(C H W,)`` (from flat
    offsets), and the sum of its absolute values: one pass that vectorises."""
    total = np.float32(0.0)
    for c in range(C):
        for j in range(HW):
            v = (pred[po + c * HW + j] - target[to + c * HW + j]) * np.float32(mask[mo + j])
            d[c * HW + j] = v
            total += abs(v)
    return total


def _pool_sum(dst, dst_at, src, src_at, C, h, w, r):
    """Sums of ``r x r`` blocks of the ``(C, h, w)`` planes at ``src[src_at:]`` into
    ``dst[dst_at:]`` ``(C, h / r, w / r)``."""
    hh, ww = h // r, w // r
    if r == 2:  # the usual chain of scales 2, 4, 8, ...: written out, it vectorises (8x faster)
        for c in range(C):
            for y in range(hh):
                a = src_at + (c * h + 2 * y) * w
                out = dst_at + (c * hh + y) * ww
                for x in range(ww):
                    dst[out + x] = src[a + 2 * x] + src[a + 2 * x + 1] + src[a + w + 2 * x] + src[a + w + 2 * x + 1]
        return
    for c in range(C):
        for y in range(hh):
            out = dst_at + (c * hh + y) * ww
            for yy in range(r):
                row = src_at + (c * h + y * r + yy) * w
                if yy == 0:
                    for x in range(ww):
                        s = src[row + x * r]
                        for xx in range(1, r):
                            s += src[row + x * r + xx]
                        dst[out + x] = s
                else:
                    for x in range(ww):
                        s = src[row + x * r]
                        for xx in range(1, r):
                            s += src[row + x * r + xx]
                        dst[out + x] += s


def _pool_any(dst, dst_at, src, src_at, h, w, r):
    """Whether each ``r x r`` block of the ``(h, w)`` uint8 plane at ``src[src_at:]`` holds a
    non-zero value, into ``dst[dst_at:]`` ``(h / r, w / r)``."""
    hh, ww = h // r, w // r
    if r == 2:
        for y in range(hh):
            a = src_at + 2 * y * w
            out = dst_at + y * ww
            for x in range(ww):
                dst[out + x] = src[a + 2 * x] | src[a + 2 * x + 1] | src[a + w + 2 * x] | src[a + w + 2 * x + 1]
        return
    for y in range(hh):
        out = dst_at + y * ww
        for x in range(ww):
            dst[out + x] = 0
        for yy in range(r):
            row = src_at + (y * r + yy) * w
            for x in range(ww):
                a = dst[out + x]
                for xx in range(r):
                    a |= src[row + x * r + xx]
                dst[out + x] = a


def _levels(lv, lm, d, mask, mo, C, H, W, ks):
    """The block sums of ``d`` at every scale of ``ks`` into ``lv`` (level after level, each
    ``(C, H / k, W / k)``), and into ``lm`` whether each block holds a masked pixel; each level
    from the one before (the first from full resolution)."""
    _pool_sum_jit(lv, 0, d, 0, C, H, W, ks[0])
    _pool_any_jit(lm, 0, mask, mo, H, W, ks[0])
    at_v, at_m, h, w = 0, 0, H // ks[0], W // ks[0]
    for li in range(1, ks.shape[0]):
        r = ks[li] // ks[li - 1]
        _pool_sum_jit(lv, at_v + C * h * w, lv, at_v, C, h, w, r)
        _pool_any_jit(lm, at_m + h * w, lm, at_m, h, w, r)
        at_v += C * h * w
        at_m += h * w
        h, w = h // r, w // r


def _forward_kernel(plain, pooled, pred, target, t_at, mask, m_at, N, C, H, W, ks, start, stop):
    """Images ``[start, stop)``: ``plain[i]``, ``pooled[i]`` (see :func:`image_terms`)."""
    HW = H * W
    d = np.empty(C * HW, np.float32)
    lv = np.empty(C * HW, np.float32)
    lm = np.empty(HW, np.uint8)
    for i in range(start, stop):
        to, mo, count = _item_jit(i, N, t_at, m_at, mask, HW)
        total = _difference_jit(d, pred, target, mask, i * C * HW, to, mo, C, HW)
        plain[i] = total / np.float32(max(count * C, 1))
        q = np.float32(0.0)
        if ks.shape[0] > 0:
            _levels_jit(lv, lm, d, mask, mo, C, H, W, ks)
            at_v, at_m = 0, 0
            for k in ks:
                hw = (H // k) * (W // k)
                kept = 0
                for j in range(hw):
                    kept += np.int64(lm[at_m + j])
                s = np.float32(0.0)
                for j in range(C * hw):
                    s += abs(lv[at_v + j])
                q += s / np.float32(k * k * max(kept * C, 1))
                at_v += C * hw
                at_m += hw
        pooled[i] = q


def _sign(v):
    """sign(v) without branches (random signs would mispredict them)."""
    return np.float32(v > np.float32(0.0)) - np.float32(v < np.float32(0.0))


def _backward_kernel(grad, g_plain, g_pooled, pred, target, t_at, mask, m_at, N, C, H, W, ks, start, stop):
    """Images ``[start, stop)`` of the gradient with respect to ``pred``: each level's sign
    times its weight, added level into level from the coarsest, then one full-resolution pass."""
    HW = H * W
    d = np.empty(C * HW, np.float32)
    lv = np.empty(C * HW, np.float32)
    lm = np.empty(HW, np.uint8)
    for i in range(start, stop):
        to, mo, count = _item_jit(i, N, t_at, m_at, mask, HW)
        _difference_jit(d, pred, target, mask, i * C * HW, to, mo, C, HW)
        w = g_plain[i] / np.float32(max(count * C, 1))
        g = grad[i * C * HW : (i + 1) * C * HW]
        if ks.shape[0] == 0:
            for j in range(C * HW):
                g[j] = w * _sign_jit(d[j])
            continue
        _levels_jit(lv, lm, d, mask, mo, C, H, W, ks)
        _level_weights_jit(lv, lm, C, H, W, ks, g_pooled[i])
        _gradient_jit(g, d, lv, mask, mo, w, C, H, W, ks[0])


def _gradient(g, d, cf, mask, mo, w, C, H, W, k0):
    """The full-resolution gradient ``g = m (w sign(d) + cf)``, ``cf`` the finest level's
    per-block weights ``(C, H / k0, W / k0)``."""
    HW = H * W
    h0, w0 = H // k0, W // k0
    for c in range(C):
        for y in range(H):
            row = c * h0 * w0 + (y // k0) * w0
            at = c * HW + y * W
            ma = mo + y * W
            if k0 == 2:
                for bx in range(w0):
                    b = cf[row + bx]
                    j = at + 2 * bx
                    g[j] = np.float32(mask[ma + 2 * bx]) * (w * _sign_jit(d[j]) + b)
                    g[j + 1] = np.float32(mask[ma + 2 * bx + 1]) * (w * _sign_jit(d[j + 1]) + b)
                continue
            for bx in range(w0):
                b = cf[row + bx]
                for xx in range(k0):
                    j = at + bx * k0 + xx
                    g[j] = np.float32(mask[ma + bx * k0 + xx]) * (w * _sign_jit(d[j]) + b)


def _level_weights(lv, lm, C, H, W, ks, weight):
    """Turn the block sums in ``lv`` into the pooled terms' gradient per block of the finest
    level: ``weight sign(sum) / (k^2 kept C)`` at each level, each added into the finer one."""
    L = ks.shape[0]
    at_v = np.zeros(L, np.int64)
    at_m = np.zeros(L, np.int64)
    for li in range(1, L):
        hw = (H // ks[li - 1]) * (W // ks[li - 1])
        at_v[li] = at_v[li - 1] + C * hw
        at_m[li] = at_m[li - 1] + hw
    for li in range(L):
        k = ks[li]
        hw = (H // k) * (W // k)
        kept = 0
        for j in range(hw):
            kept += np.int64(lm[at_m[li] + j])
        wk = weight / np.float32(k * k * max(kept * C, 1))
        base = at_v[li]
        for j in range(C * hw):
            lv[base + j] = wk * _sign_jit(lv[base + j])
    for li in range(L - 1, 0, -1):  # coarse into fine
        r = ks[li] // ks[li - 1]
        hf, wf = H // ks[li - 1], W // ks[li - 1]
        hc, wc = hf // r, wf // r
        for c in range(C):
            for y in range(hf):
                fine = at_v[li - 1] + (c * hf + y) * wf
                coarse = at_v[li] + (c * hc + y // r) * wc
                if r == 2:
                    for x in range(wc):
                        cf = lv[coarse + x]
                        lv[fine + 2 * x] += cf
                        lv[fine + 2 * x + 1] += cf
                    continue
                for x in range(wc):
                    cf = lv[coarse + x]
                    for xx in range(r):
                        lv[fine + x * r + xx] += cf


if numba is not None:  # compiled on first call, then cached on disk
    _opts = {"nogil": True, "cache": True, "boundscheck": False, "error_model": "numpy"}
    # No reassoc: vectorised sums would add in an order that may depend on where the data lie
    # in memory, and training must be bit-for-bit repeatable (a resumed run equals a straight one).
    _jit = numba.njit(**_opts, fastmath={"contract"})
    _inline = numba.njit(**_opts, fastmath={"contract"})
    _sign_jit = _inline(_sign)
    _item_jit = _inline(_item)
    _difference_jit = _inline(_difference)
    _pool_sum_jit = _inline(_pool_sum)
    _pool_any_jit = _inline(_pool_any)
    _levels_jit = _inline(_levels)
    _level_weights_jit = _inline(_level_weights)
    _gradient_jit = _inline(_gradient)
    _forward_jit = _jit(_forward_kernel)
    _backward_jit = _jit(_backward_kernel)
