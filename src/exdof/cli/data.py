"""``exdof data``: dataset commands (``check``, ``import``, ``export``, ``info``, ``preview``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="datasets: check checksums, import other formats")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    c = dsub.add_parser("check", help="verify every episode's checksums; exit 1 if anything is corrupt or missing")
    c.add_argument("dir", type=Path, help="dataset folder")
    c.set_defaults(func=run_check)
    add_import_parser(dsub)
    inf = dsub.add_parser("info", help="counts, durations, and (with -o) a figure of frames and trajectories")
    inf.add_argument("dir", type=Path)
    inf.add_argument("-o", "--out", type=Path, default=None, help="figure of sample frames and trajectories")
    inf.set_defaults(func=run_info)
    pv = dsub.add_parser("preview", help="one sample before and after VCR, with its 3-DoF and 6-DoF actions")
    pv.add_argument("dir", type=Path)
    pv.add_argument("-o", "--out", type=Path, required=True)
    pv.add_argument("--index", type=int, default=0, help="which window")
    pv.add_argument("--seed", type=int, default=0, help="seed of the virtual rotation")
    pv.set_defaults(func=run_preview)


def run_check(args: argparse.Namespace) -> int:
    from exdof.data import Dataset, check_dataset

    problems, notes = check_dataset(args.dir)
    for n in notes:
        print(f"note: {n}")
    for p in problems:
        print(f"error: {p}")
    n = len(Dataset(args.dir))
    print(f"{args.dir}: {n} episodes, {len(problems)} problems")
    return 1 if problems else 0


def add_import_parser(dsub: argparse._SubParsersAction) -> None:
    from exdof.data.importers import IMPORT_RATE_HZ, IMPORT_SIZE

    im = dsub.add_parser("import", help="import gnm folders, raw theta video/frames, or equirect images/video")
    im.add_argument("kind", choices=("gnm", "theta", "equirect", "lerobot"))
    im.add_argument("src", type=Path, help="source folder or video")
    im.add_argument("--out", type=Path, required=True, help="dataset folder")
    im.add_argument("--csv", type=Path, default=None, help="theta/equirect: 'timestamp, v, omega' per frame")
    im.add_argument(
        "--size", type=int, default=None, help=f"pixels per lens (default {IMPORT_SIZE}; lerobot: the video's)"
    )
    im.add_argument(
        "--rate",
        type=float,
        default=IMPORT_RATE_HZ,
        help=f"frame rate in Hz when the source has no times (default {IMPORT_RATE_HZ:g})",
    )
    im.add_argument(
        "--layout", default="dualfisheye", choices=("dualfisheye", "theta", "equirect"), help="gnm: the images' layout"
    )
    lr = im.add_argument_group("lerobot (a LeRobot v3.0 dataset of a wheeled robot with a 360 camera)")
    lr.add_argument("--camera", default=None, help="the video feature of the 360 view (default: exdof's key)")
    lr.add_argument("--projection", choices=("dualfisheye", "equirect"), default="dualfisheye")
    lr.add_argument("--odometry", default=None, help="a feature of planar poses (x, y, yaw)")
    lr.add_argument("--base-velocity", default=None, help="a feature of (v, omega), integrated from the origin")
    lr.add_argument("--camera-height", type=float, default=0.9, help="the camera's height above the floor, m")
    im.set_defaults(func=run_import)
    ex = dsub.add_parser("export", help="export a dataset in another format (lerobot: LeRobot v3.0)")
    ex.add_argument("kind", choices=("lerobot",))
    ex.add_argument("src", type=Path, help="exdof dataset folder")
    ex.add_argument("--out", type=Path, required=True, help="the LeRobot dataset folder (new)")
    ex.add_argument(
        "--mode",
        choices=("gs-", "gs+", "arm"),
        default=None,
        help="gs- (as recorded), gs+ (VCR), arm (default: by robot)",
    )
    ex.add_argument("--repo-id", default=None, help="the dataset's name on the Hub (recorded in meta/exdof.json)")
    ex.add_argument("--seed", type=int, default=0, help="gs+: seed of the episodes' virtual rotations")
    ex.add_argument(
        "--pix-fmt",
        choices=("yuv444p", "yuv420p"),
        default="yuv444p",
        help="video colour: yuv444p (full, default) or yuv420p (plays in browsers, half the colour resolution)",
    )
    ex.set_defaults(func=run_export)


def run_import(args: argparse.Namespace) -> int:
    from exdof.data.importers import IMPORT_SIZE, import_equirect, import_gnm, import_theta

    if args.kind == "lerobot":
        from exdof.data.lerobot import IMAGE_KEY, import_lerobot

        names = import_lerobot(
            args.src,
            args.out,
            camera=args.camera or IMAGE_KEY,
            projection=args.projection,
            odometry=args.odometry,
            base_velocity=args.base_velocity,
            size=args.size,
            camera_height=args.camera_height,
        )
    elif args.kind == "gnm":
        names = import_gnm(args.src, args.out, size=args.size or IMPORT_SIZE, rate_hz=args.rate, layout=args.layout)
    elif args.kind == "theta":
        names = import_theta(args.src, args.out, args.csv, size=args.size or IMPORT_SIZE, rate_hz=args.rate)
    else:
        names = import_equirect(args.src, args.out, args.csv, size=args.size or IMPORT_SIZE, rate_hz=args.rate)
    print(f"{args.out}: {len(names)} episodes imported" + (f" ({', '.join(names)})" if names else ""))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from exdof.data import Dataset
    from exdof.data.lerobot import export_lerobot

    mode = args.mode or ("arm" if Dataset(args.src).meta.get("robot") == "arm" else "gs-")
    info = export_lerobot(args.src, args.out, mode=mode, repo_id=args.repo_id, seed=args.seed, pix_fmt=args.pix_fmt)
    n, frames = info["total_episodes"], info["total_frames"]
    print(f"{args.out}: LeRobot {info['codebase_version']}, {n} episodes, {frames} frames ({mode})")
    return 0


def run_info(args: argparse.Namespace) -> int:
    from exdof.data.report import dataset_info, info_figure

    info = dataset_info(args.dir)
    print(
        f"{info['root']}: {info['robot']} data, {info['episodes']} episodes, {info['frames']} frames "
        f"({info['seconds'] / 60:.1f} min at {info['rate_hz']} Hz), camera travelled {info['metres']:.1f} m, "
        f"2x{info['size']}x{info['size']} px"
    )
    for e in info["per_episode"]:
        print(f"  {e['episode']}: {e['frames']} frames, {e['seconds']:.0f} s, {e['metres']:.1f} m ({e['world']})")
    if args.out:
        print(info_figure(args.dir, args.out))
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from exdof.data.report import preview_figure

    print(preview_figure(args.dir, args.out, index=args.index, seed=args.seed))
    return 0
