"""Real vs virtual camera rotation in the simulator: the table and figure of docs/simulator.md.

    python scripts/sim_vcr_report.py   # prints a Markdown table, writes docs/figures/sim_vcr.png

For each world, a camera at the world's default position is really rotated in place by 20
random rotations (uniform on SO(3)); each real view is compared with ``DualFisheye.rotate`` of
the unrotated view (PSNR inside the image circles, 2x128x128).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from exdof import DualFisheye, random_rotation, rpy_to_matrix
from exdof.sim import make_world

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "sim_vcr.png"


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64))[mask] / 255.0
    return float(10 * np.log10(1.0 / np.mean(d**2)))


def main() -> None:
    cam = DualFisheye(128)
    mask = cam.circle_mask().numpy()
    print("| world | PSNR min | median | max (dB, 20 rotations) |")
    print("|---|---:|---:|---:|")
    for name in ("arm/0", "arm/1", "arm/2", "wheeled/0", "wheeled/1", "heldout/0"):
        w = make_world(name)
        T = np.eye(4)
        T[:3, 3] = w.default_camera_position
        x0 = torch.from_numpy(w.render(T, cam)).permute(2, 0, 1)
        values = []
        for R in random_rotation(20, generator=torch.Generator().manual_seed(0), dtype=torch.float64):
            T1 = T.copy()
            T1[:3, :3] = R.numpy()
            real = w.render(T1, cam)
            values.append(psnr(real, cam.rotate(x0, R.float()).permute(1, 2, 0).numpy(), mask))
        print(f"| {name} | {min(values):.1f} | {np.median(values):.1f} | {max(values):.1f} |")
    # The paper's Fig. "Visualization of VCR": original, really rotated, VCR of the original.
    w = make_world("arm/0")
    T = np.eye(4)
    T[:3, 3] = w.default_camera_position
    original = w.render(T, cam)
    rows = [(68.0, 0.0, 88.0), (0.0, 0.0, 45.0)]
    fig, axes = plt.subplots(len(rows), 3, figsize=(12, 2.6 * len(rows)), squeeze=False)
    for r, (roll, pitch, yaw) in enumerate(rows):
        R = rpy_to_matrix(torch.tensor([roll, pitch, yaw], dtype=torch.float64).deg2rad())
        T1 = T.copy()
        T1[:3, :3] = R.numpy()
        real = w.render(T1, cam)
        vcr = cam.rotate(torch.from_numpy(original).permute(2, 0, 1), R.float()).permute(1, 2, 0).numpy()
        for c, (img, title) in enumerate(
            [
                (original, "(a) original"),
                (real, "(b) camera rotated"),
                (vcr, f"(c) VCR of (a): {psnr(real, vcr, mask):.1f} dB"),
            ]
        ):
            axes[r, c].imshow(img)
            axes[r, c].set_title(f"{title}  (roll {roll:g}, yaw {yaw:g} deg)" if c == 1 else title, fontsize=9)
            axes[r, c].axis("off")
    fig.suptitle("Simulator: really rotated camera vs virtual camera rotation (arm/0, 2x128x128)", fontsize=10)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(OUT)


if __name__ == "__main__":
    main()
