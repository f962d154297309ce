"""``exdof data``: dataset commands (``check``; importers, ``info`` and ``preview`` follow)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="datasets: check (verify checksums)")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    c = dsub.add_parser("check", help="verify every episode's checksums; exit 1 if anything is corrupt or missing")
    c.add_argument("dir", type=Path, help="dataset folder")
    c.set_defaults(func=run_check)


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
