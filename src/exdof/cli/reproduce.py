"""``exdof reproduce``: the paper's experiments from nothing, stage by stage (resumable)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from exdof.reproduce import CELLS, EVAL_JOBS, REPRODUCE_PRESETS, STAGES
    from exdof.train.configs import MODELS

    p = sub.add_parser(
        "reproduce",
        help="collect the data, train every model, run both protocols and write the report",
        description=(
            "Reproduce the paper's Tables I and II from nothing: GS and Arm data, VUNet/EnvNet/ObjNet/IL on the gs-, "
            "gs+ and arm cells, both evaluation protocols with every method, and DIR/report.md. Every stage resumes: "
            "rerun the same command after a stop. DIR/reproduce.json records what each stage made."
        ),
    )
    p.add_argument("--preset", choices=sorted(REPRODUCE_PRESETS), default="smoke", help="smoke, cpu or paper")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--stage", nargs="+", choices=STAGES, help="run only these stages (default: all, in order)")
    p.add_argument("--cells", nargs="+", choices=[c for c, _, _ in CELLS], help="train only these cells (default: all)")
    p.add_argument("--models", nargs="+", choices=MODELS, help="train only these models (default: all)")
    p.add_argument(
        "--jobs", nargs="+", choices=EVAL_JOBS, help="run only these evaluation jobs (default: all; pose_ro is RO)"
    )
    p.add_argument(
        "--bundle",
        type=Path,
        help="carry the finished work in this folder (e.g. in a git checkout) when DIR does not persist: "
        "restored into DIR first, written after each training run and evaluation job (exdof.reproduce.bundle)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", help="training device (default: cuda if available)")
    p.add_argument(
        "--parallel",
        type=int,
        help="training runs at once, each in its own process with its share of the cores (default: the preset's; "
        "logs in DIR/logs)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exdof.reproduce import STAGES, reproduce

    options = {k: getattr(args, k) for k in ("seed", "device", "cells", "models", "jobs", "bundle", "parallel")}
    doc = reproduce(args.preset, args.out, tuple(args.stage or STAGES), **options)
    for name, st in doc["stages"].items():
        print(f"{name}: {st['seconds']:.0f} s")
    if "report" in doc["stages"]:
        print(f"report: {doc['stages']['report']['made']['report']}")
    return 0
