"""Trained weights shipped inside the package, and the tool that makes them.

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
wheel. ``exdof pretrained export`` writes them from trained runs (``exdof reproduce`` makes those).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from exdof.errors import ExdofError

__all__ = ["PRETRAINED", "ROLES", "export_runs", "pretrained_provenance", "pretrained_runs", "pretrained_settings"]

#: Where the shipped weights live.
PRETRAINED = Path(__file__).resolve().parent / "assets" / "pretrained"
#: The roles shipped, in :func:`~exdof.control.make_controller`'s names.
ROLES = ("vunet", "envnet", "objnet")


def pretrained_runs(preset: str = "cpu") -> dict[str, Path]:
    """The shipped runs of ``preset`` by role (``vunet``, ``envnet``, ``objnet``), each a
    checkpoint folder for :func:`exdof.models.load` or ``make_controller(runs=...)``."""
    root = PRETRAINED / preset
    if not (root / "provenance.json").exists():
        have = sorted(p.parent.name for p in PRETRAINED.glob("*/provenance.json"))
        raise ExdofError(
            f"no shipped weights for preset {preset!r} (shipped: {have or 'none'}); write trained runs there "
            f"with `exdof pretrained export --runs vunet=RUN envnet=RUN objnet=RUN --out {root}`, or run "
            "`exdof control --runs ...` on your own runs"
        )
    runs = {role: root / role for role in ROLES if (root / role / "model.json").exists()}
    missing = [r for r in json.loads((root / "provenance.json").read_text())["roles"] if r not in runs]
    if missing:
        raise ExdofError(f"{root} is incomplete: {missing} listed in provenance.json but missing")
    return runs


def pretrained_provenance(preset: str = "cpu") -> dict:
    """The ``provenance.json`` of the shipped ``preset``."""
    pretrained_runs(preset)  # the clear error when it is missing
    return json.loads((PRETRAINED / preset / "provenance.json").read_text())


def pretrained_settings(preset: str = "cpu") -> dict:
    """The controller settings the shipped ``preset`` was exported with (``{}``: the defaults),
    as keyword arguments of :func:`exdof.control.make_controller`; list-valued fields such as
    ``gain`` come back as tuples."""
    doc = pretrained_provenance(preset).get("controller") or {}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()}


def export_runs(
    runs: dict[str, str | Path],
    out: str | Path,
    command: str,
    dtype: str = "float16",
    max_mb: float = 25.0,
    extra: dict | None = None,
    controller: dict | None = None,
) -> Path:
    """Write the latest checkpoints of ``runs`` (role -> training run folder) to ``out`` as
    shipped weights (``dtype`` ``float16`` or ``float32``), with ``provenance.json``.

    Args:
        command: the command that made the runs (recorded; e.g. the ``exdof reproduce`` line).
        max_mb: refuse to write more than this in all, ``provenance.json`` included (the
            package's size budget).
        extra: more provenance (e.g. the reproduction's data sizes), stored under ``"extra"``.
        controller: :class:`~exdof.control.ControllerConfig` settings the weights are meant to
            run with (e.g. ``{"gain": [0.5, 1.0], "mask_robot": True}``), stored under
            ``"controller"`` and given back by :func:`pretrained_settings`.

    Returns ``out``. The folder is written beside as ``out.partial`` and renamed when complete;
    an existing ``out`` is replaced only if it is an export itself (never a run or a preset root).
    """
    out = Path(out)
    if dtype not in ("float16", "float32"):
        raise ExdofError(f"dtype must be float16 or float32, got {dtype!r}")
    bad = sorted(set(runs) - set(ROLES))
    if bad or not runs:
        raise ExdofError(f"unknown roles {bad}; roles: {ROLES}" if bad else "no runs to export")
    if out.exists() and not _is_export(out):
        raise ExdofError(f"{out} exists and is not an exdof export (no provenance.json of one): not replacing it")
    controller = _check_settings(controller or {})
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        doc = _export_into(tmp, runs, command, dtype, extra, controller)
        if doc["bytes"] > max_mb * 1e6:
            raise ExdofError(f"the shipped weights would take {doc['bytes'] / 1e6:.1f} MB, more than {max_mb} MB")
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


def _check_settings(settings: dict) -> dict:
    """``settings`` if they build a :class:`~exdof.control.ControllerConfig`, JSON-ready."""
    from exdof.control.controllers import controller_config

    try:
        controller_config(**settings)
    except TypeError as exc:
        raise ExdofError(f"controller settings {settings}: {exc}") from exc
    return json.loads(json.dumps(settings))


def _export_into(
    tmp: Path, runs: dict[str, str | Path], command: str, dtype: str, extra: dict | None, controller: dict
) -> dict:
    from exdof.models.io import _read_json, cast_weights, checkpoint_dir, role_of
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
        desc = _read_json(ckpt / "model.json")
        kind = role_of(desc, run)
        if kind != role:
            raise ExdofError(f"{run} is a {kind} run, given as the {role} run")
        d = tmp / role
        d.mkdir()
        shutil.copyfile(ckpt / "model.json", d / "model.json")
        cast_weights(ckpt / "model.safetensors", d / "model.safetensors", dtype)
        cfg_path, met_path = run / "config.json", run / "metrics.json"
        cfg = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
        cfg_t = cfg.get("config", {})
        command_line, unexpressed = _train_command(cfg_t)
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


#: ``exdof train`` flags of TrainConfig fields (cli/train.py); other fields have no flag.
_FLAGS = {
    "vunet": "--vunet",
    "arch": "--arch",
    "mode": "--mode",
    "max_angle": "--max-angle",
    "goal_curriculum": "--goal-curriculum",
    "reverse_goals": "--reverse-goals",
    "goal_min_index": "--goal-min-index",
    "goal_max_index": "--goal-max-index",
    "init": "--init",
    "steps": "--steps",
    "batch": "--batch",
    "lr": "--lr",
    "seed": "--seed",
    "size": "--size",
    "widths": "--widths",
    "pool_scales": "--pool-scales",
    "workers": "--workers",
    "checkpoint_every": "--checkpoint-every",
    "val_every": "--val-every",
}


def _train_command(cfg: dict) -> tuple[str, list[str]]:
    """``(line, misses)``: the ``exdof train`` line that retrains a run of resolved config ``cfg``
    (its data, preset, and every setting with a flag that differs from the preset's default, plus
    steps, seed, mode and vunet always), and the fields that differ from the defaults but have no
    flag (the line alone does not reproduce those; the recorded config does)."""
    import shlex

    if not cfg or "model" not in cfg or "preset" not in cfg or not cfg.get("data"):
        return "", []
    from exdof.train.configs import flat_config, resolve

    cfg = flat_config(cfg)  # either layout of config.json, by flat name (the flags' names)
    try:
        base = resolve(
            cfg["model"], cfg["preset"], data=tuple(cfg["data"]), out=cfg.get("out", "RUN"), vunet=cfg.get("vunet")
        ).flat()
    except ValueError:
        return "", []
    parts = ["exdof", "train", cfg["model"], "--preset", cfg["preset"], "--data", *map(str, cfg["data"])]
    if cfg.get("val_data"):
        parts += ["--val-data", *map(str, cfg["val_data"])]
    parts += ["--out", str(cfg.get("out", "RUN"))]
    for key, flag in _FLAGS.items():
        value = cfg.get(key)
        if value is None or (value == base.get(key) and key not in ("steps", "seed", "mode", "vunet")):
            continue
        parts += [flag, *map(str, value)] if isinstance(value, list | tuple) else [flag, str(value)]
    skip = {"model", "preset", "data", "val_data", "out", *_FLAGS}
    misses = sorted(k for k, v in cfg.items() if k not in skip and v != base.get(k))
    return shlex.join(parts), misses
