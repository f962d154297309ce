"""An evaluation's recorded trials as a LeRobot v3.0 dataset (``exdof eval export lerobot RUN``),
for LeRobot's viewer and tools: one episode per recorded trial, its views as seen (the
recording's ``views.npz``), the camera pose as state, the executed motion to the next step as the
action, and per step the errors to the target ``observation.errors`` ``(e_p m, e_r rad)`` and the
arm's ``observation.joints``. Each episode's method, world, trial, success and errors are in
``meta/exdof.json``. Views of another size than most (an oracle renders at the renderer's
default) are resized to it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from exdof.data.lerobot import actions_of, pose_to_state, write_lerobot
from exdof.data.store import camera_meta
from exdof.errors import EvalError
from exdof.eval.report import load_trials
from exdof.geometry import DualFisheye
from exdof.geometry.kinematics import T_FLANGE_FROM_CAMERA
from exdof.provenance import provenance

__all__ = ["export_trials_lerobot"]

#: The trial's columns kept in each episode's metadata.
_TRIAL_KEYS = ("key", "method", "data", "world", "trial", "success", "e_p", "e_r")


def export_trials_lerobot(run: str | Path, out: str | Path) -> dict:
    """Write the recorded trials of the evaluation folder ``run`` to ``out``; returns
    ``info.json``'s contents. The frame rate is the evaluation's control rate (its ``period``);
    a step that took longer than a period keeps its own time in ``observation.time``."""
    run = Path(run)
    trials = load_trials(run)
    config = json.loads((run / "config.json").read_text()) if (run / "config.json").exists() else {}
    period = float(config.get("config", {}).get("period", 0.5))
    fps = round(1.0 / period)
    if abs(fps * period - 1.0) > 1e-6:
        raise EvalError(f"{run}: LeRobot needs an integer frame rate; the control period is {period} s")
    rec = [i for i, r in enumerate(trials["recording"]) if r and (run / r / "views.npz").exists()]
    if not rec:
        have = sum(1 for r in trials["recording"] if r)
        raise EvalError(
            f"{run}: no recorded trial with its views ({have} recordings, none with views.npz): rerun the "
            "evaluation with --record N"
        )

    def episodes():
        for i in rec:
            folder = run / trials["recording"][i]
            doc = json.loads((folder / "episode.json").read_text())
            views = _resized(np.load(folder / "views.npz")["views"], size)
            records = doc["records"]
            if len(records) != len(views):
                raise EvalError(f"{folder}: {len(views)} views for {len(records)} records")
            T = np.asarray([r["camera_pose"] for r in records], dtype=np.float64)
            meta = {
                k: _plain(trials[k][i]) for k in ("key", "method", "data", "world", "trial", "success", "e_p", "e_r")
            }
            yield {
                "images": views,
                "state": pose_to_state(T),
                "action": actions_of(T),
                "observation.errors": np.asarray([[r["e_p"], r["e_r"]] for r in records], dtype=np.float64),
                "observation.joints": np.asarray([r["joints"] for r in records], dtype=np.float64),
                "observation.time": np.asarray([[r["time"]] for r in records], dtype=np.float64),
                "meta": {**meta, "recording": str(folder.relative_to(run))},
            }

    # Methods may see the world at different sizes (an oracle at the renderer's default): one size.
    sizes = [int(np.load(run / trials["recording"][i] / "views.npz")["goal"].shape[0]) for i in rec]
    size = max(set(sizes), key=sizes.count)
    meta = {
        "mode": "eval",
        "camera": camera_meta(DualFisheye(size)),
        "T_c": None,
        "T_flange_camera": T_FLANGE_FROM_CAMERA.tolist(),
        "source": str(run.resolve()),
        "provenance": provenance(command="exdof eval export lerobot"),
    }
    return write_lerobot(out, episodes(), fps, size, "ur3e", meta)


def _resized(views: np.ndarray, size: int) -> np.ndarray:
    """Views ``(K, H, 2H, 3)`` uint8 at ``size`` px per lens."""
    if views.shape[1] == size:
        return views
    import torch

    from exdof.data.importers import to_dualfisheye

    return np.stack([to_dualfisheye(torch.from_numpy(v).permute(2, 0, 1), size, "dualfisheye") for v in views])


def _plain(v):
    return v.item() if isinstance(v, np.generic) else v
