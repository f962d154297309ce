"""The cubemap-to-dual-fisheye lookup against an analytic scene (no MuJoCo needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from exdof import DualFisheye
from exdof.geometry.analytic import render_dualfisheye, sphere_field
from exdof.sim.camera import CubemapLookup


def _analytic_strip(lk: CubemapLookup) -> np.ndarray:
    """The face strip of the smooth sphere field, each face pixel coloured by its own ray."""
    S = lk.face_size
    t = ((torch.arange(S, dtype=torch.float64) + 0.5) / S * 2 - 1) * lk.tan_half
    b, a = torch.meshgrid(t, t, indexing="ij")  # rows (down), columns (right)
    faces = []
    for axes in lk.face_axes:  # rows: right, down, forward in the body frame
        rays = a[..., None] * axes[0] + b[..., None] * axes[1] + axes[2]
        faces.append(sphere_field(rays))
    return torch.cat(faces, dim=1).numpy()  # (S, 6 S, 3)


@pytest.mark.parametrize(
    "cam", [DualFisheye(64), DualFisheye(96, fov=math.radians(210)), DualFisheye(48, lens="equisolid")]
)
def test_cubemap_lookup_reproduces_the_analytic_fisheye(cam):
    lk = CubemapLookup(cam)
    out = lk.sample(_analytic_strip(lk))
    truth = render_dualfisheye(cam, torch.eye(3, dtype=torch.float64))[0]
    circle = cam.circle_mask()
    err = (out.double() - truth)[:, circle]
    psnr = float(10 * torch.log10(1.0 / (err**2).mean()))
    assert psnr > 45.0, psnr
    assert (out[:, ~circle] == 0).all()


def test_faces_are_seen_in_the_right_directions():
    """Paint face i with value i: the front lens centre sees +x, the back centre -x, the top
    of the front image +z (face 4), the left of the front image +y (face 2)."""
    cam = DualFisheye(64)
    lk = CubemapLookup(cam)
    S = lk.face_size
    strip = np.concatenate([np.full((S, S, 1), float(i)) for i in range(6)], axis=1)
    out = lk.sample(strip, mode="nearest")[0]
    assert out[32, 32] == 0 and out[32, 64 + 32] == 1
    assert out[3, 32] == 4 and out[60, 32] == 5
    assert out[32, 3] == 2 and out[32, 60] == 3
    with pytest.raises(ValueError):
        lk.sample(np.zeros((S, S, 3)))
