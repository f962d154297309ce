"""VCR under the conditions real pipelines create: garbage outside the circles, autograd and
repeated calls, inference mode, mixed dtypes, labels, and exact uint8 rounding."""

from __future__ import annotations

import math

import pytest
import torch

from exdof import DualFisheye, matrix_to_rpy, random_rotation, rpy_to_matrix
from exdof.geometry.analytic import render_dualfisheye
from exdof.geometry.equirect import dualfisheye_to_equirect, equirect_to_dualfisheye
from exdof.geometry.theta import ThetaLayout, crop_dual_fisheye

THETA_SC = (math.radians(0.67), math.radians(1.11), math.radians(178.76))


@pytest.mark.parametrize(
    "cam",
    [DualFisheye(2, fov=math.radians(90)), DualFisheye(7), DualFisheye(33, fov=math.radians(210), T_l=THETA_SC)],
    ids=["2px-90deg", "7px", "33px-theta-sc"],
)
@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
def test_values_outside_the_circles_never_leak(cam, mode):
    """Constant inside the circles, NaN outside: every valid output is the constant (to rounding)."""
    H = cam.size
    img = torch.full((1, 3, H, 2 * H), float("nan"))
    img[..., cam.circle_mask()] = 0.25
    R = random_rotation(8, generator=torch.Generator().manual_seed(0))
    w = cam.rotation_warp(R)
    out = cam.warp(img.expand(8, -1, -1, -1), w, mode=mode)
    assert torch.isfinite(out).all()
    inside = out.permute(1, 0, 2, 3)[:, w.valid]
    torch.testing.assert_close(inside, torch.full_like(inside, 0.25), atol=1e-6, rtol=0)
    assert (out.permute(1, 0, 2, 3)[:, ~w.valid] == 0).all()


def test_autograd_path_matches_the_fast_path():
    cam = DualFisheye(40, fov=math.radians(120), T_l=THETA_SC)
    img = render_dualfisheye(cam, torch.eye(3, dtype=torch.float64)).float()
    R = random_rotation(3, generator=torch.Generator().manual_seed(1))
    fast, mask = cam.rotate(img.expand(3, -1, -1, -1), R, return_mask=True)
    R_grad = R.clone().requires_grad_(True)
    slow, mask_slow = cam.rotate(img.expand(3, -1, -1, -1), R_grad, return_mask=True)
    assert torch.equal(mask, mask_slow)
    assert (~mask & cam.circle_mask()).any()  # fov 120: some pixels have no source
    torch.testing.assert_close(slow.detach(), fast, atol=1e-5, rtol=0)


def test_two_calls_before_backward_and_no_grad_calls_between():
    cam = DualFisheye(24)
    img = render_dualfisheye(cam, torch.eye(3, dtype=torch.float64)).float()
    a = torch.tensor([0.1, 0.2, 0.3], requires_grad=True)
    (cam.rotate(img, rpy_to_matrix(a)).sum()).backward()
    reference = a.grad.clone()
    a.grad = None
    first = cam.rotate(img, rpy_to_matrix(a)).sum()
    second = cam.rotate(img, rpy_to_matrix(a * 2)).sum()  # overwrote any shared scratch memory
    with torch.no_grad():
        cam.rotate(img, random_rotation(1))
        cam.warp(img, cam.rotation_warp(random_rotation(1)))
    first.backward()
    torch.testing.assert_close(a.grad, reference)
    del second


def test_inference_mode_does_not_break_later_calls():
    cam = DualFisheye(16)
    img = torch.rand(2, 3, 16, 32)
    R = random_rotation(2, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a = cam.rotate(img, R)
    b = cam.rotate(img, R)
    c = cam.rotate(img.requires_grad_(True), R)
    c.sum().backward()
    torch.testing.assert_close(a, b)
    assert torch.isfinite(img.grad).all()


def test_mixed_precision_inputs():
    cam = DualFisheye(16, T_l=rpy_to_matrix(torch.tensor(THETA_SC)))  # a float32 T_l matrix
    R32 = random_rotation(1, generator=torch.Generator().manual_seed(0))
    img64 = torch.rand(1, 3, 16, 32, dtype=torch.float64)
    out = cam.rotate(img64, R32)  # float64 images, float32 rotation: accepted
    assert out.dtype == torch.float64
    half = cam.rotate(img64.half(), R32)
    assert half.dtype == torch.float16 and torch.isfinite(half).all()
    torch.testing.assert_close(half.double(), out, atol=2e-3, rtol=0)
    with pytest.raises(ValueError, match="finite"):
        DualFisheye(16, T_l=(float("nan"), 0.0, 0.0))


def test_uint8_is_rounded_exactly_everywhere():
    cam = DualFisheye(32)
    img8 = (torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(3)) * 255).round().to(torch.uint8)
    R = random_rotation(2, generator=torch.Generator().manual_seed(4))
    assert torch.equal(cam.rotate(img8, R), cam.rotate(img8.float(), R).round().clamp(0, 255).to(torch.uint8))
    equi8 = dualfisheye_to_equirect(img8, cam, height=32)
    assert torch.equal(equi8, dualfisheye_to_equirect(img8.float(), cam, height=32).round().to(torch.uint8))
    back8 = equirect_to_dualfisheye(equi8, cam)
    assert torch.equal(back8, equirect_to_dualfisheye(equi8.float(), cam).round().to(torch.uint8))
    frame = (torch.rand(3, 720, 1280, generator=torch.Generator().manual_seed(5)) * 255).round().to(torch.uint8)
    assert torch.equal(crop_dual_fisheye(frame, 32), crop_dual_fisheye(frame.float(), 32).round().to(torch.uint8))


def test_nearest_labels_come_from_the_projected_source_pixel():
    cam = DualFisheye(32)
    labels = torch.arange(32 * 64, dtype=torch.float64).reshape(1, 1, 32, 64)  # every pixel its own label
    R = random_rotation(1, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    out = cam.warp(labels, cam.rotation_warp(R, dtype=torch.float64), mode="nearest")[0, 0]
    rays = cam.pixel_rays(torch.float64)[0]
    lens, px, valid = cam.project((R[0] @ rays[..., None]).squeeze(-1))
    # Where the source position is not within 1e-3 px of a pixel edge, nearest is unambiguous.
    frac = px - px.floor()
    clear = valid & cam.circle_mask() & ((frac - 0.5).abs() < 0.499).all(-1)
    expected = px[..., 1].floor() * 64 + px[..., 0].floor()
    inner = clear & ((px[..., 0] % 32 - 16).hypot(px[..., 1] - 16) < 14)  # away from the rims
    assert inner.sum() > 1000
    assert torch.equal(out[inner], expected[inner])
    del lens


@pytest.mark.parametrize("lens_index", [0, 1])
def test_theta_crop_mirror_and_back_lens_rotation(lens_index):
    """Independent pins: a dot left of a mirrored crop's centre lands right of the output centre;
    a back lens turned -90 deg (clockwise) has camera-down pointing left in the raw frame."""
    layout = ThetaLayout(rotation_deg=(0.0, -90.0), mirror=(True, False))
    frame = torch.zeros(1, 720, 1280)
    cx, cy = (int(c) for c in layout.centers[lens_index])
    frame[0, cy - 10 : cy + 11, cx - 153 : cx - 132] = 1.0  # 143 px left of the centre
    out = crop_dual_fisheye(frame, 64, layout)[0, :, lens_index * 64 : (lens_index + 1) * 64]
    row, col = divmod(int(out.argmax()), 64)
    if lens_index == 0:  # mirrored: left -> right
        assert row == pytest.approx(32, abs=2) and col > 40
    else:  # turned clockwise: raw left is camera down
        assert col == pytest.approx(32, abs=2) and row > 40


@pytest.mark.parametrize("R_rpy", [(0.0, 0.0, 0.0), (0.0, 0.0, math.pi)])
def test_gradients_finite_with_pixels_on_the_lens_axes(R_rpy):
    cam = DualFisheye(7)  # odd size: the centre pixels sit exactly on the lens axes
    img = torch.rand(1, 3, 7, 14, dtype=torch.float64)
    a = torch.tensor(R_rpy, dtype=torch.float64, requires_grad=True)
    out = cam.rotate(img, rpy_to_matrix(a))
    (out * torch.rand_like(out)).sum().backward()
    assert torch.isfinite(a.grad).all()


def test_returned_masks_are_copies():
    cam = DualFisheye(16)
    m = cam.circle_mask()
    m[:] = False
    _, mask = equirect_to_dualfisheye(torch.rand(1, 3, 16, 32), cam, return_mask=True)
    mask[:] = False
    assert cam.rotate(torch.ones(1, 3, 16, 32), torch.eye(3)).count_nonzero() > 0


def test_rpy_range_at_minus_pi():
    R = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, -0.0, -1.0]], dtype=torch.float64)
    rpy = matrix_to_rpy(R)
    assert float(rpy[0]) == pytest.approx(math.pi)
    torch.testing.assert_close(rpy_to_matrix(rpy), R)
