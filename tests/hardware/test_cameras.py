"""Cameras for a real arm, on videos the tests make: a raw THETA S-layout dual-fisheye MP4 and an
equirectangular MP4 give back the scene's dual-fisheye view; the image circles of a raw frame are
found to a pixel; camera files round-trip and a lens model other than the runs' is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from exdof.errors import CameraError, ConfigError, ControllerError
from exdof.geometry import DualFisheye
from exdof.geometry.equirect import dualfisheye_to_equirect
from exdof.geometry.theta import THETA_S_1280x720, ThetaLayout
from exdof.hardware.cameras import (
    THETA_FOV_DEG,
    calibrate,
    check_camera,
    find_image_circles,
    load_camera_file,
    open_camera,
    save_camera_file,
)

pytest.importorskip("cv2")
SIZE = 64


def _scene(size: int = 128) -> np.ndarray:
    """A smooth dual-fisheye view ``(size, 2 size, 3)`` uint8 of a direction-coloured sphere
    (each colour a smooth function of the ray), black outside the image circles."""
    cam = DualFisheye(size)
    rays, inside = cam.pixel_rays(torch.float64)
    rgb = 0.5 + 0.45 * torch.stack([rays[..., 0], rays[..., 1] * rays[..., 2] * 2, torch.sin(2 * rays[..., 2])], -1)
    img = (rgb.clamp(0, 1) * 255).round().to(torch.uint8) * inside[..., None]
    return img.numpy()


def _raw(view: np.ndarray, layout: ThetaLayout, rim: float = 1.0) -> np.ndarray:
    """The raw frame a camera with ``layout`` records of ``view``: each lens image resampled into
    its circle (radius ``layout.radius * rim``), black elsewhere; the inverse of the crop."""
    W, H = layout.frame_size
    Hv = view.shape[0]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    out = np.zeros((H, W, 3), np.uint8)
    for lens, (cx, cy) in enumerate(layout.centers):
        u, v = (xx - cx) / layout.radius, (yy - cy) / layout.radius
        inside = u * u + v * v <= rim * rim
        cols = np.clip(((u + 1) / 2 * Hv).astype(int), 0, Hv - 1) + lens * Hv
        rows = np.clip(((v + 1) / 2 * Hv).astype(int), 0, Hv - 1)
        src = view[rows, cols]
        out[inside] = src[inside]
    return out


def _mp4(path, frames: list[np.ndarray]) -> str:
    import imageio.v2 as imageio

    with imageio.get_writer(path, fps=10, codec="libx264", quality=10, macro_block_size=8) as w:
        for f in frames:
            w.append_data(f)
    return str(path)


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    err = ((a.astype(np.float64) - b.astype(np.float64)) ** 2)[mask].mean()
    return 10 * math.log10(255.0**2 / err)


def _reference(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``view`` area-resized to SIZE px per lens, and the inner image circles (away from the rim)."""
    x = torch.from_numpy(view).permute(2, 0, 1)[None].float()
    ref = torch.nn.functional.interpolate(x, size=(SIZE, 2 * SIZE), mode="area")[0].permute(1, 2, 0).numpy()
    t = (np.arange(SIZE) + 0.5) / SIZE * 2 - 1
    r = np.hypot(*np.meshgrid(t, t))
    inner = np.concatenate([r < 0.9, r < 0.9], axis=1)
    return ref.round().astype(np.uint8), inner


def test_a_dual_fisheye_video_gives_the_scene_view(tmp_path):
    view = _scene()
    raw = _raw(view, THETA_S_1280x720)
    cam = open_camera(f"theta-s:{_mp4(tmp_path / 'raw.mp4', [raw] * 3)}", SIZE)
    got = cam.read()
    ref, inner = _reference(view)
    assert got.shape == (SIZE, 2 * SIZE, 3) and got.dtype == np.uint8
    assert _psnr(got, ref, inner) > 35.0
    cam.read(), cam.read()
    with pytest.raises(CameraError, match="ended"):
        cam.read()
    cam.close()


def test_an_equirectangular_video_gives_the_scene_view(tmp_path):
    view = _scene()
    equi = dualfisheye_to_equirect(torch.from_numpy(view).permute(2, 0, 1)[None], DualFisheye(128), height=512)
    frame = equi[0].permute(1, 2, 0).contiguous().numpy()
    cam = open_camera(f"theta-z1:{_mp4(tmp_path / 'equi.mp4', [frame] * 2)}", SIZE)
    ref, inner = _reference(view)
    assert _psnr(cam.read(), ref, inner) > 35.0


def test_the_image_circles_are_found_to_a_pixel_and_calibrated():
    layout = ThetaLayout(frame_size=(1280, 720), centers=((322.4, 351.0), (958.6, 347.5)), radius=271.0)
    raw = _raw(_scene(), layout)
    (lx, ly, lr), (rx, ry, rr) = find_image_circles(raw)
    assert abs(lx - 322.4) < 1 and abs(ly - 351.0) < 1 and abs(lr - 271.0) < 1.5
    assert abs(rx - 958.6) < 1 and abs(ry - 347.5) < 1 and abs(rr - 271.0) < 1.5
    doc = calibrate(raw, SIZE)
    assert abs(doc["layout"].radius - 271.0 * 180 / THETA_FOV_DEG) < 1.5
    with pytest.raises(CameraError, match="circle"):
        find_image_circles(np.zeros((720, 1280, 3), np.uint8))


def test_camera_files_round_trip_and_a_wrong_lens_is_refused(tmp_path):
    doc = calibrate(_raw(_scene(), THETA_S_1280x720), SIZE)
    path = save_camera_file(doc, tmp_path / "cam.json")
    back = load_camera_file(path)
    assert back["layout"] == doc["layout"] and back["lens"] == doc["lens"]
    check_camera(DualFisheye(128), DualFisheye(64))  # another pixel count of the same lens: fine
    with pytest.raises(ControllerError, match="lens model"):
        check_camera(DualFisheye(64, fov=math.radians(200)), DualFisheye(64))
    with pytest.raises(CameraError, match="dualfisheye camera file"):
        open_camera("theta-z1:/dev/video9", SIZE, camera_file=path)


def test_bad_camera_specs_say_what_to_give():
    with pytest.raises(ConfigError, match="KIND:SOURCE"):
        open_camera("webcam:0")
    with pytest.raises(ConfigError, match="names no source"):
        open_camera("theta-s")
    with pytest.raises(CameraError, match="no video file or device"):
        open_camera("theta-s:/no/such.mp4")
    with pytest.raises(ConfigError, match="--host fake"):
        open_camera("sim")


def test_a_live_source_returns_frames_that_arrive_after_the_call(tmp_path):
    """A device is read by a thread that keeps the newest frame; each read waits for the second
    frame after it (here on a file read as if live), and the end of the stream is an error."""
    from exdof.hardware.cameras import VideoSource

    frames = [np.full((32, 64, 3), 40 * k, np.uint8) for k in range(6)]
    src = VideoSource(_mp4(tmp_path / "live.mp4", frames), live=True, timeout=5.0)
    got = src.read()
    assert got.shape == (32, 64, 3) and got.mean() > 20  # never the first frame: the second to arrive
    with pytest.raises(CameraError):
        for _ in range(10):
            src.read()
    src.close()
