"""Make tests/data/fixtures/lerobot_foreign: a small LeRobot v3.0 dataset written by lerobot's own
API (run with a Python that has lerobot[dataset] 0.7.1, e.g. the slow test's environment):
a wheeled robot with a dual-fisheye camera under its own key, 3 episodes of 7, 5 and 9 frames in
three data and three video files (AV1, lerobot's default codec), odometry (x, y, yaw) and
commands (v, omega), two tasks; and ``source.npz`` with the frames and odometry it was given.

    /path/to/lerobot-python scripts/make_lerobot_fixture.py tests/data/fixtures/lerobot_foreign
"""

import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

H = 32


def frame(k: int) -> np.ndarray:
    """A view (H, 2H, 3) uint8 unlike its neighbours: stripes whose phase and colour change with k,
    black outside the image circles."""
    y, x = np.mgrid[0:H, 0 : 2 * H].astype(np.float64)
    u, v = (x % H + 0.5) / H * 2 - 1, (y + 0.5) / H * 2 - 1
    a = 0.9 * k  # no two frames alike
    img = np.stack(
        [
            0.5 + 0.4 * np.sin(x / 6 + a),
            0.5 + 0.4 * np.sin(y / 6 - 2 * a),
            0.5 + 0.4 * np.cos((x + y) / 9 + 3 * a),
        ],
        -1,
    )
    img = img * ((u * u + v * v) <= 1.0)[..., None]
    return (img.clip(0, 1) * 255).round().astype(np.uint8)


def main(root: Path) -> None:
    shutil.rmtree(root, ignore_errors=True)
    features = {
        "observation.images.front": {
            "dtype": "video",
            "shape": (H, 2 * H, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.odom": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "yaw"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["v", "w"]},
    }
    ds = LeRobotDataset.create(
        "exdof/foreign",
        fps=3,
        features=features,
        root=root,
        robot_type="wheeled",
        use_videos=True,
        video_files_size_in_mb=0.001,
        data_files_size_in_mb=0.001,
    )
    frames, odom = [], []
    k = 0
    for ep, n in enumerate((7, 5, 9)):
        x = y = th = 0.0
        for _ in range(n):
            v, w = 0.3, 0.2 * (ep + 1)
            img = frame(k)
            ds.add_frame(
                {
                    "observation.images.front": img,
                    "observation.odom": np.array([x, y, th], np.float32),
                    "action": np.array([v, w], np.float32),
                    "task": f"task {ep % 2}",
                }
            )
            frames.append(img)
            odom.append(np.array([x, y, th], np.float32))
            dt = 1 / 3  # an exact arc (v, w constant over the period)
            x, y = x + v / w * (np.sin(th + w * dt) - np.sin(th)), y - v / w * (np.cos(th + w * dt) - np.cos(th))
            th = th + w * dt
            k += 1
        ds.save_episode()
    ds.finalize()
    np.savez_compressed(root / "source.npz", frames=np.stack(frames), odom=np.stack(odom))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
