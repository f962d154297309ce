"""Virtual camera rotation (VCR, paper Sec. III-A, Algorithm 1 and Eq. (1)): warps of
dual-fisheye images.

The camera (lens, size, pixel <-> ray, masks) is :class:`~exdof.geometry.DualFisheye`; this
module holds the warp over it. Frames and image layout are those of
:mod:`exdof.geometry.dualfisheye`.

VCR looks up, for every pixel of the rotated (virtual) camera, the ray it sees in the
original camera's body frame (``R @ d``), projects it into the lens in which it lies
farthest inside the image circle, and samples there bilinearly. For fov = 180 deg and the
default ``T_l`` this lens choice is exactly the paper's z-filter (``Q^{mu nu}_T(z) >= 0``,
Eq. (1)), which blends the four lens-to-lens patterns (front/back to front/back) into one
image. No seams: images are sampled from a buffer in which each lens has its own padded
square and the 2-pixel band just outside each circle holds the nearest in-circle pixel, so a
bilinear tap never reads the black outside a circle nor the other lens (the effect of
weighting taps by the in-circle mask and renormalising, without its cost).

A :class:`VCR` keeps, per camera, the constants of its warps (the rays of the pixel centres
in component-major order, the rim band's indices) and per-thread scratch memory; every
:class:`~exdof.geometry.DualFisheye` owns one (``camera.vcr``), which its ``rotate``,
``rotation_warp``, ``lookup``, ``warp`` and ``warp_frames`` use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ConfigError, ShapeError
from exdof.geometry import kernels
from exdof.geometry.cache import ConstantCache, Scratch
from exdof.geometry.se3 import check_rotation

__all__ = ["VCR", "FisheyeCamera", "Warp"]

# Rays per chunk when computing grids without autograd: keeps the working set in cache.
_CHUNK_PIXELS = 1 << 19
# Margin in pixels around each lens' square in the sampling buffer (room for the rim band).
_PAD = 2


class FisheyeCamera(Protocol):
    """What VCR needs of a camera; :class:`~exdof.geometry.DualFisheye` is the one exdof has.

    Attributes:
        size: lens image size H in pixels (each lens H x H, the image H x 2H).
        fov: per-lens field of view, radians.
        R_body_from_optical: ``(2, 3, 3)`` float64, the front and back lens' optical frames
            in the camera body frame.
    """

    size: int
    fov: float
    R_body_from_optical: Tensor

    def pixel_rays(
        self, dtype: torch.dtype = torch.float32, device=None, *, copy: bool = True
    ) -> tuple[Tensor, Tensor]: ...

    def project_components(
        self, x: Tensor, y: Tensor, z: Tensor, scale: float = 1.0, out: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor]: ...


@dataclass(frozen=True)
class Warp:
    """A precomputed lookup into dual-fisheye images, reusable for images, masks and labels.

    Attributes:
        grid: ``(B, *out_shape, 2)`` sampling positions, in ``grid_sample``'s normalised
            coordinates (``align_corners=False``) of the padded source buffer (each lens in a
            square with a 2 px margin, see :meth:`VCR.source_buffer`); positions with no
            source lie far outside.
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


class VCR:
    """Virtual camera rotation and other warps of one camera's dual-fisheye images.

    Args:
        camera: the camera that took the images (and that the rotated images are seen by).

    Example:
        >>> import math, torch
        >>> from exdof.geometry import VCR, DualFisheye, rpy_to_matrix
        >>> cam = DualFisheye(32)
        >>> img = torch.rand(2, 3, 32, 64) * cam.circle_mask()
        >>> yaw_180 = rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi]))
        >>> out = VCR(cam).rotate(img, yaw_180)  # turned around: the lenses swap
        >>> torch.allclose(out, torch.cat([img[..., 32:], img[..., :32]], -1), atol=1e-5)
        True
    """

    def __init__(self, camera: FisheyeCamera) -> None:
        self.camera = camera
        R = camera.R_body_from_optical
        #: The back lens' optical frame from the front one's.
        self._Q_back_from_front = R[1].T @ R[0]
        mirror = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
        self._back_is_mirror = bool(torch.allclose(self._Q_back_from_front, mirror, rtol=0.0, atol=1e-12))
        self._cache = ConstantCache()
        self._scratch = Scratch()
        self._series: kernels.LensSeries | bool | None = False  # False: not fitted yet

    def __repr__(self) -> str:
        return f"VCR({self.camera!r})"

    # ------------------------------------------------------------------ public warps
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

        Example:
            >>> import torch
            >>> from exdof.geometry import DualFisheye, random_rotation
            >>> cam = DualFisheye(16)
            >>> out, mask = cam.vcr.rotate(torch.rand(4, 3, 16, 32), random_rotation(4), return_mask=True)
            >>> out.shape, mask.shape
            (torch.Size([4, 3, 16, 32]), torch.Size([4, 16, 32]))
        """
        images, in_dtype, squeeze = self._check_images(images)
        R = self._check_R(R, images.dtype, images.device)
        B = images.shape[0]
        if R.shape[0] not in (1, B):
            raise ShapeError(f"R has batch {R.shape[0]}, images have batch {B}")
        series = self._kernel_series(images)
        if series is not None and not (torch.is_grad_enabled() and (images.requires_grad or R.requires_grad)):
            out, valid = self._rotate_direct(images, R, series, return_mask)
            return self._finish(out, valid, in_dtype, squeeze, return_mask)
        # Without autograd the warp is internal here: it goes into scratch memory.
        scratch = images.device.type == "cpu" and not (
            torch.is_grad_enabled() and (images.requires_grad or R.requires_grad)
        )
        w = self._rotation_warp(R, scratch=scratch, want_valid=return_mask)
        out, valid = self._sample(images, w, "bilinear", reuse=True)
        return self._finish(out, valid, in_dtype, squeeze, return_mask)

    def _rotate_direct(
        self, images: Tensor, R: Tensor, series: kernels.LensSeries, return_mask: bool
    ) -> tuple[Tensor, Tensor]:
        """:meth:`rotate` of float32 CPU images without autograd, by one compiled kernel
        (:func:`exdof.geometry.kernels.rotate`): block by block the grid straight into the
        images (no padded buffer) and the bilinear samples; the pixels whose bilinear
        taps leave their source circle (about 1% at H = 128) get the values the buffer would give
        them. The same values as the buffer path."""
        H = self.camera.size
        B, C, N = images.shape[0], images.shape[1], 2 * H * H
        circle = self.camera.pixel_rays(torch.float32, None, copy=False)[1]
        limit = self._cache.get(
            ("t2_limit_circle",), None, lambda: (torch.where(circle.reshape(1, -1), series.t_max**2, -1.0),)
        )[0]
        valid = (
            torch.empty(B, N, dtype=torch.bool) if return_mask else self._scratch.get("g_ok", (B, N), torch.bool, None)
        )
        M = (self._front_from_body(torch.float32, None) @ R).expand(B, 3, 3).contiguous()
        src = images.contiguous()
        out = torch.empty(B, C, H, 2 * H, dtype=torch.float32)
        grid = self._scratch.get("grid_planar", (B, 2, N), torch.float32, None)
        rim = self._scratch.get("rim", (B, N), torch.uint8, None)
        kernels.rotate(
            out.view(B, C, N), valid, grid, rim, M, self._pixel_rays_T(torch.float32, None), limit, series,
            self._Q_back_from_front, self._back_is_mirror, src.view(B, C, N), self._pixmap(), _PAD,
        )  # fmt: skip
        return out, valid.view(B, H, 2 * H)

    def _pixmap(self) -> Tensor:
        """``(H + 4, 2 (H + 4))`` int32: the flat image index each pixel of the padded source
        buffer holds (:meth:`source_buffer` of the indices themselves), or -1 where it is 0."""

        def make() -> tuple[Tensor]:
            H = self.camera.size
            index = torch.arange(1, 2 * H * H + 1, dtype=torch.float64).view(1, 1, H, 2 * H)
            return ((self._source_buffer(index)[0, 0] - 1.0).round().to(torch.int32).contiguous(),)

        return self._cache.get(("pixmap",), None, make)[0]

    def rotation_warp(self, R: Tensor, dtype: torch.dtype = torch.float32, device=None) -> Warp:
        """The :class:`Warp` of a virtual camera rotation (compute once, apply to many tensors).

        Args:
            R: ``(3, 3)`` or ``(B, 3, 3)``: orientation of the virtual camera's body frame in
                the original camera's body frame (the paper's T). A direction seen as ``d`` by
                the original camera is seen as ``R^T d`` by the virtual one.
            dtype, device: of the warp's grid (``R`` is checked in its own precision first).
        """
        return self._rotation_warp(self._check_R(R, dtype, device))

    def lookup(self, rays: Tensor, valid: Tensor | None = None) -> Warp:
        """A :class:`Warp` that samples dual-fisheye images along body-frame rays.

        Args:
            rays: ``(B, *out_shape, 3)`` directions in the source camera's body frame (any
                non-zero length).
            valid: optional ``(B or 1, *out_shape)`` bool of output positions to fill.
        """
        if not isinstance(rays, Tensor) or rays.dim() < 3 or rays.shape[-1] != 3 or not rays.is_floating_point():
            got = tuple(rays.shape) if isinstance(rays, Tensor) else type(rays).__name__
            raise ShapeError(f"rays must be a float tensor of shape (B, *out_shape, 3), got {got}")
        M = self._front_from_body(rays.dtype, rays.device)
        out_shape = rays.shape[:-1]
        if valid is not None:
            if not isinstance(valid, Tensor) or valid.dtype != torch.bool:
                raise ShapeError("valid must be a bool tensor")
            try:
                valid = valid.expand(out_shape).reshape(out_shape[0], -1)
            except RuntimeError as exc:
                raise ShapeError(f"valid {tuple(valid.shape)} does not broadcast to {tuple(out_shape)}") from exc
        grid, ok = self._grid(M[None], torch.movedim(rays, -1, 1).flatten(2), valid)
        return Warp(grid=grid.reshape(*out_shape, 2), valid=ok.reshape(out_shape), size=self.camera.size)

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
        if not isinstance(warp, Warp):
            raise TypeError(f"warp must be a Warp (from rotation_warp or lookup), got {type(warp).__name__}")
        if warp.size != self.camera.size:
            raise ShapeError(f"the warp was made for size {warp.size}, the camera has size {self.camera.size}")
        if mode not in ("bilinear", "nearest"):
            raise ConfigError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
        B, wb = images.shape[0], warp.grid.shape[0]
        if wb not in (1, B):
            raise ShapeError(f"warp batch {wb} does not match image batch {B}")

        out, valid = self._sample(images, warp, mode, reuse=True)
        return self._finish(out, valid, in_dtype, squeeze, return_mask)

    def warp_frames(self, frames: Tensor, warp: Warp, *, scale: float = 1.0) -> tuple[Tensor, Tensor]:
        """Bilinear warp of a stack of frames that share one warp per batch item, straight
        from their stored dtype: ``frames`` ``(B, S, C, H, 2H)``, any real dtype and strides
        (e.g. uint8 ``(B, S, H, 2H, C)`` permuted) -> float32 ``(B, S, C, H, 2H)`` times
        ``scale``, and the ``(B, H, 2H)`` valid mask. The conversion happens in the one copy
        into the sampling buffer, so a training pipeline never materialises float copies of
        its uint8 frames. Same seam-free sampling as :meth:`warp`; not differentiable."""
        H = self.camera.size
        if frames.dim() != 5 or tuple(frames.shape[-2:]) != (H, 2 * H):
            raise ShapeError(f"frames must have shape (B, S, C, {H}, {2 * H}), got {tuple(frames.shape)}")
        if not isinstance(warp, Warp) or warp.size != H:
            raise ShapeError("warp must be a Warp made for this camera")
        B = frames.shape[0]
        if warp.grid.shape[0] not in (1, B):
            raise ShapeError(f"warp batch {warp.grid.shape[0]} does not match frame batch {B}")
        with torch.no_grad():
            out, valid = self._sample(frames, warp, "bilinear", reuse=True, dtype=torch.float32, scale=scale)
        return out, valid

    def source_buffer(self, images: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        """The padded sampling buffer that every warp's grid points into (a fresh tensor).

        ``images`` ``(B, *C, H, 2H)`` -> ``(B, *C, H + 4, 2 (H + 4))`` in ``dtype`` (default
        the images'): each lens in its own square with a 2 px margin, and the band just
        outside each circle (see :meth:`rim_band`) holding the nearest in-circle pixel.
        """
        return self._source_buffer(images, dtype=dtype)

    def rim_band(self, device=None) -> tuple[Tensor, Tensor]:
        """Flat int64 indices ``(K,)`` into the ``(H + 4, 2 (H + 4))`` source buffer of the band
        just outside each image circle (pixel centres within 2 px of the rim), and of the nearest
        in-circle pixel of each. Shared: never modify."""
        return self._cache.get(("band",), device, lambda: self._make_band(device))  # type: ignore[return-value]

    def reproject(self, images: Tensor, rho: Tensor, R: Tensor, t: Tensor) -> Tensor | None:
        """Images seen by moved cameras, from source images and their inverse depth, by the
        compiled kernels in one pass per pixel (the depth VUNet's render; its torch form is
        :meth:`exdof.models.vunet.DepthVUNet.render`).

        Camera ``(b, n)``, at pose ``(R[b, n], t[b, n])`` in the source camera's body frame,
        sees along its pixel ray ``d`` what the source sees along ``R d + rho(R d) t``: the
        inverse depth is looked up once, at ``R d`` (bilinear, seam-free like every warp).

        Args:
            images: ``(B or 1, C, H, 2H)`` float32 source images (no gradient).
            rho: ``(B or 1, 1, H, 2H)`` float32 inverse depth along each pixel's ray, 1/m.
            R: ``(B, N, 3, 3)`` float32 rotations, ``t``: ``(B, N, 3)`` float32 positions, metres.

        Returns:
            ``(B, N, C, H, 2H)``, 0 outside the image circles and where a ray has no source;
            differentiable with respect to ``rho``, ``R`` and ``t``. ``None`` where the kernels do
            not serve these tensors (not float32 on a CPU, images that need gradients, kernels
            off or unavailable, a lens without a series, another lens layout than the mirror):
            the caller's torch path then runs.
        """
        tensors = (images, rho, R, t)
        if images.requires_grad or not self._back_is_mirror:
            return None
        if any(x.device.type != "cpu" or x.dtype != torch.float32 for x in tensors):
            return None
        series = self._kernel_series(images)
        if series is None:
            return None
        H = self.camera.size
        B, N = R.shape[:2]
        if images.dim() != 4 or tuple(images.shape[-2:]) != (H, 2 * H) or rho.shape[1:] != (1, H, 2 * H):
            raise ShapeError(f"images (B, C, {H}, {2 * H}) and rho (B, 1, {H}, {2 * H}) expected")
        if R.shape != (B, N, 3, 3) or t.shape != (B, N, 3) or {images.shape[0], rho.shape[0]} - {1, B}:
            raise ShapeError(
                f"R (B, N, 3, 3), t (B, N, 3) and images and rho of batch B or 1 expected, got "
                f"{tuple(R.shape)}, {tuple(t.shape)}, {tuple(images.shape)}, {tuple(rho.shape)}"
            )
        M = self._front_from_body(torch.float32, None)
        A = (M @ R).reshape(B * N, 3, 3)
        mt = (t @ M.T).reshape(B * N, 3)
        with torch.no_grad():
            buf = self._source_buffer_kernel(images.contiguous(), False, 1.0)
        rho_buf = self._source_buffer(rho)[:, 0]  # torch ops: the buffer's own backward
        rays = self._pixel_rays_T(torch.float32, None)[0]
        circle = self._cache.get(
            ("circle_u8",), None, lambda: (self.camera.circle_mask().reshape(-1).to(torch.uint8).contiguous(),)
        )[0]
        out = _Reproject.apply(rho_buf, A, mt, buf, rays, circle, N, series, self._buffer_scale)
        return out.view(B, N, images.shape[1], H, 2 * H)

    # ------------------------------------------------------------------ grids
    def _check_R(self, R: Tensor, dtype, device) -> Tensor:
        R = torch.as_tensor(R, device=device)
        if not R.is_floating_point():
            R = R.to(dtype)
        if R.dim() == 2:
            R = R[None]
        if R.dim() != 3 or R.shape[-2:] != (3, 3):
            raise ShapeError(f"R must have shape (3, 3) or (B, 3, 3), got {tuple(R.shape)}")
        check_rotation(R)  # in R's own precision, then cast
        return R.to(dtype)

    def _front_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(3, 3)``: the front lens' optical frame from the body frame."""
        return self.camera.R_body_from_optical[0].T.to(dtype=dtype, device=device)

    def _pixel_rays_T(self, dtype: torch.dtype, device) -> Tensor:
        """``(1, 3, H * 2H)`` contiguous: the pixel rays, component-major."""
        rays = self.camera.pixel_rays(dtype, device, copy=False)[0]
        return self._cache.get(("rays_T", dtype), device, lambda: (rays.reshape(-1, 3).T.contiguous()[None],))[0]

    def _rotation_warp(self, R: Tensor, scratch: bool = False, want_valid: bool = True) -> Warp:
        """:meth:`rotation_warp` of a checked ``R`` ``(B, 3, 3)``; with ``scratch`` the grid lives
        in per-thread scratch memory (only for a warp used at once and dropped, autograd off),
        and without ``want_valid`` its validity is the circle mask alone."""
        dtype, device = R.dtype, R.device
        H = self.camera.size
        N, B = 2 * H * H, R.shape[0]
        out = None
        if scratch:
            out = (
                self._scratch.get("grid", (B, N, 2), dtype, device),
                self._scratch.get("valid", (B, N), torch.bool, device) if want_valid else None,
            )
        circle = self.camera.pixel_rays(torch.float32, device, copy=False)[1]
        # T^{mu nu} of Eq. (1) folded into one matrix: front optical <- original body <- virtual
        # body (the back lens follows from the front one inside _grid).
        M = self._front_from_body(dtype, device) @ R  # (B, 3, 3)
        grid, ok = self._grid(M, self._pixel_rays_T(dtype, device), circle.reshape(1, -1), out=out, unit=True)
        valid = ok.view(B, H, 2 * H) if ok is not None else circle[None]
        if scratch and ok is not None:
            valid = valid.clone()
        return Warp(grid=grid.view(B, H, 2 * H, 2), valid=valid, size=H)

    def _grid(
        self,
        M: Tensor,
        rays: Tensor,
        out_mask: Tensor | None = None,
        out: tuple[Tensor, Tensor | None] | None = None,
        unit: bool = False,
    ) -> tuple[Tensor, Tensor]:
        """Sampling grid ``(B, N, 2)`` (into the padded source buffer, see :meth:`source_buffer`)
        and validity ``(B, N)`` of rays ``rays`` ``(B or 1, 3, N)`` seen through ``M``
        ``(B or 1, 3, 3)``, the front lens' optical frame from the rays' frame. ``out_mask``
        ``(B or 1, N)`` bool: output positions to fill (others get no source). Without autograd
        the batch is processed in cache-sized chunks (about 1.5x faster on a CPU than one pass
        whose intermediates all stream through main memory), into ``out`` if given (whose
        validity may be ``None``: not wanted)."""
        B, N = max(M.shape[0], rays.shape[0]), rays.shape[-1]
        # Per-position limit on theta: fov / 2, or -1 (never met) where no output is wanted.
        half = 0.5 * self.camera.fov
        limit = half if out_mask is None else torch.where(out_mask, half, -1.0).to(rays.dtype)
        if torch.is_grad_enabled() and (M.requires_grad or rays.requires_grad):
            series = self._kernel_series(rays) if not M.requires_grad and self._back_is_mirror else None
            if series is not None:  # gradients to the rays only: the kernels' forward and backward
                return _KernelGrid.apply(rays, M, out_mask, self, series, unit)
            return self._grid_chunk(M, rays, limit, B)
        series = self._kernel_series(rays)
        if series is not None:
            return self._grid_kernel(M, rays, out_mask, B, out, series, unit)
        if out is None:
            out = (rays.new_empty(B, N, 2), torch.empty(B, N, dtype=torch.bool, device=rays.device))
        chunk = max(1, _CHUNK_PIXELS // N)
        for b0 in range(0, B, chunk):
            sl = slice(b0, min(B, b0 + chunk))
            self._grid_chunk(
                M[sl] if M.shape[0] > 1 else M,
                rays[sl] if rays.shape[0] > 1 else rays,
                limit[sl] if isinstance(limit, Tensor) and limit.shape[0] > 1 else limit,
                sl.stop - sl.start,
                (out[0][sl], None if out[1] is None else out[1][sl]),
            )
        return out  # type: ignore[return-value]

    def _kernel_series(self, x: Tensor) -> kernels.LensSeries | None:
        """The lens series of the compiled kernels where they serve tensors like ``x`` (float32
        on a CPU, kernels available and the lens fitted), else ``None``."""
        if x.device.type != "cpu" or x.dtype != torch.float32 or not kernels.available():
            return None
        if self._series is False:
            self._series = kernels.LensSeries.fit(self.camera.lens, self.camera.fov)
        return self._series  # type: ignore[return-value]

    def _grid_kernel(
        self,
        M: Tensor,
        rays: Tensor,
        out_mask: Tensor | None,
        B: int,
        out: tuple[Tensor, Tensor | None] | None,
        series: kernels.LensSeries,
        unit: bool,
    ) -> tuple[Tensor, Tensor | None]:
        """:meth:`_grid` by the compiled kernel (:func:`exdof.geometry.kernels.fill_grid`): the
        grid is a ``(B, N, 2)`` view of a planar ``(B, 2, N)`` tensor (``grid_sample`` reads it
        as fast), in scratch memory when ``out`` is given (whose tensors it does not use)."""
        N = rays.shape[-1]
        limit = self._t2_limit(out_mask, N, series)
        if out is not None:
            planar = self._scratch.get("grid_planar", (B, 2, N), torch.float32, None)
            valid = self._scratch.get("valid", (B, N), torch.bool, None) if out[1] is not None else None
        else:
            planar, valid = torch.empty(B, 2, N), torch.empty(B, N, dtype=torch.bool)
        ok = valid if valid is not None else self._scratch.get("g_ok", (B, N), torch.bool, None)
        kernels.fill_grid(
            planar,
            ok,
            M.to(torch.float32).contiguous(),
            rays.contiguous(),
            limit.contiguous(),
            series,
            unit,
            self._buffer_scale,
            self._Q_back_from_front,
            self._back_is_mirror,
            self._scratch.get("rim", (B, N), torch.uint8, None),
        )
        return planar.transpose(1, 2), valid

    @property
    def _buffer_scale(self) -> float:
        """``H / (H + 2 pad)``: the lens' circle in the padded buffer's normalised coordinates."""
        return self.camera.size / (self.camera.size + 2 * _PAD)

    def _t2_limit(self, out_mask: Tensor | None, N: int, series: kernels.LensSeries) -> Tensor:
        """``(B or 1, N)`` float32: the kernels' per-position limit on tan^2(theta / 2)
        (``series.t_max ** 2``; -1 where ``out_mask`` wants no output)."""
        if out_mask is None:
            return self._cache.get(("t2_limit", N), None, lambda: (torch.full((1, N), series.t_max**2),))[0]
        return torch.where(out_mask, series.t_max**2, -1.0).to(torch.float32).contiguous()

    def _grid_chunk(
        self,
        M: Tensor,
        rays: Tensor,
        limit: Tensor | float,
        B: int,
        out: tuple[Tensor, Tensor | None] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The grid of one chunk of ``B`` (see :meth:`_grid`): the hot path of VCR, written for
        few passes over memory (on a CPU elementwise passes, allocations and ``torch.where``
        dominate the arithmetic). With ``out`` (autograd off) every intermediate lives in
        per-thread scratch memory and the results go straight into ``out``."""
        N = rays.shape[-1]
        dtype, device = rays.dtype, rays.device
        scratch = None
        if out is not None:
            chunk = max(1, _CHUNK_PIXELS // N)
            scratch = [self._scratch.get(f"g{i}", (chunk, N), dtype, device)[:B] for i in range(3)]
            o_buf = self._scratch.get("g_o", (chunk * 3, N), dtype, device)[: 3 * B]
        if rays.shape[0] == 1:  # one gemm for the whole chunk
            o_out = o_buf if scratch is not None and M.shape[0] == B else None
            o_front = torch.mm(M.reshape(-1, 3), rays[0], out=o_out).view(M.shape[0], 3, N).expand(B, 3, N)
        else:
            o_front = M @ rays
        x, y, z = o_front.unbind(1)
        # The lens where the ray lies farthest inside its circle has the smaller theta (both
        # lenses share one monotonic model), i.e. the larger optical z: for fov = 180 deg and
        # the default T_l this is the paper's z >= 0 filter of Eq. (1). half_sign is +1/2 for
        # the front lens and -1/2 for the back one; x is the source lens' x times the sign.
        if self._back_is_mirror:
            # Default T_l: the back optical frame is (-x, y, -z) of the front one.
            half_sign = torch.copysign(o_front.new_tensor(0.5), z, out=None if scratch is None else scratch[0])
            z = torch.abs(z, out=None if scratch is None else scratch[1])
        else:
            o_back = self._Q_back_from_front.to(dtype=dtype, device=device) @ o_front
            front = (z >= o_back[:, 2]).to(dtype)
            x_b, y, z = torch.addcmul(o_back, o_front - o_back, front[:, None]).unbind(1)
            half_sign = front - 0.5
            x = x_b * (2.0 * half_sign)
        # In the padded buffer [front | back], each lens a (H + 2p)^2 square with its circle in
        # the middle: gx = half_sign (a u - 1) and gy = a v with a = H / (H + 2p), where u = k x,
        # v = k y for the source lens. Rays with no source get a u - 1 = -8, so gx = -+4: far
        # outside, where every tap is zero padding.
        scale = self._buffer_scale
        project = self.camera.project_components
        if scratch is None:
            k, theta = project(x, y, z, scale=scale)
            bad = theta > limit
            kx = (k * x).masked_fill(bad, -7.0)
            return torch.stack([(kx - 1.0) * half_sign, k * y], dim=-1), ~bad
        k, theta = project(x, y, z, scale=scale, out=(scratch[2], z))
        grid, valid = out
        bad = torch.gt(theta, limit, out=self._scratch.get("g_bad", (chunk, N), torch.bool, device)[:B])
        if valid is not None:
            torch.logical_not(bad, out=valid)
        kx = torch.addcmul(o_front.new_tensor(-1.0), k, x, out=theta).masked_fill_(bad, -8.0)
        torch.mul(kx, half_sign, out=grid[..., 0])
        torch.mul(k, y, out=grid[..., 1])
        return out  # type: ignore[return-value]

    # ------------------------------------------------------------------ sampling
    def _make_band(self, device) -> tuple[Tensor, Tensor]:
        """The rim band of :meth:`rim_band`, computed."""
        H, p = self.camera.size, _PAD
        side = H + 2 * p
        c = 0.5 * H
        t = torch.arange(side, dtype=torch.float64) + 0.5 - p - c  # offset from the centre
        dy, dx = torch.meshgrid(t, t, indexing="ij")
        dist = torch.hypot(dx, dy)
        inside = dist <= c
        by, bx = torch.nonzero((dist > c) & (dist <= c + 2.0), as_tuple=True)
        # Walk from each band pixel towards the centre until the pixel is inside the circle.
        src = torch.full_like(by, -1)
        for step in torch.arange(0.0, 4.01, 0.125, dtype=torch.float64):
            scale = (c - step) / dist[by, bx]  # the point at radius c - step
            qy = torch.floor(c + p + dy[by, bx] * scale).long().clamp(0, side - 1)
            qx = torch.floor(c + p + dx[by, bx] * scale).long().clamp(0, side - 1)
            hit = (src < 0) & inside[qy, qx]
            src = torch.where(hit, qy * 2 * side + qx, src)
        if not bool((src >= 0).all()):
            # A broken invariant of this function (every size >= 2 has the neighbour), not bad input.
            raise AssertionError(f"rim band without an in-circle neighbour at size {H}: please report this camera size")
        dst = by * 2 * side + bx
        return torch.cat([dst, dst + side]).to(device), torch.cat([src, src + side]).to(device)

    def _source_buffer(self, images: Tensor, reuse: bool = False, dtype: torch.dtype | None = None) -> Tensor:
        """:meth:`source_buffer`, with ``reuse`` in per-thread scratch memory. Every bilinear tap
        of a source point inside a circle then reads that lens' own data, never the black
        outside it nor the other lens: no seams (the same as weighting taps by the in-circle
        mask, without its cost). The copy into the buffer converts to ``dtype``."""
        H = images.shape[-2]
        p = _PAD
        side = H + 2 * p
        shape = (*images.shape[:-2], side, 2 * side)
        dtype = dtype or images.dtype
        if reuse:
            buf = self._scratch.get("buffer", shape, dtype, images.device)
        else:
            buf = torch.empty(shape, dtype=dtype, device=images.device)
        for lens in (0, 1):
            x0 = lens * side
            buf[..., p : p + H, x0 + p : x0 + p + H] = images[..., lens * H : (lens + 1) * H]
            buf[..., :p, x0 : x0 + side] = 0.0
            buf[..., p + H :, x0 : x0 + side] = 0.0
            buf[..., p : p + H, x0 : x0 + p] = 0.0
            buf[..., p : p + H, x0 + p + H : x0 + side] = 0.0
        dst, src = self.rim_band(images.device)
        flat = buf.view(-1, side * 2 * side)
        flat[:, dst] = flat[:, src]
        return buf

    def _source_buffer_kernel(self, images: Tensor, reuse: bool, scale: float) -> Tensor:
        """:meth:`_source_buffer` in float32 times ``scale`` by the compiled kernel
        (:func:`exdof.geometry.kernels.fill_source_buffer`), from any real dtype and strides."""
        H = self.camera.size
        side = H + 2 * _PAD
        lead = images.shape[:-2]
        src = images.reshape(-1, lead[-1], H, 2 * H) if len(lead) > 1 else images.reshape(-1, 1, H, 2 * H)
        shape = (*lead, side, 2 * side)
        if reuse:
            buf = self._scratch.get("buffer", shape, torch.float32, None)
        else:
            buf = torch.empty(shape, dtype=torch.float32)
        dst, near = self.rim_band(None)
        kernels.fill_source_buffer(src, buf.view(*src.shape[:2], side, 2 * side), scale, dst, near, _PAD)
        return buf

    def _check_images(self, images: Tensor) -> tuple[Tensor, torch.dtype, bool]:
        if not isinstance(images, Tensor):
            raise ShapeError(f"images must be a torch.Tensor, got {type(images).__name__}")
        squeeze = images.dim() == 3
        if squeeze:
            images = images[None]
        H = self.camera.size
        if images.dim() != 4 or tuple(images.shape[-2:]) != (H, 2 * H):
            raise ShapeError(
                f"images must have shape (B, C, {H}, {2 * H}) or (C, {H}, {2 * H}) for this camera "
                f"(size={H}), got {tuple(images.shape)}"
            )
        in_dtype = images.dtype
        if in_dtype in (torch.uint8, torch.float16, torch.bfloat16):
            images = images.float()  # computed in float32, returned in the input's dtype
        elif not images.is_floating_point():
            raise ShapeError(f"images must be float or uint8, got {in_dtype}")
        return images, in_dtype, squeeze

    def _sample(
        self,
        images: Tensor,
        warp: Warp,
        mode: str,
        reuse: bool = False,
        dtype: torch.dtype | None = None,
        scale: float = 1.0,
    ) -> tuple[Tensor, Tensor]:
        """Sample ``images`` ``(B, *C, H, 2H)`` through ``warp`` -> samples ``(B, *C, *out_shape)``
        (in ``dtype``, default the images', times ``scale``) and valid ``(B, *out_shape)``.
        Outputs without a source were sent outside the buffer by the grid, so they are 0."""
        B, channels = images.shape[0], images.shape[1:-2]
        dtype = dtype or images.dtype
        grid, valid = warp.grid.to(dtype), warp.valid
        if grid.shape[0] != B:
            grid, valid = grid.expand(B, *grid.shape[1:]), valid.expand(B, *valid.shape[1:])
        g4 = grid if grid.dim() == 4 else grid.reshape(B, -1, 1, 2)
        # Scratch memory only where nothing keeps the buffer alive: grid_sample saves it for the
        # gradient with respect to the grid, and CUDA streams may still be reading it.
        grad = torch.is_grad_enabled() and (images.requires_grad or grid.requires_grad)
        reuse = reuse and not grad and images.device.type == "cpu"
        if not grad and self._kernel_series(torch.empty(0, dtype=dtype, device=images.device)) is not None:
            buf = self._source_buffer_kernel(images, reuse, scale)
            scale = 1.0
        else:
            buf = self._source_buffer(images, reuse=reuse, dtype=dtype)
        out = F.grid_sample(buf.view(B, -1, *buf.shape[-2:]), g4, mode=mode, padding_mode="zeros", align_corners=False)
        if scale != 1.0:
            out.mul_(scale)
        return out.reshape(B, *channels, *valid.shape[1:]), valid

    @staticmethod
    def _finish(
        out: Tensor, valid: Tensor, in_dtype: torch.dtype, squeeze: bool, return_mask: bool
    ) -> Tensor | tuple[Tensor, Tensor]:
        if in_dtype == torch.uint8:
            out = out.round().clamp(0, 255).to(torch.uint8)
        elif out.dtype != in_dtype:
            out = out.to(in_dtype)
        if squeeze:
            out, valid = out[0], valid[0]
        return (out, valid) if return_mask else out


class _KernelGrid(torch.autograd.Function):
    """:meth:`VCR._grid` of rays that need gradients, by the compiled kernels: the forward of
    :func:`~exdof.geometry.kernels.fill_grid` and the chain rule through the same formula
    (:func:`~exdof.geometry.kernels.grid_backward`), instead of autograd through some twenty
    torch operations. Mirror lens layout, float32 CPU, gradients to the rays only (``M`` fixed);
    the torch path serves everything else, float64 gradcheck included."""

    @staticmethod
    def forward(ctx, rays: Tensor, M: Tensor, out_mask: Tensor | None, vcr: VCR, series, unit: bool):
        M32, rays32 = M.detach().to(torch.float32).contiguous(), rays.detach().contiguous()
        B = max(M.shape[0], rays.shape[0])
        grid, valid = vcr._grid_kernel(M32, rays32, out_mask, B, None, series, unit)
        ctx.save_for_backward(rays32, M32, valid)
        ctx.series, ctx.scale, ctx.ray_batch = series, vcr._buffer_scale, rays.shape[0]
        ctx.mark_non_differentiable(valid)
        return grid, valid

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_grid: Tensor, _grad_valid: Tensor | None):
        rays, M, valid = ctx.saved_tensors
        B, N = valid.shape
        grad = torch.empty(B, 3, N)
        kernels.grid_backward(grad, grad_grid.transpose(1, 2).contiguous(), valid, M, rays, ctx.series, ctx.scale)
        if ctx.ray_batch == 1 and B > 1:
            grad = grad.sum(0, keepdim=True)
        return grad, None, None, None, None, None


class _Reproject(torch.autograd.Function):
    """:meth:`VCR.reproject` by the compiled kernels: :func:`~exdof.geometry.kernels.reproject`
    forward, :func:`~exdof.geometry.kernels.reproject_backward` (the chain rule through the same
    per-pixel formula, the forward recomputed) for the inverse depth buffers and the poses."""

    @staticmethod
    def forward(
        ctx, rho_buf: Tensor, A: Tensor, mt: Tensor, buf: Tensor, rays: Tensor, circle: Tensor, steps, series, scale
    ):
        rho_c, A_c, mt_c = (x.detach().contiguous() for x in (rho_buf, A, mt))
        out = torch.empty(A.shape[0], buf.shape[1], rays.shape[1])
        kernels.reproject(out, buf, rho_c, A_c, mt_c, rays, circle, steps, series, scale)
        ctx.save_for_backward(rho_c, A_c, mt_c, buf, rays, circle)
        ctx.steps, ctx.series, ctx.scale = steps, series, scale
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        rho, A, mt, buf, rays, circle = ctx.saved_tensors
        want_rho = ctx.needs_input_grad[0]
        want_pose = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
        I = A.shape[0]
        g_A = torch.empty(I, 3, 3) if want_pose else None
        g_mt = torch.empty(I, 3) if want_pose else None
        g_rho = torch.zeros(I, *rho.shape[1:]) if want_rho else None
        grad_out = grad_out.contiguous()
        kernels.reproject_backward(
            g_A, g_mt, g_rho, grad_out, buf, rho, A, mt, rays, circle, ctx.steps, ctx.series, ctx.scale
        )
        if g_rho is not None:
            g_rho = g_rho.view(rho.shape[0], -1, *rho.shape[1:]).sum(1)
        return g_rho, g_A, g_mt, None, None, None, None, None, None
