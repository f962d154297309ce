"""Goal views captured on a real arm: ``goal.png`` (the dual-fisheye view, ``(H, 2H, 3)``) and
``goal.json`` beside it (the joints and camera pose where it was taken, the camera model), so an
episode toward it can also measure its errors (``e_p``, ``e_r``) on the same arm."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from exdof.errors import MissingFileError
from exdof.images import check_dual_fisheye_shape, read_image, write_image

__all__ = ["Goal", "read_goal", "write_goal"]


@dataclass(frozen=True)
class Goal:
    """A goal view ``image`` ``(H, 2H, 3)`` uint8 and, when known, where it was taken: ``joints``
    ``(6,)`` rad and ``camera_pose`` ``T_world_from_camera`` ``(4, 4)`` (m)."""

    image: np.ndarray
    joints: np.ndarray | None = None
    camera_pose: np.ndarray | None = None


def write_goal(goal: Goal, path: str | Path, meta: dict | None = None) -> tuple[Path, Path]:
    """Write ``path`` (PNG) and its ``.json`` sidecar; returns both paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, torch.from_numpy(np.ascontiguousarray(goal.image)).permute(2, 0, 1))
    doc = {
        "joints": None if goal.joints is None else np.asarray(goal.joints).tolist(),
        "camera_pose": None if goal.camera_pose is None else np.asarray(goal.camera_pose).tolist(),
        **(meta or {}),
    }
    side = path.with_suffix(".json")
    side.write_text(json.dumps(doc, indent=1))
    return path, side


def read_goal(path: str | Path, size: int) -> Goal:
    """The goal view at ``path`` (resized to ``size`` px per lens if it has another size) and its
    sidecar's joints and pose, if there is one."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"no goal image {path}: take one with exdof capture-goal")
    x = read_image(path)  # (3, H, W) uint8
    if check_dual_fisheye_shape(x, str(path)) != size:
        import torch.nn.functional as F

        y = F.interpolate(x[None].float(), size=(size, 2 * size), mode="area" if x.shape[1] > size else "bilinear")
        x = y[0].round().clamp(0, 255).to(torch.uint8)
    img = x.permute(1, 2, 0).contiguous().numpy()
    side = path.with_suffix(".json")
    joints = pose = None
    if side.exists():
        doc = json.loads(side.read_text())
        joints = None if doc.get("joints") is None else np.asarray(doc["joints"], dtype=np.float64)
        pose = None if doc.get("camera_pose") is None else np.asarray(doc["camera_pose"], dtype=np.float64)
    return Goal(img, joints, pose)
