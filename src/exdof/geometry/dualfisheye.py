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
Eq. (1)). No seams: images are sampled from a buffer in which each lens has its own padded
square and the 2-pixel band just outside each circle holds the nearest in-circle pixel, so a
bilinear tap never reads the black outside a circle nor the other lens (the effect of
weighting taps by the in-circle mask and renormalising, without its cost).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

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

# Rays per chunk when computing grids without autograd: keeps the working set in cache.
_CHUNK_PIXELS = 1 << 19
# Added to x^2 + y^2 under the square root in projection: smooth on the lens axis, and far
# below float32 resolution for any ray off it.
_AXIS_EPS = 1e-30
# Margin in pixels around each lens' square in the sampling buffer (room for the rim band).
_PAD = 2


@dataclass(frozen=True)
class Warp:
    """A precomputed lookup into dual-fisheye images, reusable for images, masks and labels.

    Attributes:
        grid: ``(B, *out_shape, 2)`` sampling positions, in ``grid_sample``'s normalised
            coordinates (``align_corners=False``) of the padded source buffer (each lens in a
            square with a 2 px margin, see ``DualFisheye._source_buffer``); positions with no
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
        self._scratch = threading.local()

    def __getstate__(self) -> dict:
        # Caches and per-thread scratch are rebuilt where the camera lands (a DataLoader worker
        # started by "spawn", a deep copy of a model): threading.local cannot be pickled.
        state = dict(self.__dict__)
        state["_cache"], state["_scratch"] = {}, None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._scratch = threading.local()

    @staticmethod
    def _parse_T_l(T_l) -> Tensor:
        if T_l is None:  # Rz(pi), exactly
            return torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        T_l = torch.as_tensor(T_l)
        T_l = T_l if T_l.is_floating_point() else T_l.double()
        if T_l.shape == (3,):
            if not bool(torch.isfinite(T_l).all()):
                raise ValueError(f"T_l angles must be finite, got {T_l.tolist()}")
            return rpy_to_matrix(T_l.double())
        if T_l.shape == (4, 4):
            T_l = T_l[:3, :3]
        if T_l.shape != (3, 3):
            raise ShapeError(f"T_l must be (3, 3), (4, 4) or (roll, pitch, yaw), got shape {tuple(T_l.shape)}")
        check_rotation(T_l, name="T_l")
        return T_l.double()

    def __repr__(self) -> str:
        lens = repr(self.lens) if isinstance(self.lens, KannalaBrandt) else self.lens.name
        return f"DualFisheye(size={self.size}, fov={math.degrees(self.fov):.1f} deg, lens={lens})"

    # ------------------------------------------------------------------ projection
    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, 2H): image height and width in pixels."""
        return (self.size, 2 * self.size)

    def _workspace(self, name: str, shape: tuple[int, ...], dtype: torch.dtype, device) -> Tensor:
        """A scratch tensor kept between calls (per thread), for intermediates never returned.

        Large tensors freshly allocated on every call cost more than the arithmetic on them on a
        CPU (the allocator hands the pages back and the kernel faults and zeroes them again):
        reusing them makes ``rotate`` about 2x faster. Only used when autograd is off.
        """
        store = self._scratch.__dict__
        dev = str(torch.device(device) if device is not None else torch.device("cpu"))
        key = (name, dtype, dev, tuple(shape))  # by shape too: callers alternate image and mask warps
        t = store.get(key)
        if t is None or t.is_inference() != torch.is_inference_mode_enabled():
            if len(store) > 32:  # many shapes seen: start again rather than grow
                store.clear()
            t = store[key] = torch.empty(shape, dtype=dtype, device=device)
        return t

    def _cached(self, key: tuple, make) -> tuple[Tensor, ...]:
        """A per-camera constant (rays, masks, indices), built once outside inference mode so it
        serves inference, no-grad and autograd calls alike."""
        key = (*key[:-1], str(torch.device(key[-1]) if key[-1] is not None else torch.device("cpu")))
        if key not in self._cache:
            with torch.inference_mode(False):
                self._cache[key] = make()
        return self._cache[key]

    def _front_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(3, 3)``: the front lens' optical frame from the body frame."""
        return self.R_body_from_optical[0].T.to(dtype=dtype, device=device)

    def _optical_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(6, 3)``: rows 0-2 front optical from body, rows 3-5 back optical from body."""
        return self.R_body_from_optical.transpose(-1, -2).reshape(6, 3).to(dtype=dtype, device=device)

    def _project_components(
        self, x: Tensor, y: Tensor, z: Tensor, scale: float = 1.0, scratch: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Optical-frame components -> radial factor ``k`` with ``scale * (u, v) = k (x, y)``, and
        the angle ``theta`` to the lens axis (the ray is inside the circle iff ``theta <= fov/2``).

        ``k = scale r(theta) / (r(fov / 2) s)`` with ``s = |(x, y)|``; on the axis k tends to the
        paraxial ``scale r'(0) / (r(fov / 2) z)``. No ``acos`` (infinite slope on the axis):
        ``theta = atan2(s, z)``, and under autograd ``s = sqrt(x^2 + y^2 + tiny)``, so gradients
        are finite everywhere. Without autograd, ``scratch`` (two tensors shaped like ``x``; the
        second may be ``z`` itself) receives ``k`` and ``theta``.
        """
        if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad or z.requires_grad):
            s = torch.sqrt(x * x + y * y + _AXIS_EPS)
            theta = torch.atan2(s, z)
            s = s * (self._r_max / scale)
        else:  # the same values in fewer passes over memory
            s_out, theta_out = scratch if scratch is not None else (None, None)
            s = torch.hypot(x, y, out=s_out)
            theta = torch.atan2(s, z, out=theta_out)
            torch.add(s.new_tensor(_AXIS_EPS), s, alpha=self._r_max / scale, out=s)
        # Beyond the model's range r may be undefined: those rays are outside the circle anyway
        # (fov / 2 <= theta_limit), so evaluate r at the limit to keep every value finite.
        limited = theta.clamp(max=self.lens.theta_limit) if self.lens.theta_limit < math.pi else theta
        r = self.lens.radius(limited)
        if s.requires_grad or r.requires_grad:
            return r / s, theta
        return torch.div(r, s, out=s), theta

    def project_optical(self, rays: Tensor) -> tuple[Tensor, Tensor]:
        """Rays in a lens' optical frame ``(..., 3)`` (any non-zero length) -> normalised lens
        coordinates ``(u, v)`` ``(..., 2)`` and normalised radius ``rho`` ``(...)``.

        ``rho = r(theta) / r(fov / 2)``: the ray is inside the image circle iff ``rho <= 1``.
        Rays beyond the lens model's range get ``rho = inf``. Gradients are finite everywhere,
        the lens axis included (see ``_project_components``).
        """
        if rays.shape[-1:] != (3,):
            raise ShapeError(f"rays must have shape (..., 3), got {tuple(rays.shape)}")
        x, y, z = rays.unbind(-1)
        k, theta = self._project_components(x, y, z)
        rho = self.lens.radius(theta.clamp(max=self.lens.theta_limit)) * (1.0 / self._r_max)
        if self.lens.theta_limit < math.pi:
            rho = torch.where(theta <= self.lens.theta_limit, rho, math.inf)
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
    def _pixel_rays(self, dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
        """Cached :meth:`pixel_rays` (shared: never modify or hand out)."""

        def make() -> tuple[Tensor, Tensor]:
            H = self.size
            ys, xs = torch.meshgrid(
                torch.arange(H, dtype=torch.float64) + 0.5,
                torch.arange(2 * H, dtype=torch.float64) + 0.5,
                indexing="ij",
            )
            rays, valid = self.backproject(torch.stack([xs, ys], -1))
            return rays.to(dtype=dtype, device=device), valid.to(device=device)

        return self._cached(("rays", dtype, device), make)  # type: ignore[return-value]

    def _circle(self, device) -> Tensor:
        return self._pixel_rays(torch.float32, device)[1]

    def pixel_rays(self, dtype: torch.dtype = torch.float32, device=None) -> tuple[Tensor, Tensor]:
        """Body-frame unit rays of every pixel centre ``(H, 2H, 3)`` and the image-circle mask
        ``(H, 2H)`` bool (fresh copies)."""
        rays, valid = self._pixel_rays(dtype, device)
        return rays.clone(), valid.clone()

    def circle_mask(self, device=None) -> Tensor:
        """``(H, 2H)`` bool: True for pixels whose centre is inside their image circle (a copy)."""
        return self._circle(device).clone()

    # ------------------------------------------------------------------ warps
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
        return Warp(grid=grid.reshape(*out_shape, 2), valid=ok.reshape(out_shape), size=self.size)

    def rotation_warp(self, R: Tensor, dtype: torch.dtype = torch.float32, device=None) -> Warp:
        """The :class:`Warp` of a virtual camera rotation (compute once, apply to many tensors).

        Args:
            R: ``(3, 3)`` or ``(B, 3, 3)``: orientation of the virtual camera's body frame in
                the original camera's body frame (the paper's T). A direction seen as ``d`` by
                the original camera is seen as ``R^T d`` by the virtual one.
        """
        return self._rotation_warp(self._check_R(R, dtype, device))

    def _rotation_warp(self, R: Tensor, scratch: bool = False, want_valid: bool = True) -> Warp:
        """:meth:`rotation_warp` of a checked ``R`` ``(B, 3, 3)``; with ``scratch`` the grid lives
        in per-thread scratch memory (only for a warp used at once and dropped, autograd off),
        and without ``want_valid`` its validity is the circle mask alone."""
        dtype, device = R.dtype, R.device
        H, N, B = self.size, 2 * self.size * self.size, R.shape[0]
        out = None
        if scratch:
            out = (
                self._workspace("grid", (B, N, 2), dtype, device),
                self._workspace("valid", (B, N), torch.bool, device) if want_valid else None,
            )
        circle = self._circle(device)
        # T^{mu nu} of Eq. (1) folded into one matrix: front optical <- original body <- virtual
        # body (the back lens follows from the front one inside _grid).
        M = self._front_from_body(dtype, device) @ R  # (B, 3, 3)
        grid, ok = self._grid(M, self._pixel_rays_T(dtype, device), circle.reshape(1, -1), out=out)
        valid = ok.view(B, H, 2 * H) if ok is not None else circle[None]
        if scratch and ok is not None:
            valid = valid.clone()
        return Warp(grid=grid.view(B, H, 2 * H, 2), valid=valid, size=H)

    def _pixel_rays_T(self, dtype: torch.dtype, device) -> Tensor:
        """``(1, 3, H * 2H)`` contiguous: the pixel rays, component-major."""
        rays = self._pixel_rays(dtype, device)[0]
        return self._cached(("rays_T", dtype, device), lambda: (rays.reshape(-1, 3).T.contiguous()[None],))[0]

    def _grid(
        self, M: Tensor, rays: Tensor, out_mask: Tensor | None = None, out: tuple[Tensor, Tensor | None] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Sampling grid ``(B, N, 2)`` (into the padded source buffer, see :meth:`_source_buffer`)
        and validity ``(B, N)`` of rays ``rays`` ``(B or 1, 3, N)`` seen through ``M``
        ``(B or 1, 3, 3)``, the front lens' optical frame from the rays' frame. ``out_mask``
        ``(B or 1, N)`` bool: output positions to fill (others get no source). Without autograd
        the batch is processed in cache-sized chunks (about 1.5x faster on a CPU than one pass
        whose intermediates all stream through main memory), into ``out`` if given (whose
        validity may be ``None``: not wanted)."""
        B, N = max(M.shape[0], rays.shape[0]), rays.shape[-1]
        # Per-position limit on theta: fov / 2, or -1 (never met) where no output is wanted.
        half = 0.5 * self.fov
        limit = half if out_mask is None else torch.where(out_mask, half, -1.0).to(rays.dtype)
        if torch.is_grad_enabled() and (M.requires_grad or rays.requires_grad):
            return self._grid_chunk(M, rays, limit, B)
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
            scratch = [self._workspace(f"g{i}", (chunk, N), dtype, device)[:B] for i in range(3)]
            o_buf = self._workspace("g_o", (chunk * 3, N), dtype, device)[: 3 * B]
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
        scale = self.size / (self.size + 2 * _PAD)
        if scratch is None:
            k, theta = self._project_components(x, y, z, scale=scale)
            bad = theta > limit
            kx = (k * x).masked_fill(bad, -7.0)
            return torch.stack([(kx - 1.0) * half_sign, k * y], dim=-1), ~bad
        k, theta = self._project_components(x, y, z, scale=scale, scratch=(scratch[2], z))
        grid, valid = out
        bad = torch.gt(theta, limit, out=self._workspace("g_bad", (chunk, N), torch.bool, device)[:B])
        if valid is not None:
            torch.logical_not(bad, out=valid)
        kx = torch.addcmul(o_front.new_tensor(-1.0), k, x, out=theta).masked_fill_(bad, -8.0)
        torch.mul(kx, half_sign, out=grid[..., 0])
        torch.mul(k, y, out=grid[..., 1])
        return out  # type: ignore[return-value]

    def _band(self, device) -> tuple[Tensor, Tensor]:
        """Flat indices ``(K,)`` into the padded buffer of the band just outside each image
        circle (pixel centres within 2 px of the rim) and of the nearest in-circle pixel of each."""

        def make() -> tuple[Tensor, Tensor]:
            H, p = self.size, _PAD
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
                raise RuntimeError("rim band without an in-circle neighbour: please report this camera size")
            dst = by * 2 * side + bx
            return torch.cat([dst, dst + side]).to(device), torch.cat([src, src + side]).to(device)

        return self._cached(("band", device), make)  # type: ignore[return-value]

    def _source_buffer(self, images: Tensor, reuse: bool = False, dtype: torch.dtype | None = None) -> Tensor:
        """``(B, *C, H, 2H)`` -> the padded sampling buffer ``(B, *C, H + 2p, 2 (H + 2p))``: each
        lens in its own square with a margin of p px, and the band just outside each circle
        holding the nearest in-circle pixel. Every bilinear tap of a source point inside a
        circle then reads that lens' own data, never the black outside it nor the other lens:
        no seams (the same as weighting taps by the in-circle mask, without its cost). The
        buffer has ``dtype`` (default: the images'); the copy into it converts."""
        H = images.shape[-2]
        p = _PAD
        side = H + 2 * p
        shape = (*images.shape[:-2], side, 2 * side)
        dtype = dtype or images.dtype
        if reuse:
            buf = self._workspace("buffer", shape, dtype, images.device)
        else:
            buf = torch.empty(shape, dtype=dtype, device=images.device)
        for lens in (0, 1):
            x0 = lens * side
            buf[..., p : p + H, x0 + p : x0 + p + H] = images[..., lens * H : (lens + 1) * H]
            buf[..., :p, x0 : x0 + side] = 0.0
            buf[..., p + H :, x0 : x0 + side] = 0.0
            buf[..., p : p + H, x0 : x0 + p] = 0.0
            buf[..., p : p + H, x0 + p + H : x0 + side] = 0.0
        dst, src = self._band(images.device)
        flat = buf.view(-1, side * 2 * side)
        flat[:, dst] = flat[:, src]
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
        if in_dtype in (torch.uint8, torch.float16, torch.bfloat16):
            images = images.float()  # computed in float32, returned in the input's dtype
        elif not images.is_floating_point():
            raise ShapeError(f"images must be float or uint8, got {in_dtype}")
        return images, in_dtype, squeeze

    def _sample(
        self, images: Tensor, warp: Warp, mode: str, reuse: bool = False, dtype: torch.dtype | None = None
    ) -> tuple[Tensor, Tensor]:
        """Sample ``images`` ``(B, *C, H, 2H)`` through ``warp`` -> samples ``(B, *C, *out_shape)``
        (in ``dtype``, default the images') and valid ``(B, *out_shape)``. Outputs without a
        source were sent outside the buffer by the grid, so they are 0."""
        B, channels = images.shape[0], images.shape[1:-2]
        dtype = dtype or images.dtype
        grid, valid = warp.grid.to(dtype), warp.valid
        if grid.shape[0] != B:
            grid, valid = grid.expand(B, *grid.shape[1:]), valid.expand(B, *valid.shape[1:])
        g4 = grid if grid.dim() == 4 else grid.reshape(B, -1, 1, 2)
        # Scratch memory only where nothing keeps the buffer alive: grid_sample saves it for the
        # gradient with respect to the grid, and CUDA streams may still be reading it.
        grad = torch.is_grad_enabled() and (images.requires_grad or grid.requires_grad)
        buf = self._source_buffer(images, reuse=reuse and not grad and images.device.type == "cpu", dtype=dtype)
        out = F.grid_sample(buf.view(B, -1, *buf.shape[-2:]), g4, mode=mode, padding_mode="zeros", align_corners=False)
        return out.reshape(B, *channels, *valid.shape[1:]), valid

    def _finish(
        self, out: Tensor, valid: Tensor, in_dtype: torch.dtype, squeeze: bool, return_mask: bool
    ) -> Tensor | tuple[Tensor, Tensor]:
        if in_dtype == torch.uint8:
            out = out.round().clamp(0, 255).to(torch.uint8)
        elif out.dtype != in_dtype:
            out = out.to(in_dtype)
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
        if not isinstance(warp, Warp):
            raise TypeError(f"warp must be a Warp (from rotation_warp or lookup), got {type(warp).__name__}")
        if warp.size != self.size:
            raise ShapeError(f"the warp was made for size {warp.size}, the camera has size {self.size}")
        if mode not in ("bilinear", "nearest"):
            raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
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
        if frames.dim() != 5 or tuple(frames.shape[-2:]) != (self.size, 2 * self.size):
            want = f"(B, S, C, {self.size}, {2 * self.size})"
            raise ShapeError(f"frames must have shape {want}, got {tuple(frames.shape)}")
        if not isinstance(warp, Warp) or warp.size != self.size:
            raise ShapeError("warp must be a Warp made for this camera")
        B = frames.shape[0]
        if warp.grid.shape[0] not in (1, B):
            raise ShapeError(f"warp batch {warp.grid.shape[0]} does not match frame batch {B}")
        with torch.no_grad():
            out, valid = self._sample(frames, warp, "bilinear", reuse=True, dtype=torch.float32)
            if scale != 1.0:
                out.mul_(scale)
        return out, valid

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
        # Without autograd the warp is internal here: it goes into scratch memory.
        scratch = images.device.type == "cpu" and not (
            torch.is_grad_enabled() and (images.requires_grad or R.requires_grad)
        )
        w = self._rotation_warp(R, scratch=scratch, want_valid=return_mask)
        out, valid = self._sample(images, w, "bilinear", reuse=True)
        return self._finish(out, valid, in_dtype, squeeze, return_mask)
