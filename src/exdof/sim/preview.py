"""A preview figure of a world: dual-fisheye views from several cameras and a top-down map
(rooms, doorways, walls and furniture, the desk and arm, the camera positions)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from exdof.geometry import DualFisheye
from exdof.images import check_image_suffix
from exdof.sim.collect import SIZE
from exdof.sim.world import World
from exdof.viz import FIGURE_SUFFIXES, save_figure

__all__ = ["preview_figure"]


def _views(world: World) -> list[tuple[str, np.ndarray]]:
    """Camera poses to show: the default camera, each room's centre, the wheeled robot."""
    out = []
    T = np.eye(4)
    T[:3, 3] = world.default_camera_position
    if world.has_arm:
        out.append(("arm camera (home)", world.arm_camera_pose()))
    else:
        out.append(("default camera", T))
    for i, room in enumerate(world.layout.rooms[:3]):
        Ti = np.eye(4)
        Ti[:3, 3] = (*room.center, 1.2)
        out.append((f"room {i} centre, 1.2 m", Ti))
    return out


def preview_figure(world: World, path: str | Path, size: int = SIZE) -> Path:
    """Write the preview of ``world`` to ``path`` (PNG or PDF) and return the path."""
    check_image_suffix(path, FIGURE_SUFFIXES)  # before the rendering, not after
    cam = DualFisheye(size)
    views = _views(world)
    fig = plt.figure(figsize=(13, 3.0 * len(views)))
    grid = fig.add_gridspec(len(views), 3)
    for i, (label, T) in enumerate(views):
        ax = fig.add_subplot(grid[i, :2])
        ax.imshow(world.render(T, cam))
        ax.set_title(f"{label}: ({T[0, 3]:.2f}, {T[1, 3]:.2f}, {T[2, 3]:.2f}) m", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[:, 2])
    lay = world.layout
    for r in lay.rooms:
        ax.add_patch(Rectangle((r.x0, r.y0), r.x1 - r.x0, r.y1 - r.y0, color="#f2efe6", zorder=0))
    for o in lay.obstacles:
        ax.add_patch(Rectangle((o.x0, o.y0), o.x1 - o.x0, o.y1 - o.y0, color="#555555", zorder=1))
    for kind, r, _ in lay.furniture:
        ax.text(*r.center, kind, fontsize=6, ha="center", va="center", color="white", zorder=2)
    for x, y, _ in lay.doorways:
        ax.plot(x, y, "s", color="tab:green", markersize=6, zorder=3)
    if lay.arm_base is not None:
        ax.plot(lay.arm_base[0], lay.arm_base[1], "o", color="tab:blue", markersize=8, zorder=4, label="arm")
    for i, (_, T) in enumerate(views):
        ax.plot(T[0, 3], T[1, 3], "x", color="tab:red", zorder=5)
        ax.text(T[0, 3], T[1, 3], f" {i}", color="tab:red", fontsize=8, zorder=5)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_title(f"{world.name}: map (walls and furniture grey, doorways green, cameras red)", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    return save_figure(fig, path)
