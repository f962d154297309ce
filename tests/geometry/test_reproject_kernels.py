"""VCR.reproject (the depth VUNet's render in one compiled pass) against its definition.

The definition, in float64 with the kernels off: every pixel ray ``d`` of the moved camera
looks up the inverse depth at ``R d`` and samples the image along ``R d + rho(R d) t``, both
through :meth:`VCR.lookup` and :meth:`VCR.warp` (themselves checked against analytic renders in
test_dualfisheye.py). The kernels run in float32, so they are held to the error that the torch
form has in float32 against the same float64 reference, for the images and for the gradients to
the inverse depth, the rotations and the positions.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch

from exdof.errors import ShapeError
from exdof.geometry import DualFisheye, action_to_pose, kernels

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed")


def _definition(cam: DualFisheye, images, rho, R, t):
    """The torch form: ``(B or 1, C, H, 2H)``, ``(B or 1, 1, H, 2H)``, ``(B, N, 3, 3)``,
    ``(B, N, 3)`` -> ``(B, N, C, H, 2H)``."""
    B = R.shape[0]
    N = R.shape[1]
    rays, circle = cam.pixel_rays(R.dtype)
    Rd = torch.einsum("bnij,hwj->bnhwi", R, rays)  # (B, N, H, 2H, 3)
    out = []
    for b in range(B):
        img, r = images[b if images.shape[0] > 1 else 0], rho[b if rho.shape[0] > 1 else 0]
        rd = Rd[b]  # (N, H, 2H, 3)
        rho_s = cam.warp(r[None].expand(N, -1, -1, -1), cam.lookup(rd))  # (N, 1, H, 2H)
        src = rd + rho_s.permute(0, 2, 3, 1) * t[b][:, None, None, :]
        out.append(cam.warp(img[None].expand(N, -1, -1, -1), cam.lookup(src)))
    return torch.stack(out) * circle.to(R.dtype)


def _scene(cam: DualFisheye, B: int, N: int, S: int, seed: int = 0):
    """Smooth images and inverse depths (low-frequency functions of the pixel ray, so that
    float32 rounding moves a bilinear tap across a pixel boundary only rarely) and random
    poses (rotations up to ~0.5 rad, translations up to ~0.3 m), in float64."""
    g = torch.Generator().manual_seed(seed)
    rays, circle = cam.pixel_rays(torch.float64)
    x, y, z = rays.unbind(-1)
    k = torch.rand(S, 3, 1, 1, generator=g, dtype=torch.float64) * 2 + 1
    images = torch.stack([0.5 + 0.4 * torch.sin(k[:, 0] * x + 1.3 * y), 0.5 + 0.4 * torch.cos(k[:, 1] * y - z),
                          0.5 + 0.3 * torch.sin(k[:, 2] * z + x)], 1) * circle  # fmt: skip
    rho = (0.6 + 0.3 * torch.sin(2 * x + k[:, :1, 0] * y))[:, None]
    actions = torch.randn(B, N, 6, generator=g, dtype=torch.float64) * torch.tensor([0.15] * 3 + [0.25] * 3)
    T = action_to_pose(actions)
    return images, rho, T[..., :3, :3].contiguous(), T[..., :3, 3].contiguous()


def _run(monkeypatch, cam, images, rho, R, t, weights, dtype, kernels_on: bool):
    """Images and gradients (to rho, R, t) of ``sum(out * weights)``, in ``dtype``."""
    with monkeypatch.context() as m:
        m.setenv(kernels.ENV, "1" if kernels_on else "0")
        r, Rr, tt = (x.to(dtype).clone().requires_grad_() for x in (rho, R, t))
        out = cam.vcr.reproject(images.to(dtype), r, Rr, tt) if kernels_on else None
        if kernels_on:
            assert out is not None, "the kernels must serve float32 CPU tensors"
        else:
            out = _definition(cam, images.to(dtype), r, Rr, tt)
        (out * weights.to(dtype)).sum().backward()
    return [x.detach().double() for x in (out, r.grad, Rr.grad, tt.grad)]


@pytest.mark.parametrize(("B", "N", "S", "H"), [(3, 4, 3, 32), (5, 3, 1, 16), (1, 1, 1, 24)])
def test_reproject_matches_its_definition_values_and_gradients(monkeypatch, B, N, S, H):
    """Values and gradients within the torch form's own float32 error (plus a little), for a
    batch of sources, one source for many cameras (a controller's CEM) and one camera."""
    cam = DualFisheye(H)
    images, rho, R, t = _scene(cam, B, N, S)
    weights = torch.randn(B, N, 3, H, 2 * H, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ref = _run(monkeypatch, cam, images, rho, R, t, weights, torch.float64, False)
    torch32 = _run(monkeypatch, cam, images, rho, R, t, weights, torch.float32, False)
    fused = _run(monkeypatch, cam, images, rho, R, t, weights, torch.float32, True)
    for name, want, a, b in zip(("images", "rho", "R", "t"), ref, torch32, fused, strict=True):
        scale = float(want.abs().max())
        err_torch, err_fused = float((a - want).abs().max()), float((b - want).abs().max())
        assert err_fused <= 2.0 * err_torch + 1e-5 * scale, (name, err_fused, err_torch, scale)


def test_wants_only_what_needs_gradients(monkeypatch):
    """Gradients to rho alone (training the VUNet) and to the pose alone (a policy through a
    frozen VUNet) are those of the full backward."""
    cam = DualFisheye(16)
    images, rho, R, t = (x.float() for x in _scene(cam, 2, 3, 2))
    w = torch.rand(2, 3, 3, 16, 32)
    r1, R1, t1 = (x.clone().requires_grad_() for x in (rho, R, t))
    (cam.vcr.reproject(images, r1, R1, t1) * w).sum().backward()
    r2 = rho.clone().requires_grad_()
    (cam.vcr.reproject(images, r2, R, t) * w).sum().backward()
    R3, t3 = R.clone().requires_grad_(), t.clone().requires_grad_()
    (cam.vcr.reproject(images, rho, R3, t3) * w).sum().backward()
    torch.testing.assert_close(r2.grad, r1.grad)
    torch.testing.assert_close(R3.grad, R1.grad)
    torch.testing.assert_close(t3.grad, t1.grad)
    with torch.no_grad():
        torch.testing.assert_close(cam.vcr.reproject(images, rho, R, t), cam.vcr.reproject(images, r1, R1, t1).detach())


def test_threads_do_not_change_results():
    cam = DualFisheye(16)
    images, rho, R, t = (x.float() for x in _scene(cam, 4, 2, 4))
    old = torch.get_num_threads()
    outs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            r = rho.clone().requires_grad_()
            out = cam.vcr.reproject(images, r, R, t)
            out.sum().backward()
            outs.append((out.detach(), r.grad))
    finally:
        torch.set_num_threads(old)
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])


def test_declines_what_it_does_not_serve_and_checks_shapes(monkeypatch):
    """``None`` (the caller's torch form runs) for float64, images that need gradients, the
    kernels off and another lens layout; clear errors for wrong shapes."""
    cam = DualFisheye(16)
    images, rho, R, t = (x.float() for x in _scene(cam, 2, 3, 2))
    assert cam.vcr.reproject(images.double(), rho.double(), R.double(), t.double()) is None
    assert cam.vcr.reproject(images.clone().requires_grad_(), rho, R, t) is None
    general = DualFisheye(16, T_l=(0.0117, 0.0194, 3.12))  # the THETA's measured lens layout
    assert general.vcr.reproject(images, rho, R, t) is None
    with monkeypatch.context() as m:
        m.setenv(kernels.ENV, "0")
        assert cam.vcr.reproject(images, rho, R, t) is None
    with pytest.raises(ShapeError, match="batch B or 1"):
        cam.vcr.reproject(images[:1].expand(3, -1, -1, -1), rho, R, t)
    with pytest.raises(ShapeError, match=r"rho \(B, 1, 16, 32\)"):
        cam.vcr.reproject(images, rho[..., :16], R, t)


def test_projection_loop_vectorises_on_this_cpu():
    """The reprojection's speed rests on its projection loop vectorising (as the grid kernel's,
    test_vcr_kernels.py): compiled afresh, its LLVM IR must hold a vectorised loop body."""
    f32 = np.float32
    n = 64
    a = lambda *shape: np.zeros(shape, f32)  # noqa: E731
    f = numba.njit(nogil=True, boundscheck=False, error_model="numpy", fastmath={"contract"})(kernels._project_block)
    f(a(n), a(n), np.zeros(n, np.uint8), a(n), a(n), a(n), n, a(kernels.DEGREE + 1), f32(1), f32(1), f32(1))
    assert "vector.body" in f.inspect_llvm(f.signatures[0])
