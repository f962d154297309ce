"""``exdof sim collect``: episodes in the dataset format, consistent with the simulator, resumable."""

from __future__ import annotations

import numpy as np
import pytest

from exdof.cli.main import main
from exdof.data import Dataset, check_dataset
from exdof.sim import make_world
from exdof.sim.wheeled import explore


def test_collect_wheeled_and_resume(tmp_path, capsys):
    out = tmp_path / "gs"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/0", "wheeled/1"]
    assert main([*args, "--frames", "6", "--size", "16", "--out", str(out)]) == 0
    ds = Dataset(out)
    assert len(ds) == 2 and ds.meta["robot"] == "wheeled" and ds.meta["T_c"][2][3] == 0.9
    ep = ds.episode(0)
    assert ep["images"].shape == (6, 16, 32, 3) and ep["mask"][...].any()
    # The recorded base poses are the explorer's (same world, same seed).
    np.testing.assert_array_equal(ep["base_pose"][...], explore(make_world("wheeled/0").layout, 6, seed=0).base)
    assert check_dataset(out) == ([], [])
    capsys.readouterr()
    assert main([*args, "--frames", "6", "--size", "16", "--out", str(out)]) == 0
    assert "wheeled/0: skipped" in capsys.readouterr().out


def test_collect_arm(tmp_path):
    out = tmp_path / "arm"
    assert (
        main(
            [
                "sim",
                "collect",
                "--robot",
                "arm",
                "--worlds",
                "arm/0",
                "--frames",
                "5",
                "--size",
                "16",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    ep = Dataset(out).episode(0)
    assert ep["joints"].shape == (5, 6) and ep["camera_pose"].shape == (5, 4, 4)
    assert ep["mask"][...].sum() < ep["mask"].size  # only the end-effector's pixels


def test_collect_at_another_rate(tmp_path):
    from exdof.sim.wheeled import ExplorerConfig

    out = tmp_path / "gs9"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/0", "--frames", "8", "--size", "16"]
    assert main([*args, "--rate", "9", "--out", str(out)]) == 0
    ds = Dataset(out)
    assert ds.meta["rate_hz"] == 9.0
    ep = ds.episode(0)
    np.testing.assert_allclose(np.diff(ep["t"][...]), 1 / 9)
    want = explore(make_world("wheeled/0").layout, 8, seed=0, config=ExplorerConfig(rate_hz=9.0)).base
    np.testing.assert_array_equal(ep["base_pose"][...], want)


def test_collect_wheeled_with_a_lower_pitched_camera(tmp_path):
    """Another camera mount: the dataset records it as T_c, the camera poses are the base poses
    times it, and the mast is cut below the camera (the robot covers no more of the view than
    with the default mount)."""
    import torch

    from exdof.geometry import DualFisheye, planar_to_pose
    from exdof.sim.wheeled import camera_mount

    out = tmp_path / "low"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/3", "--frames", "4", "--size", "32"]
    assert main([*args, "--camera-height", "0.6", "--camera-pitch", "0.4", "--out", str(out)]) == 0
    assert main([*args, "--out", str(tmp_path / "default")]) == 0
    ds = Dataset(out)
    T_c = camera_mount(0.6, 0.4)
    np.testing.assert_allclose(ds.meta["T_c"], T_c)
    ep = ds.episode(0)
    base = planar_to_pose(torch.as_tensor(ep["base_pose"][...])).numpy()
    np.testing.assert_allclose(ep["camera_pose"][...], base @ T_c, atol=1e-9)
    assert np.allclose(ep["camera_pose"][:, 2, 3], 0.6)
    assert np.allclose(ep["camera_pose"][:, 2, 0], -np.sin(0.4))  # the front lens looks down
    # The mast ends below the camera: the robot shows only below it (the plates, nearer than at
    # 0.9 m, cover more of the lower view), never in the upper half of the view sphere.
    low = ep["mask"][...]
    assert 0 < low.mean() < 0.25
    rays, _ = DualFisheye(32).pixel_rays(dtype=torch.float64)
    up = rays.reshape(-1, 3).numpy() @ T_c[:3, :3].T  # pixel rays in the base frame
    assert (up[low.reshape(-1), 2] < 0.05).all()
    assert check_dataset(out) == ([], [])
    # The arm's camera has no such mount.
    args = ["sim", "collect", "--robot", "arm", "--worlds", "arm/0", "--frames", "2", "--camera-height", "0.6"]
    with pytest.raises(SystemExit, match="wheeled robot"):
        main([*args, "--out", str(tmp_path / "arm")])


_STOPPED_COLLECT = """
import signal, sys
def stop(signum, frame):
    raise SystemExit(143)
signal.signal(signal.SIGTERM, stop)  # as `exdof reproduce` turns a SIGTERM into an exit
from exdof.sim.collect import collect
collect("wheeled", [f"wheeled/{i}" for i in range(6)], 3000, sys.argv[1], size=16, workers=2)
"""


def test_a_stopped_parallel_collection_ends_its_workers_at_once(tmp_path):
    """Leaving :func:`collect` early (here a SIGTERM raised as SystemExit while both workers write
    their first worlds) ends the workers at once: the process is gone within seconds, its workers
    with it, nothing of the queued worlds is collected, and no episode is left half-committed."""
    import os
    import subprocess
    import sys
    import time

    out = tmp_path / "gs"
    proc = subprocess.Popen([sys.executable, "-c", _STOPPED_COLLECT, str(out)], stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while len(list((out / "episodes").glob(".*.partial"))) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    workers = [
        int(p) for p in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    ]
    assert proc.poll() is None and len(workers) >= 2, "the workers did not start writing: the test proves nothing"
    t0 = time.time()
    proc.send_signal(15)
    assert proc.wait(timeout=60) == 143
    assert time.time() - t0 < 10, "the stop waited for the workers' worlds"
    time.sleep(0.5)
    alive = [
        pid
        for pid in workers
        if os.path.exists(f"/proc/{pid}") and "Z" not in open(f"/proc/{pid}/stat").read().split()[2]
    ]
    assert alive == [], f"workers {alive} outlived the stop"
    assert not list((out / "episodes").glob("*.zarr"))  # 3,000 frames a world: none was finished
