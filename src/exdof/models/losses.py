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
    C, H, W = pred.shape[-3:]
    m = mask.to(pred.dtype).expand(*lead, H, W).reshape(-1, 1, H, W)
    p = pred.reshape(-1, C, H, W) * m
    t = target.expand_as(pred).reshape(-1, C, H, W) * m
    total = pred.new_zeros(p.shape[0])
    for k in scales:
        if H % k:
            raise ConfigError(f"pool scale {k} does not divide the lens size {H}: choose pool scales that divide it")
        mp = F.avg_pool2d(m, k)
        total = total + masked_l1(F.avg_pool2d(p, k), F.avg_pool2d(t, k), mp[:, 0] > 0)
    return total.view(lead)


def image_loss(pred: Tensor, target: Tensor, mask: Tensor, scales: tuple[int, ...] = ()) -> tuple[Tensor, Tensor]:
    """``J_v`` / ``J_i`` of predictions ``(B, N, 3, H, 2H)`` against targets ``(B, N, ...)`` or
    one goal ``(B, 1, ...)``, with ``mask`` ``(B, N or 1, H, 2H)``.

    Returns:
        ``(loss, per_step)``: the training loss (plain term plus the pooled terms), a scalar, and
        the plain term per step ``(N,)`` (detached; the paper's metric).
    """
    target = target.expand_as(pred)
    mask = mask.expand(*pred.shape[:2], *pred.shape[-2:])
    plain = masked_l1(pred, target, mask)  # (B, N)
    loss = plain.mean()
    if scales:
        loss = loss + pooled_l1(pred, target, mask, scales).mean()
    return loss, plain.detach().mean(0)


def action_regulariser(actions: Tensor) -> Tensor:
    """``J_r`` (Eq. 4): ``1 / (6N) sum_i (x^2 + y^2 + z^2 + roll^2 + pitch^2 + yaw^2)``, batch mean."""
    return actions.pow(2).mean()
