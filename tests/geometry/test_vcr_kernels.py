"""The compiled CPU kernels of VCR (exdof.geometry.kernels) against the torch path they replace.

The torch path (``EXDOF_VCR_KERNELS=0``, and every GPU or autograd call) is the reference: it is
itself checked against analytic renders, identities and round trips in test_dualfisheye.py. Here
every warp the kernels serve must give the same values on the same inputs, for every lens model,
both lens layouts (the default mirror T_l and a general one), odd and tiny sizes, batches of one
and many, one rotation for many images, uint8 and strided inputs, and any thread count.
"""

from __future__ import annotations

import math
import multiprocessing as mp

import numpy as np
import pytest
import torch

from exdof.geometry import DualFisheye, kernels, random_rotation, rpy_to_matrix

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed")

ATOL = 2e-4  # float32 paths that round differently: 1e-4 of a [0, 1] image is far below 1/255


def _torch_path(monkeypatch, fn):
    """``fn()`` with the kernels off (the torch reference), then on."""
    with monkeypatch.context() as m:
        m.setenv(kernels.ENV, "0")
        ref = fn()
    return ref, fn()


def _images(B: int, H: int, seed: int = 0) -> torch.Tensor:
    """Random values everywhere, outside the circles too: a warp that read outside a circle or
    across the lens seam would show."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, 3, H, 2 * H, generator=g)


def _assert_rotate_matches(monkeypatch, cam: DualFisheye, B: int, seed: int, image_seed: int = 0) -> None:
    """``cam.rotate`` of ``B`` random images by ``B`` random rotations (seeded) gives the torch
    path's images and masks."""
    img = _images(B, cam.size, seed=image_seed)
    R = random_rotation(B, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        (ref, vref), (out, v) = _torch_path(monkeypatch, lambda: cam.rotate(img, R, return_mask=True))
    assert torch.equal(v, vref)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("lens", ["equidistant", "equisolid", "stereographic", "kannala_brandt"])
@pytest.mark.parametrize("fov_deg", [160.0, 180.0, 200.0])
def test_rotate_matches_torch_path(monkeypatch, lens, fov_deg):
    cam = DualFisheye(24, fov=math.radians(fov_deg), lens=lens)
    assert kernels.LensSeries.fit(cam.lens, cam.fov) is not None  # the kernels do serve this camera
    _assert_rotate_matches(monkeypatch, cam, 5, seed=1)


def test_orthographic_180_matches_torch_path(monkeypatch):
    cam = DualFisheye(20, fov=math.pi, lens="orthographic")
    img, R = _images(3, 20), random_rotation(3, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref, out = _torch_path(monkeypatch, lambda: cam.rotate(img, R))
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("H", [2, 3, 17, 64])
@pytest.mark.parametrize("B", [1, 4])
def test_sizes_and_batches(monkeypatch, H, B):
    _assert_rotate_matches(monkeypatch, DualFisheye(H), B, seed=H, image_seed=H)


def test_general_lens_layout(monkeypatch):
    """A T_l whose back lens is not the mirror of the front one: the kernels' general lens
    choice, not the mirror shortcut."""
    T_l = torch.eye(4, dtype=torch.float64)
    T_l[:3, :3] = rpy_to_matrix(torch.tensor([0.0, 0.0, math.radians(170.0)], dtype=torch.float64))
    cam = DualFisheye(20, fov=math.radians(200.0), T_l=T_l)
    assert not cam.vcr._back_is_mirror
    _assert_rotate_matches(monkeypatch, cam, 3, seed=3)


def test_one_rotation_for_many_images_and_uint8(monkeypatch):
    cam = DualFisheye(16)
    img = (_images(4, 16) * 255).round().to(torch.uint8)
    R = random_rotation(1, generator=torch.Generator().manual_seed(4))[0]
    with torch.no_grad():
        ref, out = _torch_path(monkeypatch, lambda: cam.rotate(img, R))
    assert out.dtype == torch.uint8
    assert (out.int() - ref.int()).abs().max() <= 1  # rounding of values that differ by < 1e-4


def test_identity_and_half_turn_exact_enough():
    """The kernels keep VCR's defining properties on their own: the identity returns the image
    inside the circles, a half turn about z swaps the lenses."""
    cam = DualFisheye(32)
    img = _images(2, 32) * cam.circle_mask()
    with torch.no_grad():
        same = cam.rotate(img, torch.eye(3))
        swapped = cam.rotate(img, rpy_to_matrix(torch.tensor([0.0, 0.0, math.pi])))
    torch.testing.assert_close(same, img, atol=1e-5, rtol=0)
    torch.testing.assert_close(swapped, torch.cat([img[..., 32:], img[..., :32]], -1), atol=1e-5, rtol=0)


def test_rotation_warp_and_frames(monkeypatch):
    """rotation_warp's grid (kernel, planar) and warp_frames from strided uint8 frames."""
    cam = DualFisheye(16)
    R = random_rotation(3, generator=torch.Generator().manual_seed(5))
    frames = (torch.rand(3, 4, 16, 32, 3, generator=torch.Generator().manual_seed(6)) * 255).to(torch.uint8)
    frames = frames.permute(0, 1, 4, 2, 3)  # (B, S, C, H, 2H), strided, as the sample pipeline reads it

    def run():
        w = cam.rotation_warp(R)
        x, valid = cam.warp_frames(frames, w, scale=1 / 255)
        labels = cam.warp(frames[:, 0, :1].float(), w, mode="nearest")
        return w.grid.clone(), w.valid.clone(), x, valid, labels

    ref, out = _torch_path(monkeypatch, run)
    assert torch.equal(out[1], ref[1]) and torch.equal(out[3], ref[3])
    torch.testing.assert_close(out[0][ref[1]], ref[0][ref[1]], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[2], ref[2], atol=ATOL, rtol=0)
    assert (out[4] != ref[4]).float().mean() < 1e-3  # nearest: only exact ties may differ


def test_lookup_with_non_unit_rays(monkeypatch):
    cam = DualFisheye(16)
    g = torch.Generator().manual_seed(7)
    rays = torch.randn(2, 10, 12, 3, generator=g) * 3.0  # any non-zero length
    img = _images(2, 16)

    def run():
        w = cam.lookup(rays)
        return w.valid.clone(), cam.warp(img, w)

    (vref, ref), (v, out) = _torch_path(monkeypatch, run)
    assert torch.equal(v, vref)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=0)


def test_threads_do_not_change_results():
    cam = DualFisheye(96)
    img, R = _images(6, 96), random_rotation(6, generator=torch.Generator().manual_seed(8))
    before = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            with torch.no_grad():
                outs.append(cam.rotate(img, R))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


def test_chunks_that_start_mid_image_match_the_torch_path(monkeypatch):
    """The kernels split ``B x N`` pixels into chunks that start and end inside an image (an
    odd, small chunk size here, on 2 threads): every kernel walks its chunk item by item and
    block by block, and the result is the torch path's."""
    monkeypatch.setattr(kernels, "_MIN_GRID_CHUNK", 777)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for H in (24, 40):
            _assert_rotate_matches(monkeypatch, DualFisheye(H), 3, seed=H)
    finally:
        torch.set_num_threads(before)


def test_lens_series_fit_and_fallback(monkeypatch):
    """A camera the series cannot fit (fov 300 deg) keeps the torch path, with the same results."""
    wide = DualFisheye(12, fov=math.radians(300.0), lens="stereographic")
    far = DualFisheye(12, fov=math.radians(300.0), lens="equidistant")
    assert kernels.LensSeries.fit(far.lens, far.fov) is None
    series = kernels.LensSeries.fit(wide.lens, wide.fov)
    assert series is not None and series.error <= kernels.FIT_TOLERANCE
    img, R = _images(2, 12), random_rotation(2, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        ref, out = _torch_path(monkeypatch, lambda: far.rotate(img, R))
    assert torch.equal(out, ref)  # the same torch path both times


def test_lens_series_values():
    """q(t) = r(2 atan t) / (t r(fov / 2)) from the series, against the lens model in float64."""
    cam = DualFisheye(8, fov=math.radians(190.0), lens="equisolid")
    s = kernels.LensSeries.fit(cam.lens, cam.fov)
    t = np.linspace(1e-3, s.t_max, 101)
    q = np.polynomial.chebyshev.chebval(2 * (t / s.t_max) ** 2 - 1, s.coefficients.astype(np.float64))
    r = cam.lens.radius(torch.from_numpy(2 * np.arctan(t))).numpy()
    r_max = float(cam.lens.radius(torch.tensor(cam.fov / 2, dtype=torch.float64)))
    np.testing.assert_allclose(q, r / (t * r_max), rtol=1e-6)


_CAM = DualFisheye(16)


def _child(queue) -> None:
    torch.set_num_threads(1)  # as a DataLoader worker does (torch's OpenMP does not survive fork)
    pool_inherited = kernels._pool is not None
    with torch.no_grad():
        out = _CAM.rotate(_images(2, 16), random_rotation(2, generator=torch.Generator().manual_seed(10)))
    queue.put((pool_inherited, float(out.sum())))


def test_works_after_fork():
    """A process forked after the kernels ran on their thread pool (a DataLoader worker) runs
    them too, without the parent's pool threads (which a fork does not copy)."""
    with torch.no_grad():
        big = DualFisheye(128).rotate(_images(8, 128), random_rotation(8))  # the pool starts
        expected = _CAM.rotate(_images(2, 16), random_rotation(2, generator=torch.Generator().manual_seed(10)))
    assert big.shape[0] == 8 and (torch.get_num_threads() == 1 or kernels._pool is not None)
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    p = ctx.Process(target=_child, args=(queue,))
    p.start()
    try:
        pool_inherited, got = queue.get(timeout=60)
    finally:
        p.join(timeout=60)
        if p.is_alive():
            p.kill()
    assert p.exitcode == 0 and not pool_inherited
    assert got == pytest.approx(float(expected.sum()), abs=1e-3)


def test_autograd_keeps_the_torch_path():
    """With gradients wanted, rotate runs the torch path (float64 gradcheck lives in
    test_dualfisheye.py); the kernels are for no-grad float32 calls."""
    cam = DualFisheye(8)
    img = _images(1, 8).requires_grad_()
    out = cam.rotate(img, torch.eye(3))
    out.sum().backward()
    assert img.grad is not None and torch.isfinite(img.grad).all()


def test_lookup_gradients_to_the_rays_match_the_torch_path(monkeypatch):
    """Lookups whose rays need gradients (the depth VUNet's reprojection, training through it)
    run the kernels' forward and analytic backward; gradients equal autograd through the torch
    path's formula (atan2 and the lens model), and finite differences of the grid."""
    cam = DualFisheye(16, fov=math.radians(190.0), lens="equisolid")
    g = torch.Generator().manual_seed(11)
    img = _images(2, 16)
    rays0 = torch.randn(2, 9, 14, 3, generator=g) * 2.0
    weights = torch.rand(2, 3, 9, 14, generator=g)

    def run():
        rays = rays0.clone().requires_grad_()
        out = cam.warp(img, cam.lookup(rays))
        (out * weights).sum().backward()
        return out.detach(), rays.grad

    (ref, ref_g), (out, grad) = _torch_path(monkeypatch, run)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=0)
    torch.testing.assert_close(grad, ref_g, atol=1e-4, rtol=1e-3)
    # The grid's own derivative by central differences (float64 rays, rounded to float32 in).
    rays = rays0[:1, :2, :3].clone().requires_grad_()
    w = cam.lookup(rays)
    coeff = torch.randn(w.grid.shape, generator=g)
    (grad,) = torch.autograd.grad((w.grid * coeff).sum(), rays)
    eps = 1e-2
    for idx in [(0, 0, 0, 0), (0, 1, 2, 1), (0, 1, 1, 2)]:
        plus, minus = rays0[:1, :2, :3].clone(), rays0[:1, :2, :3].clone()
        plus[idx] += eps
        minus[idx] -= eps
        with torch.no_grad():
            fd = ((cam.lookup(plus).grid - cam.lookup(minus).grid) * coeff).sum() / (2 * eps)
        assert float(grad[idx]) == pytest.approx(float(fd), rel=2e-2, abs=2e-3)


@pytest.mark.parametrize("name", ["_grid_kernel", "_grid_grad_kernel", "_buffer_kernel", "_rotate_kernel"])
def test_pixel_loops_vectorise_on_this_cpu(name):
    """The kernels' speed rests on LLVM vectorising their pixel loops, which its cost model can
    refuse silently (a load it cannot prove independent of the outputs did, on AVX2: 4.8x
    slower). Compiled afresh (the cached code cannot be inspected), the LLVM IR must hold a
    vectorised loop body."""
    import numba

    f32 = np.float32
    B, N, H, pad = 2, 64, 8, 2
    a32 = lambda *shape: np.zeros(shape, f32)  # noqa: E731
    cheb = np.zeros(kernels.DEGREE + 1, f32)
    M = np.tile(np.eye(3, dtype=f32), (B, 1, 1))
    args = {
        "_grid_kernel": (
            a32(B, 2, N), np.zeros((B, N), np.uint8), np.zeros((B, N), np.uint8), f32(0.0), M, a32(B, 3, N),
            True, a32(B, N), cheb, f32(1.0), f32(1.0), np.eye(3, dtype=f32), True, 0, B * N,
        ),
        "_grid_grad_kernel": (
            a32(B, 3, N), a32(B, 2, N), np.zeros((B, N), np.uint8), M, a32(B, 3, N), cheb, cheb,
            f32(1.0), f32(1.0), 0, B * N,
        ),
        "_rotate_kernel": (
            a32(B, 3, 2 * H * H), np.zeros((B, 2 * H * H), np.uint8), a32(B, 2, 2 * H * H),
            np.zeros((B, 2 * H * H), np.uint8), M, a32(1, 3, 2 * H * H), a32(1, 2 * H * H), cheb, f32(1.0),
            np.eye(3, dtype=f32), True, a32(B, 3, 2 * H * H), np.zeros((H + 2 * pad, 2 * (H + 2 * pad)), np.int32),
            pad, 0, B * 2 * H * H,
        ),
        "_buffer_kernel": (
            a32(B, 3, H, 2 * H), a32(B, 3, H + 2 * pad, 2 * (H + 2 * pad)), f32(1.0),
            np.zeros(1, np.int64), np.zeros(1, np.int64), pad, 0, B * 3,
        ),
    }[name]  # fmt: skip
    f = numba.njit(nogil=True, boundscheck=False, error_model="numpy", fastmath={"contract"})(getattr(kernels, name))
    f(*args)
    ir = f.inspect_llvm(f.signatures[0])
    assert "vector.body" in ir
    import llvmlite.binding as llvm

    # Its own loops (the module also holds the linked _grid_kernel's) gather their texels where
    # the CPU has AVX-512; LLVM's cost model keeps scalar loads elsewhere (Zen 3's AVX2 gathers
    # are slow), and the loop body is still vectorised.
    if name == "_rotate_kernel" and llvm.get_host_cpu_features().get("avx512f", False):
        assert "masked.gather" in ir
