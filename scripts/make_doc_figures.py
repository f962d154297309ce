"""Draw the figures of docs/conventions.md from exdof's own definitions.

    python scripts/make_doc_figures.py   # writes docs/figures/frames.png and dualfisheye_layout.png

Every arrow and label comes from the library (``R_body_from_optical``, ``project``), so the
figures cannot drift from the code.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from exdof import DualFisheye
from exdof.assets import example_image

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"


def frames_figure(cam: DualFisheye, path: Path) -> None:
    fig = plt.figure(figsize=(10, 4.6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    colours = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}
    for i, name in enumerate("xyz"):
        d = np.eye(3)[i]
        ax.quiver(0, 0, 0, *d, color=colours[name], linewidth=2.5, arrow_length_ratio=0.12)
        ax.text(*(1.12 * d), f"body {name}", color=colours[name], fontsize=10)
    for lens, (label, origin) in enumerate((("front", (0.5, 0, 0)), ("back", (-0.5, 0, 0)))):
        R = cam.R_body_from_optical[lens].numpy()
        for i, name in enumerate("xyz"):
            d = 0.45 * R[:, i]
            ax.quiver(*origin, *d, color=colours[name], linewidth=1.2, linestyle="--", arrow_length_ratio=0.2)
            ax.text(*(np.array(origin) + 1.15 * d), f"{label} {name}", fontsize=7, color=colours[name])
    ax.set_xlim(-1, 1), ax.set_ylim(-1, 1), ax.set_zlim(-1, 1)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-130)
    ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
    ax.set_title("Camera body frame (solid) and lens optical frames (dashed)", fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.axis("off")
    ax2.text(
        0.0,
        0.95,
        "Body frame: x forward (front lens axis), y left, z up.\n"
        "Optical frame of a lens: z along its axis, x to the image\n"
        "right, y to the image bottom.\n\n"
        "Front lens: optical (x, y, z) = body (-y, -z, x).\n"
        "Back lens (default T_l = Rz(pi)): optical (x, y, z) = body (y, -z, -x),\n"
        "stored as the lens sees it (not mirrored).\n\n"
        "rpy: R = Rz(yaw) Ry(pitch) Rx(roll); radians in code.\n"
        "+yaw turns left, +pitch looks down, +roll tilts left side up.\n\n"
        "A 6-DoF action is the pose of the camera body frame at\n"
        "step i in its frame at step 0: (x, y, z, roll, pitch, yaw).",
        va="top",
        fontsize=9,
        family="monospace",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def layout_figure(cam: DualFisheye, path: Path) -> None:
    img = example_image().permute(1, 2, 0).numpy()
    H = cam.size
    fig, ax = plt.subplots(figsize=(10, 5.6))
    ax.imshow(img)
    for lens, name in enumerate(("front lens (looks along +x)", "back lens (looks along -x)")):
        cx = H / 2 + lens * H
        ax.add_patch(plt.Circle((cx, H / 2), H / 2, fill=False, color="white", linewidth=1, linestyle=":"))
        ax.text(cx, H + 18, name, ha="center", fontsize=10)
        ax.annotate("", xy=(cx + 60, H / 2), xytext=(cx, H / 2), arrowprops=dict(arrowstyle="->", color="red", lw=2))
        ax.text(cx + 64, H / 2 - 4, "optical x", color="red", fontsize=8)
        ax.annotate("", xy=(cx, H / 2 + 60), xytext=(cx, H / 2), arrowprops=dict(arrowstyle="->", color="lime", lw=2))
        ax.text(cx + 4, H / 2 + 72, "optical y", color="lime", fontsize=8)
    # Where body directions land, computed by the library's projection.
    dirs = {"+y (left)": (0.0, 1.0, 0.0), "-y (right)": (0.0, -1.0, 0.0), "+z (up)": (1e-3, 0.0, 1.0)}
    for label, d in dirs.items():
        for sign in (1.0, -1.0):
            ray = torch.tensor([[sign * 0.3, d[1], d[2]]], dtype=torch.float64)
            _, px, _ = cam.project(ray)
            x, y = px[0].tolist()
            ax.plot(x, y, "o", color="yellow", markersize=5)
            ax.text(x + 4, y + 14, label, color="yellow", fontsize=8)
    ax.set_xticks([0, H, 2 * H]), ax.set_yticks([0, H])
    ax.set_xticklabels(["0", "H", "2H"]), ax.set_yticklabels(["0", "H"])
    ax.set_title("Dual-fisheye image (..., C, H, 2H): front lens left, back lens right, inscribed circles", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    cam = DualFisheye(256)
    frames_figure(cam, OUT / "frames.png")
    layout_figure(cam, OUT / "dualfisheye_layout.png")
    print(OUT)


if __name__ == "__main__":
    main()
