"""``exdof eval``: the paper's evaluation protocols over many trials, and their report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from exdof.errors import ConfigError

_EPILOG = """\
methods: envnet (the paper's MPC / "Ours (EnvNet)"), full (EnvNet + ObjNet), il, ro, each as
NAME:DATA with a manifest cell (e.g. envnet:gs+ ro:arm), or NAME with --runs; and the built-in
bounds oracle (the true relative pose through the same planner) and still (never moves).

examples:
  exdof eval pose-reaching --manifest manifest.json --methods envnet:gs+ envnet:gs- oracle still \\
      --worlds arm/0 arm/1 arm/2 heldout/0 --trials 250 --out out/pose
  exdof eval object-reaching --manifest manifest.json --methods envnet:gs+ full:gs+ --trials 500 --out out/obj
  exdof eval report out/pose -o out/pose/report.md
Rerunning a command with the same --out resumes: finished trials are skipped.
"""


_THREADS = "torch threads per trial (default: all cores for RO and refinement, else 1)"
_WORKERS = "local worker processes (default: as many as the trials' threads leave cores for; 0: this process)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.control.episode import CONTROL_PERIOD, EPISODE_STEPS
    from exdof.eval.protocols import SIM_WORLDS, TRIALS, ObjectReaching, PoseReaching
    from exdof.eval.runner import EvalConfig

    p = sub.add_parser(
        "eval",
        help="run the evaluation protocols (pose reaching, object reaching) and write their report",
        description="Evaluate controllers over many seeded trials (paper Sec. V-D) and report Tables I and II.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    esub = p.add_subparsers(dest="eval_command", required=True, metavar="PROTOCOL|report")
    for name, text in (
        ("pose-reaching", "random pose reaching (Table I): start and target from recorded arm motion"),
        ("object-reaching", "object reaching (Table II): the object displaced after the goal image"),
    ):
        fmt = argparse.RawDescriptionHelpFormatter
        q = esub.add_parser(name, help=text, description=text, epilog=_EPILOG, formatter_class=fmt)
        q.add_argument("--methods", nargs="+", required=True, metavar="METHOD[:DATA]")
        q.add_argument("--manifest", type=Path, help="JSON: controller -> data -> {role: run folder}")
        q.add_argument("--runs", nargs="+", default=[], metavar="ROLE=DIR", help="runs for methods given without :DATA")
        # Unset options take EvalConfig's defaults (and the protocol's).
        q.add_argument("--worlds", nargs="+", help=f"default: {' '.join(SIM_WORLDS)} (Sim)")
        q.add_argument("--trials", type=int, help=f"trials per world (default {TRIALS})")
        q.add_argument("--seed", type=int, help=f"the evaluation seed (default {EvalConfig.seed})")
        q.add_argument("--steps", type=int, help=f"control steps per trial (default {EPISODE_STEPS})")
        q.add_argument("--period", type=float, help=f"control period, s (default {CONTROL_PERIOD})")
        q.add_argument("--threads", type=int, help=_THREADS)
        q.add_argument("--workers", type=int, help=_WORKERS)
        q.add_argument("--ray", metavar="ADDRESS", help="run trials as Ray tasks: 'auto', ray://HOST:PORT or 'local'")
        q.add_argument("--record", type=int, default=1, help="record N trials per method and world")
        q.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="e.g. mask_robot=true")
        if name == "pose-reaching":
            lo, hi = PoseReaching.distance
            q.add_argument("--distance", type=float, nargs=2, metavar=("MIN", "MAX"), help=f"m (default {lo} {hi})")
            q.add_argument("--max-angle", type=float, help=f"rad (default {PoseReaching.max_angle})")
        else:
            x, y = ObjectReaching.range_x, ObjectReaching.range_y
            q.add_argument("--range", type=float, nargs=2, metavar=("X", "Y"), help=f"m (default {x} {y})")
        q.add_argument("--out", type=Path, required=True)
        q.add_argument("--no-progress", action="store_true")
        q.set_defaults(func=_run, protocol=name)
    _add_open_loop(esub)
    r = esub.add_parser("report", help="write the report (tables, intervals, figures) of an evaluation folder")
    r.add_argument("dirs", nargs="+", type=Path, help="evaluation folders (their trials.parquet are combined)")
    r.add_argument("-o", "--out", type=Path, help="the Markdown file (default: DIR/report.md)")
    r.set_defaults(func=_report)
    _add_compare(esub)
    _add_export(esub)


def _add_open_loop(esub: argparse._SubParsersAction) -> None:
    from exdof.control.controllers import REFINE_ITERS
    from exdof.data.samples import MODES

    o = esub.add_parser(
        "open-loop",
        help="compare policies' actions with recorded motion of any dataset (a transfer check)",
        description=(
            "Feed each policy goal pairs (I(0), I(i)) from DATA (e.g. the target robot's own recordings) and compare "
            "its a(i) (for absolute outputs, its first action) with the recorded relative pose per DoF: "
            "correlation, slope (1: right scale) and RMSE. "
            "A policy that reads its wheeled validation data well and the arm's poorly has a transfer gap."
        ),
    )
    o.add_argument("--runs", nargs="+", required=True, metavar="[LABEL=]RUN", help="policy run or checkpoint folders")
    o.add_argument("--data", type=Path, required=True, help="a dataset folder (exdof layout)")
    # Unset options take open_loop()'s defaults.
    d = open_loop_defaults()
    o.add_argument("--mode", choices=MODES, help=f"pair sampling (default {d['mode']})")
    o.add_argument("--pairs", type=int, help=f"goal pairs drawn (default {d['pairs']})")
    o.add_argument("--max-angle", type=float, default=None, help="keep pairs with every |rotation| below (rad)")
    o.add_argument("--max-distance", type=float, default=None, help="keep pairs with translation below (m)")
    o.add_argument("--seed", type=int, help=f"the seed of the pair draws (default {d['seed']})")
    o.add_argument("--vunet", type=Path, help="a depth VUNet run: also score each action refined through it")
    o.add_argument(
        "--refine-iters",
        type=int,
        default=None,
        help=f"Adam steps of the refinement (with --vunet; default {REFINE_ITERS})",
    )
    o.add_argument("--refine-lr", type=float, help=f"Adam step size of the refinement (default {d['refine_lr']})")
    o.add_argument("--derotate", type=int, metavar="K", help="the policies' de-rotated looks (default: as trained)")
    o.add_argument(
        "--ensemble",
        type=int,
        metavar="K",
        help="the policies' copies of both inputs turned by K fixed rotations, read back and averaged (default: none)",
    )
    o.add_argument(
        "--pure-rotation",
        type=float,
        metavar="RAD",
        help="also feed goals that are the current view rotated (VCR) up to RAD: is a rotation read as one, "
        "or partly as a translation?",
    )
    o.add_argument("--out", type=Path, help="write open_loop.json and open_loop.png here")
    o.set_defaults(func=_open_loop)


def _add_export(esub: argparse._SubParsersAction) -> None:
    x = esub.add_parser(
        "export",
        help="an evaluation's recorded trials as a LeRobot v3.0 dataset (for LeRobot's tools and viewer)",
        description="One episode per recorded trial (exdof eval ... --record N): the views as seen, the camera "
        "pose as state, the executed motion as action, the errors and joints per step.",
    )
    x.add_argument("kind", choices=("lerobot",))
    x.add_argument("dir", type=Path, help="the evaluation folder")
    x.add_argument("--out", type=Path, required=True, help="the LeRobot dataset folder (new)")
    x.set_defaults(func=_export)


def _add_compare(esub: argparse._SubParsersAction) -> None:
    c = esub.add_parser(
        "compare",
        help="paired effects of methods on the same trials: an ablation table",
        description="Each method of --chain against the one before it (or --base), on the trials both ran (same "
        "start and goal): success and stuck rates and the paired difference with its 95%% bootstrap interval, "
        "per family (Sim, Held-out). Methods as METHOD:DATA, as in the evaluation's rows.",
    )
    c.add_argument("dirs", nargs="+", type=Path, help="evaluation folders (their trials are combined)")
    c.add_argument("--chain", nargs="+", required=True, metavar="METHOD:DATA", help="methods in ablation order")
    c.add_argument("--base", metavar="METHOD:DATA", help="compare every method with this one instead")
    c.set_defaults(func=_compare)


def _export(args: argparse.Namespace) -> int:
    from exdof.eval.export import export_trials_lerobot

    info = export_trials_lerobot(args.dir, args.out)
    print(
        f"{args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} trials, {info['total_frames']} steps"
    )
    return 0


def open_loop_defaults() -> dict:
    """The defaults of :func:`exdof.eval.offline.open_loop`'s keyword arguments, by name (what
    ``exdof eval open-loop`` uses for an option not given)."""
    import inspect

    from exdof.eval.offline import open_loop

    params = inspect.signature(open_loop).parameters.values()
    return {p.name: p.default for p in params if p.default is not inspect.Parameter.empty}


def _open_loop(args: argparse.Namespace) -> int:
    import numpy as np

    from exdof.control.controllers import REFINE_ITERS
    from exdof.eval.offline import DOF, open_loop

    if args.refine_iters is not None and args.vunet is None:
        raise ConfigError(f"--refine-iters {args.refine_iters} refines through a VUNet: pass --vunet RUN")
    if args.vunet is not None and args.refine_iters is None:
        args.refine_iters = REFINE_ITERS
    defaults = open_loop_defaults()
    for key in ("mode", "pairs", "seed", "refine_lr"):
        if getattr(args, key) is None:
            setattr(args, key, defaults[key])
    options = {k: getattr(args, k) for k in ("mode", "pairs", "max_angle", "max_distance", "seed")}
    results, spun = {}, {}
    for item in args.runs:
        label, sep, path = item.partition("=")
        label, path = (label, path) if sep else (Path(item).name, item)
        refine = {"vunet": args.vunet, "refine_iters": args.refine_iters if args.vunet else 0}
        res = open_loop(
            path,
            args.data,
            **options,
            **refine,
            refine_lr=args.refine_lr,
            derotate=args.derotate,
            ensemble=args.ensemble,
        )
        results[label] = res
        if args.pure_rotation:
            spun[label] = _pure_rotation(label, path, args)
        print(f"{label}: {len(res.truth)} of {res.drawn} pairs from {args.data}")
        shown = [(label, res)] + ([(f"{label}+refine", res.refined)] if res.refined is not None else [])
        for name_, r in shown:
            err = np.linalg.norm(r.pred[:, :3] - r.truth[:, :3], axis=1)
            print(f"  {name_}: translation error median {100 * np.median(err):.1f} cm")
            print("  dof    corr  slope   rmse  std_truth")
            for name in DOF:
                m = r.metrics[name]
                print(f"  {name:6s} {m['corr']:5.2f} {m['slope']:6.2f} {m['rmse']:6.3f}  {m['std_truth']:.3f}")
    if args.out:
        _write_open_loop(args, options, results, spun)
    return 0


def _write_open_loop(args: argparse.Namespace, options: dict, results: dict, spun: dict) -> None:
    """``open_loop.json`` (settings, per run its metrics, provenance) and ``open_loop.png``."""
    from exdof.eval.offline import DOF
    from exdof.provenance import provenance
    from exdof.viz import policy_figure

    args.out.mkdir(parents=True, exist_ok=True)
    doc = {
        "data": str(args.data),
        "settings": {
            **options,
            "derotate": args.derotate,
            "ensemble": args.ensemble,
            "pure_rotation": args.pure_rotation,
            **(
                {"vunet": str(args.vunet), "refine_iters": args.refine_iters, "refine_lr": args.refine_lr}
                if args.vunet
                else {}
            ),
        },
        "runs": {
            label: {"run": item, **r.to_json(), **({"pure_rotation": spun[label].to_json()} if spun else {})}
            for (label, r), item in zip(results.items(), args.runs, strict=True)
        },
        "provenance": provenance(command="exdof eval open-loop"),
    }
    (args.out / "open_loop.json").write_text(json.dumps(doc, indent=1))
    scored = {}
    for k, r in results.items():
        scored[k] = r
        if r.refined is not None:
            scored[f"{k}+refine"] = r.refined
    rows = {
        k: {"pred": r.pred, "truth": r.truth, **{s: {d: r.metrics[d][s] for d in DOF} for s in ("corr", "slope")}}
        for k, r in scored.items()
    }
    policy_figure(rows, args.out / "open_loop.png")
    print(f"wrote {args.out / 'open_loop.json'} and {args.out / 'open_loop.png'}")


def _pure_rotation(label: str, run: str, args: argparse.Namespace):
    """Run and print :func:`~exdof.eval.offline.pure_rotation` for one policy."""
    from exdof.eval.offline import pure_rotation

    res = pure_rotation(
        run, args.data, max_angle=args.pure_rotation, seed=args.seed, derotate=args.derotate, ensemble=args.ensemble
    )
    print(f"  {label}: pure rotations up to {args.pure_rotation} rad ({len(res.truth)} views)")
    print("  axis   corr  slope")
    for axis, m in res.metrics.items():
        print(f"  {axis:6s} {m['corr']:5.2f} {m['slope']:6.2f}")
    print(f"  angle read / true (median) {res.angle_ratio:.2f}; translation read where there is none (median) "
          f"{100 * res.phantom_translation:.1f} cm")  # fmt: skip
    return res


def _protocol(args: argparse.Namespace) -> dict:
    """The protocol of ``exdof eval pose-reaching|object-reaching``: its name and its options
    with a flag, unset ones at the protocol's defaults."""
    from exdof.eval.protocols import ObjectReaching, PoseReaching

    if args.protocol == "pose-reaching":
        distance = PoseReaching.distance if args.distance is None else args.distance
        max_angle = PoseReaching.max_angle if args.max_angle is None else args.max_angle
        return {"name": args.protocol, "distance": list(distance), "max_angle": max_angle}
    x, y = (ObjectReaching.range_x, ObjectReaching.range_y) if args.range is None else args.range
    return {"name": args.protocol, "range_x": x, "range_y": y}


def _run(args: argparse.Namespace) -> int:
    from exdof.cli.common import parse_runs, parse_settings
    from exdof.eval.methods import load_manifest, resolve
    from exdof.eval.runner import EvalConfig, run_evaluation

    manifest = load_manifest(args.manifest) if args.manifest else None
    runs = {k: str(v) for k, v in parse_runs(args.runs).items()} if args.runs else None
    methods = resolve(args.methods, manifest, runs)
    extra = parse_settings(args.set)
    if extra:
        from dataclasses import replace

        methods = [m if not m.runs else replace(m, settings={**m.settings, **extra}) for m in methods]
    given = {k: getattr(args, k) for k in ("worlds", "trials", "seed", "steps", "period", "threads")}
    config = EvalConfig(
        protocol=_protocol(args),
        methods=methods,
        record=args.record,
        **{k: v for k, v in given.items() if v is not None},
    )
    result = run_evaluation(config, args.out, workers=args.workers, ray=args.ray, progress=not args.no_progress)
    print(
        f"{result['ran']} trials run, {result['skipped']} already done, in {result['seconds']:.0f} s: "
        f"{result['parquet']}\nreport: exdof eval report {args.out}"
    )
    return 0


def _compare(args: argparse.Namespace) -> int:
    from exdof.eval.report import load_trials_of, paired_difference

    def parse(text: str) -> tuple[str, str]:
        method, _, data = text.partition(":")
        return method, data

    cols = load_trials_of(args.dirs)
    chain = [parse(m) for m in args.chain]
    known = set(zip(cols["method"].tolist(), cols["data"].tolist(), strict=True))
    missing = [":".join(m) for m in chain + ([parse(args.base)] if args.base else []) if m not in known]
    if missing:
        raise ConfigError(f"no trials of {missing} in {[str(d) for d in args.dirs]}; they have {sorted(known)}")
    print("| family | method | vs | n | SR % | vs SR % | diff [95% CI] | stuck % | diff stuck [95% CI] |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for family in sorted(set(cols["family"].tolist())):
        for k, m in enumerate(chain):
            ref = parse(args.base) if args.base else (chain[k - 1] if k else None)
            if ref is None or ref == m:
                continue
            s = paired_difference(cols, ref, m, "success", family=family)
            t = paired_difference(cols, ref, m, "stuck", family=family)
            pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
            print(
                f"| {family} | {':'.join(m)} | {':'.join(ref)} | {s['n']} | {pct(s['b'])} | {pct(s['a'])} | "
                f"{100 * s['diff']:+.1f} [{100 * s['lo']:+.1f}, {100 * s['hi']:+.1f}] | {pct(t['b'])} | "
                f"{100 * t['diff']:+.1f} [{100 * t['lo']:+.1f}, {100 * t['hi']:+.1f}] |"
            )
    return 0


def _report(args: argparse.Namespace) -> int:
    from exdof.eval.report import write_report

    if len(args.dirs) > 1:
        from exdof.eval.runner import combine

        run_dir = combine(args.dirs, args.out.parent if args.out else args.dirs[0].parent / "combined")
    else:
        run_dir = args.dirs[0]
    path = write_report(run_dir, args.out)
    print(f"report: {path}")
    return 0
