"""``exdof control``: one closed-loop episode of a controller on a simulated arm."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from exdof.cli.common import parse_runs
from exdof.errors import ConfigError, RobotError


def _joints(text: str | None, name: str) -> np.ndarray | None:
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
        help="run one closed-loop episode of a controller on the simulated UR3e",
        description=(
            "Drive the arm of a simulated world from a start to the view at a goal at 2 Hz and record the "
            "episode: episode.json and steps.csv (every step: actions, chosen step, policy, planner result, "
            "camera pose, errors), episode.mp4 and episode.rrd (open with `rerun EP/episode.rrd`)."
        ),
    )
    p.add_argument("--world", default="arm/0", help="an arm world: arm/0..2 or heldout/<seed> (default arm/0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="full")
    p.add_argument(
        "--runs",
        nargs="+",
        required=True,
        metavar="ROLE=DIR",
        help="trained runs, e.g. vunet=RUN envnet=RUN objnet=RUN",
    )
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


def run_control(args: argparse.Namespace) -> int:
    import torch

    import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
    from exdof.control import SimArm, make_controller
    from exdof.control.episode import run_episode, sample_start, write_episode
    from exdof.geometry.kinematics import READY
    from exdof.provenance import provenance
    from exdof.sim import make_world

    if args.steps < 1 or args.period <= 0:
        raise ConfigError(f"--steps must be >= 1 and --period > 0, got --steps {args.steps} --period {args.period}")
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {k: v for k, v in (("eta_p", args.eta_p), ("eta_r", args.eta_r)) if v is not None}
    if args.mask_robot:
        overrides["mask_robot"] = True
    if args.gain is not None:
        overrides["gain"] = tuple(args.gain)
    ctrl = make_controller(args.controller, runs=parse_runs(args.runs), seed=args.seed, device=args.device, **overrides)
    world = make_world(args.world)
    robot = SimArm(world, camera=ctrl.camera)
    goal = _joints(args.goal_joints, "goal-joints")
    goal = np.array(READY) if goal is None else goal
    start = _joints(args.start_joints, "start-joints")
    start = sample_start(robot, goal, seed=args.seed) if start is None else start
    for name, q in (("goal", goal), ("start", start)):
        if not robot.within_limits(q) or robot.in_collision(q):
            raise RobotError(
                f"the {name} joints {np.round(q, 3).tolist()} are outside the limits or in collision in "
                f"{args.world}: pick others (--{name}-joints)"
            )
    runs = parse_runs(args.runs)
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
    paths = write_episode(ep, args.out, video=not args.no_video, rerun=not args.no_rerun, meta=meta)
    s = ep.summary
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in s.items()}))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0
