"""Procedural worlds rendered headless with MuJoCo (EGL): determinism, structure, VCR agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import exdof
from exdof import DualFisheye, random_rotation, rpy_to_matrix
from exdof.sim import make_world
from exdof.sim.worlds import build_layout, parse_world_name


@pytest.fixture(scope="module")
def arm0():
    return make_world("arm/0")


def _pose(world, R=None) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = world.default_camera_position
    if R is not None:
        T[:3, :3] = R
    return T


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64))[mask] / 255.0
    return float(10 * np.log10(1.0 / np.mean(d**2)))


def test_world_names():
    assert parse_world_name("wheeled/12") == ("wheeled", 12)
    for bad in ("arm/3", "wheeled", "office/1", "wheeled/-1", "heldout/x"):
        with pytest.raises(ValueError, match="world"):
            parse_world_name(bad)


def test_layouts_are_deterministic_and_varied():
    a, b = build_layout("wheeled/5"), build_layout("wheeled/5")
    assert a.rooms == b.rooms and a.furniture == b.furniture and a.doorways == b.doorways
    rooms = {tuple(build_layout(f"wheeled/{s}").rooms) for s in range(8)}
    assert len(rooms) == 8
    for s in range(8):
        lay = build_layout(f"wheeled/{s}")
        assert len(lay.rooms) >= 2 and len(lay.doorways) >= len(lay.rooms) - 1, lay.name
        assert lay.desk is None
    for name in ("arm/0", "arm/1", "arm/2", "heldout/0"):
        lay = build_layout(name)
        assert lay.desk is not None and lay.arm_base is not None
        top, h = lay.desk
        assert top.contains(lay.arm_base[0], lay.arm_base[1]) and lay.arm_base[2] == h
    assert build_layout("heldout/0").rooms != build_layout("arm/0").rooms


def test_render_is_deterministic_and_in_layout(arm0):
    cam = DualFisheye(32)
    a = arm0.render(_pose(arm0), cam)
    b = make_world("arm/0").render(_pose(arm0), cam)
    assert a.shape == (32, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert np.array_equal(a, arm0.render(_pose(arm0), cam))
    circle = cam.circle_mask().numpy()
    assert (a[~circle] == 0).all() and a[circle].mean() > 30  # lit, not black


def test_real_rotation_matches_virtual_rotation(arm0):
    """A camera rotated in place sees what DualFisheye.rotate makes of the unrotated view."""
    cam = DualFisheye(64)
    circle = cam.circle_mask().numpy()
    img0 = arm0.render(_pose(arm0), cam)
    x0 = torch.from_numpy(img0).permute(2, 0, 1)
    for R in random_rotation(5, generator=torch.Generator().manual_seed(0), dtype=torch.float64):
        real = arm0.render(_pose(arm0, R.numpy()), cam)
        virtual = cam.rotate(x0, R.float()).permute(1, 2, 0).numpy()
        assert _psnr(real, virtual, circle) >= 28.0


def test_images_change_clearly_for_small_motions():
    """10 cm or 5 deg changes the image more than the VCR mismatch the test above allows
    (28 dB), and in practice by 4-12 dB more than the mismatch measured (31-34 dB at 128 px)."""
    cam = DualFisheye(128)
    circle = cam.circle_mask().numpy()
    for name in ("arm/1", "wheeled/2"):
        w = make_world(name)
        T = _pose(w)
        img = w.render(T, cam)
        for axis in range(3):
            moved = T.copy()
            moved[axis, 3] += 0.1
            assert _psnr(img, w.render(moved, cam), circle) < 28.0, (name, axis)
        for k in range(3):
            rpy = torch.zeros(3, dtype=torch.float64)
            rpy[k] = math.radians(5)
            turned = T.copy()
            turned[:3, :3] = rpy_to_matrix(rpy).numpy()
            assert _psnr(img, w.render(turned, cam), circle) < 28.0, (name, k)


def test_free_space_queries(arm0):
    lay = arm0.layout
    assert not arm0.free_point(lay.rooms[0].x0 - 1.0, lay.rooms[0].y0 - 1.0)  # outside every room
    top, _ = lay.desk
    assert not arm0.free_point(*top.center)  # the desk
    xs = np.linspace(lay.rooms[0].x0, lay.rooms[0].x1, 25)
    ys = np.linspace(lay.rooms[0].y0, lay.rooms[0].y1, 25)
    assert sum(arm0.free_point(x, y) for x in xs for y in ys) > 100


def test_bad_poses(arm0):
    with pytest.raises(ValueError, match="4x4"):
        arm0.render(np.eye(3), DualFisheye(16))


@pytest.mark.slow
def test_real_rotation_matches_virtual_rotation_20_rotations_128px():
    cam = DualFisheye(128)
    circle = cam.circle_mask().numpy()
    for name in ("arm/0", "wheeled/0"):
        w = make_world(name)
        img0 = torch.from_numpy(w.render(_pose(w), cam)).permute(2, 0, 1)
        for R in random_rotation(20, generator=torch.Generator().manual_seed(1), dtype=torch.float64):
            real = w.render(_pose(w, R.numpy()), cam)
            assert _psnr(real, cam.rotate(img0, R.float()).permute(1, 2, 0).numpy(), circle) >= 28.0


def test_quality_options_compile():
    w = make_world("wheeled/1", exdof.sim.RenderOptions(shadows=True, antialias=True))
    assert w.render(_pose(w), DualFisheye(16)).shape == (16, 32, 3)
