"""The dual-fisheye camera model and virtual camera rotation (VCR, paper Sec. III-A).

Frames and layout (defined here once; see ``docs/conventions.md``):

- Camera body frame: x forward (the front lens' axis), y left, z up.
- Lens optical frame: z along the lens axis, x to the image right, y to the image bottom.
  The front lens' optical frame in the body frame is ``R_body_from_front`` with columns
  ``(0, -1, 0), (0, 0, -1), (1, 0, 0)``; the back lens' is ``T_l @ R_body_from_front``, where
  ``T_l`` (body frame) defaults to 180 deg about the vertical: the back lens looks along -x,
  its image right is +y, and its image is stored as that lens sees it (not mirrored).
- Image ``(..., C, H, 2H)``: the front lens in columns ``[0, H)``, the back lens in
  ``[H, 2H)``, each an inscribed image circle of radius H/2 pixels.
- Pixel coordinates are continuous with pixel ``(row i, col j)`` centred at
  ``(x, y) = (j + 0.5, i + 0.5)``; a pixel is inside its image circle when its centre is.
  Normalised lens coordinates ``(u, v) = (x, y) / (H / 2) - 1`` per lens, so the image-circle
  rim is ``u^2 + v^2 = 1`` and ``r(fov / 2)`` maps to radius 1 (the paper's standardised
  ``(u, v) in [-1, 1]^2``).

VCR looks up, for every pixel of the rotated (virtual) camera, the ray it sees in the
original camera's body frame (``R @ d``), projects it into the lens in which it lies
farthest inside the image circle, and samples there bilinearly. For fov = 180 deg and the
default ``T_l`` this lens choice is exactly the paper's z-filter (``Q^{mu nu}_T(z) >= 0``,
Eq. (1)). No seams: before sampling, the 2-pixel band just outside each circle is filled
with the nearest in-circle pixel, and sample positions are kept inside the source lens'
square, so a tap never reads the black outside a circle nor the other lens (equivalent to
weighting taps by the in-circle mask, at a third of the cost).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ShapeError
from exdof.geometry.lenses import KannalaBrandt, LensModel, get_lens
from exdof.geometry.se3 import check_rotation, rpy_to_matrix

__all__ = ["R_BODY_FROM_FRONT", "DualFisheye", "Warp"]

#: Orientation of the front lens' optical frame in the camera body frame (columns: the
#: optical x, y, z axes in body coordinates).
R_BODY_FROM_FRONT = ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))

# Pixels per chunk when sampling a batch without autograd: keeps the working set in cache.
_CHUNK_PIXELS = 1 << 19
# Added to x^2 + y^2 under the square root in projection: smooth on the lens axis, and far
# below float32 resolution for any ray off it.
_AXIS_EPS = 1e-30


@dataclass(frozen=True)
class Warp:
    """A precomputed lookup into dual-fisheye images, reusable for images, masks and labels.

    Attributes:
        grid: ``(B, *out_shape, 2)`` sampling positions in the ``(H, 2H)`` source image, in
            ``grid_sample``'s normalised coordinates (``align_corners=False``); positions with
            no source lie far outside.
        valid: ``(B, *out_shape)`` bool, True where the output pixel is inside its image circle
            (or is a requested ray) and has a source inside a source image circle.
        size: lens size H of the source images, in pixels.
    """

    grid: Tensor
    valid: Tensor
    size: int

    @property
    def batch(self) -> int:
        return self.grid.shape[0]


class DualFisheye:
    """A dual-fisheye (two back-to-back fisheye lenses) camera: rays, projection and VCR.

    Args:
        size: lens image size H in pixels; each lens is H x H, the image H x 2H.
        fov: per-lens field of view in radians (90 deg to the lens model's limit, 360 deg for
            equidistant); above 180 deg the lenses overlap.
        lens: lens model name (``equidistant``, ``equisolid``, ``stereographic``,
            ``orthographic``, ``kannala_brandt``) or a :class:`LensModel` object.
        T_l: front-to-back lens rotation in the body frame: the back lens' optical frame is
            ``T_l @ R_BODY_FROM_FRONT``. A ``(3, 3)`` or ``(4, 4)`` matrix (translation ignored:
            only directions matter for rotation) or ``(roll, pitch, yaw)`` in radians. Default
            ``Rz(pi)``, 180 deg about the lens' vertical image axis. A measured Theta SC value
            is ``T_l=(radians(0.67), radians(1.11), radians(178.76))``.

    Example:
        >>> cam = DualFisheye(64)
        >>> img = torch.rand(2, 3, 64, 128)
        >>> R = rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi]))
        >>> out = cam.rotate(img, R)
        >>> out.shape
        torch.Size([2, 3, 64, 128])
    """

    def __init__(
        self,
        size: int,
        fov: float = math.pi,
        lens: str | LensModel = "equidistant",
        T_l: Tensor | Sequence[float] | Sequence[Sequence[float]] | None = None,
    ) -> None:
        if not isinstance(size, int) or isinstance(size, bool) or size < 2:
            raise ShapeError(f"size must be an int >= 2 (pixels per lens), got {size!r}")
        fov = float(fov)
        if not (math.radians(90.0) - 1e-9 <= fov <= 2 * math.pi):
            raise ValueError(f"fov must be between 90 and 360 deg (in radians), got {math.degrees(fov):.2f} deg")
        self.size = size
        self.fov = fov
        self.lens = get_lens(lens)
        self.lens.validate(fov / 2)
        self.T_l = self._parse_T_l(T_l)
        front = torch.tensor(R_BODY_FROM_FRONT, dtype=torch.float64)
        #: ``(2, 3, 3)`` float64: optical frames of the front and back lens in the body frame.
        self.R_body_from_optical = torch.stack([front, self.T_l @ front])
        #: The back lens' optical frame from the front one's.
        self._Q_back_from_front = self.R_body_from_optical[1].T @ self.R_body_from_optical[0]
        mirror = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
        self._back_is_mirror = bool(torch.allclose(self._Q_back_from_front, mirror, rtol=0.0, atol=1e-12))
        self._r_max = float(self.lens.radius(torch.tensor(fov / 2, dtype=torch.float64)))
        self._cache: dict[tuple, tuple[Tensor, ...]] = {}

    @staticmethod
    def _parse_T_l(T_l) -> Tensor:
        if T_l is None:  # Rz(pi), exactly
            return torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        T_l = torch.as_tensor(T_l, dtype=torch.float64)
        if T_l.shape == (3,):
            return rpy_to_matrix(T_l)
        if T_l.shape == (4, 4):
            T_l = T_l[:3, :3]
        if T_l.shape != (3, 3):
            raise ShapeError(f"T_l must be (3, 3), (4, 4) or (roll, pitch, yaw), got shape {tuple(T_l.shape)}")
        check_rotation(T_l, name="T_l")
        return T_l

    def __repr__(self) -> str:
        lens = repr(self.lens) if isinstance(self.lens, KannalaBrandt) else self.lens.name
        return f"DualFisheye(size={self.size}, fov={math.degrees(self.fov):.1f} deg, lens={lens})"

    # ------------------------------------------------------------------ projection
    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, 2H): image height and width in pixels."""
        return (self.size, 2 * self.size)

    def _front_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(3, 3)``: the front lens' optical frame from the body frame."""
        return self.R_body_from_optical[0].T.to(dtype=dtype, device=device)

    def _optical_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(6, 3)``: rows 0-2 front optical from body, rows 3-5 back optical from body."""
        return self.R_body_from_optical.transpose(-1, -2).reshape(6, 3).to(dtype=dtype, device=device)

    def _project_components(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Optical-frame components -> radial factor ``k`` (u = k x, v = k y), ``rho`` and, for
        lens models with a limited range, the in-range mask (``None`` when every ray is)."""
        if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad or z.requires_grad):
            # sqrt(x^2 + y^2 + tiny) keeps theta and k smooth on the axis: there theta ~ s / z
            # and k = r(theta) / s -> r'(0) / z, the paraxial limit, with finite gradients.
            s = torch.sqrt(x * x + y * y + _AXIS_EPS)
        else:  # the same value in two passes
            s = torch.hypot(x, y).clamp_min_(_AXIS_EPS**0.5)
        theta = torch.atan2(s, z)  # accurate everywhere, unlike acos(z)
        in_range = None
        if self.lens.theta_limit < math.pi:
            in_range = theta <= self.lens.theta_limit
            theta = theta.clamp(max=self.lens.theta_limit)
        rho = self.lens.radius(theta) * (1.0 / self._r_max)
        return rho / s, rho, in_range

    def project_optical(self, rays: Tensor) -> tuple[Tensor, Tensor]:
        """Rays in a lens' optical frame ``(..., 3)`` (any non-zero length) -> normalised lens
        coordinates ``(u, v)`` ``(..., 2)`` and normalised radius ``rho`` ``(...)``.

        ``rho = r(theta) / r(fov / 2)``: the ray is inside the image circle iff ``rho <= 1``.
        Rays beyond the lens model's range get ``rho = inf``. Gradients are finite everywhere,
        the lens axis included (no ``acos``; see ``_project_components``).
        """
        if rays.shape[-1:] != (3,):
            raise ShapeError(f"rays must have shape (..., 3), got {tuple(rays.shape)}")
        x, y, z = rays.unbind(-1)
        k, rho, in_range = self._project_components(x, y, z)
        if in_range is not None:
            rho = torch.where(in_range, rho, math.inf)
        return torch.stack([k * x, k * y], dim=-1), rho

    def backproject_optical(self, uv: Tensor) -> Tensor:
        """Normalised lens coordinates ``(..., 2)`` -> unit rays in the lens' optical frame
        ``(..., 3)`` (Algorithm 1, BackProj, for any lens model). Points with radius > 1 get
        rays beyond fov / 2 where the model allows it."""
        if uv.shape[-1:] != (2,):
            raise ShapeError(f"uv must have shape (..., 2), got {tuple(uv.shape)}")
        rho2 = (uv * uv).sum(-1)
        tiny = rho2 <= 1e-24
        rho = torch.sqrt(torch.where(tiny, torch.ones_like(rho2), rho2))
        theta = self.lens.theta(rho * self._r_max)
        # sin(theta) / rho -> theta'(0) r_max at the centre.
        k = torch.where(tiny, torch.full_like(rho, self._r_max), torch.sin(theta) / rho)
        return torch.stack(
            [k * uv[..., 0], k * uv[..., 1], torch.where(tiny, torch.ones_like(rho), torch.cos(theta))], -1
        )

    def pixel_to_uv(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """Full-image pixel coordinates ``(..., 2)`` = (x, y), x in ``[0, 2H)`` -> lens index
        ``(...)`` (0 front, 1 back, int64) and normalised lens coordinates ``(..., 2)``."""
        if pixels.shape[-1:] != (2,):
            raise ShapeError(f"pixels must have shape (..., 2), got {tuple(pixels.shape)}")
        half = 0.5 * self.size
        lens = (pixels[..., 0] >= self.size).long()
        x = pixels[..., 0] - lens.to(pixels.dtype) * self.size
        return lens, torch.stack([x / half - 1.0, pixels[..., 1] / half - 1.0], -1)

    def backproject(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """Full-image pixel coordinates ``(..., 2)`` -> unit rays in the body frame ``(..., 3)``
        and ``valid`` ``(...)`` (True inside the image circles)."""
        lens, uv = self.pixel_to_uv(pixels)
        rays_opt = self.backproject_optical(uv)
        R = self.R_body_from_optical.to(dtype=pixels.dtype, device=pixels.device)[lens]
        valid = (uv * uv).sum(-1) <= 1.0
        return (R @ rays_opt[..., None]).squeeze(-1), valid

    def project(self, rays: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Rays in the body frame ``(..., 3)`` -> (lens, pixels, valid).

        ``lens`` ``(...)`` int64 (0 front, 1 back) is the lens in which the ray lies farthest
        inside the image circle; ``pixels`` ``(..., 2)`` are full-image (x, y) coordinates
        (x offset by H for the back lens); ``valid`` is True where the ray is inside that
        lens' image circle.
        """
        if rays.shape[-1:] != (3,):
            raise ShapeError(f"rays must have shape (..., 3), got {tuple(rays.shape)}")
        M = self._optical_from_body(rays.dtype, rays.device)
        o = (rays @ M.T).unflatten(-1, (2, 3))  # (..., 2 lenses, 3)
        uv, rho = self.project_optical(o)
        lens = (rho[..., 1] < rho[..., 0]).long()
        uv_sel = torch.gather(uv, -2, lens[..., None, None].expand(*lens.shape, 1, 2)).squeeze(-2)
        rho_sel = torch.gather(rho, -1, lens[..., None]).squeeze(-1)
        half = 0.5 * self.size
        px = (uv_sel[..., 0] + 1.0) * half + lens.to(rays.dtype) * self.size
        py = (uv_sel[..., 1] + 1.0) * half
        return lens, torch.stack([px, py], -1), rho_sel <= 1.0

    # ------------------------------------------------------------------ cached grids
    def pixel_rays(self, dtype: torch.dtype = torch.float32, device=None) -> tuple[Tensor, Tensor]:
        """Body-frame unit rays of every pixel centre ``(H, 2H, 3)`` and the image-circle mask
        ``(H, 2H)`` bool. Cached per dtype and device."""
        key = ("rays", dtype, str(device))
        if key not in self._cache:
            H = self.size
            ys, xs = torch.meshgrid(
                torch.arange(H, dtype=torch.float64) + 0.5,
                torch.arange(2 * H, dtype=torch.float64) + 0.5,
                indexing="ij",
            )
            rays, valid = self.backproject(torch.stack([xs, ys], -1))
            self._cache[key] = (rays.to(dtype=dtype, device=device), valid.to(device=device))
        return self._cache[key]  # type: ignore[return-value]

    def circle_mask(self, device=None) -> Tensor:
        """``(H, 2H)`` bool: True for pixels whose centre is inside their image circle."""
        return self.pixel_rays(torch.float32, device)[1]

    # ------------------------------------------------------------------ warps
    def _check_R(self, R: Tensor, dtype, device) -> Tensor:
        R = torch.as_tensor(R, dtype=dtype, device=device)
        if R.dim() == 2:
            R = R[None]
        if R.dim() != 3 or R.shape[-2:] != (3, 3):
            raise ShapeError(f"R must have shape (3, 3) or (B, 3, 3), got {tuple(R.shape)}")
        check_rotation(R)
        return R

    def lookup(self, rays: Tensor, valid: Tensor | None = None) -> Warp:
        """A :class:`Warp` that samples dual-fisheye images along body-frame rays.

        Args:
            rays: ``(B, *out_shape, 3)`` directions in the source camera's body frame (any
                non-zero length).
            valid: optional ``(B or 1, *out_shape)`` bool of output positions to fill.
        """
        if rays.dim() < 2 or rays.shape[-1] != 3:
            raise ShapeError(f"rays must have shape (B, ..., 3), got {tuple(rays.shape)}")
        M = self._front_from_body(rays.dtype, rays.device)
        out_shape = rays.shape[:-1]
        if valid is not None:
            valid = valid.expand(out_shape).reshape(out_shape[0], -1)
        grid, ok = self._grid(M[None], torch.movedim(rays, -1, 1).flatten(2), valid)
        return Warp(grid=grid.reshape(*out_shape, 2), valid=ok.reshape(out_shape), size=self.size)

    def rotation_warp(self, R: Tensor, dtype: torch.dtype = torch.float32, device=None) -> Warp:
        """The :class:`Warp` of a virtual camera rotation (compute once, apply to many tensors).

        Args:
            R: ``(3, 3)`` or ``(B, 3, 3)``: orientation of the virtual camera's body frame in
                the original camera's body frame (the paper's T). A direction seen as ``d`` by
                the original camera is seen as ``R^T d`` by the virtual one.
        """
        R = self._check_R(R, dtype, device)
        circle = self.pixel_rays(dtype, R.device)[1]
        H = self.size
        # T^{mu nu} of Eq. (1) folded into one matrix: front optical <- original body <- virtual
        # body (the back lens follows from the front one inside _grid).
        M = self._front_from_body(dtype, R.device) @ R  # (B, 3, 3)
        grid, ok = self._grid(M, self._pixel_rays_T(dtype, R.device), circle.reshape(1, -1))
        return Warp(grid=grid.reshape(-1, H, 2 * H, 2), valid=ok.reshape(-1, H, 2 * H), size=H)

    def _pixel_rays_T(self, dtype: torch.dtype, device) -> Tensor:
        """``(1, 3, H * 2H)`` contiguous: the pixel rays, component-major."""
        key = ("rays_T", dtype, str(device))
        if key not in self._cache:
            rays = self.pixel_rays(dtype, device)[0]
            self._cache[key] = (rays.reshape(-1, 3).T.contiguous()[None],)
        return self._cache[key][0]

    def _grid(self, M: Tensor, rays: Tensor, out_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Sampling grid ``(B, N, 2)`` and validity ``(B, N)`` of rays ``rays`` ``(B or 1, 3, N)``
        seen through ``M`` ``(B or 1, 3, 3)``, the front lens' optical frame from the rays' frame.
        ``out_mask`` ``(B or 1, N)`` bool: output positions to fill (others get no source).

        The hot path of VCR, written for few passes over memory (on a CPU, elementwise passes
        and ``torch.where`` dominate): lens selection and invalidation by arithmetic.
        """
        B, N = max(M.shape[0], rays.shape[0]), rays.shape[-1]
        if rays.shape[0] == 1:  # one gemm for the whole batch
            o_front = (M.reshape(-1, 3) @ rays[0]).reshape(M.shape[0], 3, N).expand(B, 3, N)
        else:
            o_front = M @ rays
        dtype, device = o_front.dtype, o_front.device
        x, y, z = o_front.unbind(1)
        # The lens where the ray lies farthest inside its circle has the smaller theta (both
        # lenses share one monotonic model), i.e. the larger optical z: for fov = 180 deg and
        # the default T_l this is the paper's z >= 0 filter of Eq. (1). half_sign is +1/2 for
        # the front lens and -1/2 for the back one; x is the source lens' x times the sign.
        if self._back_is_mirror:
            # Default T_l: the back optical frame is (-x, y, -z) of the front one.
            half_sign = torch.copysign(o_front.new_tensor(0.5), z)
            z = z.abs()
        else:
            o_back = self._Q_back_from_front.to(dtype=dtype, device=device) @ o_front
            front = (z >= o_back[:, 2]).to(dtype)
            x_b, y, z = torch.addcmul(o_back, o_front - o_back, front[:, None]).unbind(1)
            half_sign = front - 0.5
            x = x_b * (2.0 * half_sign)
        k, rho, in_range = self._project_components(x, y, z)
        ok = rho <= 1.0
        if in_range is not None:
            ok = ok & in_range
        if out_mask is not None:
            ok = ok & out_mask
        # grid_sample x over the whole (H, 2H) image: gx = u / 2 - 1 / 2 for the front lens and
        # u / 2 + 1 / 2 for the back one, i.e. gx = half_sign (k x - 1); gy = v. u and v are
        # clamped to the outermost pixel centres of the lens (a move of < 0.5 px, at the four
        # points where the circle touches its square only), so every bilinear tap lies in the
        # source lens' own square. Rays with no source get k x = -7, so gx = -+4: far outside,
        # where every tap is zero padding.
        lim = 1.0 - 1.0 / self.size
        if torch.is_grad_enabled() and k.requires_grad:
            kx = torch.clamp(k * x, -lim, lim).masked_fill(~ok, -7.0)
            grid = torch.stack([(kx - 1.0) * half_sign, torch.clamp(k * y, -lim, lim)], dim=-1)
        else:  # in place, and straight into the interleaved grid: fewer passes over memory
            grid = torch.empty(B, N, 2, dtype=dtype, device=device)
            kx = torch.mul(k, x).clamp_(-lim, lim).masked_fill_(~ok, -7.0).sub_(1.0)
            torch.mul(kx, half_sign, out=grid[..., 0])
            torch.mul(k, y, out=grid[..., 1]).clamp_(-lim, lim)
        return grid, ok

    def _rim_band(self, device) -> tuple[Tensor, Tensor]:
        """Flat pixel indices ``(K,)`` of the band just outside each image circle (centres within
        2 px of the rim, inside the lens' square) and of the nearest in-circle pixel of each."""
        key = ("band", str(device))
        if key not in self._cache:
            H = self.size
            c = 0.5 * H
            ys, xs = np.meshgrid(np.arange(H) + 0.5, np.arange(H) + 0.5, indexing="ij")
            dx, dy = xs - c, ys - c
            dist = np.hypot(dx, dy)
            band = (dist > c) & (dist <= c + 2.0)
            by, bx = np.nonzero(band)
            # Walk from the band pixel towards the centre until the pixel is inside the circle.
            src = np.zeros((len(by), 2), dtype=np.int64)
            for i, (py, px) in enumerate(zip(by, bx, strict=True)):
                d = dist[py, px]
                for step in np.arange(d - c, d + 1.0, 0.25):
                    qx = int(np.floor(c + dx[py, px] * (d - step) / d))
                    qy = int(np.floor(c + dy[py, px] * (d - step) / d))
                    if 0 <= qx < H and 0 <= qy < H and dist[qy, qx] <= c:
                        src[i] = (qy, qx)
                        break
            dst_idx = [by * 2 * H + bx + lens * H for lens in (0, 1)]
            src_idx = [src[:, 0] * 2 * H + src[:, 1] + lens * H for lens in (0, 1)]
            self._cache[key] = (
                torch.as_tensor(np.concatenate(dst_idx), device=device),
                torch.as_tensor(np.concatenate(src_idx), device=device),
            )
        return self._cache[key]  # type: ignore[return-value]

    def _source_buffer(self, images: Tensor) -> Tensor:
        """``(B, C, H, 2H)`` -> a copy in which the band just outside each image circle holds
        the nearest in-circle pixel's value: bilinear taps of any source point inside a circle
        then never read the black (or anything else) outside it, so there are no seams."""
        dst, src = self._rim_band(images.device)
        buf = images.clone()
        flat = buf.view(*buf.shape[:2], -1)
        flat[:, :, dst] = flat[:, :, src]
        return buf

    def _check_images(self, images: Tensor) -> tuple[Tensor, torch.dtype, bool]:
        if not isinstance(images, Tensor):
            raise ShapeError(f"images must be a torch.Tensor, got {type(images).__name__}")
        squeeze = images.dim() == 3
        if squeeze:
            images = images[None]
        H = self.size
        if images.dim() != 4 or tuple(images.shape[-2:]) != (H, 2 * H):
            raise ShapeError(
                f"images must have shape (B, C, {H}, {2 * H}) or (C, {H}, {2 * H}) for this camera "
                f"(size={H}), got {tuple(images.shape)}"
            )
        in_dtype = images.dtype
        if in_dtype == torch.uint8:
            images = images.float()
        elif not images.is_floating_point():
            raise ShapeError(f"images must be float or uint8, got {in_dtype}")
        return images, in_dtype, squeeze

    def _sample(self, images: Tensor, grid: Tensor, mode: str, out: Tensor | None = None) -> Tensor:
        """Seam-free sampling of ``images`` ``(b, C, H, 2H)`` at ``grid`` ``(b, h, w, 2)`` ->
        ``(b, C, h, w)`` (written into ``out`` if given). Outputs without a source were sent
        outside the image by the grid, so they are 0."""
        buf = self._source_buffer(images)
        if out is None:
            return F.grid_sample(buf, grid, mode=mode, padding_mode="zeros", align_corners=False)
        out.copy_(F.grid_sample(buf, grid, mode=mode, padding_mode="zeros", align_corners=False))
        return out

    def _sample_batched(self, images: Tensor, warp_of, mode: str, needs_grad: bool) -> tuple[Tensor, Tensor]:
        """Sample a batch in cache-sized chunks (about 2x faster on a CPU than one pass, whose
        intermediates all stream through main memory). ``warp_of(slice)`` gives that chunk's
        ``(grid, valid)``, with a batch of 1 or of the chunk. Returns samples ``(B, C, h, w)``
        and valid ``(B, *out_shape)``."""
        B = images.shape[0]
        chunk = B if needs_grad else max(1, _CHUNK_PIXELS // (images.shape[-1] * images.shape[-2]))
        out, valid = None, []
        for b0 in range(0, B, chunk):
            sl = slice(b0, min(B, b0 + chunk))
            n = sl.stop - sl.start
            grid, v = warp_of(sl)
            grid = grid.to(images.dtype)
            if grid.shape[0] != n:
                grid, v = grid.expand(n, *grid.shape[1:]), v.expand(n, *v.shape[1:])
            grid = grid if grid.dim() == 4 else grid.reshape(n, -1, 1, 2)
            if n == B:
                return self._sample(images, grid, mode), v
            if out is None:
                out = images.new_empty(B, images.shape[1], *grid.shape[1:3])
            self._sample(images[sl], grid, mode, out=out[sl])
            valid.append(v)
        return out, torch.cat(valid)

    def _finish(
        self, out: Tensor, valid: Tensor, in_dtype: torch.dtype, squeeze: bool, return_mask: bool
    ) -> Tensor | tuple[Tensor, Tensor]:
        out = out.reshape(out.shape[0], out.shape[1], *valid.shape[1:])
        if in_dtype == torch.uint8:
            out = out.round().clamp(0, 255).to(torch.uint8)
        if squeeze:
            out, valid = out[0], valid[0]
        return (out, valid) if return_mask else out

    def warp(
        self, images: Tensor, warp: Warp, *, mode: str = "bilinear", return_mask: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Sample dual-fisheye ``images`` ``(B, C, H, 2H)`` (or ``(C, H, 2H)``; float or uint8)
        through a precomputed :class:`Warp`.

        ``mode`` is ``"bilinear"`` or ``"nearest"`` (for labels and masks); both are seam-free
        (taps near a rim read the nearest in-circle pixel, never the outside). Output pixels
        with no source are 0. A warp of batch 1 applies to every image; otherwise batches must
        match. uint8 in, uint8 out (rounded). Differentiable with respect to the images (and the
        warp's grid).

        Returns:
            ``(B, C, *out_shape)`` images, and with ``return_mask`` the ``(B, *out_shape)`` bool
            validity mask (``warp.valid``).
        """
        images, in_dtype, squeeze = self._check_images(images)
        if warp.size != self.size:
            raise ShapeError(f"the warp was made for size {warp.size}, the camera has size {self.size}")
        if mode not in ("bilinear", "nearest"):
            raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
        B, wb = images.shape[0], warp.grid.shape[0]
        if wb not in (1, B):
            raise ShapeError(f"warp batch {wb} does not match image batch {B}")

        def warp_of(sl: slice) -> tuple[Tensor, Tensor]:
            return (warp.grid, warp.valid) if wb == 1 else (warp.grid[sl], warp.valid[sl])

        needs_grad = torch.is_grad_enabled() and (images.requires_grad or warp.grid.requires_grad)
        out, valid = self._sample_batched(images, warp_of, mode, needs_grad)
        return self._finish(out, valid, in_dtype, squeeze, return_mask)

    def rotate(self, images: Tensor, R: Tensor, *, return_mask: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Virtual camera rotation: the image the camera would have taken rotated by ``R``.

        Args:
            images: ``(B, C, H, 2H)`` or ``(C, H, 2H)``, float (any range) or uint8.
            R: ``(3, 3)`` or ``(B, 3, 3)`` rotation: the orientation of the virtual camera's
                body frame expressed in the original camera's body frame (the paper's T); a
                direction seen as ``d`` originally is seen as ``R^T d`` by the virtual camera.
            return_mask: also return the ``(B, H, 2H)`` bool mask of pixels that are inside
                the image circles and have a source.

        Returns:
            The rotated images, same shape and dtype; 0 outside the circles and where no lens
            saw the ray (fov < 180 deg). Differentiable with respect to ``images`` and ``R``.
        """
        images, in_dtype, squeeze = self._check_images(images)
        R = self._check_R(R, images.dtype, images.device)
        B = images.shape[0]
        if R.shape[0] not in (1, B):
            raise ShapeError(f"R has batch {R.shape[0]}, images have batch {B}")
        if R.shape[0] == 1:  # one warp for all: compute it once
            w = self.rotation_warp(R, dtype=images.dtype, device=images.device)

            def warp_of(sl: slice) -> tuple[Tensor, Tensor]:
                return w.grid, w.valid
        else:

            def warp_of(sl: slice) -> tuple[Tensor, Tensor]:
                w = self.rotation_warp(R[sl], dtype=images.dtype, device=images.device)
                return w.grid, w.valid

        needs_grad = torch.is_grad_enabled() and (images.requires_grad or R.requires_grad)
        out, valid = self._sample_batched(images, warp_of, "bilinear", needs_grad)
        return self._finish(out, valid, in_dtype, squeeze, return_mask)
