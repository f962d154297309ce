"""Radially symmetric fisheye lens models: projection functions r(theta) and their inverses.

A lens model maps the incidence angle ``theta`` of a ray (radians, measured from the lens'
optical axis) to a radius ``r`` on the image plane in units of the focal length (paper
Sec. III-A: light from direction (theta, phi) lands at polar image coordinates
(r(theta), phi)). :class:`~exdof.geometry.dualfisheye.DualFisheye` scales ``r`` so that
``r(fov / 2)`` lands on the rim of the image circle; the models themselves know nothing of
pixels.

Models, with ``theta`` in radians and ``r`` in focal lengths:

============================  ================================================  ===========
name                          r(theta)                                          theta range
============================  ================================================  ===========
``equidistant`` (default)     theta                                             [0, pi]
``equisolid``                 2 sin(theta / 2)                                  [0, pi]
``stereographic``             2 tan(theta / 2)                                  [0, pi)
``orthographic``              sin(theta)                                        [0, pi / 2]
``kannala_brandt``            theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6    where r is
                              + k4 theta^8)  (OpenCV's ``cv2.fisheye`` model)   increasing
============================  ================================================  ===========

Every model is strictly increasing on its range, so each has an inverse; the
Kannala-Brandt inverse is Newton's method safeguarded by bisection, with gradients by the
implicit function theorem (one differentiable Newton step at the converged root).

Example:
    >>> import torch
    >>> lens = get_lens("equidistant")
    >>> float(lens.radius(torch.tensor(0.5)))
    0.5
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from exdof.errors import LensModelError

__all__ = [
    "LENS_MODELS",
    "Equidistant",
    "Equisolid",
    "KannalaBrandt",
    "LensModel",
    "Orthographic",
    "Stereographic",
    "get_lens",
]


class LensModel(ABC):
    """A radially symmetric projection function r(theta) with its inverse.

    Subclasses are frozen dataclasses. ``theta_limit`` is the largest incidence angle
    (radians) at which the model is defined and strictly increasing.
    """

    name: str = "lens"
    theta_limit: float = math.pi

    @abstractmethod
    def radius(self, theta: Tensor) -> Tensor:
        """r(theta): incidence angle (radians, any shape) -> image radius (focal lengths)."""

    @abstractmethod
    def theta(self, r: Tensor) -> Tensor:
        """Inverse r^-1: image radius (focal lengths, any shape, >= 0) -> angle (radians)."""

    def radius_derivative_at_zero(self) -> float:
        """dr/dtheta at theta = 0, the paraxial focal scale (1 for every model here)."""
        return 1.0

    def validate(self, half_fov: float) -> None:
        """Raise :class:`LensModelError` if the model cannot cover ``[0, half_fov]`` radians."""
        if not (0.0 < half_fov <= self.theta_limit + 1e-12):
            raise LensModelError(
                f"the {self.name} lens model covers incidence angles up to "
                f"{math.degrees(self.theta_limit):.1f} deg (fov {2 * math.degrees(self.theta_limit):.1f}"
                f" deg); a fov of {2 * math.degrees(half_fov):.1f} deg was asked for"
            )


@dataclass(frozen=True)
class Equidistant(LensModel):
    """Equidistant ("f-theta") projection r = theta, the paper's choice (Algorithm 1)."""

    name: str = "equidistant"
    theta_limit: float = math.pi

    def radius(self, theta: Tensor) -> Tensor:
        return theta

    def theta(self, r: Tensor) -> Tensor:
        return r


@dataclass(frozen=True)
class Equisolid(LensModel):
    """Equisolid-angle (equal-area) projection r = 2 sin(theta / 2)."""

    name: str = "equisolid"
    theta_limit: float = math.pi

    def radius(self, theta: Tensor) -> Tensor:
        return 2.0 * torch.sin(0.5 * theta)

    def theta(self, r: Tensor) -> Tensor:
        return 2.0 * torch.asin(torch.clamp(0.5 * r, max=1.0))


@dataclass(frozen=True)
class Stereographic(LensModel):
    """Stereographic (conformal) projection r = 2 tan(theta / 2); defined below theta = pi."""

    name: str = "stereographic"
    theta_limit: float = math.pi * (1.0 - 1e-6)

    def radius(self, theta: Tensor) -> Tensor:
        return 2.0 * torch.tan(0.5 * theta)

    def theta(self, r: Tensor) -> Tensor:
        return 2.0 * torch.atan(0.5 * r)


@dataclass(frozen=True)
class Orthographic(LensModel):
    """Orthographic projection r = sin(theta); a fov of at most 180 deg."""

    name: str = "orthographic"
    theta_limit: float = 0.5 * math.pi

    def radius(self, theta: Tensor) -> Tensor:
        return torch.sin(theta)

    def theta(self, r: Tensor) -> Tensor:
        return torch.asin(torch.clamp(r, max=1.0))


@dataclass(frozen=True)
class KannalaBrandt(LensModel):
    """Kannala-Brandt polynomial r = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).

    The same model and coefficients as OpenCV's ``cv2.fisheye`` (``D = (k1, k2, k3, k4)``).
    ``theta_limit`` (radians) bounds the range the model is used on; it is checked for strict
    monotonicity there at construction, so the inverse always converges.

    Args:
        k1, k2, k3, k4: distortion coefficients (dimensionless).
        theta_limit: the largest incidence angle the model will be used at (radians); a
            :class:`DualFisheye` with this lens needs ``fov / 2 <= theta_limit``.

    Raises:
        LensModelError: if r(theta) is not strictly increasing on ``[0, theta_limit]``.
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    theta_limit: float = math.pi
    name: str = "kannala_brandt"

    def __post_init__(self) -> None:
        if not all(math.isfinite(k) for k in self.coefficients):
            raise LensModelError(f"Kannala-Brandt coefficients must be finite, got {self.coefficients}")
        if not (0.0 < self.theta_limit <= math.pi):
            raise LensModelError(f"theta_limit must be in (0, pi], got {self.theta_limit}")
        bad = self._first_non_increasing_angle(self.theta_limit)
        if bad is not None:
            raise LensModelError(
                f"Kannala-Brandt model with k = {self.coefficients} is not strictly increasing on "
                f"[0, {math.degrees(self.theta_limit):.1f} deg]: dr/dtheta <= 0 at theta = "
                f"{math.degrees(bad):.2f} deg, so r(theta) has no inverse there. Calibrate again, "
                "or lower theta_limit (and the camera's fov) below that angle."
            )

    @property
    def coefficients(self) -> tuple[float, float, float, float]:
        return (self.k1, self.k2, self.k3, self.k4)

    def _first_non_increasing_angle(self, theta_max: float) -> float | None:
        # dr/dtheta = 1 + 3 k1 t + 5 k2 t^2 + 7 k3 t^3 + 9 k4 t^4 with t = theta^2 equals 1 at
        # t = 0, so r is strictly increasing on [0, theta_max] iff this polynomial in t has no
        # real root in [0, theta_max^2]. A double root (dr/dtheta touching 0) counts as a failure
        # too: the inverse is ill-conditioned there.
        k1, k2, k3, k4 = self.coefficients
        coeffs = np.array([9 * k4, 7 * k3, 5 * k2, 3 * k1, 1.0])
        t_max = theta_max**2
        # Candidates: a dense grid, and the real parts of the polynomial's roots (which catch a
        # dip between grid points); a candidate fails only where dr/dtheta really is <= 0 there.
        lead = np.flatnonzero(np.abs(coeffs) > 1e-300)
        roots = np.roots(coeffs[lead[0] :]) if lead[0] < 4 else np.array([])
        t = np.concatenate([np.linspace(0.0, t_max, 4097), roots.real[(roots.real >= 0) & (roots.real <= t_max)]])
        bad = [float(x) for x in t[np.polyval(coeffs, t) <= 1e-12]]
        return math.sqrt(min(bad)) if bad else None

    def radius(self, theta: Tensor) -> Tensor:
        t2 = theta * theta
        k1, k2, k3, k4 = self.coefficients
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _radius_derivative(self, theta: Tensor) -> Tensor:
        t2 = theta * theta
        k1, k2, k3, k4 = self.coefficients
        return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def theta(self, r: Tensor, iterations: int = 60) -> Tensor:
        """Inverse by safeguarded Newton on ``[0, theta_limit]``; radii beyond ``r(theta_limit)``
        map to ``theta_limit`` (they lie outside any image circle this model can serve).

        Converges for every radius in range because r is strictly increasing there (checked at
        construction). Gradients flow by the implicit function theorem: d theta / d r = 1 / r'.
        """
        with torch.no_grad():
            target = r.detach()
            lo = torch.zeros_like(target)
            hi = torch.full_like(target, self.theta_limit)
            x = torch.clamp(target, min=0.0, max=self.theta_limit)
            tol = 4 * torch.finfo(target.dtype).eps
            for _ in range(iterations):
                f = self.radius(x) - target
                lo = torch.where(f < 0, x, lo)
                hi = torch.where(f > 0, x, hi)
                step = x - f / self._radius_derivative(x)
                # Take the Newton step where it stays inside the bracket, else bisect.
                inside = (step > lo) & (step < hi)
                x_new = torch.where(inside, step, 0.5 * (lo + hi))
                if bool(torch.all(torch.abs(x_new - x) <= tol * (1.0 + torch.abs(x)))):
                    x = x_new
                    break
                x = x_new
        if not r.requires_grad:
            return x
        # One Newton step with gradients: the value stays x (f(x) ~ 0) and its derivative with
        # respect to r is exactly 1 / r'(x), the implicit-function-theorem gradient.
        return x - (self.radius(x) - r) / self._radius_derivative(x).detach()


LENS_MODELS: dict[str, type[LensModel]] = {
    "equidistant": Equidistant,
    "equisolid": Equisolid,
    "stereographic": Stereographic,
    "orthographic": Orthographic,
    "kannala_brandt": KannalaBrandt,
}


def get_lens(lens: str | LensModel) -> LensModel:
    """A lens model from its name (see :data:`LENS_MODELS`) or an existing model object."""
    if isinstance(lens, LensModel):
        return lens
    if isinstance(lens, str):
        key = lens.lower().replace("-", "_")
        if key in LENS_MODELS:
            return LENS_MODELS[key]()
    raise LensModelError(
        f"unknown lens model {lens!r}; use one of {sorted(LENS_MODELS)} or a LensModel object "
        "(e.g. KannalaBrandt(k1, k2, k3, k4))"
    )
