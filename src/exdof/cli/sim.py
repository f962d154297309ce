"""``exdof sim``: the simulator's commands (``preview``; ``collect`` follows with the dataset format)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the MuJoCo simulator: worlds, robots, data")
    ssub = p.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    pv = ssub.add_parser(
        "preview",
        help="camera views and a top-down map of a world",
        description="Render dual-fisheye views of a world (wheeled/<seed>, arm/0..2, heldout/<seed>) and its map.",
    )
    pv.add_argument("--world", default="arm/0", help="world name (default arm/0)")
    pv.add_argument("--size", type=int, default=128, help="pixels per lens (default 128)")
    pv.add_argument("-o", "--out", type=Path, required=True, help="output figure (.png)")
    pv.set_defaults(func=run_preview)


def run_preview(args: argparse.Namespace) -> int:
    from exdof.sim import make_world  # MuJoCo only when a sim command runs
    from exdof.sim.preview import preview_figure

    if args.size < 8:
        raise SystemExit("exdof sim preview: error: --size must be at least 8 pixels")
    try:
        world = make_world(args.world)
    except ValueError as exc:
        raise SystemExit(f"exdof sim preview: error: {exc}") from None
    print(preview_figure(world, args.out, size=args.size))
    return 0
