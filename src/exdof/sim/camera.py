"""The simulated dual-fisheye camera: a cubemap at the camera centre, resampled per pixel through
the geometry core's :class:`~exdof.geometry.DualFisheye` (so any lens model and fov works).

The six cube faces are aligned with the camera body frame (x forward, y left, z up), so the map
from dual-fisheye pixels to cube-face pixels depends on the camera model only: it is computed
once, and each frame costs six face renders and one ``grid_sample``. Each face is rendered with
a margin of a few pixels beyond 90 deg, so bilinear taps never cross a face edge (no seams).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ConfigError, ShapeError
from exdof.geometry import DualFisheye

__all__ = ["FACES", "CubemapLookup"]

#: The cube faces as (forward, up) directions in the camera body frame; image right is
#: forward x up. Order: +x (front), -x, +y (left), -y, +z (up), -z.
FACES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    ((0.0, 0.0, 1.0), (-1.0, 0.0, 0.0)),
    ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0)),
)

#: Pixels beyond the 90 deg square on each side of a rendered face.
MARGIN = 2


def default_face_size(cam: DualFisheye) -> int:
    """A face size that samples the scene about 1.5x finer than the fisheye does at its centre
    (so resampling averages, rather than aliases), plus the margins."""
    px_per_rad = (cam.size / 2) / float(cam.lens.radius(torch.tensor(cam.fov / 2, dtype=torch.float64)))
    return math.ceil(1.5 * px_per_rad * 2.0) + 2 * MARGIN


class CubemapLookup:
    """Precomputed sampling of a face strip ``(C, S, 6 S)`` into a dual-fisheye image.

    Args:
        cam: the dual-fisheye camera model.
        face_size: rendered face size S in pixels (margins included); default
            :func:`default_face_size`.

    Attributes:
        tan_half: tangent of the half-angle each rendered face covers (> 1: the margins).
        face_axes: ``(6, 3, 3)`` rows = (right, down, forward) of each face in the body frame.
    """

    def __init__(self, cam: DualFisheye, face_size: int | None = None) -> None:
        self.cam = cam
        S = face_size or default_face_size(cam)
        if S <= 2 * MARGIN + 2:
            raise ConfigError(f"face_size must exceed {2 * MARGIN + 2} pixels, got {S}")
        self.face_size = S
        self.tan_half = S / (S - 2.0 * MARGIN)
        axes = []
        for fwd, up in FACES:
            f, u = np.asarray(fwd), np.asarray(up)
            axes.append(np.stack([np.cross(f, u), -u, f]))
        self.face_axes = torch.tensor(np.stack(axes), dtype=torch.float64)
        rays, self.mask = cam.pixel_rays(torch.float64)
        local = torch.einsum("fij,hwj->fhwi", self.face_axes, rays)  # (6, H, 2H, 3)
        face = local[..., 2].argmax(0)  # the face whose axis is nearest the ray
        sel = torch.gather(local, 0, face[None, ..., None].expand(1, *face.shape, 3))[0]
        a, b = sel[..., 0] / sel[..., 2], sel[..., 1] / sel[..., 2]  # in [-1, 1]
        col = (a / self.tan_half + 1.0) * 0.5 * S + face * S  # continuous, pixel-centre convention
        row = (b / self.tan_half + 1.0) * 0.5 * S
        self.face_of_pixel = face
        grid = torch.stack([col / (3.0 * S) - 1.0, row / (0.5 * S) - 1.0], -1)
        self.grid = grid[None].float()

    def sample(self, strip: np.ndarray | Tensor, mode: str = "bilinear") -> Tensor:
        """A face strip ``(S, 6 S, C)`` (uint8 or float; face i in columns ``[i S, (i + 1) S)``)
        -> dual-fisheye ``(C, H, 2H)`` float32, zero outside the image circles."""
        f = torch.as_tensor(np.ascontiguousarray(strip) if isinstance(strip, np.ndarray) else strip)
        if f.shape[:2] != (self.face_size, 6 * self.face_size):
            raise ShapeError(f"strip must be ({self.face_size}, {6 * self.face_size}, C), got {tuple(f.shape)}")
        x = f.permute(2, 0, 1)[None].float()
        out = F.grid_sample(x, self.grid, mode=mode, padding_mode="border", align_corners=False)[0]
        return out * self.mask.to(out.dtype)
