"""``exdof capture-goal``, ``exdof record`` and ``exdof calibrate-camera``: a real UR arm's goal
views, Arm data and camera calibration (docs/real-robot.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from exdof.cli.control import add_arm_arguments, arm_from_args, parse_joints
from exdof.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser(
        "capture-goal",
        help="take a goal view on a real arm (goal.png and goal.json: joints and camera pose)",
        description="Take the camera's view where the arm is (or after moving to --joints) as an episode's goal.",
    )
    _common(g)
    g.add_argument("--joints", default=None, help="6 joint angles (rad) to move to first")
    g.add_argument("--out", type=Path, required=True, help="the goal image (PNG); its .json is written beside it")
    g.set_defaults(func=run_capture_goal)

    r = sub.add_parser(
        "record",
        help="record Arm data on a real arm: random reachable poses inside the safety limits",
        description=(
            "Move the arm toward random reachable camera poses inside its safety limits, as the paper's Arm "
            "data, and record the view, camera pose and joints at --rate Hz (stop-and-go) into a dataset."
        ),
    )
    _common(r)
    r.add_argument("--frames", type=int, default=1000)
    r.add_argument("--rate", type=float, default=3.0, help="frames per second of motion (default 3)")
    r.add_argument("--name", default=None, help="the episode's name (default: ur-seedN)")
    r.add_argument("--out", required=True, help="the dataset folder")
    r.set_defaults(func=run_record)

    c = sub.add_parser(
        "calibrate-camera",
        help="find a dual-fisheye camera's image circles in one frame and write its camera file",
        description="Find the two image circles of a raw dual-fisheye frame (THETA S) and write the camera file.",
    )
    c.add_argument("--camera", required=True, help="KIND:SOURCE of a dualfisheye camera, e.g. theta-s:/dev/video0")
    c.add_argument("--size", type=int, default=64, help="pixels per lens of the views (the runs')")
    c.add_argument("--lens-fov", type=float, default=None, help="one lens' field of view, deg (default THETA's 202)")
    c.add_argument("--out", type=Path, required=True, help="the camera file (JSON)")
    c.set_defaults(func=run_calibrate)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", choices=("ur",), default="ur")
    p.add_argument("--world", default="arm/0", help="--host fake: the simulated world standing in for the cell")
    p.add_argument("--size", type=int, default=64, help="pixels per lens of the views (default 64, the runs')")
    p.add_argument("--seed", type=int, default=0)
    add_arm_arguments(p)


def run_capture_goal(args: argparse.Namespace) -> int:
    from exdof.hardware.goals import Goal, write_goal

    q = parse_joints(args.joints, "joints")
    arm = arm_from_args(args, args.size)
    try:
        if q is not None:
            arm.reset(q)
        goal = Goal(arm.image(), arm.joints, arm.camera_pose)
    finally:
        arm.close()
    meta = {"camera": arm.camera.to_dict(), "T_flange_from_camera": arm.T_flange_from_camera.tolist()}
    for path in write_goal(goal, args.out, meta=meta):
        print(f"wrote {path}")
    return 0


def run_record(args: argparse.Namespace) -> int:
    from exdof.hardware.record import record_arm

    if args.dry_run:
        raise ConfigError("record moves the arm to take its views: --dry-run records nothing")
    arm = arm_from_args(args, args.size)
    try:
        res = record_arm(arm, args.out, args.frames, args.name or f"ur-seed{args.seed}", args.rate, args.seed)
    finally:
        arm.close()
    print(json.dumps(res.__dict__))
    return 0 if res.stopped is None else 1


def run_calibrate(args: argparse.Namespace) -> int:
    from exdof.hardware.cameras import CAMERA_KINDS, THETA_FOV_DEG, VideoSource, calibrate, save_camera_file

    kind, _, source = args.camera.partition(":")
    if CAMERA_KINDS.get(kind) != "dualfisheye" or not source:
        raise ConfigError(
            f"calibrate-camera takes a dual-fisheye camera (theta-s:SOURCE, dualfisheye:SOURCE), got {args.camera!r}"
        )
    video = VideoSource(source)
    try:
        frame = video.read()
    finally:
        video.close()
    doc = calibrate(frame, args.size, args.lens_fov or THETA_FOV_DEG)
    save_camera_file(doc, args.out)
    (lx, ly, lr), (rx, ry, rr) = doc["circles"]
    print(f"circles: front ({lx:.1f}, {ly:.1f}) r {lr:.1f} px, back ({rx:.1f}, {ry:.1f}) r {rr:.1f} px")
    print(f"wrote {args.out}")
    return 0
