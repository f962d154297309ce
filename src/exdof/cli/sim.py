"""``exdof sim``: the simulator's commands (``preview``, ``collect``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from exdof.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.sim.collect import RATE_HZ, SIZE
    from exdof.sim.wheeled import CAMERA_HEIGHT

    p = sub.add_parser("sim", help="the MuJoCo simulator: worlds, robots, data")
    ssub = p.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    pv = ssub.add_parser(
        "preview",
        help="camera views and a top-down map of a world",
        description="Render dual-fisheye views of a world (wheeled/<seed>, arm/0..2, heldout/<seed>) and its map.",
    )
    pv.add_argument("--world", default="arm/0", help="world name (default arm/0)")
    pv.add_argument("--size", type=int, default=SIZE, help=f"pixels per lens (default {SIZE})")
    pv.add_argument("-o", "--out", type=Path, required=True, help="output figure (.png)")
    pv.set_defaults(func=run_preview)
    co = ssub.add_parser(
        "collect",
        help="collect simulated data into a dataset (one episode per world; resumable)",
        description="Collect --frames frames per world of the wheeled robot's explorer or the arm's random reaching "
        "into the dataset DIR. Worlds whose episode is already there are skipped, so a stopped run resumes "
        "(with --carry, per episode of the world).",
    )
    co.add_argument("--robot", choices=("wheeled", "arm"), required=True)
    co.add_argument("--worlds", nargs="+", required=True, help="world names, e.g. wheeled/0 wheeled/1")
    co.add_argument("--frames", type=int, required=True, help="frames per world")
    co.add_argument("--out", type=Path, required=True, help="dataset folder")
    co.add_argument("--size", type=int, default=SIZE, help=f"pixels per lens (default {SIZE})")
    co.add_argument("--seed", type=int, default=0)
    co.add_argument("--workers", type=int, default=1, help="worker processes (one world each at a time)")
    co.add_argument("--rate", type=float, default=RATE_HZ, help=f"recording rate, Hz (default {RATE_HZ:g}, like GS4)")
    co.add_argument("--camera-height", type=float, help=f"wheeled: camera above the floor, m (default {CAMERA_HEIGHT})")
    co.add_argument("--camera-pitch", type=float, help="wheeled: camera pitched down, rad (default 0)")
    co.add_argument(
        "--near-obstacles",
        type=float,
        default=0.0,
        help="wheeled: the share of the explorer's goals next to walls and furniture (default 0)",
    )
    _add_carry_options(co)
    co.set_defaults(func=run_collect)
    sm = ssub.add_parser(
        "self-mask",
        help="the simulated UR3e's self-view mask (for training policies: --self-mask-file)",
        description="Render the pixels where the simulated UR3e's flange, gripper and camera holder show in its "
        "own camera (rigid with it: one mask for every configuration) into a PNG (255: the robot) or .npy.",
    )
    sm.add_argument("--size", type=int, default=128, help="pixels per lens (default 128; resized to a run's)")
    sm.add_argument("--world", default="arm/0", help="an arm world (default arm/0; the mask is the same in all)")
    sm.add_argument("-o", "--out", type=Path, required=True, help="output file (.png or .npy)")
    sm.set_defaults(func=run_self_mask)


def _add_carry_options(co: argparse.ArgumentParser) -> None:
    """``exdof sim collect``'s options of a carried object (:class:`~exdof.sim.carry.CarryConfig`)."""
    co.add_argument(
        "--carry",
        type=int,
        metavar="FRAMES",
        help="wheeled: an object rides before the camera and wanders against the scene, the odometry is the "
        "object's (ObjNet's data, exdof.sim.carry); episodes of FRAMES frames, one object each",
    )
    co.add_argument(
        "--carry-still",
        type=float,
        default=0.0,
        metavar="P",
        help="with --carry: the share of episodes in which the robot stands still while the object wanders",
    )
    co.add_argument(
        "--carry-tray",
        action="store_true",
        help="with --carry: where the robot stands still or creeps, the object stands on a tray fixed in the world",
    )
    co.add_argument(
        "--carry-pace",
        type=float,
        default=1.0,
        metavar="S",
        help="with --carry: in the other episodes the robot's motion scaled to S of the explored one (default 1)",
    )
    co.add_argument(
        "--carry-still-pace",
        type=float,
        default=0.0,
        metavar="S",
        help="with --carry-still: in those episodes the robot creeps at S of its explored motion while the object "
        "stays where it was placed in the world (default 0: the robot stands still)",
    )
    co.add_argument(
        "--carry-radius", type=float, default=0.08, help="with --carry: how far the object wanders, m (default 0.08)"
    )


def run_collect(args: argparse.Namespace) -> int:
    from exdof.sim.carry import CarryConfig
    from exdof.sim.collect import collect
    from exdof.sim.wheeled import CAMERA_HEIGHT, camera_mount

    try:
        mount = args.camera_height is not None or args.camera_pitch is not None
        if mount and args.robot != "wheeled":
            raise ConfigError(f"--camera-height and --camera-pitch are for the wheeled robot, not --robot {args.robot}")
        height = CAMERA_HEIGHT if args.camera_height is None else args.camera_height
        T_c = camera_mount(height, args.camera_pitch or 0.0) if mount else None
        results = collect(
            args.robot,
            args.worlds,
            args.frames,
            args.out,
            args.size,
            args.seed,
            args.workers,
            args.rate,
            T_c,
            args.near_obstacles,
            carry=None
            if args.carry is None
            else CarryConfig(
                segment=args.carry,
                still=args.carry_still,
                radius=args.carry_radius,
                pace=args.carry_pace,
                tray=args.carry_tray,
                still_pace=args.carry_still_pace,
            ),
        )
    except ValueError as exc:  # the ValueError-kind ExdofErrors (ConfigError, WorldError, ...); others reach main
        raise SystemExit(f"exdof sim collect: error: {exc}") from None
    for world, what in results.items():
        print(f"{world}: {what}")
    print(args.out)
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from exdof.sim import make_world  # MuJoCo only when a sim command runs (not at parse time)
    from exdof.sim.preview import preview_figure

    if args.size < 8:
        raise ConfigError(f"--size must be at least 8 pixels per lens, got {args.size}")
    try:
        world = make_world(args.world)
    except ValueError as exc:  # the ValueError-kind ExdofErrors (ConfigError, WorldError, ...); others reach main
        raise SystemExit(f"exdof sim preview: error: {exc}") from None
    print(preview_figure(world, args.out, size=args.size))
    return 0


def run_self_mask(args: argparse.Namespace) -> int:
    from exdof.assets import render_self_mask
    from exdof.models.masks import write_mask_file

    if args.size < 8:
        raise ConfigError(f"--size must be at least 8 pixels per lens, got {args.size}")
    try:
        mask = render_self_mask(args.size, args.world)
    except ValueError as exc:  # the ValueError-kind ExdofErrors (WorldError, ...); others reach main
        raise SystemExit(f"exdof sim self-mask: error: {exc}") from None
    path = write_mask_file(mask, args.out)
    print(
        f"{path}: {mask.mean():.1%} of the image ({mask[:, : args.size].mean():.1%} of the front lens, "
        f"{mask[:, args.size :].mean():.1%} of the back)"
    )
    return 0
