"""Equirectangular <-> dual-fisheye conversion, for users of other 360 cameras.

Equirectangular layout (one definition, used everywhere in exdof): an image ``(..., C, He, We)``
(usually ``We = 2 He``) whose pixel ``(row i, col j)`` centre sees longitude
``lon = pi (1 - 2 (j + 0.5) / We)`` and latitude ``lat = (pi / 2) (1 - 2 (i + 0.5) / He)`` in
the camera body frame (x forward, y left, z up): the image centre looks forward (+x), moving
right in the image turns right (towards -y), the top row looks up. The direction is
``(cos lat cos lon, cos lat sin lon, sin lat)``.

Both conversions take an optional orientation ``R_equi_from_body`` ``(3, 3)`` or
``(B, 3, 3)``: the dual-fisheye camera's body frame expressed in the equirectangular frame.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ConfigError, ShapeError
from exdof.geometry.dualfisheye import DualFisheye
from exdof.geometry.se3 import check_rotation

__all__ = ["equirect_rays", "rays_to_equirect_grid", "dualfisheye_to_equirect", "equirect_to_dualfisheye"]


def equirect_rays(height: int, width: int | None = None, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Unit body-frame rays ``(He, We, 3)`` of the pixel centres of an equirectangular image."""
    width = 2 * height if width is None else width
    j = torch.arange(width, dtype=torch.float64, device=device) + 0.5
    i = torch.arange(height, dtype=torch.float64, device=device) + 0.5
    lon = math.pi * (1.0 - 2.0 * j / width)
    lat = 0.5 * math.pi * (1.0 - 2.0 * i / height)
    lat, lon = torch.meshgrid(lat, lon, indexing="ij")
    rays = torch.stack([torch.cos(lat) * torch.cos(lon), torch.cos(lat) * torch.sin(lon), torch.sin(lat)], -1)
    return rays.to(dtype)


def rays_to_equirect_grid(rays: Tensor, height: int, width: int) -> Tensor:
    """Rays ``(..., 3)`` -> ``grid_sample`` positions ``(..., 2)`` in an equirectangular image
    padded by one wrapped column on each side (``(He, We + 2)``, see :func:`_wrap_pad`)."""
    x, y, z = rays.unbind(-1)
    lon = torch.atan2(y, x)
    lat = torch.atan2(z, torch.hypot(x, y))
    px = 0.5 * width * (1.0 - lon / math.pi) + 1.0  # +1: the wrapped column on the left
    gx = px * (2.0 / (width + 2)) - 1.0
    gy = -lat * (2.0 / math.pi)
    return torch.stack([gx, gy], -1)


def _wrap_pad(equi: Tensor) -> Tensor:
    """Pad one column on each side with the opposite edge, so bilinear taps wrap in longitude."""
    return torch.cat([equi[..., -1:], equi, equi[..., :1]], dim=-1)


def _as_float(images: Tensor, name: str) -> tuple[Tensor, torch.dtype]:
    if not isinstance(images, Tensor) or images.dim() != 4:
        got = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
        raise ShapeError(f"{name} must be a (B, C, H, W) tensor, got {got}")
    if images.dtype == torch.uint8:
        return images.float(), torch.uint8
    if not images.is_floating_point():
        raise ShapeError(f"{name} must be float or uint8, got {images.dtype}")
    return images, images.dtype


def _restore(out: Tensor, dtype: torch.dtype) -> Tensor:
    return out.round().clamp(0, 255).to(torch.uint8) if dtype == torch.uint8 else out


def _batched_R(R: Tensor | None, dtype, device, batch: int) -> Tensor | None:
    """``R_equi_from_body`` checked and broadcast against an image batch of ``batch``."""
    if R is None:
        return None
    R = torch.as_tensor(R, device=device)
    R = R if R.is_floating_point() else R.double()
    if R.dim() == 2:
        R = R[None]
    if R.dim() != 3 or R.shape[-2:] != (3, 3):
        raise ShapeError(f"R_equi_from_body must be (3, 3) or (B, 3, 3), got {tuple(R.shape)}")
    check_rotation(R, name="R_equi_from_body")
    if R.shape[0] not in (1, batch) and batch != 1:
        raise ShapeError(f"R_equi_from_body has batch {R.shape[0]}, the images {batch}")
    return R.to(dtype)


def dualfisheye_to_equirect(
    images: Tensor, cam: DualFisheye, height: int | None = None, R_equi_from_body: Tensor | None = None
) -> Tensor:
    """Dual-fisheye images ``(B, C, H, 2H)`` (float or uint8) -> equirectangular
    ``(B, C, height, 2 height)`` (default height H). Directions no lens saw are 0."""
    x, dtype = _as_float(images, "images")
    height = cam.size if height is None else int(height)
    if height < 1:
        raise ConfigError(f"height must be a positive number of pixels, got {height}")
    rays = equirect_rays(height, 2 * height, x.dtype, x.device)[None]  # in the equirect frame
    R = _batched_R(R_equi_from_body, x.dtype, x.device, x.shape[0])
    if R is not None:  # body = R^T equi
        rays = torch.einsum("bji,bhwj->bhwi", R, rays.expand(R.shape[0], -1, -1, -1))
        x = x.expand(R.shape[0], *x.shape[1:]) if x.shape[0] == 1 else x
    return _restore(cam.warp(x, cam.lookup(rays)), dtype)


def equirect_to_dualfisheye(
    equi: Tensor, cam: DualFisheye, R_equi_from_body: Tensor | None = None, *, return_mask: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """Equirectangular images ``(B, C, He, We)`` (float or uint8) -> dual-fisheye
    ``(B, C, H, 2H)`` for camera ``cam``; 0 outside the image circles. Bilinear, wrapping in
    longitude. With ``return_mask`` also the ``(B or 1, H, 2H)`` image-circle mask."""
    x, dtype = _as_float(equi, "equi")
    He, We = x.shape[-2:]
    rays, circle = cam.pixel_rays(x.dtype, x.device)
    rays = rays[None]
    R = _batched_R(R_equi_from_body, x.dtype, x.device, x.shape[0])
    if R is not None:  # equi = R body
        rays = torch.einsum("bij,bhwj->bhwi", R, rays.expand(R.shape[0], -1, -1, -1))
        x = x.expand(R.shape[0], *x.shape[1:]) if x.shape[0] == 1 else x
    grid = rays_to_equirect_grid(rays, He, We)
    if grid.shape[0] != x.shape[0]:
        grid = grid.expand(x.shape[0], -1, -1, -1)
    out = F.grid_sample(_wrap_pad(x), grid, mode="bilinear", padding_mode="border", align_corners=False)
    out = out * circle.to(out.dtype)
    out = _restore(out, dtype)
    return (out, circle[None]) if return_mask else out
