"""Trained weights shipped inside the package: where they lie, how they are read, their layout
and its writer.

Layout (``exdof/assets/pretrained/<preset>/``)::

    provenance.json        per role: the source run, its resolved training config, seed, git
                           revision, step, validation metrics, and the command that retrains it;
                           per file: size and SHA-256
    vunet/  model.json  model.safetensors      a checkpoint folder (float16 weights)
    envnet/ model.json  model.safetensors
    objnet/ model.json  model.safetensors

Each role folder is a checkpoint folder, so :func:`exdof.models.load` and
``make_controller(..., runs=pretrained_runs("cpu"))`` take it as they take a training run; float16
weights are cast to the model's float32 on load. Nothing is downloaded: the files are part of the
wheel. ``exdof pretrained export`` writes them from trained runs (``exdof reproduce`` makes those):
:func:`exdof.cli.pretrained.export_runs` checks the controller settings and the runs' training
commands (it needs :mod:`exdof.control` and :mod:`exdof.train`, which sit above the models) and
writes with :func:`write_pretrained`, which owns the layout.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

from exdof.errors import CheckpointError, ConfigError

__all__ = [
    "PRETRAINED",
    "PRETRAINED_PRESET",
    "ROLES",
    "TrainCommand",
    "pretrained_provenance",
    "pretrained_runs",
    "pretrained_settings",
    "write_pretrained",
]

#: Where the shipped weights live (``exdof/assets/pretrained``).
PRETRAINED = Path(__file__).resolve().parents[1] / "assets" / "pretrained"
#: The roles shipped, in :func:`~exdof.control.make_controller`'s names.
ROLES = ("vunet", "envnet", "objnet")
#: The preset of the weights the package ships (a folder of :data:`PRETRAINED`).
PRETRAINED_PRESET = "cpu"


def pretrained_runs(preset: str = PRETRAINED_PRESET) -> dict[str, Path]:
    """The shipped runs of ``preset`` by role (``vunet``, ``envnet``, ``objnet``), each a
    checkpoint folder for :func:`exdof.models.load` or ``make_controller(runs=...)``."""
    root = PRETRAINED / preset
    if not (root / "provenance.json").exists():
        have = sorted(p.parent.name for p in PRETRAINED.glob("*/provenance.json"))
        raise CheckpointError(
            f"no shipped weights for preset {preset!r} (shipped: {have or 'none'}); write trained runs there "
            f"with `exdof pretrained export --runs vunet=RUN envnet=RUN objnet=RUN --out {root}`, or run "
            "`exdof control --runs ...` on your own runs"
        )
    runs = {role: root / role for role in ROLES if (root / role / "model.json").exists()}
    missing = [r for r in json.loads((root / "provenance.json").read_text())["roles"] if r not in runs]
    if missing:
        raise CheckpointError(
            f"{root} is incomplete: {missing} listed in provenance.json but missing; export the runs again"
        )
    return runs


def pretrained_provenance(preset: str = PRETRAINED_PRESET) -> dict:
    """The ``provenance.json`` of the shipped ``preset``."""
    pretrained_runs(preset)  # the clear error when it is missing
    return json.loads((PRETRAINED / preset / "provenance.json").read_text())


def pretrained_settings(preset: str = PRETRAINED_PRESET) -> dict:
    """The controller settings the shipped ``preset`` was exported with (``{}``: the defaults),
    as keyword arguments of :func:`exdof.control.make_controller`; list-valued fields such as
    ``gain`` come back as tuples."""
    doc = pretrained_provenance(preset).get("controller") or {}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()}


#: ``train_command(resolved_config) -> (line, misses)``: the ``exdof train`` line that retrains a
#: run of that resolved training config, and the fields the line cannot express.
TrainCommand = Callable[[dict], tuple[str, list[str]]]


def write_pretrained(
    runs: dict[str, str | Path],
    out: str | Path,
    command: str,
    dtype: str = "float16",
    max_mb: float = 25.0,
    extra: dict | None = None,
    controller: dict | None = None,
    train_command: TrainCommand | None = None,
) -> Path:
    """Write the latest checkpoints of ``runs`` (role -> training run folder) to ``out`` as
    shipped weights (``dtype`` ``float16`` or ``float32``), with ``provenance.json``.

    Args:
        command: the command that made the runs (recorded; e.g. the ``exdof reproduce`` line).
        max_mb: refuse to write more than this in all, ``provenance.json`` included (the
            package's size budget).
        extra: more provenance (e.g. the reproduction's data sizes), stored under ``"extra"``.
        controller: :class:`~exdof.control.ControllerConfig` settings the weights are meant to
            run with (e.g. ``{"gain": [0.5, 1.0], "mask_robot": True}``), already checked and
            JSON-ready, stored under ``"controller"`` and given back by
            :func:`pretrained_settings`.
        train_command: gives each run's ``train_command`` and ``train_command_misses`` from its
            resolved config (``None``: recorded as ``""`` and ``[]``).

    Returns ``out``. The folder is written beside as ``out.partial`` and renamed when complete;
    an existing ``out`` is replaced only if it is an export itself (never a run or a preset root).
    """
    out = Path(out)
    if dtype not in ("float16", "float32"):
        raise ConfigError(f"dtype must be float16 or float32, got {dtype!r}")
    bad = sorted(set(runs) - set(ROLES))
    if bad or not runs:
        raise ConfigError(f"unknown roles {bad}; roles: {ROLES}" if bad else f"no runs to export (runs: {runs!r})")
    if out.exists() and not _is_export(out):
        raise ConfigError(
            f"{out} exists and is not an exdof export (no provenance.json of one): not replacing it; "
            "pass a new --out folder"
        )
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        doc = _export_into(tmp, runs, command, dtype, extra, controller or {}, train_command)
        if doc["bytes"] > max_mb * 1e6:
            raise CheckpointError(
                f"the shipped weights would take {doc['bytes'] / 1e6:.1f} MB, more than {max_mb} MB: "
                "export float16 weights or smaller models"
            )
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    return out


def _is_export(folder: Path) -> bool:
    try:
        return json.loads((folder / "provenance.json").read_text()).get("format") == "exdof-pretrained"
    except (OSError, ValueError, AttributeError):
        return False


def _export_into(
    tmp: Path,
    runs: dict[str, str | Path],
    command: str,
    dtype: str,
    extra: dict | None,
    controller: dict,
    train_command: TrainCommand | None,
) -> dict:
    from exdof.models.io import cast_weights, checkpoint_dir, read_model_json, role_of
    from exdof.provenance import provenance, sha256_file

    doc: dict = {
        "format": "exdof-pretrained",
        "version": 1,
        "command": command,
        "dtype": dtype,
        "exported": provenance(),
        "roles": {},
        "controller": controller,
        "extra": extra or {},
    }
    total = 0
    for role, run in runs.items():
        run = Path(run)
        ckpt = checkpoint_dir(run)
        desc = read_model_json(ckpt)
        kind = role_of(desc, run)
        if kind != role:
            raise CheckpointError(f"{run} is a {kind} run, given as the {role} run")
        d = tmp / role
        d.mkdir()
        shutil.copyfile(ckpt / "model.json", d / "model.json")
        cast_weights(ckpt / "model.safetensors", d / "model.safetensors", dtype)
        cfg_path, met_path = run / "config.json", run / "metrics.json"
        cfg = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
        cfg_t = cfg.get("config", {})
        command_line, unexpressed = train_command(cfg_t) if train_command else ("", [])
        files = {}
        for f in sorted(d.iterdir()):
            files[f.name] = {"bytes": f.stat().st_size, "sha256": sha256_file(f)}
            total += f.stat().st_size
        doc["roles"][role] = {
            "source": str(run),
            "checkpoint": ckpt.name,
            "step": desc.get("step"),
            "seed": cfg_t.get("seed"),
            "data": cfg_t.get("data"),
            "val_data": cfg_t.get("val_data"),
            "vunet_checkpoint": cfg.get("vunet_checkpoint"),
            "train_command": command_line,
            "train_command_misses": unexpressed,
            "config": cfg_t,
            "provenance": cfg.get("provenance"),
            "metrics": json.loads(met_path.read_text()) if met_path.exists() else None,
            "files": files,
        }
    text = json.dumps(doc, indent=1)
    doc["bytes"] = total + len(text.encode()) + 20
    (tmp / "provenance.json").write_text(json.dumps(doc, indent=1))
    return doc
