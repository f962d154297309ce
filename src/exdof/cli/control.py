"""``exdof control``: one closed-loop episode of a controller on the simulated arm, or on a real
UR arm over RTDE (``--robot ur``; ``--host fake`` for the fake controller)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from exdof.cli.common import parse_runs
from exdof.errors import ConfigError, RobotError


def parse_joints(text: str | None, name: str) -> np.ndarray | None:
    """``--NAME a,b,c,d,e,f`` (rad) as ``(6,)``, or ``None``."""
    if text is None:
        return None
    try:
        q = np.array([float(v) for v in text.replace(" ", "").split(",")], dtype=np.float64)
    except ValueError as exc:
        raise ConfigError(f"--{name} must be 6 comma-separated angles in radians, got {text!r}") from exc
    if q.shape != (6,):
        raise ConfigError(f"--{name} must be 6 comma-separated angles in radians, got {len(q)}: {text!r}")
    return q


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.control.controllers import CONTROLLERS, ETA_P, ETA_R
    from exdof.control.episode import CONTROL_PERIOD, EPISODE_STEPS

    p = sub.add_parser(
        "control",
        help="run one closed-loop episode of a controller on the simulated UR3e or a real UR arm",
        description=(
            "Drive the arm from a start to the view at a goal at 2 Hz and record the episode: episode.json and "
            "steps.csv (every step: actions, chosen step, policy, planner result, camera pose, errors), "
            "episode.mp4 and episode.rrd (open with `rerun EP/episode.rrd`). --robot sim (default) drives the "
            "arm of a simulated world; --robot ur a real UR arm over RTDE (--host IP, --camera KIND:SOURCE, "
            "--goal IMAGE; docs/real-robot.md), every command checked against the safety limits first."
        ),
    )
    p.add_argument("--robot", choices=("sim", "ur"), default="sim", help="the simulated UR3e, or a real UR arm")
    p.add_argument("--world", default="arm/0", help="an arm world: arm/0..2 or heldout/<seed> (default arm/0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="full")
    p.add_argument(
        "--runs",
        nargs="+",
        default=None,
        metavar="ROLE=DIR",
        help="trained runs, e.g. vunet=RUN envnet=RUN objnet=RUN (default: the shipped weights)",
    )
    add_arm_arguments(p)
    p.add_argument("--goal", type=Path, default=None, help="--robot ur: the goal view (PNG from exdof capture-goal)")
    p.add_argument(
        "--goal-joints",
        default=None,
        help="6 comma-separated joint angles, rad (default: exdof.geometry.kinematics.READY)",
    )
    p.add_argument(
        "--start-joints",
        default=None,
        help="6 joint angles, rad (default: a random start 15-25 cm and <= 0.3 rad away)",
    )
    p.add_argument("--steps", type=int, default=EPISODE_STEPS, help=f"control periods (default {EPISODE_STEPS})")
    p.add_argument("--period", type=float, default=CONTROL_PERIOD, help=f"control period, s (default {CONTROL_PERIOD})")
    p.add_argument("--seed", type=int, default=0, help="seed of the random start and of CEM")
    p.add_argument("--eta-p", type=float, default=None, help=f"selector position threshold, m (default {ETA_P})")
    p.add_argument("--eta-r", type=float, default=None, help=f"selector rotation threshold, rad (default {ETA_R})")
    p.add_argument(
        "--mask-robot", action="store_true", help="hide the arm's own links from the policies (see ControllerConfig)"
    )
    p.add_argument(
        "--gain",
        type=float,
        nargs=2,
        default=None,
        metavar=("T", "R"),
        help="factors on the proposed translations and rotations (default 1 1; see docs/control.md)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-video", action="store_true", help="skip episode.mp4")
    p.add_argument("--no-rerun", action="store_true", help="skip episode.rrd")
    p.add_argument("--out", type=Path, required=True, help="episode folder")
    p.set_defaults(func=run_control)


#: The UR controller's RTDE port.
RTDE_PORT = 30004


def preflight(argv: list[str]) -> str | None:
    """Before anything heavy loads: with ``--robot ur --host IP`` (not ``fake``), whether the
    address answers on the RTDE port within a second; the one-line error when it does not."""
    import socket

    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--robot", default="ur" if argv[:1] != ["control"] else "sim")
    p.add_argument("--host", default=None)
    known, _ = p.parse_known_args(argv[1:])
    if known.robot != "ur" or not known.host or known.host == "fake":
        return None
    try:
        socket.create_connection((known.host, RTDE_PORT), timeout=1.0).close()
    except OSError as exc:
        return (
            f"no UR controller answers at {known.host} (RTDE port {RTDE_PORT}): {exc.strerror or exc}. Check the "
            "address, the network and that the arm is powered on and in remote control."
        )
    return None


def add_arm_arguments(p: argparse.ArgumentParser) -> None:
    """The real arm's flags (``--robot ur``), shared by ``control`` and the ``robot`` commands."""
    g = p.add_argument_group("real arm (--robot ur)")
    g.add_argument("--host", default=None, help="the UR controller's address, or 'fake' (the fake RTDE controller)")
    g.add_argument(
        "--camera",
        default=None,
        help="KIND:SOURCE: theta-s:/dev/video0, theta-z1:/dev/video2, equirect:pano.mp4; sim with --host fake",
    )
    g.add_argument("--camera-file", default=None, help="the camera's calibration (exdof calibrate-camera)")
    g.add_argument("--model", default="ur3e", help="the UR model: ur3e (default), ur5e, ur10e, ur16e")
    g.add_argument("--safety", default=None, help="safety limits JSON (default: conservative; docs/real-robot.md)")
    g.add_argument("--mount", default=None, help="JSON with the measured T_flange_from_camera (4x4, m)")
    g.add_argument("--dry-run", action="store_true", help="plan, check and record every step, move nothing")
    g.add_argument("--yes", action="store_true", help="do not ask before the first motion")


def arm_from_args(args: argparse.Namespace, size: int, start: np.ndarray | None = None):
    """The :class:`~exdof.hardware.URArm` of ``--host``, ``--camera``, ... (the fake starts at ``start``)."""
    from exdof.hardware.setup import ArmSettings, open_arm

    if not args.host or not args.camera:
        raise ConfigError("a real arm needs --host (IP or fake) and --camera (KIND:SOURCE; sim with --host fake)")
    settings = ArmSettings(
        host=args.host,
        camera=args.camera,
        camera_file=args.camera_file,
        model=args.model,
        safety=args.safety,
        mount=args.mount,
        world=args.world,
        joints=None if start is None else tuple(start),
        dry_run=args.dry_run,
    )
    return open_arm(settings, size=size, confirm=None if args.yes else _ask)


def _ask(text: str) -> bool:
    """Ask on the terminal before the first motion."""
    reply = input(f"{text}\nMove the arm? Keep a hand on the emergency stop. [y/N] ")
    return reply.strip().lower() in ("y", "yes")


def _runs(args: argparse.Namespace) -> dict:
    """The runs ``--runs`` names, or the shipped weights that ``--controller`` uses."""
    from exdof.control.controllers import NEEDS, OPTIONAL
    from exdof.models.pretrained import pretrained_runs

    if args.runs:
        return parse_runs(args.runs)
    return {r: d for r, d in pretrained_runs().items() if r in NEEDS[args.controller] + OPTIONAL[args.controller]}


def _controller(args: argparse.Namespace, runs: dict | None = None):
    """The controller of ``args`` on ``runs`` (default :func:`_runs`); returns it and its runs."""
    from exdof.control import make_controller

    overrides = {k: v for k, v in (("eta_p", args.eta_p), ("eta_r", args.eta_r)) if v is not None}
    if args.mask_robot:
        overrides["mask_robot"] = True
    if args.gain is not None:
        overrides["gain"] = tuple(args.gain)
    runs = _runs(args) if runs is None else runs
    ctrl = make_controller(args.controller, runs=runs, seed=args.seed, device=args.device, **overrides)
    return ctrl, runs


def run_control(args: argparse.Namespace) -> int:
    if args.robot == "ur":
        return _run_real(args)
    return _run_sim(args)


def _run_sim(args: argparse.Namespace) -> int:
    import torch

    import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
    from exdof.control import SimArm
    from exdof.control.episode import run_episode, sample_start
    from exdof.geometry.kinematics import READY
    from exdof.provenance import provenance
    from exdof.sim import make_world

    if args.steps < 1 or args.period <= 0:
        raise ConfigError(f"--steps must be >= 1 and --period > 0, got --steps {args.steps} --period {args.period}")
    if args.threads:
        torch.set_num_threads(args.threads)
    ctrl, runs = _controller(args)
    world = make_world(args.world)
    robot = SimArm(world, camera=ctrl.camera)
    goal = parse_joints(args.goal_joints, "goal-joints")
    goal = np.array(READY) if goal is None else goal
    start = parse_joints(args.start_joints, "start-joints")
    start = sample_start(robot, goal, seed=args.seed) if start is None else start
    for name, q in (("goal", goal), ("start", start)):
        if not robot.within_limits(q) or robot.in_collision(q):
            raise RobotError(
                f"the {name} joints {np.round(q, 3).tolist()} are outside the limits or in collision in "
                f"{args.world}: pick others (--{name}-joints)"
            )
    ep = run_episode(robot, ctrl, goal, start, steps=args.steps, period=args.period, predict=True, progress=True)
    meta = provenance(
        command="exdof control",
        world=args.world,
        controller=args.controller,
        runs={k: str(v) for k, v in runs.items()},
        goal_joints=goal.tolist(),
        start_joints=start.tolist(),
        seed=args.seed,
        period=args.period,
        config=ctrl.config.__dict__,
    )
    _write(ep, args, meta)
    return 0


def _write(ep, args: argparse.Namespace, meta: dict) -> dict:
    """Write the episode's files to ``--out`` and print its summary and paths; returns the summary."""
    from exdof.control.episode import write_episode

    paths = write_episode(ep, args.out, video=not args.no_video, rerun=not args.no_rerun, meta=meta)
    s = ep.summary
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in s.items()}))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return s


def _run_real(args: argparse.Namespace) -> int:
    """One episode on a real UR arm (or the fake): the goal from ``--goal`` (or ``--goal-joints``:
    the arm goes there to take it), the start where the arm is (or ``--start-joints``)."""
    import torch

    from exdof.control.episode import run_episode
    from exdof.hardware.cameras import check_camera
    from exdof.hardware.goals import read_goal
    from exdof.models.io import read_model_json
    from exdof.provenance import provenance

    if args.steps < 1 or args.period <= 0:
        raise ConfigError(f"--steps must be >= 1 and --period > 0, got --steps {args.steps} --period {args.period}")
    if (args.goal is None) == (args.goal_joints is None):
        raise ConfigError("--robot ur needs one goal: --goal IMAGE (exdof capture-goal) or --goal-joints")
    if args.dry_run and (args.goal_joints is not None or (args.start_joints is not None and args.host != "fake")):
        raise ConfigError(
            "--dry-run moves nothing, so the arm cannot go to --goal-joints or --start-joints: give --goal IMAGE "
            "and start where the arm is"
        )
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = _runs(args)
    cfg = read_model_json(next(iter(runs.values())))["config"]
    size = int((cfg.get("camera") or {}).get("size", cfg["size"]))
    start = parse_joints(args.start_joints, "start-joints")
    goal_joints = parse_joints(args.goal_joints, "goal-joints")
    goal = read_goal(args.goal, size) if args.goal is not None else None
    # The arm first: a wrong address fails at once, before the networks load.
    arm = arm_from_args(args, size, start=start if args.host == "fake" else None)
    try:
        ctrl, runs = _controller(args, runs)
        check_camera(arm.camera, ctrl.camera)
        ep = run_episode(
            arm,
            ctrl,
            goal_joints,
            start,
            steps=args.steps,
            period=args.period,
            predict=True,
            progress=True,
            goal_image=None if goal is None else goal.image,
            target_pose=None if goal is None else goal.camera_pose,
        )
    finally:
        arm.close()
    meta = provenance(
        command="exdof control",
        robot="ur",
        host=args.host,
        camera=args.camera,
        dry_run=args.dry_run,
        controller=args.controller,
        runs={k: str(v) for k, v in runs.items()},
        goal=str(args.goal) if args.goal else None,
        goal_joints=None if goal_joints is None else goal_joints.tolist(),
        start_joints=None if start is None else start.tolist(),
        seed=args.seed,
        period=args.period,
        safety=repr(arm.safety),
        T_flange_from_camera=arm.T_flange_from_camera.tolist(),
        trajectories=len(arm.trajectories),
        config=ctrl.config.__dict__,
    )
    s = _write(ep, args, meta)
    if s["stopped"]:
        print(f"the episode ended: {s['stopped']}")
    return 0 if not s["stopped"] else 1
