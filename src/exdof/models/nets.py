"""Building blocks shared by VUNet-6DoF and the policies: the lens-stacked input layout and the
convolutional encoder of the predecessor networks (VUNet-360 / PoliNet, ../shared/REFERENCE.md).

The networks see a dual-fisheye image ``(B, 3, H, 2H)`` as ``(B, 6, H, H)``: front-lens RGB then
back-lens RGB stacked as channels, each lens its own ``H x H`` square.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

from exdof.errors import ConfigError

__all__ = ["LENS_SIZE", "Encoder", "lenses_to_channels", "channels_to_lenses", "check_widths", "model_camera"]

#: The default pixels per lens H of the networks (the ``cpu`` training preset's) and of the
#: simulated arm's camera that feeds them.
LENS_SIZE = 64


def lenses_to_channels(image: Tensor) -> Tensor:
    """``(..., C, H, 2H)`` dual-fisheye -> ``(..., 2C, H, H)``: front lens channels, then back."""
    H = image.shape[-2]
    return torch.cat([image[..., :H], image[..., H:]], dim=-3)


def channels_to_lenses(x: Tensor) -> Tensor:
    """``(..., 2C, H, H)`` -> ``(..., C, H, 2H)``: inverse of :func:`lenses_to_channels`."""
    C = x.shape[-3] // 2
    return torch.cat([x[..., :C, :, :], x[..., C:, :, :]], dim=-1)


def model_camera(entry: dict | None, size: int):
    """The :class:`~exdof.geometry.DualFisheye` of a model config's ``camera`` entry (a
    ``dataset.json`` camera) at ``size`` px per lens; ``None``: equidistant, 180 deg."""
    from exdof.data.store import camera_from_meta
    from exdof.geometry import DualFisheye

    return DualFisheye(size) if entry is None else camera_from_meta({**entry, "size": size})


def check_widths(size: int, widths: tuple[int, ...], extra: int = 0) -> int:
    """The number of stride-2 blocks for ``size`` px (``log2(size)``, down to 1x1); raises a
    clear error when ``size`` is not a power of two or ``widths`` has the wrong length."""
    n = round(math.log2(size)) if size > 0 else 0
    if size < 4 or 2**n != size:
        raise ConfigError(f"image size must be a power of two >= 4 pixels per lens, got {size}")
    if len(widths) != n + 1 + extra:
        raise ConfigError(
            f"widths must have {n + 1 + extra} entries for {size} px per lens (the first conv and "
            f"{n + extra} stride-2 blocks), got {len(widths)}: {widths}"
        )
    return n


class Encoder(nn.Module):
    """3x3 stride-1 conv + leaky ReLU, then stride-2 blocks (4x4 conv, BatchNorm, leaky ReLU)
    down to ``1 x 1``: the paper's "eight-layer" encoder at 128 px (widths 64, 128, 256, 512,
    512, 512, 512, 512).

    Args:
        in_channels: input channels (6 for one dual-fisheye image in the lens-stacked layout).
        widths: channels of the first conv and of each block; ``len(widths) - 1`` blocks.

    Shapes: ``(B, in_channels, H, H)`` -> ``(B, widths[-1], H / 2^k, H / 2^k)``; ``features``
    returns every block's output (for skip connections).
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, widths[0], 3, 1, 1), nn.LeakyReLU(0.2))
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(a, b, 4, 2, 1, bias=False), nn.BatchNorm2d(b), nn.LeakyReLU(0.2))
            for a, b in itertools.pairwise(widths)
        )

    def features(self, x: Tensor) -> list[Tensor]:
        out = [self.stem(x)]
        for block in self.blocks:
            out.append(block(out[-1]))
        return out

    def forward(self, x: Tensor) -> Tensor:
        return self.features(x)[-1]


def up_block(a: int, b: int) -> nn.Sequential:
    """4x4 stride-2 transposed conv + BatchNorm + ReLU: doubles the resolution."""
    return nn.Sequential(nn.ConvTranspose2d(a, b, 4, 2, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU())
