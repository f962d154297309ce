"""Figures a person would rather look at than read: VCR grids, image strips, and the figures of
training and evaluation (VUNet predictions, policy readings, training curves).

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

__all__ = [
    "DEFAULT_GRID_ROTATIONS",
    "FIGURE_SUFFIXES",
    "episode_strip",
    "policy_figure",
    "save_figure",
    "training_curves_figure",
    "vcr_grid_figure",
    "vunet_figure",
]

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


def vunet_figure(images: Tensor, pred: Tensor, path: str | Path) -> Path:
    """VUNet predictions against the truth: per sample a row of ``I(0)`` and the true views at
    steps 1, (N + 1) // 2 and N, and below it the predicted views.

    Args:
        images: ``(B, N + 1, 3, H, W)`` the true views ``I(0..N)``, floats in [0, 1].
        pred: ``(B, N, 3, H, W)`` the predicted views ``I(1..N)``.
    """
    N = pred.shape[1]
    steps = sorted({1, (N + 1) // 2, N})
    fig, axes = plt.subplots(
        2 * images.shape[0], len(steps) + 1, figsize=(3.2 * (len(steps) + 1), 3.4 * images.shape[0])
    )
    for b in range(images.shape[0]):
        axes[2 * b, 0].imshow(images[b, 0].permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        axes[2 * b, 0].set_title("I(0)")
        axes[2 * b + 1, 0].axis("off")
        for c, i in enumerate(steps, start=1):
            axes[2 * b, c].imshow(images[b, i].permute(1, 2, 0).clamp(0, 1).cpu().numpy())
            axes[2 * b, c].set_title(f"truth I({i})")
            axes[2 * b + 1, c].imshow(pred[b, i - 1].permute(1, 2, 0).clamp(0, 1).cpu().numpy())
            axes[2 * b + 1, c].set_title(f"predicted I({i})")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return save_figure(fig, path)


def policy_figure(results: dict[str, dict], path: str | Path) -> Path:
    """First action against the true relative pose of the goal, per DoF: one row per labelled
    result; the dashed line is a perfect reading.

    Each result (:func:`exdof.train.validation.policy_correlations`'s) holds ``"pred"`` and
    ``"truth"`` ``(n, 6)`` (m, rad), ``"corr"``: per DoF name, in the order of the columns, and
    optionally a per-DoF ``"slope"``.
    """
    fig, axes = plt.subplots(len(results), 6, figsize=(17, 2.8 * len(results)), squeeze=False)
    for r, (label, out) in enumerate(results.items()):
        for k, name in enumerate(out["corr"]):
            ax = axes[r, k]
            ax.scatter(out["truth"][:, k], out["pred"][:, k], s=3, alpha=0.4)
            ax.axline((0.0, 0.0), slope=1.0, ls="--", lw=0.8, color="0.5")  # a perfect reading
            slope = out.get("slope", {}).get(name)
            extra = f", slope {slope:.2f}" if slope is not None else ""
            ax.set_title(f"{label}: {name}, r = {out['corr'][name]:.2f}{extra}", fontsize=8)
            if k == 0:
                ax.set_ylabel("first action")
            if r == len(results) - 1:
                ax.set_xlabel("true relative pose")
    fig.tight_layout()
    return save_figure(fig, path)


def training_curves_figure(curves: dict[str, dict[str, tuple[list, list]]], path: str | Path) -> Path:
    """The validation curves of training runs: ``J_v`` of the VUNets (left) and ``J_i`` of the
    policies trained through one (right), one line per run.

    ``curves``: per run name, ``{metric: (steps, values)}`` (the runs' ``metrics.csv``)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for name, c in curves.items():
        if "J_v" in c:
            axes[0].plot(*c["J_v"], label=name)
        if "J_i" in c:
            axes[1].plot(*c["J_i"], label=name)
    axes[0].set(title="VUNet-6DoF: validation J_v", xlabel="step")
    axes[1].set(title="EnvNet / ObjNet: validation J_i", xlabel="step")
    for ax in axes:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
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
