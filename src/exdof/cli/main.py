"""``exdof`` console script: dispatches to one module per command group."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from exdof._version import __version__
from exdof.cli import control, data, demo, eval, reproduce, sim, train, vcr
from exdof.errors import ExdofError

COMMANDS = {
    "vcr": vcr,
    "sim": sim,
    "data": data,
    "train": train,
    "control": control,
    "eval": eval,
    "reproduce": reproduce,
    "demo": demo,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exdof",
        description="Ex-DoF: 6-DoF vision-based control from 3-DoF wheeled-robot data by virtual camera rotation.",
    )
    parser.add_argument("--version", action="version", version=f"exdof {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ExdofError as exc:
        print(f"exdof {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
