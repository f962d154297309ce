"""Figures a person would rather look at than read: VCR grids and image strips.

Matplotlib with the Agg backend (headless); every function writes a file and returns its path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from torch import Tensor

from exdof.errors import ImageFileError
from exdof.geometry import DualFisheye, rpy_to_matrix
from exdof.images import check_image_suffix

__all__ = ["DEFAULT_GRID_ROTATIONS", "FIGURE_SUFFIXES", "episode_strip", "save_figure", "vcr_grid_figure"]

#: (roll, pitch, yaw) in degrees: the paper's Fig. "Visualization of VCR" rotations first.
DEFAULT_GRID_ROTATIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (68.0, 0.0, 88.0),
    (0.0, 0.0, 45.0),
    (0.0, 30.0, 0.0),
    (90.0, 0.0, 0.0),
    (0.0, 0.0, 180.0),
)


def _to_hwc(image: Tensor):
    img = image.detach().cpu()
    if not img.is_floating_point():
        img = img.float() / 255.0
    return img.clamp(0, 1).permute(1, 2, 0).numpy()


def vcr_grid_figure(
    image: Tensor,
    cam: DualFisheye,
    path: str | Path,
    rotations_deg: Sequence[tuple[float, float, float]] = DEFAULT_GRID_ROTATIONS,
    title: str | None = None,
) -> Path:
    """A grid of virtual rotations of one dual-fisheye image ``(3, H, 2H)``, each panel titled
    with its (roll, pitch, yaw) in degrees, like the paper's Fig. "Visualization of VCR"."""
    rpy = torch.tensor(rotations_deg, dtype=torch.float64).deg2rad()
    x = image[None].float() / 255.0 if not image.is_floating_point() else image[None].float()
    out = cam.rotate(x.expand(len(rpy), -1, -1, -1), rpy_to_matrix(rpy).float())
    cols = 2 if len(rpy) > 3 else 1
    rows = math.ceil(len(rpy) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 3.5 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, (r, p, y) in zip(axes.flat, out, rotations_deg, strict=False):
        ax.imshow(_to_hwc(img))
        label = "original" if (r, p, y) == (0.0, 0.0, 0.0) else f"roll {r:g}, pitch {p:g}, yaw {y:g} deg"
        ax.set_title(label, fontsize=10)
    fig.suptitle(title or f"Virtual camera rotation (front lens left, back lens right; {cam!r})", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def episode_strip(episodes, path: str | Path, title: str = "") -> Path:
    """A closed-loop episode at a glance: the start view, the goal, the final view of the first
    of ``episodes`` (:class:`~exdof.control.episode.Episode`), and the position error (cm) over
    simulated time of every episode given (the first in red), with the 5 cm success line."""
    episodes = list(episodes) if isinstance(episodes, list | tuple) else [episodes]
    ep = episodes[0]
    fig = plt.figure(figsize=(13, 3.2))
    gs = fig.add_gridspec(1, 4, width_ratios=[1, 1, 1, 1.2])
    shown = ((ep.frames[0], "start"), (ep.goal_image, "goal"), (ep.frames[-1], f"final ({ep.summary['steps']} steps)"))
    for k, (img, name) in enumerate(shown):
        ax = fig.add_subplot(gs[k])
        ax.imshow(img)
        ax.set_title(name)
        ax.axis("off")
    ax = fig.add_subplot(gs[3])
    for i, e in enumerate(episodes):
        t = [r["time"] for r in e.records]
        ax.plot(t, [100 * r["e_p"] for r in e.records], color="C0" if i else "C3", alpha=0.35 if i else 1.0)
    ax.axhline(5, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time, s (2 Hz)")
    ax.set_ylabel("e_p, cm")
    ax.set_title("position error" + (" (red: the episode shown)" if len(episodes) > 1 else ""))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


FIGURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg")


def save_figure(fig, path: str | Path, dpi: int = 100) -> Path:
    """Save and close a matplotlib figure, creating folders; :class:`ImageFileError` with the
    reason when the path has no figure extension or cannot be written."""
    path = Path(path)
    try:
        check_image_suffix(path, FIGURE_SUFFIXES)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    except (OSError, ValueError) as exc:
        if isinstance(exc, ImageFileError):
            raise
        raise ImageFileError(f"cannot write {path} ({type(exc).__name__}: {exc})") from exc
    finally:
        plt.close(fig)
    return path
