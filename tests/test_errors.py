"""The error taxonomy (:mod:`exdof.errors`): every deliberate error is an ``ExdofError``
subclass that is also the builtin a caller expects, and the CLI prints it as one line."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

import exdof
from exdof import errors
from exdof.cli import vcr
from exdof.cli.main import ERROR_STATUS, main

SRC = Path(exdof.__file__).parent
#: Builtins never raised directly: each has an ExdofError subclass that also derives from it
#: (see the table in exdof.errors). ``ExdofError`` itself is the base, not an error kind.
FORBIDDEN = {"ValueError", "RuntimeError", "KeyError", "FileNotFoundError", "ExdofError"}


def _raised_name(node: ast.Raise) -> str | None:
    """The class name in ``raise Name(...)`` or ``raise Name``; None for anything else."""
    exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
    return exc.id if isinstance(exc, ast.Name) else None


def direct_raises(root: Path = SRC) -> list[str]:
    """``path:line: raise Name`` of every builtin in :data:`FORBIDDEN` raised directly under ``root``."""
    sites = []
    for path in sorted(root.rglob("*.py")):
        found = [
            (node.lineno, name)
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path)))
            if isinstance(node, ast.Raise) and (name := _raised_name(node)) in FORBIDDEN
        ]
        sites += [f"{path.relative_to(root.parent)}:{line}: raise {name}" for line, name in sorted(found)]
    return sites


def test_no_bare_builtin_errors_are_raised():
    sites = direct_raises()
    assert not sites, (
        f"{len(sites)} deliberate errors are not ExdofError subclasses (pick one from exdof.errors):\n"
        + "\n".join(sites)
    )


def test_the_scan_finds_direct_raises(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text(
        "def f(x):\n"
        "    if x:\n"
        "        raise ValueError(f'bad {x}')\n"
        "    raise KeyError\n"
        "def g():\n"
        "    raise ConfigError('fine')\n"
        "def h(exc):\n"
        "    raise exc\n"
    )
    assert direct_raises(pkg) == ["pkg/m.py:3: raise ValueError", "pkg/m.py:4: raise KeyError"]


def _error_classes() -> list[type]:
    return [obj for _, obj in inspect.getmembers(errors, inspect.isclass) if obj.__module__ == errors.__name__]


def test_every_error_is_an_exdof_error_and_a_builtin():
    classes = _error_classes()
    assert sorted(c.__name__ for c in classes) == sorted(errors.__all__)
    for cls in classes:
        if cls is errors.ExdofError:
            continue
        assert issubclass(cls, errors.ExdofError), cls
        builtins = [
            b for b in cls.__mro__ if b.__module__ == "builtins" and b not in (Exception, BaseException, object)
        ]
        assert builtins, f"{cls.__name__} derives from no builtin a caller would catch"
        assert cls.__name__ in errors.__doc__, f"{cls.__name__} is missing from the table in exdof.errors"


def test_the_package_exports_every_error():
    for name in errors.__all__:
        assert getattr(exdof, name) is getattr(errors, name) and name in exdof.__all__, name


def test_errors_keep_their_names_where_they_were_defined():
    from exdof.control.controllers import ControllerError
    from exdof.data.store import DatasetError
    from exdof.models.io import CheckpointError
    from exdof.sim.world import RenderError
    from exdof.train.run import TrainError

    assert ControllerError is errors.ControllerError and DatasetError is errors.DatasetError
    assert CheckpointError is errors.CheckpointError and RenderError is errors.RenderError
    assert TrainError is errors.TrainError


def test_unknown_key_error_is_a_key_error_with_a_plain_message():
    exc = errors.UnknownKeyError("cannot group by ['x']")
    assert isinstance(exc, KeyError) and isinstance(exc, ValueError) and isinstance(exc, errors.ConfigError)
    assert str(exc) == "cannot group by ['x']"  # not KeyError's quoted repr


def test_library_errors_are_the_subclasses(tmp_path):
    from exdof.eval.report import load_trials, summarize
    from exdof.sim.worlds import parse_world_name

    with pytest.raises(errors.WorldError, match=r"arm/0\.\.arm/2"):
        parse_world_name("arm/7")
    with pytest.raises(errors.MissingFileError, match="run the evaluation"):
        load_trials(tmp_path)
    with pytest.raises(errors.UnknownKeyError, match="nope"):
        summarize({"success": []}, by=("nope",))


@pytest.mark.parametrize(
    "exc",
    [
        errors.ConfigError("speed must be in (0, 1],\n  got 2.0"),
        errors.MissingFileError("no trials at /x: run the evaluation first"),
        FileNotFoundError(2, "No such file or directory", "/nowhere/run"),
    ],
)
def test_cli_prints_an_error_as_one_line(exc, monkeypatch, capsys):
    def fail(args):
        raise exc

    monkeypatch.setattr(vcr, "run", fail)
    assert main(["vcr", "-o", "unused.png"]) == ERROR_STATUS == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert captured.out == "" and len(lines) == 1, captured.err
    assert lines[0].startswith("exdof vcr: error: ")
    assert " ".join(str(exc).split()) in " ".join(lines[0].split())


def test_cli_leaves_bugs_their_traceback(monkeypatch):
    def fail(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(vcr, "run", fail)
    with pytest.raises(ZeroDivisionError):
        main(["vcr", "-o", "unused.png"])
