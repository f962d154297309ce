"""Equirectangular conversion and raw Theta-frame cropping against analytic references."""

from __future__ import annotations

import math

import pytest
import torch

from exdof import DualFisheye, ShapeError, random_rotation
from exdof.geometry.analytic import render_dualfisheye, sphere_field
from exdof.geometry.equirect import dualfisheye_to_equirect, equirect_rays, equirect_to_dualfisheye
from exdof.geometry.theta import THETA_S_1280x720, ThetaLayout, crop_dual_fisheye


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(10 * torch.log10(1.0 / ((a - b) ** 2).mean()))


def test_equirect_layout():
    rays = equirect_rays(64, dtype=torch.float64)
    centre = rays[31:33, 63:65].mean((0, 1))
    torch.testing.assert_close(
        centre / centre.norm(), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-3, rtol=0
    )
    assert rays[0, 64, 2] > 0.99  # top row looks up
    assert rays[32, 96, 1] < -0.99  # right of the centre looks right (-y)
    assert rays[32, 32, 1] > 0.99  # left of the centre looks left (+y)


@pytest.mark.parametrize("fov_deg", [180.0, 210.0])
def test_equirect_to_dualfisheye_matches_analytic_render(fov_deg):
    cam = DualFisheye(128, fov=math.radians(fov_deg))
    R = random_rotation(2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    # The equirectangular image of the field as seen by a camera at R (its rays rotated by R).
    rays = equirect_rays(512, dtype=torch.float64)
    equi = sphere_field(torch.einsum("bij,hwj->bhwi", R, rays)).permute(0, 3, 1, 2)
    out, mask = equirect_to_dualfisheye(equi.float(), cam, return_mask=True)
    truth = render_dualfisheye(cam, R)
    circle = cam.circle_mask()
    assert torch.equal(mask[0], circle)
    assert _psnr(out.double()[..., circle], truth[..., circle]) > 45.0
    # With an orientation: the same as rendering at that orientation.
    R2 = random_rotation(generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    out2 = equirect_to_dualfisheye(equi[:1], cam, R_equi_from_body=R2)
    assert _psnr(out2[..., circle], render_dualfisheye(cam, R[:1] @ R2)[..., circle]) > 45.0


def test_dualfisheye_to_equirect_matches_analytic_render():
    cam = DualFisheye(256)
    R = random_rotation(1, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    dual = render_dualfisheye(cam, R)
    equi = dualfisheye_to_equirect(dual.float(), cam, height=128)
    truth = sphere_field(torch.einsum("bij,hwj->bhwi", R, equirect_rays(128, dtype=torch.float64))).permute(0, 3, 1, 2)
    assert equi.shape == (1, 3, 128, 256)
    assert _psnr(equi.double(), truth) > 40.0


def test_equirect_round_trip_uint8_and_errors():
    cam = DualFisheye(64)
    dual = (render_dualfisheye(cam, torch.eye(3, dtype=torch.float64)) * 255).round().to(torch.uint8)
    equi = dualfisheye_to_equirect(dual, cam, height=128)
    assert equi.dtype == torch.uint8
    back = equirect_to_dualfisheye(equi, cam)
    circle = cam.circle_mask()
    assert (back.float() - dual.float())[..., circle].abs().mean() < 2.0
    with pytest.raises(ShapeError):
        equirect_to_dualfisheye(torch.zeros(3, 64, 128), cam)


def _raw_frame(layout: ThetaLayout, channels: int = 3) -> torch.Tensor:
    """A smooth raw frame: channel c is a known function of the raw pixel position."""
    w, h = layout.frame_size
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    return torch.stack([0.5 + 0.5 * torch.sin(x / 97.0 + c) * torch.cos(y / 53.0 - c) for c in range(channels)])


@pytest.mark.parametrize(
    "layout",
    [
        THETA_S_1280x720,
        ThetaLayout(rotation_deg=(90.0, -90.0), mirror=(False, True)),
        THETA_S_1280x720.scaled(1920, 1080),
    ],
    ids=["theta_s", "rotated_mirrored", "scaled_1080p"],
)
def test_theta_crop_samples_the_circles_where_the_layout_says(layout):
    frame = _raw_frame(layout)
    size = 64
    out = crop_dual_fisheye(frame, size, layout)
    assert out.shape == (3, size, 2 * size)
    # Reference: output pixel (u, v) of lens L comes from raw c_L + radius * rot(mirror(u), v).
    t = (torch.arange(size, dtype=torch.float64) + 0.5) * 2 / size - 1
    v, u = torch.meshgrid(t, t, indexing="ij")
    inside = u * u + v * v <= 1
    for lens in (0, 1):
        a = math.radians(layout.rotation_deg[lens])
        uu = -u if layout.mirror[lens] else u
        px = layout.centers[lens][0] + layout.radius * (math.cos(a) * uu + math.sin(a) * v)
        py = layout.centers[lens][1] + layout.radius * (-math.sin(a) * uu + math.cos(a) * v)
        ref = torch.stack([0.5 + 0.5 * torch.sin(px / 97.0 + c) * torch.cos(py / 53.0 - c) for c in range(3)])
        got = out[:, :, lens * size : (lens + 1) * size]
        torch.testing.assert_close(got[:, inside], ref[:, inside], atol=2e-3, rtol=0)
        assert (got[:, ~inside] == 0).all()


def test_theta_crop_rotation_direction():
    """A lens image stored turned 90 deg counter-clockwise has the camera's "down" pointing right in
    the raw frame: a dot right of the front centre must land below the centre of the crop."""
    layout = ThetaLayout(rotation_deg=(90.0, 0.0))
    frame = torch.zeros(1, 720, 1280)
    frame[0, 311:332, 443:464] = 1.0  # 143 px right of (310, 321)
    out = crop_dual_fisheye(frame, 64, layout)[0, :, :64]
    row, col = divmod(int(out.argmax()), 64)
    assert col == pytest.approx(32, abs=2) and row > 40


def test_theta_errors():
    with pytest.raises(ShapeError, match="scaled"):
        crop_dual_fisheye(torch.zeros(3, 1080, 1920), 64)
    with pytest.raises(ValueError, match="outside"):
        ThetaLayout(centers=((2000.0, 10.0), (10.0, 10.0)))
    with pytest.raises(ValueError, match="aspect"):
        THETA_S_1280x720.scaled(1000, 1000)
    u8 = crop_dual_fisheye((_raw_frame(THETA_S_1280x720) * 255).round().to(torch.uint8), 32)
    assert u8.dtype == torch.uint8
