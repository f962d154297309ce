"""``exdof vcr``: virtually rotate a dual-fisheye image, or draw a grid of rotations."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

#: The shipped example image (exdof.assets.EXAMPLE_IMAGE; not imported here, so that the command
#: line starts without torch).
EXAMPLE_IMAGE = Path(__file__).resolve().parents[1] / "assets" / "example_dualfisheye.png"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vcr",
        help="virtual camera rotation of a dual-fisheye image",
        description=(
            "Rotate a dual-fisheye image (W = 2H, front lens left, back lens right) virtually: the output is "
            "the image the camera would have taken rotated by (roll, pitch, yaw), R = Rz(yaw) Ry(pitch) Rx(roll), "
            "in the camera body frame (x forward, y left, z up). Without IMAGE, the shipped example is used."
        ),
    )
    p.add_argument("image", nargs="?", type=Path, default=EXAMPLE_IMAGE, help="input dual-fisheye image")
    p.add_argument("--roll", type=_degrees, default=0.0, help="roll in degrees (about x, forward)")
    p.add_argument("--pitch", type=_degrees, default=0.0, help="pitch in degrees (about y, left)")
    p.add_argument("--yaw", type=_degrees, default=0.0, help="yaw in degrees (about z, up)")
    p.add_argument("--grid", action="store_true", help="write a figure of several rotations instead")
    p.add_argument("--fov", type=_fov, default=180.0, help="per-lens field of view in degrees (default 180)")
    p.add_argument("--lens", default="equidistant", help="lens model: equidistant, equisolid, stereographic, ...")
    p.add_argument("-o", "--out", type=Path, required=True, help="output PNG")
    p.set_defaults(func=run)


def _degrees(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an angle in degrees: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"angles must be finite, got {text!r}")
    return value


def _fov(text: str) -> float:
    value = _degrees(text)
    if not 90.0 <= value <= 360.0:
        raise argparse.ArgumentTypeError(f"fov must be between 90 and 360 degrees, got {value:g}")
    return value


def run(args: argparse.Namespace) -> int:
    import torch

    from exdof.geometry import DualFisheye, rpy_to_matrix
    from exdof.images import check_dual_fisheye_shape, read_image, write_image
    from exdof.viz import vcr_grid_figure

    image = read_image(args.image)
    size = check_dual_fisheye_shape(image, source=str(args.image))
    cam = DualFisheye(size, fov=math.radians(args.fov), lens=args.lens)
    if args.grid:
        path = vcr_grid_figure(image, cam, args.out)
    else:
        rpy = torch.tensor([args.roll, args.pitch, args.yaw], dtype=torch.float64).deg2rad()
        path = write_image(args.out, cam.rotate(image, rpy_to_matrix(rpy).float()))
    print(path)
    return 0
