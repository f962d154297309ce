"""Cropping the two image circles out of a raw Theta-style dual-fisheye frame.

A raw frame from a Ricoh Theta S (USB live stream, 1280x720) holds the two lens images side
by side, each a circle that sees more than 180 deg. :class:`ThetaLayout` says where the circles
are; :func:`crop_dual_fisheye` resamples them into exdof's ``(C, size, 2 size)`` layout (front
lens left, back lens right, inscribed circles, black outside). The defaults are the GS4
preprocessing of the predecessor code (../shared/REFERENCE.md): centres (310, 321) and
(971, 321), crop radius 280 px, which keeps a field of view of about 180 deg of each lens.

Raw-frame pixel coordinates here are pixel indices: pixel ``(row i, col j)`` has its centre at
``(x, y) = (j, i)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from exdof.errors import ConfigError, LensModelError, ShapeError

__all__ = ["ThetaLayout", "THETA_S_1280x720", "crop_dual_fisheye"]


@dataclass(frozen=True)
class ThetaLayout:
    """Where the two image circles lie in a raw frame.

    Attributes:
        frame_size: ``(width, height)`` of the raw frame in pixels.
        centers: ``((x, y) front, (x, y) back)`` circle centres, pixel-index coordinates.
        radius: crop radius in raw pixels (the circle mapped onto each output lens' rim).
        rotation_deg: ``(front, back)``: how far each lens image is turned in the raw frame,
            degrees counter-clockwise as displayed; the crop turns it back upright (image down
            = camera down). Cameras whose sensors are mounted sideways need +-90.
        mirror: ``(front, back)``: flip a crop left-right (for recorders that store a lens
            mirrored); exdof stores each lens as it sees the world, not mirrored.
    """

    frame_size: tuple[int, int] = (1280, 720)
    centers: tuple[tuple[float, float], tuple[float, float]] = ((310.0, 321.0), (971.0, 321.0))
    radius: float = 280.0
    rotation_deg: tuple[float, float] = (0.0, 0.0)
    mirror: tuple[bool, bool] = (False, False)

    def __post_init__(self) -> None:
        w, h = self.frame_size
        if self.radius <= 0:
            raise LensModelError(f"ThetaLayout radius must be positive (pixels), got {self.radius}")
        for cx, cy in self.centers:
            if not (0 <= cx < w and 0 <= cy < h):
                raise LensModelError(
                    f"ThetaLayout circle centre ({cx}, {cy}) lies outside the {w}x{h} frame: check frame_size"
                )

    def scaled(self, width: int, height: int) -> ThetaLayout:
        """The same layout for a frame resized to ``width x height`` (e.g. 1920x1080 video)."""
        sx, sy = width / self.frame_size[0], height / self.frame_size[1]
        if not math.isclose(sx, sy, rel_tol=1e-3):
            raise ShapeError(
                f"a {width}x{height} frame does not have the aspect ratio of the layout's {self.frame_size}: "
                "give a ThetaLayout measured on this camera"
            )
        centers = tuple(((cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5) for cx, cy in self.centers)
        return replace(self, frame_size=(width, height), centers=centers, radius=self.radius * sx)  # type: ignore[arg-type]


THETA_S_1280x720 = ThetaLayout()


def crop_dual_fisheye(frames: Tensor, size: int, layout: ThetaLayout = THETA_S_1280x720) -> Tensor:
    """Raw frames ``(B, C, Hf, Wf)`` or ``(C, Hf, Wf)`` (float or uint8) -> dual-fisheye images
    ``(B, C, size, 2 size)`` (same dtype), bilinear, black outside the image circles.

    Raises:
        ShapeError: if the frame size differs from ``layout.frame_size`` (use
            ``layout.scaled(width, height)`` for a resized stream).
    """
    if not isinstance(size, int) or isinstance(size, bool) or size < 2:
        raise ConfigError(f"size must be an int >= 2 (pixels per lens), got {size!r}")
    if not isinstance(frames, Tensor) or frames.dim() not in (3, 4):
        raise ShapeError(f"frames must be (B, C, H, W) or (C, H, W), got {getattr(frames, 'shape', type(frames))}")
    squeeze = frames.dim() == 3
    x = frames[None] if squeeze else frames
    Hf, Wf = x.shape[-2:]
    if (Wf, Hf) != tuple(layout.frame_size):
        raise ShapeError(
            f"raw frame is {Wf}x{Hf} but the layout is for {layout.frame_size[0]}x{layout.frame_size[1]}; "
            f"pass layout=layout.scaled({Wf}, {Hf}) or a ThetaLayout measured for this camera"
        )
    in_dtype = x.dtype
    x = x.float() if in_dtype == torch.uint8 else x
    if not x.is_floating_point():
        raise ShapeError(f"frames must be float or uint8, got {in_dtype}")
    # Normalised lens coordinates (u, v) of each output pixel centre.
    t = (torch.arange(size, dtype=x.dtype, device=x.device) + 0.5) * (2.0 / size) - 1.0
    v, u = torch.meshgrid(t, t, indexing="ij")
    inside = (u * u + v * v) <= 1.0
    grids = []
    for lens in (0, 1):
        a = math.radians(layout.rotation_deg[lens])
        uu = -u if layout.mirror[lens] else u
        # Undo a counter-clockwise turn by a (as displayed; raw y points down): output down <- raw
        # direction (sin a, cos a), output right <- (cos a, -sin a).
        ru = math.cos(a) * uu + math.sin(a) * v
        rv = -math.sin(a) * uu + math.cos(a) * v
        cx, cy = layout.centers[lens]
        px = cx + layout.radius * ru
        py = cy + layout.radius * rv
        grids.append(torch.stack([(px + 0.5) * (2.0 / Wf) - 1.0, (py + 0.5) * (2.0 / Hf) - 1.0], -1))
    grid = torch.cat(grids, dim=1)[None].expand(x.shape[0], -1, -1, -1)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    out = out * torch.cat([inside, inside], dim=1).to(out.dtype)
    if in_dtype == torch.uint8:
        out = out.round().clamp(0, 255).to(torch.uint8)
    return out[0] if squeeze else out
