"""The writing side of ``exdof pretrained export``: the shipped weights from trained runs, with
the controller settings checked against :class:`~exdof.control.ControllerConfig` and each run's
``exdof train`` line recorded.

It sits in the CLI layer because it needs both :mod:`exdof.control` (the settings) and
:mod:`exdof.train` plus ``exdof train``'s flags (the training command); the layout of the
shipped weights and their reading belong to :mod:`exdof.models.pretrained`.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from exdof.cli.train import config_flags
from exdof.control.controllers import controller_config
from exdof.errors import ConfigError, ControllerError
from exdof.models.pretrained import write_pretrained
from exdof.train.configs import flat_config, resolve

__all__ = ["export_runs", "train_command"]


def export_runs(
    runs: dict[str, str | Path], out: str | Path, command: str, controller: dict | None = None, **options
) -> Path:
    """:func:`~exdof.models.pretrained.write_pretrained` of ``runs`` (role -> training run folder)
    to ``out``, with the ``controller`` settings checked against
    :class:`~exdof.control.ControllerConfig` and each run's ``exdof train`` line recorded.

    Args:
        command: the command that made the runs (recorded; e.g. the ``exdof reproduce`` line).
        controller: the settings the weights are meant to run with (e.g.
            ``{"gain": [0.5, 1.0], "mask_robot": True}``).
        options: ``dtype``, ``max_mb`` and ``extra``, as for
            :func:`~exdof.models.pretrained.write_pretrained`.

    Returns ``out``, as :func:`~exdof.models.pretrained.write_pretrained` writes it.
    """
    settings = _check_settings(controller or {})
    return write_pretrained(runs, out, command, controller=settings, train_command=train_command, **options)


def _check_settings(settings: dict) -> dict:
    """``settings`` if they build a :class:`~exdof.control.ControllerConfig`, JSON-ready."""
    try:
        controller_config(**settings)
    except TypeError as exc:
        raise ControllerError(f"controller settings {settings}: {exc}") from exc
    return json.loads(json.dumps(settings))


def train_command(cfg: dict) -> tuple[str, list[str]]:
    """``(line, misses)``: the ``exdof train`` line that retrains a run of resolved config ``cfg``
    (its data, preset, and every setting with a flag that differs from the preset's default, plus
    steps, seed, mode and vunet always), and the fields that differ from the defaults but have no
    flag (the line alone does not reproduce those; the recorded config does)."""
    if not cfg or "model" not in cfg or "preset" not in cfg or not cfg.get("data"):
        return "", []
    cfg = flat_config(cfg)  # either layout of config.json, by flat name (the flags' names)
    try:
        base = resolve(
            cfg["model"], cfg["preset"], data=tuple(cfg["data"]), out=cfg.get("out", "RUN"), vunet=cfg.get("vunet")
        ).flat()
    except ConfigError:
        return "", []
    parts = ["exdof", "train", cfg["model"], "--preset", cfg["preset"], "--data", *map(str, cfg["data"])]
    if cfg.get("val_data"):
        parts += ["--val-data", *map(str, cfg["val_data"])]
    parts += ["--out", str(cfg.get("out", "RUN"))]
    flags = config_flags()
    for key, flag in flags.items():
        value = cfg.get(key)
        if value is None or (value == base.get(key) and key not in ("steps", "seed", "mode", "vunet")):
            continue
        parts += [flag, *map(str, value)] if isinstance(value, list | tuple) else [flag, str(value)]
    skip = {"model", "preset", "data", "val_data", "out", *flags}
    misses = sorted(k for k, v in cfg.items() if k not in skip and v != base.get(k))
    return shlex.join(parts), misses
