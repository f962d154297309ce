"""``exdof demo``: the full controller on the shipped weights, one episode, in about a minute;
``exdof pretrained``: list, inspect and export shipped weights."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from exdof.errors import ConfigError, WorldError

#: The shipped weights' preset (exdof.models.pretrained.PRETRAINED_PRESET, which a test holds equal;
#: not imported here, so that the command line starts without torch).
SHIPPED = "cpu"

#: The demo's defaults: a start 15-25 cm and <= 0.3 rad from the goal in ``arm/0``; it runs an
#: evaluation episode's length (:data:`~exdof.control.episode.EPISODE_STEPS` at 2 Hz).
DEMO_WORLD, DEMO_SEED = "arm/0", 0
#: Goals: ``grasp``, the object-reaching grasp pose over an object on the desk (the object in
#: ObjNet's region of interest); ``ready``, the arm's READY pose (no object).
SCENES = ("grasp", "ready")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.control.episode import EPISODE_STEPS

    p = sub.add_parser(
        "demo",
        help="run the full controller (EnvNet + ObjNet, shipped weights) on the simulated UR3e",
        description=(
            "Build the arm/0 world, put an object on the desk, take the goal view at the grasp pose over it "
            "(object reaching's, or --scene ready: exdof.geometry.kinematics.READY), start the arm 15-25 cm and "
            "<= 0.3 rad away, and drive it back with the full controller (EnvNet far, ObjNet near, receding "
            "horizon, motion planner) at 2 Hz, on the weights shipped in the package. Writes episode.mp4, "
            "strip.png (start, goal, final view, error curve), metrics.json and the episode's records."
        ),
    )
    p.add_argument("--out", type=Path, default=Path("exdof_demo"), help="output folder (default ./exdof_demo)")
    p.add_argument("--world", default=DEMO_WORLD, help=f"an arm world (default {DEMO_WORLD})")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"seed of the start pose (default {DEMO_SEED})")
    p.add_argument("--scene", choices=SCENES, default="grasp", help="goal: over an object on the desk (grasp) or READY")
    p.add_argument("--object", default="can", help="grasp: which object (exdof.sim.objects.OBJECTS)")
    p.add_argument("--steps", type=int, default=EPISODE_STEPS, help=f"control periods (default {EPISODE_STEPS})")
    p.add_argument("--preset", default=SHIPPED, help=f"which shipped weights (default {SHIPPED})")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: the same episode on any machine; another count rounds floats "
        "differently, and a closed loop turns that into another episode)",
    )
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="controller settings over those shipped with the weights (e.g. gain=[1,1] mask_robot=false)",
    )
    p.add_argument("--no-video", action="store_true", help="skip episode.mp4")
    p.set_defaults(func=run_demo)

    q = sub.add_parser("pretrained", help="the weights shipped with exdof: list them, or export trained runs")
    qs = q.add_subparsers(dest="action", required=True, metavar="ACTION")
    ls = qs.add_parser("list", help="print the shipped runs and their provenance")
    ls.add_argument("--preset", default=SHIPPED)
    ls.set_defaults(func=run_list)
    ex = qs.add_parser("export", help="write trained runs as shipped weights (float16 safetensors + provenance)")
    ex.add_argument(
        "--runs", nargs="+", required=True, metavar="[ROLE=]RUN", help="vunet=RUN envnet=RUN objnet=RUN (or plain RUNs)"
    )
    ex.add_argument("--out", type=Path, required=True, help="e.g. src/exdof/assets/pretrained/cpu")
    ex.add_argument("--made-by", required=True, help="the command that made the runs (recorded)")
    ex.add_argument("--dtype", choices=("float16", "float32"), default="float16")
    ex.add_argument("--extra", type=Path, default=None, help="a JSON file of more provenance to record")
    ex.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="controller settings the weights run with (exdof demo uses them), e.g. gain=[0.5,1] mask_robot=true",
    )
    ex.set_defaults(func=run_export)


def run_demo(args: argparse.Namespace) -> int:
    """The demo, with torch's thread count restored afterwards (it runs in-process from tests
    and notebooks too, and the count changes every later float reduction)."""
    import torch

    before = torch.get_num_threads()
    try:
        return _demo(args)
    finally:
        torch.set_num_threads(before)


def _demo(args: argparse.Namespace) -> int:
    import torch

    import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
    from exdof.cli.common import parse_settings
    from exdof.control.episode import run_episode
    from exdof.models.pretrained import pretrained_runs, pretrained_settings

    if args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    t0 = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = pretrained_runs(args.preset)
    settings = {**pretrained_settings(args.preset), **parse_settings(args.set), "seed": args.seed}
    ctrl = _full_controller(runs, settings)
    robot, goal, start = _scene(args, ctrl.camera)
    _announce(args, settings, ctrl.config.refine_iters)
    ep = run_episode(robot, ctrl, goal, start, steps=args.steps, progress=True, seed=args.seed)
    paths, metrics = _write(args, ep, runs, settings, goal, start, t0)
    verdict = "reached" if metrics["success"] else "did not reach"
    s = ep.summary
    print(
        f"{verdict} the goal: e_p {100 * metrics['initial_e_p']:.1f} cm -> {100 * s['final_e_p']:.1f} cm, "
        f"e_r {s['final_e_r']:.3f} rad, {s['steps']} steps, {metrics['seconds']:.0f} s"
    )
    for kind in ("mp4", "strip", "metrics", "json"):
        if kind in paths:
            print(f"{kind}: {paths[kind]}")
    return 0


def _full_controller(runs: dict, settings: dict):
    """The full controller on the shipped ``runs`` with ``settings``; the VUNet serves the
    refinement (``refine_iters``) when the settings ask for it."""
    from exdof.control import make_controller

    roles = ("envnet", "objnet", "vunet") if settings.get("refine_iters") else ("envnet", "objnet")
    return make_controller("full", runs={k: runs.get(k) for k in roles}, **settings)


def _scene(args: argparse.Namespace, camera):
    """The simulated arm in ``args.world`` (seeing through ``camera``), the goal joints (the grasp
    pose over ``args.object``, placed on the desk with the other objects parked, or READY) and
    the start joints drawn from ``args.seed``: ``(robot, goal (6,), start (6,))``, rad."""
    import numpy as np

    from exdof.control import SimArm
    from exdof.control.episode import sample_start
    from exdof.eval.protocols import ObjectReaching, shared_world
    from exdof.geometry.kinematics import READY
    from exdof.sim.objects import OBJECTS

    if args.scene == "grasp" and args.object not in OBJECTS:
        raise ConfigError(f"unknown object {args.object!r}; the objects are {OBJECTS}")
    world = shared_world(args.world)  # the one the protocol's grasp pose is planned in
    if not world.has_arm:
        raise WorldError(f"world {args.world!r} has no arm: use arm/0..2 or heldout/<seed>")
    robot = SimArm(world, camera=camera)
    if args.scene == "grasp":
        origin, _, goal = ObjectReaching().grasp(args.world)  # a RobotError if out of reach
        for name in OBJECTS:
            world.park_object(name)
        world.place_object(args.object, float(origin[0]), float(origin[1]))
    else:
        goal = np.array(READY)
    return robot, goal, sample_start(robot, goal, seed=args.seed)


def _announce(args: argparse.Namespace, settings: dict, refine_iters: int) -> None:
    """Print what the demo runs: world, goal, weights, seed and the settings over the defaults."""
    where = f"over the {args.object}" if args.scene == "grasp" else "at READY"
    shown = {k: v for k, v in settings.items() if k != "seed"}
    print(
        f"exdof demo: {args.world}, goal {where}, full controller on the shipped {args.preset!r} weights, "
        f"seed {args.seed}" + (f"; settings {shown}" if shown else "")
    )
    if refine_iters:
        print("  (refine_iters: each proposal refined through the VUNet, beyond the paper; docs/control.md)")


def _write(args: argparse.Namespace, ep, runs: dict, settings: dict, goal, start, t0: float) -> tuple[dict, dict]:
    """Write the episode (records, video), ``strip.png`` and ``metrics.json`` to ``args.out``;
    returns the paths written (by kind) and the metrics (``seconds`` since ``t0``)."""
    from exdof.control.episode import write_episode
    from exdof.eval.metrics import final_success
    from exdof.provenance import provenance
    from exdof.viz import episode_strip

    out = Path(args.out)
    s = ep.summary
    meta = provenance(
        command="exdof demo",
        world=args.world,
        seed=args.seed,
        preset=args.preset,
        scene=args.scene,
        object=args.object if args.scene == "grasp" else None,
        runs={k: str(v) for k, v in runs.items()},
        controller=settings,
        goal_joints=goal.tolist(),
        start_joints=start.tolist(),
    )
    paths = write_episode(ep, out, video=not args.no_video, rerun=False, meta=meta)
    paths["strip"] = episode_strip(ep, out / "strip.png", title=f"exdof demo: full controller, {args.world}")
    metrics = {
        "final_e_p": s["final_e_p"],
        "final_e_r": s["final_e_r"],
        "initial_e_p": ep.records[0]["e_p"] if ep.records else float("nan"),
        "steps": s["steps"],
        "success": final_success(s),
        "stuck": s.get("stuck"),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    paths["metrics"] = out / "metrics.json"
    paths["metrics"].write_text(json.dumps(metrics, indent=1))
    return paths, metrics


def run_list(args: argparse.Namespace) -> int:
    from exdof.models.pretrained import pretrained_provenance, pretrained_runs

    runs, doc = pretrained_runs(args.preset), pretrained_provenance(args.preset)
    print(f"preset {args.preset!r}: {doc['bytes'] / 1e6:.1f} MB ({doc['dtype']}), made by: {doc['command']}")
    for role, path in runs.items():
        r = doc["roles"][role]
        print(f"  {role}: {path}  (step {r['step']}, seed {r['seed']}, git {(r.get('provenance') or {}).get('git')})")
    print(f"  controller settings: {doc.get('controller') or 'defaults'}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from exdof.cli.common import parse_runs, parse_settings
    from exdof.cli.pretrained import export_runs

    runs = parse_runs(args.runs)
    try:
        extra = json.loads(args.extra.read_text()) if args.extra else None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--extra {args.extra} is not valid JSON ({exc})") from exc
    controller = parse_settings(args.set)
    out = export_runs(runs, args.out, command=args.made_by, dtype=args.dtype, extra=extra, controller=controller)
    print(f"wrote {out}")
    return 0
