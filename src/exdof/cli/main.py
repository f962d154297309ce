"""``exdof`` console script: dispatches to one module per command group.

Errors are turned into messages here, once: an :class:`~exdof.errors.ExdofError` (every error
exdof raises on purpose) or a ``FileNotFoundError`` (a path given that is not there) prints one
line, ``exdof COMMAND: error: MESSAGE``, on stderr and exits with status 2, as argparse does for
bad flags. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from exdof._version import __version__
from exdof.cli import control, data, demo, eval, reproduce, robot, sim, train, vcr
from exdof.errors import ExdofError

COMMANDS = {
    "vcr": vcr,
    "sim": sim,
    "data": data,
    "train": train,
    "control": control,
    "robot": robot,  # capture-goal, record, calibrate-camera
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


#: Commands that may drive a real arm: the address is tried first (:func:`control.preflight`).
ARM_COMMANDS = ("control", "capture-goal", "record")
#: The exit status of a command stopped by an error (argparse's for bad flags).
ERROR_STATUS = 2


def error_line(command: str, exc: BaseException) -> str:
    """``exdof COMMAND: error: MESSAGE`` on one line (a multi-line message joined with spaces)."""
    message = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"exdof {command}: error: {message or type(exc).__name__}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``exdof`` command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in ARM_COMMANDS and (problem := control.preflight(argv)):
        print(f"exdof {argv[0]}: error: {problem}", file=sys.stderr)  # before torch and the networks load
        return ERROR_STATUS
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ExdofError, FileNotFoundError) as exc:
        print(error_line(args.command, exc), file=sys.stderr)
        return ERROR_STATUS


if __name__ == "__main__":
    sys.exit(main())
