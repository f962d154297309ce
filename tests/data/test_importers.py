"""Importers on fixtures the tests make themselves: GNM folders, raw Theta video and frames,
equirectangular images; and the restricted unpickler."""

from __future__ import annotations

import os
import pickle

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from exdof import DualFisheye, integrate_unicycle
from exdof.cli.main import main
from exdof.data import Dataset, DatasetError, check_dataset
from exdof.data.importers import import_gnm, import_theta, load_pickle
from exdof.geometry.analytic import box_room, render_dualfisheye, sphere_field
from exdof.geometry.equirect import equirect_rays


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64))[mask] / 255.0
    return float(10 * np.log10(1.0 / np.mean(d**2)))


def _dual(size: int, yaw: float = 0.0) -> np.ndarray:
    R = torch.tensor([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]], dtype=torch.float64)
    img = render_dualfisheye(DualFisheye(size), R, scene=box_room)[0]
    return (img * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()


def _gnm_folder(root, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    root.mkdir(parents=True)
    # A drivable path: integrated from smooth (v, omega) commands at 3 Hz.
    v = torch.full((n - 1,), 0.3, dtype=torch.float64)
    w = torch.linspace(-0.4, 0.6, n - 1, dtype=torch.float64)
    poses = integrate_unicycle(v, w, 1 / 3.0, torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)).numpy()
    pos, yaw = poses[:, :2], poses[:, 2]
    for k in range(n):
        iio.imwrite(root / f"{k}.jpg", _dual(64, yaw[k]), quality=95)
    with (root / "traj_data.pkl").open("wb") as f:
        pickle.dump({"position": pos, "yaw": yaw}, f)
    return pos, yaw


def test_gnm_folders(tmp_path):
    pos, yaw = _gnm_folder(tmp_path / "gs4" / "traj_0")
    _gnm_folder(tmp_path / "gs4" / "traj_1")
    out = tmp_path / "ds"
    assert main(["data", "import", "gnm", str(tmp_path / "gs4"), "--out", str(out), "--size", "32"]) == 0
    ds = Dataset(out)
    assert len(ds) == 2 and check_dataset(out) == ([], [])
    ep = ds.episode(0)
    assert ep["images"].shape == (6, 32, 64, 3)
    np.testing.assert_allclose(ep["base_pose"][...], np.concatenate([pos, yaw[:, None]], 1))
    # The derived commands carry each pose to the next.
    v, w = torch.from_numpy(ep["commands"][...].astype(np.float64)).T
    again = integrate_unicycle(v[:-1], w[:-1], 1 / 3.0, torch.from_numpy(ep["base_pose"][0])).numpy()
    np.testing.assert_allclose(again, ep["base_pose"][...], atol=1e-5)
    np.testing.assert_allclose(ep["camera_pose"][:, 2, 3], 0.9)
    # The frames are the dual-fisheye images, resized.
    ref = (
        F.interpolate(
            torch.from_numpy(_dual(64, yaw[0])).permute(2, 0, 1)[None].float(),
            size=(32, 64),
            mode="bilinear",
            antialias=True,
        )[0]
        .permute(1, 2, 0)
        .numpy()
    )
    assert _psnr(ep["images"][0], ref, DualFisheye(32).circle_mask().numpy()) > 30
    # Importing again skips what is there.
    assert import_gnm(tmp_path / "gs4", out, size=32) == []


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/exdof_pwned",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(pickle.dumps({"position": np.zeros((2, 2)), "yaw": _Evil()}))
    with pytest.raises(DatasetError, match=r"traj_data.pkl.*refused.*system"):
        load_pickle(path)
    assert not os.path.exists("/tmp/exdof_pwned")
    ok = tmp_path / "ok.pkl"
    ok.write_bytes(pickle.dumps({"a": [1, 2.5, "x", (3,)], "b": np.arange(4.0)}))
    data = load_pickle(ok)
    assert data["a"] == [1, 2.5, "x", (3,)] and np.array_equal(data["b"], np.arange(4.0))


def _theta_frame(dual: np.ndarray, centers=((310, 321), (971, 321)), radius: float = 280.0) -> np.ndarray:
    """A raw 1280x720 frame whose two circles hold the lenses of ``dual`` (crop layout inverted)."""
    H = dual.shape[0]
    frame = np.zeros((720, 1280, 3), dtype=np.float32)
    y, x = np.mgrid[0:720, 0:1280].astype(np.float64)
    src = torch.from_numpy(dual).permute(2, 0, 1)[None].float()
    for lens, (cx, cy) in enumerate(centers):
        u, v = (x - cx) / radius, (y - cy) / radius
        inside = u * u + v * v <= 1.0
        gx = ((u + 1) * 0.5 * H + lens * H) / (2 * H) * 2 - 1
        gy = v
        grid = torch.from_numpy(np.stack([gx, gy], -1)[None]).float()
        s = F.grid_sample(src, grid, align_corners=False)[0].permute(1, 2, 0).numpy()
        frame[inside] = s[inside]
    return frame.round().clip(0, 255).astype(np.uint8)


@pytest.mark.parametrize("as_video", [False, True], ids=["frames", "mp4"])
def test_theta_frames_and_video(tmp_path, as_video):
    duals = [_dual(256, yaw) for yaw in (0.0, 0.3, 0.6, 0.9)]
    frames = [_theta_frame(d) for d in duals]
    if as_video:
        src = tmp_path / "run.mp4"
        iio.imwrite(src, np.stack(frames), fps=3, codec="libx264", quality=9)
    else:
        src = tmp_path / "frames"
        src.mkdir()
        for k, f in enumerate(frames):
            iio.imwrite(src / f"{k}.png", f)
    csv = tmp_path / "cmd.csv"
    csv.write_text("timestamp,v,omega\n" + "".join(f"{10 + k / 3:.6f},0.3,{0.1 * k}\n" for k in range(4)))
    out = tmp_path / "ds"
    assert import_theta(src, out, csv, size=64) != []
    ep = Dataset(out).episode(0)
    assert ep["images"].shape == (4, 64, 128, 3)
    mask = DualFisheye(64).circle_mask().numpy()
    ref = _dual(64, 0.6)
    assert _psnr(ep["images"][2], ref, mask) > 24  # through a raw frame (and a video codec)
    np.testing.assert_allclose(ep["t"][...], np.arange(4) / 3, atol=1e-6)
    np.testing.assert_allclose(ep["commands"][:, 0], 0.3)


def test_equirect_images(tmp_path):
    src = tmp_path / "pano"
    src.mkdir()
    rays = equirect_rays(256, dtype=torch.float64)
    equi = (sphere_field(rays).numpy() * 255).round().astype(np.uint8)
    for k in range(3):
        iio.imwrite(src / f"{k}.png", equi)
    out = tmp_path / "ds"
    assert main(["data", "import", "equirect", str(src), "--out", str(out), "--size", "64"]) == 0
    ep = Dataset(out).episode(0)
    truth = (render_dualfisheye(DualFisheye(64), torch.eye(3, dtype=torch.float64))[0] * 255).permute(1, 2, 0).numpy()
    assert _psnr(ep["images"][1], truth, DualFisheye(64).circle_mask().numpy()) > 35


def test_bad_inputs_are_named(tmp_path):
    folder = tmp_path / "t0"
    _gnm_folder(folder, n=3)
    (folder / "2.jpg").unlink()
    with pytest.raises(DatasetError, match=r"t0: 2 images"):
        import_gnm(folder, tmp_path / "ds", size=16)
    csv = tmp_path / "c.csv"
    csv.write_text("0,0.1,0\n0.3,nan,0\n")
    frames = tmp_path / "f"
    frames.mkdir()
    with pytest.raises(DatasetError, match=r"c.csv: row 2 is not finite"):
        import_theta(frames, tmp_path / "ds2", csv, size=16)
    with pytest.raises(DatasetError, match="no GNM trajectory"):
        import_gnm(tmp_path / "f", tmp_path / "ds3")
