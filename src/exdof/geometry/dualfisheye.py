"""The dual-fisheye camera model (paper Sec. III-A): lenses, pixels, rays and masks.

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

The camera model lives here (lens, size, pixel <-> ray, validity and image-circle masks, its
serialisation :meth:`DualFisheye.to_dict`); the warps (VCR) live in :mod:`exdof.geometry.vcr`,
and the camera's ``rotate``, ``rotation_warp``, ``lookup``, ``warp`` and ``warp_frames`` hand
their work to its :class:`~exdof.geometry.vcr.VCR`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from exdof.errors import LensModelError, RotationError, ShapeError
from exdof.geometry.cache import ConstantCache
from exdof.geometry.lenses import KannalaBrandt, LensModel, get_lens
from exdof.geometry.se3 import check_rotation, rpy_to_matrix
from exdof.geometry.vcr import VCR, Warp

__all__ = ["R_BODY_FROM_FRONT", "DualFisheye", "Warp"]

#: Orientation of the front lens' optical frame in the camera body frame (columns: the
#: optical x, y, z axes in body coordinates).
R_BODY_FROM_FRONT = ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))

# Added to x^2 + y^2 under the square root in projection: smooth on the lens axis, and far
# below float32 resolution for any ray off it.
_AXIS_EPS = 1e-30
#: Parameters that define a Kannala-Brandt lens in :meth:`DualFisheye.to_dict`.
_KB_PARAMS = ("k1", "k2", "k3", "k4", "theta_limit")


class DualFisheye:
    """A dual-fisheye (two back-to-back fisheye lenses) camera: pixels, rays, projection and masks.

    Equal cameras (``==``, and the same hash) have the same :meth:`to_dict`. The warps of its
    images (VCR) are in :attr:`vcr`; :meth:`rotate` and the other warp methods hand their work
    to it.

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
        >>> import math, torch
        >>> from exdof.geometry import DualFisheye, rpy_to_matrix
        >>> cam = DualFisheye(64)
        >>> img = torch.rand(2, 3, 64, 128)
        >>> R = rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi]))
        >>> out = cam.rotate(img, R)
        >>> out.shape
        torch.Size([2, 3, 64, 128])
        >>> lens, px, valid = cam.project(torch.tensor([[1.0, 0.0, 0.0]]))  # straight ahead
        >>> lens.tolist(), px.tolist(), valid.tolist()  # the front lens' centre
        ([0], [[32.0, 32.0]], [True])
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
            raise LensModelError(
                f"fov must be between 90 and 360 deg (pi/2 to 2 pi, given in radians), "
                f"got {fov:.4g} rad = {math.degrees(fov):.2f} deg"
            )
        self.size = size
        self.fov = fov
        self.lens = get_lens(lens)
        self.lens.validate(fov / 2)
        self.T_l = self._parse_T_l(T_l)
        front = torch.tensor(R_BODY_FROM_FRONT, dtype=torch.float64)
        #: ``(2, 3, 3)`` float64: optical frames of the front and back lens in the body frame.
        self.R_body_from_optical = torch.stack([front, self.T_l @ front])
        self._r_max = float(self.lens.radius(torch.tensor(fov / 2, dtype=torch.float64)))
        self._cache = ConstantCache()
        #: The camera's warps (VCR), with their caches; ``rotate`` and the other warps use it.
        self.vcr = VCR(self)

    @staticmethod
    def _parse_T_l(T_l) -> Tensor:
        if T_l is None:  # Rz(pi), exactly
            return torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        T_l = torch.as_tensor(T_l)
        T_l = T_l if T_l.is_floating_point() else T_l.double()
        if T_l.shape == (3,):
            if not bool(torch.isfinite(T_l).all()):
                raise RotationError(f"T_l angles (roll, pitch, yaw, rad) must be finite, got {T_l.tolist()}")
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

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """The camera as plain JSON values: the one record of a camera (a dataset's
        ``dataset.json``, a model's config, the controllers' and the evaluation's checks).

        ``{"size": H, "fov": radians, "lens": name, "T_l": 3 x 3 nested list}`` (float64
        values), plus ``"lens_params": {"k1", "k2", "k3", "k4", "theta_limit"}`` for a
        ``kannala_brandt`` lens. :meth:`from_dict` inverts it exactly.

        Example:
            >>> from exdof.geometry import DualFisheye
            >>> cam = DualFisheye(64)
            >>> cam.to_dict()["lens"], cam.to_dict()["T_l"]
            ('equidistant', [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
            >>> DualFisheye.from_dict(cam.to_dict()) == cam
            True
        """
        out: dict[str, Any] = {"size": self.size, "fov": self.fov, "lens": self.lens.name, "T_l": self.T_l.tolist()}
        if self.lens.name == "kannala_brandt":
            out["lens_params"] = {k: getattr(self.lens, k) for k in _KB_PARAMS}
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DualFisheye:
        """The camera of a :meth:`to_dict` record. ``size`` is required; a missing ``fov``,
        ``lens`` or ``T_l`` takes the constructor's default (180 deg, equidistant, ``Rz(pi)``).
        ``T_l`` is read in float64, so the round trip is exact.

        Raises:
            ShapeError: without ``size``, or with one that is not a lens size.
            LensModelError: an unknown lens name or ``lens_params``.
        """
        if not isinstance(d, Mapping) or "size" not in d:
            raise ShapeError(f"a camera record needs 'size' (pixels per lens), got {d!r}")
        lens = d.get("lens", "equidistant")
        if lens == "kannala_brandt":
            params = d.get("lens_params", {})
            try:
                lens = KannalaBrandt(**params)
            except TypeError as exc:
                raise LensModelError(f"kannala_brandt lens_params must be among {_KB_PARAMS}, got {params!r}") from exc
        T_l = d.get("T_l")
        return cls(
            int(d["size"]),
            fov=float(d.get("fov", math.pi)),
            lens=lens,
            T_l=None if T_l is None else torch.as_tensor(T_l, dtype=torch.float64),
        )

    def _record(self) -> tuple:
        """:meth:`to_dict` as nested tuples (hashable)."""
        d = self.to_dict()
        return (
            d["size"],
            d["fov"],
            d["lens"],
            tuple(map(tuple, d["T_l"])),
            tuple(sorted(d.get("lens_params", {}).items())),
        )

    def __eq__(self, other: object) -> bool:
        """Cameras are equal when they record the same :meth:`to_dict`: same size, fov, lens
        (and its parameters) and ``T_l``."""
        if not isinstance(other, DualFisheye):
            return NotImplemented
        return self._record() == other._record()

    def __hash__(self) -> int:
        return hash(self._record())

    # ------------------------------------------------------------------ projection
    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, 2H): image height and width in pixels."""
        return (self.size, 2 * self.size)

    def _optical_from_body(self, dtype: torch.dtype, device) -> Tensor:
        """``(6, 3)``: rows 0-2 front optical from body, rows 3-5 back optical from body."""
        return self.R_body_from_optical.transpose(-1, -2).reshape(6, 3).to(dtype=dtype, device=device)

    def project_components(
        self, x: Tensor, y: Tensor, z: Tensor, scale: float = 1.0, out: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor]:
        """The lens projection of rays given by their optical-frame components ``x``, ``y``,
        ``z`` (same shape ``(...)``, any non-zero length): the radial factor ``k`` ``(...)`` with
        ``scale * (u, v) = k (x, y)`` in normalised lens coordinates, and the angle ``theta``
        ``(...)`` to the lens axis in radians (the ray is inside the circle iff
        ``theta <= fov / 2``). The one projection formula: :meth:`project_optical` and the
        warps of :mod:`exdof.geometry.vcr` both use it.

        ``k = scale r(theta) / (r(fov / 2) s)`` with ``s = |(x, y)|``; on the axis k tends to the
        paraxial ``scale r'(0) / (r(fov / 2) z)``. No ``acos`` (infinite slope on the axis):
        ``theta = atan2(s, z)``, and under autograd ``s = sqrt(x^2 + y^2 + tiny)``, so gradients
        are finite everywhere. Without autograd, ``out`` (two tensors shaped like ``x``; the
        second may be ``z`` itself) receives ``k`` and ``theta``.
        """
        if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad or z.requires_grad):
            s = torch.sqrt(x * x + y * y + _AXIS_EPS)
            theta = torch.atan2(s, z)
            s = s * (self._r_max / scale)
        else:  # the same values in fewer passes over memory
            s_out, theta_out = out if out is not None else (None, None)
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
        the lens axis included (see :meth:`project_components`).
        """
        if rays.shape[-1:] != (3,):
            raise ShapeError(f"rays must have shape (..., 3), got {tuple(rays.shape)}")
        x, y, z = rays.unbind(-1)
        k, theta = self.project_components(x, y, z)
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

    # ------------------------------------------------------------------ pixel grids
    def pixel_rays(
        self, dtype: torch.dtype = torch.float32, device=None, *, copy: bool = True
    ) -> tuple[Tensor, Tensor]:
        """The rays of every pixel centre: unit directions ``(H, 2H, 3)`` in the camera body
        frame (x forward, y left, z up; see the module docstring), in ``dtype`` on ``device``,
        and the image-circle mask ``(H, 2H)`` bool (True where the pixel centre is inside its
        lens' circle; rays outside it point beyond fov / 2 where the lens model allows it).

        Computed once per dtype and device (in float64, then cast). With ``copy`` (the default)
        the tensors are fresh copies; without it they are the camera's cached ones, shared by
        every caller: read them, never modify them in place.

        Example:
            >>> import torch
            >>> from exdof.geometry import DualFisheye
            >>> rays, circle = DualFisheye(8).pixel_rays(torch.float64)
            >>> rays.shape, circle.shape
            (torch.Size([8, 16, 3]), torch.Size([8, 16]))
            >>> bool(torch.allclose(rays.norm(dim=-1), torch.ones(8, 16, dtype=torch.float64)))
            True
        """

        def make() -> tuple[Tensor, Tensor]:
            H = self.size
            ys, xs = torch.meshgrid(
                torch.arange(H, dtype=torch.float64) + 0.5,
                torch.arange(2 * H, dtype=torch.float64) + 0.5,
                indexing="ij",
            )
            rays, valid = self.backproject(torch.stack([xs, ys], -1))
            return rays.to(dtype=dtype, device=device), valid.to(device=device)

        rays, valid = self._cache.get(("rays", dtype), device, make)
        return (rays.clone(), valid.clone()) if copy else (rays, valid)

    def circle_mask(self, device=None) -> Tensor:
        """``(H, 2H)`` bool: True for pixels whose centre is inside their image circle (a copy)."""
        return self.pixel_rays(torch.float32, device, copy=False)[1].clone()

    # ------------------------------------------------------------------ warps (see exdof.geometry.vcr)
    def rotate(self, images: Tensor, R: Tensor, *, return_mask: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Virtual camera rotation of ``images`` ``(B, C, H, 2H)`` by ``R`` ``(B or 1, 3, 3)``
        (the virtual body frame in the original one): :meth:`VCR.rotate
        <exdof.geometry.vcr.VCR.rotate>` with this camera's :attr:`vcr`."""
        return self.vcr.rotate(images, R, return_mask=return_mask)

    def rotation_warp(self, R: Tensor, dtype: torch.dtype = torch.float32, device=None) -> Warp:
        """The :class:`~exdof.geometry.vcr.Warp` of a rotation: :meth:`VCR.rotation_warp
        <exdof.geometry.vcr.VCR.rotation_warp>`."""
        return self.vcr.rotation_warp(R, dtype=dtype, device=device)

    def lookup(self, rays: Tensor, valid: Tensor | None = None) -> Warp:
        """A :class:`~exdof.geometry.vcr.Warp` along body-frame ``rays`` ``(B, *out_shape, 3)``:
        :meth:`VCR.lookup <exdof.geometry.vcr.VCR.lookup>`."""
        return self.vcr.lookup(rays, valid)

    def warp(
        self, images: Tensor, warp: Warp, *, mode: str = "bilinear", return_mask: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Sample ``images`` ``(B, C, H, 2H)`` through ``warp``: :meth:`VCR.warp
        <exdof.geometry.vcr.VCR.warp>`."""
        return self.vcr.warp(images, warp, mode=mode, return_mask=return_mask)

    def warp_frames(self, frames: Tensor, warp: Warp, *, scale: float = 1.0) -> tuple[Tensor, Tensor]:
        """Warp a stack of stored frames ``(B, S, C, H, 2H)`` to float32: :meth:`VCR.warp_frames
        <exdof.geometry.vcr.VCR.warp_frames>`."""
        return self.vcr.warp_frames(frames, warp, scale=scale)
