"""Losses (paper Sec. IV-A, Eqs. 2-4), with masks inside.

- ``J_v`` (Eq. 2): mean absolute pixel difference between the true images I(i) and the
  predictions, over the N steps, counted only where the mask allows (inside the image circles,
  not the robot body; for ObjNet only the RoI).
- ``J_i`` (Eq. 3): the same between the goal image I_G and every step's prediction.
- ``J_r`` (Eq. 4): the mean square of the actions (translations in metres, rotations in radians).
- ``J_p = J_i + k_r J_r``.

Beyond the paper, every image term can add L1 differences of average-pooled images (scales 2, 4,
8, ...): coarse terms give gradients that reach farther than bilinear sampling of fine texture,
which is what makes policies learn through the predictor sooner (../shared/REFERENCE.md, sec. 6).
The reported metric is always the plain ``J_v`` / ``J_i``.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ConfigError
from exdof.models import kernels

__all__ = ["masked_l1", "pooled_l1", "image_loss", "action_regulariser", "policy_pool_scales"]


def policy_pool_scales(size: int) -> tuple[int, ...]:
    """The pooled terms of policy training (and of the controllers' cost J_i) for lenses of
    ``size`` px: 2, 4, ... 32, up to ``size / 2``."""
    return tuple(k for k in (2, 4, 8, 16, 32) if k <= size // 2)


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean |pred - target| over masked pixels, per leading index.

    Args:
        pred, target: ``(..., C, H, W)``.
        mask: ``(..., H, W)`` bool or float (broadcast over C).

    Returns:
        ``(...)``: per image, the mean over its masked pixels and channels (0 where the mask is empty).
    """
    m = mask.to(pred.dtype).unsqueeze(-3)
    num = ((pred - target).abs() * m).sum(dim=(-3, -2, -1))
    den = m.sum(dim=(-3, -2, -1)) * pred.shape[-3]
    return num / den.clamp_min(1.0)


def pooled_l1(pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...]) -> Tensor:
    """Sum over ``scales`` of the masked L1 between ``k x k`` average-pooled masked images (each
    lens pooled on its own): ``(..., C, H, 2H)`` -> ``(...)``."""
    if not scales:
        return pred.new_zeros(pred.shape[:-3])
    lead = pred.shape[:-3]
    m = mask.to(pred.dtype).expand(*lead, *pred.shape[-2:]).unsqueeze(-3)
    return _pooled_terms((pred - target.expand_as(pred)) * m, m, scales)


def _pooled_terms(d: Tensor, m: Tensor, scales: tuple[int, ...]) -> Tensor:
    """:func:`pooled_l1` from the masked difference ``d = (pred - target) m`` ``(..., C, H, W)``
    and the mask ``m`` ``(..., 1, H, W)``: pooling is linear, so ``pool(p m) - pool(t m) =
    pool(d)``, and a scale that a smaller one divides is pooled from that one's level (a 2x2
    average of 2x2 averages is the 4x4 average): one pass at full resolution in all."""
    lead = d.shape[:-3]
    C, H, W = d.shape[-3:]
    level, mlevel, at = d.reshape(-1, C, H, W), m.reshape(-1, 1, H, W), 1
    total = d.new_zeros(level.shape[0])
    for k in sorted(scales):
        _check_scale(k, H)
        if k % at:  # not a multiple of the level reached: pool from full resolution
            level, mlevel, at = d.reshape(-1, C, H, W), m.reshape(-1, 1, H, W), 1
        level, mlevel, at = F.avg_pool2d(level, k // at), F.avg_pool2d(mlevel, k // at), k
        keep = (mlevel > 0).to(d.dtype)
        num = (level.abs() * keep).sum(dim=(-3, -2, -1))
        total = total + num / (keep.sum(dim=(-3, -2, -1)) * C).clamp_min(1.0)
    return total.view(lead)


def _check_scale(k: int, H: int) -> None:
    if H % k:
        raise ConfigError(f"pool scale {k} does not divide the lens size {H}: choose pool scales that divide it")


def image_loss(pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...] = ()) -> tuple[Tensor, Tensor]:
    """``J_v`` / ``J_i`` of predictions ``(B, N, 3, H, 2H)`` against targets ``(B, N, ...)`` or
    one goal ``(B, 1, ...)``, with ``mask`` ``(B, N or 1, H, 2H)``.

    The same values as :func:`masked_l1` plus :func:`pooled_l1`, in fewer passes over the
    images: the masked difference ``d = (pred - target) m`` is formed once, ``|d| = m |pred -
    target|`` gives the plain term (``m >= 0``) and the pooled terms pool ``d`` itself. On a CPU
    (float32, bool mask) the compiled kernels of :mod:`exdof.models.kernels` compute it.

    Returns:
        ``(loss, per_step)``: the training loss (plain term plus the pooled terms), a scalar, and
        the plain term per step ``(N,)`` (detached; the paper's metric).
    """
    if kernels.serves(pred, target, mask, scales):  # the compiled kernels: the same terms in fewer passes
        for k in scales:
            _check_scale(k, pred.shape[-2])
        plain, pooled = kernels.image_terms(pred, target, mask, scales)
        loss = plain.mean() + pooled.mean() if scales else plain.mean()
        return loss, plain.detach().mean(0)
    m = mask.to(pred.dtype).expand(*pred.shape[:2], *pred.shape[-2:]).unsqueeze(-3)  # (B, N, 1, H, 2H)
    d = (pred - target.expand_as(pred)) * m
    den = (m.sum(dim=(-3, -2, -1)) * pred.shape[-3]).clamp_min(1.0)
    plain = d.abs().sum(dim=(-3, -2, -1)) / den  # (B, N)
    loss = plain.mean()
    if scales:
        loss = loss + _pooled_terms(d, m, scales).mean()
    return loss, plain.detach().mean(0)


def action_regulariser(actions: Tensor) -> Tensor:
    """``J_r`` (Eq. 4): ``1 / (6N) sum_i (x^2 + y^2 + z^2 + roll^2 + pitch^2 + yaw^2)``, batch mean."""
    return actions.pow(2).mean()
