"""DualFisheye: projection round trips, VCR exactness, ground truth, gradients and errors."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from exdof import DualFisheye, KannalaBrandt, RotationError, ShapeError, random_rotation, rpy_to_matrix
from exdof.geometry.analytic import render_dualfisheye

LENS_FOVS = [
    ("equidistant", 90.0),
    ("equidistant", 180.0),
    ("equidistant", 220.0),
    ("equidistant", 360.0),
    ("equisolid", 180.0),
    ("equisolid", 220.0),
    ("stereographic", 200.0),
    ("orthographic", 180.0),
    ("orthographic", 120.0),
    (KannalaBrandt(-0.02, 0.003, 0.0, 0.0, theta_limit=math.radians(110)), 220.0),
]


def _cam(lens, fov_deg: float, size: int = 32, **kw) -> DualFisheye:
    return DualFisheye(size, fov=math.radians(fov_deg), lens=lens, **kw)


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(10 * torch.log10(1.0 / ((a - b) ** 2).mean()))


def _smooth_image(cam: DualFisheye, n: int = 1, seed: int = 0) -> torch.Tensor:
    R0 = random_rotation(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return render_dualfisheye(cam, R0)


# ----------------------------------------------------------------------------- projection
@pytest.mark.parametrize(("lens", "fov"), LENS_FOVS)
def test_project_backproject_round_trip_over_whole_fov(lens, fov):
    cam = _cam(lens, fov, size=64)
    g = torch.Generator().manual_seed(1)
    # Random points in both lens images, the rim included.
    r = torch.sqrt(torch.rand(4000, generator=g, dtype=torch.float64)) * 0.9999
    phi = torch.rand(4000, generator=g, dtype=torch.float64) * 2 * math.pi
    lens_idx = torch.randint(0, 2, (4000,), generator=g)
    half = cam.size / 2
    px = torch.stack([half * (1 + r * torch.cos(phi)) + cam.size * lens_idx, half * (1 + r * torch.sin(phi))], -1)
    rays, valid = cam.backproject(px)
    assert valid.all()
    torch.testing.assert_close(torch.linalg.vector_norm(rays, dim=-1), torch.ones(4000, dtype=torch.float64))
    if fov <= 180.0:  # with overlap a ray may be seen better by the other lens
        lens_back, px_back, valid_back = cam.project(rays)
        assert valid_back.all()
        assert torch.equal(lens_back, lens_idx) or fov == 180.0
        same = lens_back == lens_idx
        torch.testing.assert_close(px_back[same], px[same], atol=1e-8, rtol=0)
    # In each lens' own optical frame the round trip holds everywhere inside its circle.
    R_opt = cam.R_body_from_optical[lens_idx]
    opt = (R_opt.transpose(-1, -2) @ rays[..., None]).squeeze(-1)
    uv, rho = cam.project_optical(opt)
    _, uv_in = cam.pixel_to_uv(px)
    torch.testing.assert_close(uv, uv_in, atol=1e-9, rtol=0)
    torch.testing.assert_close(rho, r, atol=1e-9, rtol=0)


@settings(max_examples=60, deadline=None)
@given(
    fov_deg=st.floats(90.0, 220.0),
    u=st.floats(-1.0, 1.0),
    v=st.floats(-1.0, 1.0),
    model=st.sampled_from(["equidistant", "equisolid", "stereographic"]),
)
def test_backproject_project_property(fov_deg, u, v, model):
    cam = _cam(model, fov_deg, size=16)
    uv = torch.tensor([u, v], dtype=torch.float64)
    if float(uv.norm()) > 1.0:
        uv = uv / uv.norm()
    ray = cam.backproject_optical(uv)
    uv2, rho = cam.project_optical(ray)
    torch.testing.assert_close(uv2, uv, atol=1e-9, rtol=0)
    assert float(rho) <= 1.0 + 1e-9


def test_lens_axis_projects_to_centre_with_finite_gradient():
    cam = DualFisheye(16)
    rays = torch.tensor([[0.0, 0.0, 1.0], [1e-20, 0.0, 1.0], [0.0, 0.0, 2.0]], dtype=torch.float64, requires_grad=True)
    uv, _ = cam.project_optical(rays)
    torch.testing.assert_close(uv.detach(), torch.zeros(3, 2, dtype=torch.float64), atol=1e-15, rtol=0)
    uv.sum().backward()
    assert torch.isfinite(rays.grad).all()
    # d(u)/d(x) at the axis is the paraxial scale 1 / (z r_max) with r_max = pi / 2.
    assert float(rays.grad[0, 0]) == pytest.approx(2 / math.pi, rel=1e-9)


@pytest.mark.parametrize(("lens", "fov"), [("equidistant", 180.0), ("equisolid", 200.0), LENS_FOVS[-1]])
def test_project_optical_gradcheck_against_finite_differences(lens, fov):
    cam = _cam(lens, fov)
    g = torch.Generator().manual_seed(3)
    rays = torch.randn(12, 3, generator=g, dtype=torch.float64)
    rays[:, 2] = rays[:, 2].abs() + 0.05
    rays[0] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # on the axis
    rays.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r: cam.project_optical(r)[0], (rays,))


def test_sign_rule_for_180_degrees():
    """fov = 180 deg, default T_l: the source lens is front iff the ray's x >= 0 (Eq. (1) z-filter)."""
    cam = DualFisheye(32)
    rays = torch.randn(5000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    lens, _, valid = cam.project(rays)
    assert valid.all()
    assert torch.equal(lens == 0, rays[:, 0] >= 0)


def test_overlapping_lenses_choose_the_ray_farthest_inside():
    cam = _cam("equidistant", 200.0)
    # 95 deg from the front axis: inside the front circle (rho 0.95) but farther inside the back (85 deg).
    a = math.radians(95)
    lens, _, valid = cam.project(torch.tensor([[math.cos(a), math.sin(a), 0.0]], dtype=torch.float64))
    assert valid.all() and int(lens) == 1


def test_back_lens_layout_is_not_mirrored():
    """Body +y (left) appears on the right half of the back image, on the left half of the front."""
    cam = DualFisheye(32)
    _, px, _ = cam.project(torch.tensor([[1.0, 0.5, 0.0], [-1.0, 0.5, 0.0], [1.0, 0.0, -0.5]], dtype=torch.float64))
    assert px[0, 0] < 16  # front: left of its centre
    assert px[1, 0] > 32 + 16  # back: right of its centre
    assert px[2, 1] > 16  # below the horizon: lower half


# ----------------------------------------------------------------------------- VCR exactness
@pytest.mark.parametrize(("lens", "fov"), LENS_FOVS)
def test_identity_returns_input(lens, fov):
    cam = _cam(lens, fov)
    img = torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out, mask = cam.rotate(img, torch.eye(3, dtype=torch.float64), return_mask=True)
    circle = cam.circle_mask()
    u8 = (img * 255).round().to(torch.uint8)
    out8 = cam.rotate(u8, torch.eye(3))
    if fov > 180.0:
        # Overlapping lenses: a ray near a rim is taken from the other lens, where it lies
        # farther inside; elsewhere the identity is exact.
        rays = cam.pixel_rays(torch.float64)[0]
        lens, _, _ = cam.project(rays)
        own = circle & (lens == (torch.arange(64) >= 32).long())
        assert 0 < int(own.sum()) < int(circle.sum())
        circle = own
    else:
        assert torch.equal(mask, circle.expand(2, -1, -1))
    torch.testing.assert_close(out[..., circle], img[..., circle], atol=1e-12, rtol=0)
    assert torch.equal(out8[..., circle], u8[..., circle])
    assert (out[..., ~cam.circle_mask()] == 0).all()


def test_yaw_180_swaps_lenses_exactly():
    cam = DualFisheye(48)
    img = (torch.rand(3, 3, 48, 96, generator=torch.Generator().manual_seed(0)) * 255).round().to(torch.uint8)
    img = img * cam.circle_mask()
    out = cam.rotate(img, rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi])))
    assert torch.equal(out, torch.cat([img[..., 48:], img[..., :48]], -1))
    f64 = img.double()
    out64 = cam.rotate(f64, rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi], dtype=torch.float64)))
    torch.testing.assert_close(out64, torch.cat([f64[..., 48:], f64[..., :48]], -1), atol=1e-9, rtol=0)


def test_rotate_then_inverse_recovers_original():
    cam = DualFisheye(128)
    img = _smooth_image(cam, 4).float()
    R = random_rotation(4, generator=torch.Generator().manual_seed(5))
    back = cam.rotate(cam.rotate(img, R), R.transpose(-1, -2))
    circle = cam.circle_mask()
    assert _psnr(back[..., circle], img[..., circle]) > 50.0


def test_composition_equals_single_rotation():
    cam = DualFisheye(128)
    img = _smooth_image(cam, 4).float()
    g = torch.Generator().manual_seed(6)
    R1, R2 = random_rotation(4, generator=g), random_rotation(4, generator=g)
    twice = cam.rotate(cam.rotate(img, R1), R2)
    once = cam.rotate(img, R1 @ R2)
    circle = cam.circle_mask()
    assert _psnr(twice[..., circle], once[..., circle]) > 50.0
    # The other order is a different rotation: the test can tell them apart.
    wrong = cam.rotate(img, R2 @ R1)
    assert _psnr(twice[..., circle], wrong[..., circle]) < 30.0


# ----------------------------------------------------------------------------- ground truth
def _ground_truth_errors(cam: DualFisheye, n: int, seed: int) -> tuple[float, float]:
    g = torch.Generator().manual_seed(seed)
    R0 = random_rotation(n, generator=g, dtype=torch.float64)
    R = random_rotation(n, generator=g, dtype=torch.float64)
    taken = render_dualfisheye(cam, R0)  # camera at R0
    truth = render_dualfisheye(cam, R0 @ R)  # the camera really rotated by R
    out, mask = cam.rotate(taken.float(), R.float(), return_mask=True)
    circle = cam.circle_mask()
    err = (out.double() - truth).abs().permute(1, 0, 2, 3)[:, mask & circle]
    psnr = float(10 * torch.log10(1.0 / (err**2).mean()))
    return psnr, float(torch.quantile(err.flatten()[:: max(1, err.numel() // 2_000_000)], 0.999))


def test_ground_truth_analytic_scene_256px_20_rotations():
    """Done-when: PSNR >= 45 dB inside the circles, 99.9th percentile |error| <= 0.05: no seams."""
    psnr, p999 = _ground_truth_errors(DualFisheye(256), n=20, seed=11)
    assert psnr >= 45.0, psnr
    assert p999 <= 0.05, p999


@pytest.mark.parametrize(
    "cam",
    [
        _cam("equidistant", 202.0, size=128),
        _cam("equisolid", 180.0, size=128),
        _cam("stereographic", 220.0, size=128),
        _cam(KannalaBrandt(-0.02, 0.003, 0.0, 0.0, theta_limit=math.radians(110)), 220.0, size=128),
        # A measured Theta SC lens transform: exercises the general (non-mirror) lens pair.
        _cam(
            "equidistant",
            202.0,
            size=128,
            T_l=(math.radians(0.67), math.radians(1.11), math.radians(178.76)),
        ),
    ],
    ids=["equidistant202", "equisolid180", "stereographic220", "kb220", "theta_sc_T_l"],
)
def test_ground_truth_other_lenses_and_lens_transforms(cam):
    psnr, p999 = _ground_truth_errors(cam, n=6, seed=12)
    assert psnr >= 45.0, psnr
    assert p999 <= 0.05, p999


def test_ground_truth_would_catch_seams():
    """Negative control: plain grid_sample on the same grid (black outside the circles bleeding
    in at the rims) fails the seam threshold, so the ground-truth test can fail."""
    cam = DualFisheye(256)
    g = torch.Generator().manual_seed(11)
    R0 = random_rotation(4, generator=g, dtype=torch.float64)
    R = random_rotation(4, generator=g, dtype=torch.float64)
    taken = render_dualfisheye(cam, R0).float()
    truth = render_dualfisheye(cam, R0 @ R)
    w = cam.rotation_warp(R.float())
    # The same positions in the same padded buffer, but with the black band left outside the
    # circles instead of exdof's rim fill.
    buf = cam.vcr.source_buffer(taken)
    band, _ = cam.vcr.rim_band(buf.device)
    buf.view(*buf.shape[:2], -1)[:, :, band] = 0.0
    naive = F.grid_sample(buf, w.grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    err = (naive.double() - truth).abs().permute(1, 0, 2, 3)[:, w.valid]
    assert float(torch.quantile(err.flatten(), 0.999)) > 0.05


def test_fov_below_180_leaves_holes_that_are_zero():
    cam = _cam("equidistant", 120.0, size=64)
    img = _smooth_image(cam).float()
    out, mask = cam.rotate(img, rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2])), return_mask=True)
    circle = cam.circle_mask()
    holes = circle & ~mask[0]
    assert holes.sum() > 100  # looking sideways, neither 120 deg lens saw the centre
    assert (out[0][:, holes] == 0).all()
    assert (out[0][:, ~circle] == 0).all()


# ----------------------------------------------------------------------------- batching, dtypes
def test_batch_with_one_rotation_and_chunking_match_per_image():
    cam = DualFisheye(128)
    img = torch.rand(40, 3, 128, 256, generator=torch.Generator().manual_seed(0))
    R = random_rotation(40, generator=torch.Generator().manual_seed(1))
    batched = cam.rotate(img, R)  # 40 > one chunk: exercises the chunked path
    single = torch.stack([cam.rotate(img[i], R[i]) for i in range(0, 40, 7)])
    # The same per-image result up to float32 rounding of the sampling grid: the batched path's
    # matrix products round differently on some CPUs (2.6e-5 seen on an AMD EPYC, under 1e-6 on
    # an Intel Xeon), i.e. sample positions within ~1e-4 px on these random-noise images.
    torch.testing.assert_close(batched[::7], single, atol=1e-4, rtol=0)
    shared = cam.rotate(img[:3], R[0])
    torch.testing.assert_close(shared, torch.stack([cam.rotate(img[i], R[0]) for i in range(3)]))


def test_uint8_in_uint8_out_and_float_agree():
    cam = DualFisheye(32)
    img = (torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(0)) * 255).to(torch.uint8)
    R = random_rotation(2, generator=torch.Generator().manual_seed(2))
    out = cam.rotate(img, R)
    assert out.dtype == torch.uint8
    ref = cam.rotate(img.float(), R).round()
    assert torch.equal(out.float(), ref)


def test_one_warp_serves_images_masks_and_labels():
    cam = DualFisheye(64)
    R = random_rotation(2, generator=torch.Generator().manual_seed(4))
    w = cam.rotation_warp(R)
    labels = torch.randint(0, 5, (2, 1, 64, 128), generator=torch.Generator().manual_seed(0)).float()
    warped = cam.warp(labels, w, mode="nearest")
    assert set(torch.unique(warped).tolist()) <= {0.0, 1.0, 2.0, 3.0, 4.0}
    ones = cam.warp(torch.ones(2, 1, 64, 128), w)
    torch.testing.assert_close(ones[:, 0], w.valid.float())


def test_lookup_arbitrary_rays_matches_rotation():
    cam = DualFisheye(64)
    R = random_rotation(1, generator=torch.Generator().manual_seed(8))
    rays = cam.pixel_rays(torch.float32)[0]
    w = cam.lookup((R[0] @ rays[..., None]).squeeze(-1)[None], valid=cam.circle_mask()[None])
    img = _smooth_image(cam).float()
    torch.testing.assert_close(cam.warp(img, w), cam.rotate(img, R), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------- gradients
def test_gradcheck_images_float64():
    cam = DualFisheye(6)
    R = random_rotation(2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    img = torch.rand(2, 2, 6, 12, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: cam.rotate(x, R), (img,))


def test_gradient_with_respect_to_rotation_matches_finite_differences():
    """Gradients flow into the grid (no NaN from acos at the axis); compare with central differences
    on a smooth image, where the sampled image is differentiable in the angles."""
    cam = DualFisheye(64)
    img = _smooth_image(cam)
    rpy = torch.tensor([0.2, -0.3, 0.4], dtype=torch.float64, requires_grad=True)
    weights = torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    weights = weights * cam.circle_mask()

    def loss(a: torch.Tensor) -> torch.Tensor:
        return (cam.rotate(img, rpy_to_matrix(a)) * weights).sum()

    loss(rpy).backward()
    assert torch.isfinite(rpy.grad).all()
    h = 1e-4
    fd = torch.stack(
        [(loss(rpy.detach() + h * e) - loss(rpy.detach() - h * e)) / (2 * h) for e in torch.eye(3, dtype=torch.float64)]
    )
    torch.testing.assert_close(rpy.grad, fd, rtol=0.05, atol=0.05 * float(fd.abs().max()))


# ----------------------------------------------------------------------------- errors
def test_errors_for_bad_inputs():
    cam = DualFisheye(16)
    with pytest.raises(ShapeError, match=r"\(B, C, 16, 32\)"):
        cam.rotate(torch.zeros(1, 3, 16, 16), torch.eye(3))
    with pytest.raises(ShapeError):
        cam.rotate(torch.zeros(3, 16, 32, dtype=torch.int32), torch.eye(3))
    with pytest.raises(ShapeError, match="R must have shape"):
        cam.rotate(torch.zeros(1, 3, 16, 32), torch.eye(4))
    with pytest.raises(RotationError, match="not a rotation"):
        cam.rotate(torch.zeros(1, 3, 16, 32), 2 * torch.eye(3))
    with pytest.raises(RotationError, match="reflection"):
        cam.rotate(torch.zeros(1, 3, 16, 32), torch.diag(torch.tensor([1.0, 1.0, -1.0])))
    with pytest.raises(ShapeError, match="batch"):
        cam.rotate(torch.zeros(3, 3, 16, 32), random_rotation(2))
    with pytest.raises(ShapeError):
        DualFisheye(0)
    with pytest.raises(ValueError, match="fov"):
        DualFisheye(16, fov=math.radians(60))
    with pytest.raises(ValueError, match="orthographic"):
        DualFisheye(16, fov=math.radians(200), lens="orthographic")
    with pytest.raises(ValueError, match="unknown lens model"):
        DualFisheye(16, lens="pinhole")
    with pytest.raises(RotationError):
        DualFisheye(16, T_l=torch.ones(3, 3))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cam = DualFisheye(64)
    img = _smooth_image(cam, 3).float()
    R = random_rotation(3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(cam.rotate(img.cuda(), R.cuda()).cpu(), cam.rotate(img, R), atol=1e-4, rtol=0)


def test_warp_frames_equals_warp_of_float_images():
    cam = DualFisheye(16)
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (3, 4, 16, 32, 2), dtype=torch.uint8, generator=g)  # channels last
    R = random_rotation(3, generator=g)
    w = cam.rotation_warp(R)
    got, valid = cam.warp_frames(frames.permute(0, 1, 4, 2, 3), w, scale=1 / 255)
    want, want_valid = cam.warp(frames.permute(0, 1, 4, 2, 3).reshape(3, 8, 16, 32).float() / 255, w, return_mask=True)
    assert got.shape == (3, 4, 2, 16, 32) and got.dtype == torch.float32
    torch.testing.assert_close(got.reshape(3, 8, 16, 32), want, rtol=0, atol=1e-6)
    assert torch.equal(valid, want_valid)
    with pytest.raises(ShapeError):
        cam.warp_frames(frames, w)
