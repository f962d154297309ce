"""Files shipped with exdof, made by exdof itself (no downloads).

- ``example_dualfisheye.png``: a 256 px-per-lens dual-fisheye image (equidistant, 180 deg,
  default lens transform) of the analytic box room of :mod:`exdof.geometry.analytic`, seen
  from the room's centre, level, facing the window. Regenerate with
  ``python -m exdof.assets``.
- ``ur3e_self_mask.png``: the simulated UR3e's self-view at 128 px per lens (255: the flange,
  gripper and camera holder, rigid with the camera, as its camera sees them), the mask a
  policy for the arm trains with (``--self-mask-file``, :mod:`exdof.models.masks`).
  Regenerate with ``python -m exdof.assets`` or ``exdof sim self-mask --out FILE``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

__all__ = ["ASSETS", "EXAMPLE_IMAGE", "UR3E_SELF_MASK", "example_image", "render_example", "render_self_mask"]

ASSETS = Path(__file__).resolve().parent
EXAMPLE_IMAGE = ASSETS / "example_dualfisheye.png"
EXAMPLE_SIZE = 256
UR3E_SELF_MASK = ASSETS / "ur3e_self_mask.png"
SELF_MASK_SIZE = 128


def render_example(size: int = EXAMPLE_SIZE) -> Tensor:
    """Render the example image: uint8 ``(3, size, 2 size)``."""
    from exdof.geometry import DualFisheye
    from exdof.geometry.analytic import box_room, render_dualfisheye

    img = render_dualfisheye(DualFisheye(size), torch.eye(3, dtype=torch.float64), scene=box_room, supersample=3)
    return (img[0] * 255.0).round().clamp(0, 255).to(torch.uint8)


def example_image() -> Tensor:
    """The shipped example dual-fisheye image, uint8 ``(3, 256, 512)``."""
    from exdof.images import read_image

    return read_image(EXAMPLE_IMAGE)


def render_self_mask(size: int = SELF_MASK_SIZE, world: str = "arm/0"):
    """The simulated UR3e's self-view ``(size, 2 size)`` bool: the parts rigid with its camera
    (:meth:`exdof.control.SimArm.static_mask`), the same in every configuration and world."""
    from exdof.control import SimArm
    from exdof.geometry import DualFisheye
    from exdof.sim import make_world

    return SimArm(make_world(world), camera=DualFisheye(size)).static_mask()
