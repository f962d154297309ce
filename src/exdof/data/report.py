"""Dataset summaries a person can read and look at: ``exdof data info`` and ``exdof data preview``."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from exdof.data.samples import DEFAULT_ROI, HORIZON, SampleConfig, Windows, augment
from exdof.data.store import Dataset
from exdof.images import check_image_suffix
from exdof.viz import FIGURE_SUFFIXES, save_figure

__all__ = ["dataset_info", "info_figure", "preview_figure"]


def dataset_info(root: str | Path) -> dict:
    """Counts and durations of a dataset: episodes, frames, seconds, metres driven or travelled."""
    ds = Dataset(root)
    frames, seconds, metres = 0, 0.0, 0.0
    per = []
    for i in range(len(ds)):
        ep = ds.episode(i)
        n = len(ep)
        t = ep["t"][...]
        p = ep["camera_pose"][...][:, :3, 3]
        dist = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if n > 1 else 0.0
        dur = float(t[-1] - t[0]) if n > 1 else 0.0
        frames, seconds, metres = frames + n, seconds + dur, metres + dist
        per.append({"episode": ep.name, "frames": n, "seconds": dur, "metres": dist, "world": ep.attrs.get("world")})
    return {
        "root": str(root),
        "robot": ds.meta.get("robot"),
        "size": ds.meta.get("camera", {}).get("size"),
        "rate_hz": ds.meta.get("rate_hz"),
        "episodes": len(ds),
        "frames": frames,
        "seconds": seconds,
        "metres": metres,
        "per_episode": per,
    }


def info_figure(root: str | Path, path: str | Path, frames_per_episode: int = 3, max_episodes: int = 4) -> Path:
    """Sample frames of the first episodes and every episode's camera trajectory (top view)."""
    check_image_suffix(path, FIGURE_SUFFIXES)
    ds = Dataset(root)
    shown = min(len(ds), max_episodes)
    fig = plt.figure(figsize=(4.0 * frames_per_episode + 4.5, 2.2 * max(shown, 2)))
    grid = fig.add_gridspec(max(shown, 2), frames_per_episode + 1)
    for e in range(shown):
        ep = ds.episode(e)
        n = len(ep)
        for j, k in enumerate(np.linspace(0, n - 1, frames_per_episode).astype(int)):
            ax = fig.add_subplot(grid[e, j])
            ax.imshow(ep["images"][int(k)])
            ax.set_title(f"{ep.name}  frame {k} ({ep['t'][int(k)]:.1f} s)", fontsize=7)
            ax.axis("off")
    ax = fig.add_subplot(grid[:, -1])
    for e in range(len(ds)):
        ep = ds.episode(e)
        p = ep["camera_pose"][...][:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], lw=0.8, label=ep.name if e < 8 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("camera trajectories (top view)", fontsize=9)
    if len(ds) <= 8:
        ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def _draw_actions(ax, actions: np.ndarray, title: str) -> None:
    names = ("x (m)", "y (m)", "z (m)", "roll", "pitch", "yaw")
    steps = np.arange(1, len(actions) + 1)
    for j in range(6):
        ax.plot(steps, actions[:, j], marker="o", ms=3, label=names[j])
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_xlabel("step i")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=3)


def preview_figure(root: str | Path, path: str | Path, index: int = 0, seed: int = 0, horizon: int = HORIZON) -> Path:
    """One sample before and after VCR: I(0) and I(N), and its 3-DoF and expanded 6-DoF actions
    (rad for angles)."""
    check_image_suffix(path, FIGURE_SUFFIXES)
    ds = Dataset(root)
    windows = Windows(root, horizon=horizon)
    item = windows[index % len(windows)]
    batch = {k: torch.as_tensor(np.asarray(v))[None] for k, v in item.items()}
    T_c = ds.meta.get("T_c")
    wheeled = "base_pose" in item and T_c is not None
    gen = torch.Generator().manual_seed(seed)
    # A carried object's windows are ObjNet's, with an RoI; VCR turns them to it (exdof.sim.carry).
    roi = DEFAULT_ROI if ds.meta.get("carry") is not None else None
    before = augment(batch, SampleConfig(horizon=horizon, mode="gs-" if wheeled else "arm", roi=roi), T_c, gen)
    after = augment(batch, SampleConfig(horizon=horizon, mode="gs+", roi=roi), T_c, gen) if wheeled else before
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.5))
    for r, (s, label) in enumerate(((before, "original"), (after, "after VCR"))):
        for c, k in enumerate((0, horizon)):
            axes[r, c].imshow(s["images"][0, k].permute(1, 2, 0).clamp(0, 1).numpy())
            axes[r, c].set_title(f"{label}: I({k})", fontsize=9)
            axes[r, c].axis("off")
        kind = "3-DoF (gs-)" if (r == 0 and wheeled) else ("expanded 6-DoF (gs+)" if wheeled else "6-DoF (arm)")
        _draw_actions(axes[r, 2], s["actions"][0].numpy(), f"{label}: actions a(1..{horizon}), {kind}")
    fig.suptitle(f"{root}: window {index % len(windows)}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
