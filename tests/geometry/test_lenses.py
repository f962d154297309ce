"""Lens models: inverses, monotonicity checks, OpenCV agreement and implicit gradients."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from exdof import DualFisheye, KannalaBrandt, LensModelError
from exdof.geometry.lenses import LENS_MODELS, Equidistant, Equisolid, Orthographic, Stereographic, get_lens

MODELS = [
    Equidistant(),
    Equisolid(),
    Stereographic(),
    Orthographic(),
    KannalaBrandt(0.05, -0.01, 0.002, -0.0001),
    KannalaBrandt(-0.04, 0.002, theta_limit=math.radians(115)),
]


@pytest.mark.parametrize("lens", MODELS, ids=lambda m: repr(m)[:40])
def test_inverse_round_trip_over_whole_range(lens):
    theta = torch.linspace(0.0, lens.theta_limit * (1 - 1e-9), 20001, dtype=torch.float64, requires_grad=True)
    r = lens.radius(theta)
    (slope,) = torch.autograd.grad(r.sum(), theta)
    theta, r = theta.detach(), r.detach()
    assert (torch.diff(r) > 0).all(), "r(theta) must be strictly increasing"
    # Accurate to rounding, amplified by the conditioning 1 / r'(theta) (large where a model
    # flattens out, e.g. equisolid near 180 deg off-axis).
    err = (lens.theta(r) - theta).abs()
    assert (err <= 1e-12 + 1e-14 / slope).all(), float((err * slope).max())


@pytest.mark.parametrize("name", sorted(LENS_MODELS))
def test_models_by_name(name):
    lens = get_lens(name)
    assert lens.name == name
    assert float(lens.radius(torch.tensor(0.0))) == 0.0
    # Every model here has unit paraxial focal scale: r(theta) ~ theta near 0.
    assert float(lens.radius(torch.tensor(1e-6, dtype=torch.float64))) == pytest.approx(1e-6, rel=1e-6)


def test_closed_forms():
    t = torch.tensor([0.3, 1.0, 1.4], dtype=torch.float64)
    torch.testing.assert_close(Equisolid().radius(t), 2 * torch.sin(t / 2))
    torch.testing.assert_close(Stereographic().radius(t), 2 * torch.tan(t / 2))
    torch.testing.assert_close(Orthographic().radius(t), torch.sin(t))


@settings(max_examples=80, deadline=None)
@given(
    k1=st.floats(-0.08, 0.08),
    k2=st.floats(-0.01, 0.01),
    k3=st.floats(-0.002, 0.002),
    k4=st.floats(-0.0003, 0.0003),
    frac=st.floats(0.0, 1.0),
)
def test_kannala_brandt_inverse_converges_for_every_monotonic_model(k1, k2, k3, k4, frac):
    limit = math.radians(110)
    try:
        lens = KannalaBrandt(k1, k2, k3, k4, theta_limit=limit)
    except LensModelError:
        # Then r really is not increasing somewhere on [0, limit]: confirm on a dense grid.
        t = np.linspace(0, limit, 200001)
        d = 1 + 3 * k1 * t**2 + 5 * k2 * t**4 + 7 * k3 * t**6 + 9 * k4 * t**8
        assert d.min() <= 1e-9
        return
    theta = torch.tensor(frac * limit, dtype=torch.float64)
    assert float(lens.theta(lens.radius(theta))) == pytest.approx(float(theta), abs=1e-10)


def test_kannala_brandt_rejects_non_monotonic_polynomials():
    # dr/dtheta = 1 - 0.9 theta^2 vanishes at theta = 1.054 rad (60.4 deg).
    with pytest.raises(LensModelError, match="not strictly increasing"):
        KannalaBrandt(k1=-0.3)
    # Fine on a smaller range.
    KannalaBrandt(k1=-0.3, theta_limit=math.radians(55))
    with pytest.raises(LensModelError, match=r"55\.0 deg"):
        DualFisheye(32, fov=math.radians(180), lens=KannalaBrandt(k1=-0.3, theta_limit=math.radians(55)))
    with pytest.raises(LensModelError):
        KannalaBrandt(k1=float("nan"))


def test_kannala_brandt_inverse_gradient_is_implicit_function_theorem():
    lens = KannalaBrandt(0.05, -0.01, 0.002, -0.0001)
    r = torch.linspace(0.05, 2.5, 7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lens.theta, (r,))


def _cv2_fisheye_pixels(rays: np.ndarray, f: float, c: float, D) -> np.ndarray:
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    pts, _ = cv2.fisheye.projectPoints(
        rays.reshape(-1, 1, 3).astype(np.float64), np.zeros(3), np.zeros(3), K, np.asarray(D, dtype=np.float64)
    )
    return pts.reshape(-1, 2)


@pytest.mark.parametrize(
    "lens",
    [Equidistant(), KannalaBrandt(0.05, -0.01, 0.002, -0.0001), KannalaBrandt(-0.04, 0.002, 0.0, 0.0)],
    ids=["equidistant", "kb1", "kb2"],
)
def test_agrees_with_opencv_fisheye_below_90_degrees(lens):
    size = 256
    cam = DualFisheye(size, fov=math.pi, lens=lens)
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, math.radians(89), 3000)
    phi = rng.uniform(-math.pi, math.pi, 3000)
    rays_opt = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    # exdof: the front lens, optical frame = OpenCV camera frame (x right, y down, z forward).
    rays_body = (cam.R_body_from_optical[0].numpy() @ rays_opt.T).T
    lens_idx, px, valid = cam.project(torch.from_numpy(rays_body))
    assert valid.all() and (lens_idx == 0).all()
    # OpenCV pixel (0, 0) is a pixel centre; exdof's centres are at +0.5.
    f = (size / 2) / float(lens.radius(torch.tensor(math.pi / 2, dtype=torch.float64)))
    D = lens.coefficients if isinstance(lens, KannalaBrandt) else (0.0, 0.0, 0.0, 0.0)
    ref = _cv2_fisheye_pixels(rays_opt, f, size / 2 - 0.5, D)
    np.testing.assert_allclose(px.numpy() - 0.5, ref, atol=1e-6)


def test_unknown_lens_name():
    with pytest.raises(LensModelError, match="unknown lens model"):
        get_lens("fisheye9000")
